"""Particle groups (jaxdem.scene.Group): a clamp, a prescribed velocity (constant or a
table, with free components), a load shared over a group, the support reaction
recorded in the result file, and boundaries moved by a motion table (jaxdem.motion).

References: static equilibrium (a clamp's support reaction equals the load it holds);
the exact integral of a piecewise-linear velocity (a driven particle's displacement);
the leapfrog's exactness for a constant acceleration (x = x0 + a t^2 / 2 on a free
component); the derivative of that displacement with respect to the load (F t^2 / 2m);
the work balance of jaxdem.io.total_energy."""
import dataclasses
import h5py
import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem.io import total_energy
from jaxdem.motion import constant_table, pad_tables, table_motion
from conftest import run_frames

D = 0.01   # lattice spacing [m]


def bar(nx=4, ny=2, nz=2, **mat):
    """A bonded bar of nx x ny x nz particles (cubic, spacing D) along x, bonds to 2 d
    (face and body diagonals: it bends)."""
    kw = dict(density=7800.0, young=2e8, tensile_strength=1e12, r_infl=4.0, damping_ratio=0.2)
    kw.update(mat)
    m = jd.Material("steel", **kw)
    b = jd.Body("bar", "steel", lattice="cubic", lo=(0, 0, 0), hi=(nx * D, ny * D, nz * D), radius=D / 2)
    return m, b


def test_clamp_holds_exactly_and_its_reaction_is_the_load(x64, tmp_path):
    """A bar clamped at x = 0 under a tip load F, damped to rest: the clamped particles'
    displacement is exactly 0 at every frame, the recorded support reaction tends to F
    (static equilibrium of the whole bar) and the energy balance closes (the clamp does
    no work, the load's work is booked as external work)."""
    m, b = bar()
    F = np.array([0.0, 0.0, -2.0])
    groups = [jd.Group("clamp", region={"lo": [0, 0, 0], "hi": [D, 2 * D, 2 * D]}, fix="clamped"),
              jd.Group("tip", region={"lo": [3 * D, 0, 0], "hi": [4 * D, 2 * D, 2 * D]}, force=list(F))]
    # global damping near the first bending mode's critical value: at rest in ~40 ms
    run = jd.Run(t_end=0.04, precision="float64", global_damping=300.0, frame_interval=0.002)
    sc = jd.Scene([m], [b], groups=groups, run=run)
    res = jd.simulate(sc, tmp_path / "c.h5")
    model = res.model
    clamp = model.a["group_members"][0]
    assert len(clamp) == 4 and len(model.a["group_members"][1]) == 4
    assert np.all(res.frames["displacement"][:, clamp] == 0.0)          # exactly put
    assert np.all(res.frames["velocity"][:, clamp] == 0.0)
    R = res.reactions["clamp"]["force"]
    # the last sample: at rest to 1e-4 of the load (the residual motion decays as exp(-c t / 2))
    np.testing.assert_allclose(R[-1], F, atol=1e-4 * np.linalg.norm(F))
    with h5py.File(tmp_path / "c.h5") as f:
        np.testing.assert_array_equal(f["groups/clamp/force"][()], R)
        assert "clamp" not in f["boundaries"]
    e = {k: res.frames[k] for k in ("kinetic_leapfrog", "elastic", "gravity", "dissipated", "fracture",
                                      "boundary_work", "external_work")}
    assert np.all(np.abs(e["boundary_work"]) < 1e-12)    # a clamp does no work
    assert e["external_work"][-1] > 0
    bal = total_energy(e)
    assert np.ptp(bal) < 1e-9 * np.max(np.abs(e["external_work"]))


def test_driven_component_follows_the_table_and_free_ones_stay_free(x64):
    """One grain driven in x by a piecewise-linear velocity table, y and z free (nan)
    under gravity: x is the exact integral of the table at every step (to rounding),
    z the free fall x0 + g t^2 / 2 the leapfrog integrates exactly; the driving does
    the work that the kinetic energy of x gains (balance to rounding)."""
    table = [[0.0, 0.0, np.nan, np.nan], [0.01, 0.3, np.nan, np.nan], [0.02, 0.3, np.nan, np.nan],
             [0.03, -0.1, np.nan, np.nan]]
    g = jd.Material("g", density=2500.0, young=1e7)
    body = jd.Body("p", "g", lattice="explicit", positions=[[0.0, 0.0, 0.0]], radius=0.01,
                   velocity=(5.0, 0.0, 0.0))   # overridden in x by the constraint
    sc = jd.Scene([g], [body], groups=[jd.Group("drive", indices=[0], motion=table)],
                  run=jd.Run(precision="float64", gravity=(0, 0, -9.81), dt=1e-4, t_end=0.05))
    model = jd.build(sc)
    assert model.features.constraints and not model.features.group_loads
    p = model.params()
    _, fr, _ = run_frames(model, p, model.init_state(p), 50, 10, 10)
    t = fr["time"]
    tt, vv = pad_tables([np.nan_to_num(np.asarray(table))])
    expect = np.array([float(table_motion(jnp.asarray(tt[0]), jnp.asarray(vv[0]), s)[1][0]) for s in t])
    # by hand: the integral of the table at t = 0.025 s
    assert expect[25] == pytest.approx(0.0015 + 0.003 + 0.3 * 0.005 - 0.5 * 0.4 / 0.01 * 0.005 ** 2, rel=1e-12)
    np.testing.assert_allclose(fr["displacement"][:, 0, 0], expect, rtol=0, atol=1e-15)
    np.testing.assert_allclose(fr["position"][:, 0, 2], -0.5 * 9.81 * t ** 2, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fr["position"][:, 0, 1], 0.0, atol=0)
    bal = fr["kinetic_leapfrog"] + fr["gravity"] - fr["boundary_work"]
    assert np.ptp(bal) < 1e-12 * np.max(fr["kinetic"])


def test_gradient_through_a_group_load(x64):
    """d(displacement)/d(force) of a loaded free grain through Model.run: F t^2 / (2 m)
    is linear in F, so the gradient is t^2 / (2 m) / count exactly (the force is shared
    by the group's 2 grains); forward differences agree."""
    g = jd.Material("g", density=2500.0, young=1e7)
    body = jd.Body("p", "g", lattice="explicit", positions=[[0, 0, 0], [0.1, 0, 0]], radius=0.01)
    sc = jd.Scene([g], [body], groups=[jd.Group("pull", indices=[0, 1], force=[0.0, 0.0, 1.0])],
                  run=jd.Run(precision="float64", dt=1e-4, t_end=0.01, contact_steps=0))
    model = jd.build(sc)
    assert model.features.group_loads and not model.features.constraints
    p = model.params()
    st = model.init_state(p)
    n = 100

    def z(fz):
        q = dataclasses.replace(p, group_force=jnp.array([[0.0, 0.0, fz]]))
        # the start v_{-1/2} = -dt F / 2m depends on the force too: made from q
        return model.run(q, model.init_state(q, st.nbrs), n, model.topology()).u[0, 2]

    grad = jax.jit(jax.grad(z))(1.0)
    mass = float(model.mass(p)[0])
    t = n * model.dt
    assert float(grad) == pytest.approx(t ** 2 / (2 * mass) / 2, rel=1e-9)
    assert float(grad) == pytest.approx((float(z(1.5)) - float(z(1.0))) / 0.5, rel=1e-9)


def test_boundary_motion_table(x64):
    """A box moved by a table and a plane by a constant velocity from 0.01 s to 0.02 s
    in one scene (so the plane's motion is a table too, jaxdem.motion.constant_table):
    Model.wall_kinematics, traced under jit, gives the table's velocity and its exact
    integral, and the plane's old law v (clip(t, t0, t1) - t0)."""
    g = jd.Material("g", density=2500.0, young=1e7)
    body = jd.Body("p", "g", lattice="explicit", positions=[[0.0, 0.0, 0.05]], radius=0.01)
    tab = [[0.0, 0.0, 0.0, 0.0], [0.01, 0.0, 0.0, 1.0], [0.03, 0.0, 0.0, -1.0]]
    box = jd.Box("lid", young=1e8, center=(0, 0, 0.2), half_size=(0.1, 0.1, 0.01), motion=tab)
    floor = jd.Plane("floor", young=1e8, point=(0, 0, 0), normal=(0, 0, 1), velocity=(0, 0, 0.5),
                     motion_start=0.01, motion_end=0.02)
    sc = jd.Scene([g], [body], [box, floor], run=jd.Run(precision="float64", t_end=0.05))
    model = jd.build(sc)
    assert model.features.wall_tables
    p = model.params()
    kin = jax.jit(lambda t: (model.wall_kinematics(p, 0, t), model.wall_kinematics(p, 1, t)))
    for t in (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.04):
        (v0, x0), (v1, x1) = kin(t)
        # the box: v linear 0 -> 1 over [0, 0.01], 1 -> -1 over [0.01, 0.03], then -1
        v = t / 0.01 if t < 0.01 else 1 - (t - 0.01) / 0.01 if t < 0.03 else -1.0
        z = (0.5 * t * t / 0.01 if t < 0.01 else 0.005 + (t - 0.01) - 0.5 * (t - 0.01) ** 2 / 0.01
             if t < 0.03 else 0.005 + 0.02 - 0.02 - (t - 0.03))
        assert float(v0[2]) == pytest.approx(v, abs=1e-12) and float(x0[2]) == pytest.approx(0.2 + z, abs=1e-14)
        assert float(v1[2]) == (0.5 if 0.01 <= t < 0.02 else 0.0)
        assert float(x1[2]) == pytest.approx(0.5 * (np.clip(t, 0.01, 0.02) - 0.01), abs=1e-15)
    np.testing.assert_array_equal(constant_table((1, 2, 3), 0.5)[:, 0], [0.5, 0.5, 1.5])
    # a run: the health checks follow the table's boundary (jaxdem.health) and pass
    res = jd.simulate(dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=0.005, contact_steps=0)))
    assert res.health["health"] == "ok" and res.complete
