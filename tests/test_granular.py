"""Granular physics beyond Eq. 5 (jaxdem.granular): the Cundall-Strack
tangential spring with history, grain rotations and rolling resistance.

References, all analytic for a rigid sphere or a rigid clump (I = 2/5 m R^2):
- a block on an incline: at rest for tan(theta) < mu, sliding with the acceleration
  g (sin(theta) - mu cos(theta)) above;
- a sphere launched sliding on a plane: friction mu g slows it until it rolls, at
  5/7 of its initial speed (its angular momentum about the contact point is
  conserved); with a rolling torque capped at mu_r R m g it then slows at
  (5/7) mu_r g;
- oblique impact of a sphere on a wall with a linear tangential spring of
  k_t = 2/7 k_n (tangential and normal periods equal): with
  psi = v_c / (7/2 mu (1 + e) v_n) (v_c the slip speed of the contact point) the
  contact sticks throughout for psi_in <= 1/2 and the slip reverses, psi_out =
  -psi_in, and slides throughout above, psi_out = psi_in - 1 (the Coulomb impulse
  mu J_n); in both the translational and rotational changes share the slip change
  as 2/7 : 5/7 (Maw, Barber & Fawcett 1976; Thornton et al. 2013);
- central finite differences for gradients through a run; a run whose list is
  rebuilt often equals one that never rebuilds (the springs follow their pairs).

Float64 throughout; the tolerances are stated where they are used.
"""
import dataclasses

import h5py

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem.io import total_energy
from conftest import run_frames

R = 0.01
G = 9.81


def sphere_on_floor(v=(1.0, 0, 0), mu=0.3, tangential="history", rolling=0.0, z=R, damping=0.3, **run):
    mat = jd.Material("g", density=2500.0, young=1e7, friction=mu, damping_ratio=damping,
                      rolling_friction=rolling)
    body = jd.Body("s", "g", lattice="explicit", positions=[[0, 0, z]], radius=R, velocity=v)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7, friction=mu)
    # the stability rule alone (contact_steps = 0): rolling and sliding, not collisions;
    # the default would take 36x the steps
    kw = dict(precision="float64", tangential=tangential, rotations=True, contact_steps=0)
    kw.update(run)
    return jd.Scene([mat], [body], [floor], run=jd.Run(**kw))


@pytest.mark.parametrize("tangential", ["history", "eq5"])
def test_sliding_sphere_rolls_at_five_sevenths(x64, tangential):
    """v_final = 5/7 v0 and w R = v (rolling without slip), for both tangential
    laws; while sliding the deceleration is mu g (Eq. 5 too: its slip speed is far
    above mu |P| / eta). Tolerances: 2e-4 on 5/7 (the sphere starts just touching and
    sinks by m g / k_n = 1e-7 m, whose small bounce perturbs the angular momentum at
    that level), 0.5 % on mu g (the frames' central differences)."""
    model = jd.build(sphere_on_floor(tangential=tangential, gravity=(0, 0, -G)))
    p = model.params()
    spf = 200
    _, fr, _ = run_frames(model, p, model.init_state(p), 80, spf)
    v, w = fr["velocity"][:, 0, 0], fr["angular_velocity"][:, 0, 1]
    assert v[-1] == pytest.approx(5 / 7, rel=2e-4)
    assert w[-1] * R == pytest.approx(v[-1], rel=1e-6)
    dt = spf * model.dt
    sliding = v - w * R > 0.1                    # well before the slip ends
    acc = -np.diff(v)[sliding[1:] & sliding[:-1]][2:] / dt
    np.testing.assert_allclose(acc, 0.3 * G, rtol=5e-3)
    assert np.all(np.abs(fr["angular_velocity"][:, 0, [0, 2]]) < 1e-12)   # spin about y only
    # the energy balance with sliding springs, torques and the rotational kinetic
    # energy: constant to 1e-9 of the energy dissipated, once the first small bounce
    # (the nonlinear normal law's O(dt^2)) has passed
    e = total_energy({k: fr[k] for k in fr})
    assert np.ptp(e[5:]) < 1e-9 * fr["dissipated"][-1]
    # rolling keeps (1 + 2/5)(5/7)^2 = 5/7 of the kinetic energy: 2/7 is dissipated
    assert fr["dissipated"][-1] == pytest.approx(fr["kinetic"][0] * 2 / 7, rel=2e-3)


def test_rolling_resistance_decelerates_at_five_sevenths_mu_r_g(x64):
    """Once rolling, a torque capped at mu_r R |F_n| slows the sphere at
    (5/7) mu_r g (I = 2/5 m R^2). Tolerance 0.5 %: the spring-dashpot-slider sits at
    its cap while the sphere rolls; the residual is the dashpot's share."""
    mu_r = 0.05
    model = jd.build(sphere_on_floor(rolling=mu_r, gravity=(0, 0, -G)))
    p = model.params()
    spf = 200
    _, fr, _ = run_frames(model, p, model.init_state(p), 100, spf)
    v, w = fr["velocity"][:, 0, 0], fr["angular_velocity"][:, 0, 1]
    rolling = np.abs(v - w * R) < 1e-6 * v[0]
    assert rolling[-30:].all()
    k = np.flatnonzero(rolling)[5:]
    slope = np.polyfit(fr["time"][k], v[k], 1)[0]
    assert -slope == pytest.approx(5 / 7 * mu_r * G, rel=5e-3)
    # energy: the rolling spring's stored energy is elastic, the rest of the torque's
    # work dissipated; the balance (with the rotational kinetic energy) holds to 1e-9
    # of the energy dissipated while rolling
    e = total_energy({k: fr[k] for k in fr})
    assert np.ptp(e[5:]) < 1e-9 * fr["dissipated"][-1]


def block_on_incline(theta, mu, tangential, t_end, **kw):
    """A rigid 2 x 2 x 2 bonded clump on a floor under gravity tilted by theta (the
    same as a floor tilted by theta); bonds to the body diagonal (r_infl 3.5) make
    it rigid. No rotations: the clump's grains cannot roll under it."""
    mat = jd.Material("b", density=2000.0, young=2e6, tensile_strength=np.inf, r_infl=3.5,
                      damping_ratio=0.3, friction=mu)
    body = jd.Body("block", "b", lattice="cubic", lo=(0, 0, 0), hi=(4 * R, 4 * R, 4 * R), radius=R)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=2e6, friction=mu)
    g = (G * np.sin(theta), 0.0, -G * np.cos(theta))
    # the stability rule alone (contact_steps = 0): static and sliding friction, not
    # collisions; the default would take 11x the steps
    return jd.Scene([mat], [body], [floor], run=jd.Run(precision="float64", gravity=g, t_end=t_end,
                                                         tangential=tangential, contact_steps=0, **kw))


def test_block_on_incline_static_below_tan_mu_and_slides_above(x64):
    """History friction: at tan(theta) = 0.3 < mu = 0.4 the clump comes to rest
    (its speed after 0.15 s is below 1e-7 m/s: the spring holds it; with the
    paper's Eq. 5 it creeps at about m g sin(theta) / eta, more than 1e-4 m/s); at
    tan(theta) = 0.5 it slides with g (sin - mu cos) within 0.3 % (from the velocity
    slope once sliding)."""
    mu = 0.4
    spf = 250
    out = {}
    for tang in ("history", "eq5"):
        model = jd.build(block_on_incline(np.arctan(0.3), mu, tang, 0.2))
        fn = jax.jit(model.chunk, static_argnums=(2, 3, 4))
        n = int(0.2 / (spf * model.dt))
        cases = (("hold", 0.3), ("slide", 0.5)) if tang == "history" else (("creep", 0.3),)
        for name, tan in cases:
            th = np.arctan(tan)
            p = model.params()
            p = dataclasses.replace(p, gravity=jnp.array([G * np.sin(th), 0.0, -G * np.cos(th)]))
            _, fr, _ = fn(p, model.init_state(p), n, spf, spf, model.topology())
            out[name] = (np.asarray(fr["time"]), np.mean(np.asarray(fr["velocity"])[:, :, 0], axis=1))
    t, v = out["hold"]
    late = t > 0.15
    assert np.max(np.abs(v[late])) < 1e-7
    t, v = out["creep"]
    assert np.min(v[late]) > 1e-4          # Eq. 5 cannot hold a static load
    t, v = out["slide"]
    th = np.arctan(0.5)
    k = t > 0.05
    slope = np.polyfit(t[k], v[k], 1)[0]
    assert slope == pytest.approx(G * (np.sin(th) - mu * np.cos(th)), rel=3e-3)


@pytest.mark.parametrize("psi_in", [0.2, 0.4, 0.8, 2.0])
def test_oblique_impact_matches_linear_model(x64, psi_in):
    """Rebound slip psi_out against the analytic solution of the linear model with
    k_t / k_n = 2/7 (module docstring): -psi_in (stick) for psi_in <= 1/2, psi_in -
    (1 + e)/2 (slide) above, e the normal restitution measured in the same run
    (1 to 1e-3: the contact law of Eqs. 3-4 is nearly linear at 0.01 m/s). Tolerance
    2e-3 on psi: the nonlinearity of the normal law at strain 1e-4 and the 30 steps
    of the contact. The spin takes 5/7 of the slip change (momentum about the
    contact point), to 1e-9."""
    mu, vn = 0.5, 0.01
    vt = psi_in * 3.5 * mu * 2 * vn
    sc = sphere_on_floor(v=(vt, 0, -vn), mu=mu, z=R + 2e-7, damping=0.0, dt_safety=0.05)
    model = jd.build(sc)
    p = model.params()
    _, fr, _ = run_frames(model, p, model.init_state(p), 400, 1)
    v, w = fr["velocity"][-1, 0], fr["angular_velocity"][-1, 0]
    e = v[2] / vn
    # undamped: e = 1 but for the leapfrog's error over the ~40 steps of the contact,
    # whose sign the phase of the first touch within a step sets (measured: 0.99899 at
    # dt = 12.9 us, 1.00074 at 10 us where the touch falls on a step; 1e-3 bounds both)
    assert abs(e - 1.0) < 1e-3
    vc = v[0] - R * w[1]
    scale = 3.5 * mu * (1 + e) * vn
    vc_in = vt                                   # no initial spin
    vc_expect = -vc_in if psi_in <= 0.5 else vc_in - scale
    assert vc / scale == pytest.approx(vc_expect / scale, abs=2e-3)
    assert (v[0] - vt) / (vc - vt) == pytest.approx(2 / 7, rel=1e-9)
    # the rebound angle from the vertical, tan = v_t / v_n, with v_t = v_t0 + 2/7 dv_c
    angle = np.degrees(np.arctan2(vt + 2 / 7 * (vc_expect - vc_in), e * vn))
    assert np.degrees(np.arctan2(v[0], v[2])) == pytest.approx(angle, abs=0.1)


def grains_scene(tangential="history", rolling=0.05, skin=None, **mat):
    """Twelve grains poured into a corner: pair and wall springs, spins, rolling."""
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(2), np.arange(2), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    pos = g * 2.04 * R + 1.03 * R + rng.uniform(-0.015, 0.015, (len(g), 3)) * R
    kw = dict(density=2500.0, young=1e6, friction=0.5, damping_ratio=0.2, rolling_friction=rolling)
    kw.update(mat)
    m = jd.Material("g", **kw)
    b = jd.Body("s", "g", lattice="explicit", positions=pos, radius=R, velocity=(-0.2, 0.1, 0))
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7, friction=0.5),
             jd.Plane("wall", point=(0, 0, 0), normal=(1, 0, 0), young=1e7, friction=0.5)]
    return jd.Scene([m], [b], walls, run=jd.Run(precision="float64", gravity=(-3.0, 0, -G), t_end=0.05,
                                                   frame_interval=0.005, tangential=tangential,
                                                   rotations=True, neighbor_skin=skin, dt=4e-5))


def test_springs_follow_their_pairs_through_rebuilds_regrowth_and_resume(x64, tmp_path):
    """A run with a tiny skin (the list is rebuilt about every step), allocated for 4
    pairs (the runner regrows it after the overflow), stopped after two chunks and
    resumed from its checkpoint (angular velocities and every spring included),
    equals the run with a skin so large that its list hardly changes: the springs are
    matched by particle pair, not by slot, and survive the checkpoint. Tolerance 1e-9
    relative: only the order of the force sums differs. A list carried into another
    (Model.with_neighbors) keeps every spring of its pairs exactly."""
    big = grains_scene(skin=3 * R)
    small = grains_scene(skin=0.02 * R)
    for sc in (big, small):
        sc.run.chunk_steps = 250
    ref = jd.simulate(big, tmp_path / "ref.h5")
    part = jd.simulate(small, tmp_path / "part.h5", neighbor_capacity=4, max_chunks=2)
    assert part.reallocations >= 1 and not part.complete
    res = jd.resume(tmp_path / "part.h5")
    assert res.complete and res.resumed_from == part.frames["time"].shape[0] < len(ref.frames["time"])
    assert np.max(np.abs(ref.frames["velocity"][-1])) > 0.05              # the grains still move
    for k in ("position", "velocity", "angular_velocity", "dissipated", "elastic"):
        np.testing.assert_allclose(res.frames[k], ref.frames[k], rtol=1e-9, atol=1e-12, err_msg=k)
    with h5py.File(tmp_path / "ref.h5") as f:
        assert f["frames/angular_velocity"].shape == (len(ref.frames["time"]), 12, 3)
    st = ref.state
    assert float(jnp.abs(st.contact_tangential).max()) > 0 and float(jnp.abs(st.contact_rolling).max()) > 0
    # the big list (3 R skin) carried into a list of the small skin made at the same
    # positions: other pairs in other slots, the same springs for every pair in touch
    model = ref.model
    other = res.model.contact_list.allocate(np.asarray(st.x), extra_capacity=12)
    moved = model.with_neighbors(st, other)

    def springs(st):
        idx = np.asarray(st.nbrs.idx)
        keep = idx[0] < model.n
        return {(a, b): (t, r) for a, b, t, r in zip(idx[0][keep], idx[1][keep], np.asarray(st.contact_tangential)[keep],
                                                      np.asarray(st.contact_rolling)[keep])}
    before, after = springs(st), springs(moved)
    assert len(after) < len(before)
    touching = [pr for pr, (t, r) in before.items() if np.any(t != 0) or np.any(r != 0)]
    assert touching
    for pair in touching:
        assert np.array_equal(after[pair][0], before[pair][0]) and np.array_equal(after[pair][1], before[pair][1])
    assert all(not np.any(after[pr][0]) for pr in after if pr not in before)


def test_grad_through_history_rotations_and_rolling(x64):
    """d(final positions and spins)/d(mu) (particle and wall friction) through 250 steps
    of a column of three grains thrown into a corner
    with the tangential springs (pairs and walls), torques and rolling springs,
    against central finite differences (relative 1e-5; the run is smooth in mu while
    no contact changes between stick and slip within the stencil, h = 1e-6
    relative)."""
    sc = grains_scene()
    pos = sc.bodies[0].positions[[0, 1, 2]]        # a column: it slides down the wall, spins
    sc.bodies[0] = dataclasses.replace(sc.bodies[0], positions=pos)
    model = jd.build(sc)
    p0 = model.params()
    nbrs = model.contact_list.allocate(model.a["position"], extra_capacity=3, capacity=3)

    def f(mu):
        p = dataclasses.replace(p0, friction=jnp.atleast_1d(mu), wall_friction=jnp.stack([mu, mu]))
        st = model.run(p, model.init_state(p, nbrs=nbrs), 250, model.topology())
        return jnp.sum(st.x[:, 0]) + R * jnp.sum(st.omega[:, 1])
    g = float(jax.jit(jax.grad(f))(0.5))
    h = 5e-7
    fj = jax.jit(f)                              # one compilation for both FD points
    fd = float((fj(0.5 + h) - fj(0.5 - h)) / (2 * h))
    assert abs(g) > 1e-6
    assert g == pytest.approx(fd, rel=1e-5)


def test_granular_options_compile_only_when_used_and_are_checked():
    """A scene without the options traces none of their code (no named scope in the
    HLO) and has no extra state; rolling resistance without rotations, spin without
    rotations and an unknown tangential model are refused, naming the field."""
    sc = grains_scene(tangential="eq5", rolling=0.0)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, rotations=False, precision="float32"))
    model = jd.build(sc)
    p = model.params()
    st = model.init_state(p)
    assert st.omega is None and st.contact_tangential is None and st.wall_tangential is None
    hlo = jax.jit(lambda p, s: model.step(p, model.derived(p), s)[0]).lower(p, st).as_text(debug_info=True)
    assert "contact_forces" in hlo      # the scopes are in the lowered text
    for scope in ("tangential_history", "rolling_resistance"):
        assert scope not in hlo
    model_h = jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, tangential="history")))
    ph = model_h.params()
    sh = model_h.init_state(ph)
    hlo = jax.jit(lambda p, s: model_h.step(p, model_h.derived(p), s)[0]).lower(ph, sh).as_text(debug_info=True)
    assert "tangential_history" in hlo and "rolling_resistance" not in hlo
    with pytest.raises(jd.SceneError, match=r"materials\.g\.rolling_friction.*run\.rotations"):
        jd.build(grains_scene(rolling=0.1).replace(run=sc.run))
    bad = grains_scene(rolling=0.0)
    bad.bodies[0].angular_velocity = (0, 1.0, 0)
    with pytest.raises(jd.SceneError, match=r"bodies\[0\]\.angular_velocity"):
        jd.build(bad.replace(run=sc.run))
    with pytest.raises(jd.SceneError, match=r"run\.tangential.*'eq5'"):
        jd.build(grains_scene(tangential="spring"))
