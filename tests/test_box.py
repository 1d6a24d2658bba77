"""Finite boxes (plates, blades): geometry, a moving box pushing a grain, and the
energy balance of a driven, damped, frictional run.

References: the distance to an axis-aligned box by hand; Coulomb sliding (a grain
pushed at constant speed takes mu m g from the floor, so the pusher's reaction is
-mu m g); the energy identity KE + elastic + gravity + dissipated - boundary work =
const (booked so that the leapfrog kinetic energy balances exactly)."""

import numpy as np
import pytest

import jax.numpy as jnp

import jaxdem as jd
import jaxdem.io
from jaxdem.boundaries import box_distance
from conftest import run_frames


def test_box_distance_by_hand(x64):
    c, h = jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0, 2.0, 3.0])
    pts = jnp.array([[1.5, 0, 0], [0, -2.2, 0], [2.0, 3.0, 0.0], [2, 3, 4], [0.9, 0, 0]])
    d, n = box_distance(pts, c, h)
    np.testing.assert_allclose(d, [0.5, 0.2, np.sqrt(2), np.sqrt(3), -0.1], rtol=1e-12)
    np.testing.assert_allclose(n[0], [1, 0, 0])
    np.testing.assert_allclose(n[1], [0, -1, 0])
    np.testing.assert_allclose(n[2], [1 / np.sqrt(2), 1 / np.sqrt(2), 0], rtol=1e-12)
    np.testing.assert_allclose(n[3], np.ones(3) / np.sqrt(3), rtol=1e-12)
    np.testing.assert_allclose(n[4], [1, 0, 0])


R, RHO, G, MU, V = 0.01, 2500.0, 9.81, 0.3, 0.05


def pushed_grain(dt_safety=0.5):
    # the grain rests on the floor and touches the blade's face at t = 0
    mat = jd.Material("g", density=RHO, young=1e7, damping_ratio=0.3, friction=MU)
    grain = jd.Body("g", "g", lattice="explicit", positions=[[0.0, 0.0, R]], radius=R)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e8, friction=MU)
    blade = jd.Box("blade", center=(-R - 0.005, 0, 0.025), half_size=(0.005, 0.05, 0.02),
                   young=1e8, velocity=(V, 0, 0))
    # the stability rule alone (contact_steps = 0): a pushed grain, not a collision; the
    # default would take 25x the steps
    run = jd.Run(precision="float64", gravity=(0, 0, -G), dt_safety=dt_safety, contact_steps=0)
    return jd.Scene([mat], [grain], [floor, blade], run=run)


def test_moving_box_pushes_grain_against_floor_friction(x64):
    model = jd.build(pushed_grain())
    p = model.params()
    n_frames = 60
    spf = int(round(0.5 / n_frames / model.dt))
    _, fr, reac = run_frames(model, p, model.init_state(p), n_frames, spf, spf)
    m = RHO * np.pi * (2 * R) ** 3 / 6
    late = slice(n_frames // 2, None)
    # steady pushing: the grain moves with the blade and the blade takes -mu m g
    np.testing.assert_allclose(fr["velocity"][late, 0, 0], V, rtol=1e-3)
    np.testing.assert_allclose(reac[late, 1, 0], -MU * m * G, rtol=1e-3)
    np.testing.assert_allclose(reac[late, 0, 2], -m * G, rtol=1e-3)   # floor carries the weight


def balance(dt_safety):
    model = jd.build(pushed_grain(dt_safety))
    p = model.params()
    n = int(round(0.3 / model.dt))
    _, fr, _ = run_frames(model, p, model.init_state(p), 30, n // 30, n // 30)
    total = jd.io.total_energy(fr)
    return np.abs(total - total[0]).max(), fr["boundary_work"][-1]


def test_energy_balance_of_driven_run(x64):
    err, work = balance(0.5)
    assert work > 0
    assert err < 5e-4 * work       # measured 3.0e-4 of the work put in by the blade
    err_half, _ = balance(0.25)
    assert err_half < err / 3      # discretisation error, O(dt^2) (measured ratio 4.6)


def test_boundary_motion_window(x64):
    # prescribed motion: rest until motion_start, velocity V until motion_end, rest after
    sc = pushed_grain()
    sc.boundaries[1].motion_start, sc.boundaries[1].motion_end = 0.1, 0.3
    model = jd.build(sc)
    p = model.params()
    for t, v_expect, dx in ((0.05, 0.0, 0.0), (0.2, V, 0.1 * V), (0.5, 0.0, 0.2 * V)):
        vel, origin = model.wall_kinematics(p, 1, t)
        assert float(vel[0]) == v_expect
        assert float(origin[0] - p.wall_origin[1, 0]) == pytest.approx(dx, abs=1e-15)
