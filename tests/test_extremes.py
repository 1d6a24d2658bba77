"""Stability at the extremes (docs/performance.md, "Stability at the extremes").

References: the exact leapfrog stability limit of one bonded pair, 2 / omega with
omega^2 = 2k/m (the estimate is exact there, tests/test_timestep.py), so 1.5x the
limit amplifies every step by |a| + sqrt(a^2 - 1) = 6.85 (a = 1 - (omega dt)^2 / 2);
conservation of the leapfrog energy balance (jaxdem.io.total_energy) for undamped
runs; momentum conservation of a symmetric head-on impact (equal and opposite
rebound speeds, at most the incoming speed: no energy created); float32's spacing
|x| 2^-23 at coordinate x; the working precision's normal range."""
import dataclasses

import h5py
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.extremes import recentre
from jaxdem.io import total_energy

R = 0.01


def bonded_pair(dt=None, force=False, precision="float32", t_end=2e-3):
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=np.inf, r_infl=2.0)
    body = jd.Body("pair", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=R,
                   velocity=(0.0, 0.0, 0.0))
    run = jd.Run(precision=precision, dt=dt, force_dt=force, contact_coordination=1, t_end=t_end,
                 frame_interval=t_end / 40, chunk_steps=100)
    return jd.Scene([mat], [body], run=run)


def head_on(v, mat=None, offset=(0.0, 0.0, 0.0), precision="float32", gap=0.05, t_end=None):
    mat = mat or jd.Material("g", density=2500.0, young=1e7)
    pos = np.array([[-R * (1 + gap), 0, 0], [R * (1 + gap), 0, 0]]) + np.asarray(offset)
    bodies = [jd.Body("a", mat.name, lattice="explicit", positions=pos[:1], radius=R, velocity=(v, 0, 0)),
              jd.Body("b", mat.name, lattice="explicit", positions=pos[1:], radius=R, velocity=(-v, 0, 0))]
    t_end = t_end or 6 * R / v
    return jd.Scene([mat], bodies, run=jd.Run(t_end=t_end, frame_interval=t_end / 200, precision=precision))


# ------------------------------------------------------------------ time step


def test_dt_just_under_the_limit_is_stable():
    limit = jd.build(bonded_pair()).dt_info["limit"]
    sc = bonded_pair(dt=0.99 * limit, t_end=600 * limit)
    v = np.array([[-1e-3, 0, 0], [1e-3, 0, 0]])
    model = jd.build(sc)
    p = model.params()
    st = model.run(p, model.init_state(p, velocity=v), 600, model.topology())
    gap = float(np.linalg.norm(np.asarray(st.x[1] - st.x[0]))) - 2 * R
    # amplitude of the oscillation: v / omega ~ 1e-3 / (2 / limit) ~ 3e-8 m; bounded
    assert np.isfinite(gap) and abs(gap) < 1e-6


def test_dt_one_and_a_half_times_the_limit_is_refused():
    limit = jd.build(bonded_pair()).dt_info["limit"]
    with pytest.raises(jd.SceneError) as e:
        jd.build(bonded_pair(dt=1.5 * limit))
    assert e.value.field == "run.dt" and "stability limit" in str(e.value) and "force_dt" in str(e.value)


def test_forced_blow_up_is_detected_and_the_good_frames_kept(tmp_path):
    # a grain strikes the bonded pair and excites its bond, which at 1.5x the limit
    # grows 6.85x per step: float32 overflows within a few hundred steps
    sc = bonded_pair()
    striker = jd.Body("striker", "s", lattice="explicit", positions=[[-2.1 * R, R, R]], radius=R,
                      velocity=(0.1, 0, 0))
    sc = dataclasses.replace(sc, bodies=[sc.bodies[0], striker])
    limit = jd.build(sc).dt_info["limit"]
    # (health checks off: they would stop it earlier, tests/test_health.py)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=1.5 * limit, force_dt=True,
                                                         t_end=2100 * limit, frame_interval=10.5 * limit,
                                                         chunk_steps=100, health="off"))
    out = tmp_path / "blowup.h5"
    with pytest.raises(jd.SimulationError) as e:
        jd.simulate(sc, out)
    msg = str(e.value)
    assert "non-finite" in msg and "good frames kept" in msg
    with h5py.File(out, "r") as f:
        x = f["frames/position"][...]
    assert len(x) > 0 and np.all(np.isfinite(x))


# ------------------------------------------------------------------ impacts


@pytest.mark.parametrize("v", [10.0, 100.0, 1000.0])
def test_head_on_impacts_never_pass_through(v):
    res = jd.simulate(head_on(v))
    assert res.model.dt_info["limited_by"] == "impact"
    x = res.frames["position"][:, :, 0]
    d = x[:, 1] - x[:, 0]
    assert np.all(d > 0)                                   # the order never changes
    rebound = res.frames["velocity"][-1, :, 0]
    assert rebound[0] < 0 < rebound[1]                     # they came back apart
    assert rebound[1] == pytest.approx(-rebound[0], rel=1e-4)  # momentum
    # no energy created by the barrier (at most the incoming speed, within 5 %)
    assert 0.5 * v < rebound[1] < 1.05 * v


def test_impact_beyond_the_barrier_capacity_is_refused():
    with pytest.raises(jd.SceneError) as e:
        jd.build(head_on(3000.0))
    assert e.value.field == "bodies[0].velocity" and "barrier" in str(e.value)


# ------------------------------------------------------------------ materials


def test_stiffness_contrast_of_1e4_conserves_energy():
    soft = jd.Material("soft", density=2500.0, young=1e6)
    stiff = jd.Material("stiff", density=2500.0, young=1e10)
    pos = np.array([[-R * 1.02, 0, 0], [R * 1.02, 0, 0]])
    bodies = [jd.Body("a", "soft", lattice="explicit", positions=pos[:1], radius=R, velocity=(0.5, 0, 0)),
              jd.Body("b", "stiff", lattice="explicit", positions=pos[1:], radius=R, velocity=(-0.5, 0, 0))]
    sc = jd.Scene([soft, stiff], bodies, run=jd.Run(t_end=0.0015, frame_interval=5e-5, precision="float64"))
    res = jd.simulate(sc)
    e = total_energy(res.energy)
    assert np.all(np.isfinite(e))
    assert np.max(np.abs(e - e[0])) < 1e-3 * e[0]
    v = res.frames["velocity"][-1, :, 0]
    assert v[0] < 0 < v[1] and v[1] == pytest.approx(-v[0], rel=1e-6)


# ------------------------------------------------------------------ far from the origin


def test_far_from_the_origin_in_float32():
    ref = jd.simulate(head_on(1.0, t_end=0.005)).frames["velocity"][-1, 1, 0]
    # 1 km: coordinates rounded to 6e-5 m at t = 0, 0.6 % of the 1 mm gap; the
    # relative motion (x0 + u, exact differences) is unchanged to 1 %
    near = jd.simulate(head_on(1.0, offset=(1e3, -1e3, 1e3), t_end=0.005)).frames["velocity"][-1, 1, 0]
    assert near == pytest.approx(ref, rel=1e-2)
    # 100 km: the spacing of float32 there (7.8 mm) is most of a radius; the initial
    # positions themselves are off by up to 3.9 mm
    sc = head_on(1.0, offset=(1e5, 0, 0), t_end=0.005)
    model = jd.build(sc)
    x32 = np.asarray(model.init_state(model.params()).x0, np.float64)
    err = np.abs(x32 - model.a["position"]).max()
    assert 0.1 * R < err <= 0.5 * np.spacing(np.float32(1e5))
    # the remedy: recentre the scene (float64 shift), run, add the origin back
    moved, origin = recentre(sc)
    res = jd.simulate(moved)
    assert res.frames["velocity"][-1, 1, 0] == pytest.approx(ref, rel=1e-4)
    np.testing.assert_allclose(origin, [1e5, 0, 0], atol=1e-9)


# ------------------------------------------------------------------ near-zero scales


@pytest.mark.parametrize("radius", [1e-12, 1e-30])
def test_near_zero_radius_is_refused(radius):
    mat = jd.Material("g", density=2500.0, young=1e7)
    body = jd.Body("dust", "g", lattice="explicit", positions=[[0, 0, 0], [3 * radius, 0, 0]], radius=radius)
    with pytest.raises(jd.SceneError) as e:
        jd.build(jd.Scene([mat], [body]))
    assert e.value.field == "bodies[0].radius" and e.value.value == radius
    assert "float32" in str(e.value)


def test_near_zero_mass_is_refused_and_float64_accepts_what_float32_cannot():
    mat = jd.Material("g", density=1e-30, young=1e7)
    body = jd.Body("light", "g", lattice="explicit", positions=[[0, 0, 0], [0.03, 0, 0]], radii=[0.01, 0.01])
    with pytest.raises(jd.SceneError) as e:
        jd.build(jd.Scene([mat], [body]))
    assert e.value.field == "bodies[0].radii[0]" and "mass" in str(e.value)
    import jax
    with jax.enable_x64(True):
        jd.build(jd.Scene([mat], [body], run=jd.Run(precision="float64")))
