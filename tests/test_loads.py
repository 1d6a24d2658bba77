"""Gravity, prescribed loads and global viscous damping on free particles.

References: constant acceleration, which the leapfrog integrates exactly
(x_n = x_0 + v_0 t + a t^2 / 2); the work of a constant force; the discrete decay
(1 - gamma dt)^n of v under the force -gamma m v evaluated at v_{n-1/2}."""
import numpy as np
import pytest

import jaxdem as jd
from conftest import run_frames


def free_body(**run):
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=1e9, r_infl=2.0)
    body = jd.Body("b", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=0.01,
                   velocity=(0.5, 0, 0))
    return mat, body


def test_gravity_and_load_accelerate_exactly(x64):
    mat, body = free_body()
    load = jd.Load("b", force=(0.0, 0.16, 0.0))    # on 2 x 8 g: a_y = 10 m/s^2
    sc = jd.Scene([mat], [body], loads=[load], run=jd.Run(precision="float64", gravity=(0, 0, -9.81)))
    model = jd.build(sc)
    p = model.params()
    _, fr, _ = run_frames(model, p, model.init_state(p), 20, 10, 10)
    t = fr["time"][:, None]
    x0 = model.a["position"]
    expect = x0[None] + np.array([0.5, 0, 0]) * t[..., None] + 0.5 * np.array([0, 10.0, -9.81]) * t[..., None] ** 2
    np.testing.assert_allclose(fr["position"], expect, rtol=0, atol=1e-12)
    # work of the load = F . displacement; gravity shows as its potential
    disp_y = fr["position"][-1, :, 1].mean() - x0[:, 1].mean()
    assert fr["external_work"][-1] == pytest.approx(0.16 * disp_y, rel=1e-6)
    total = fr["kinetic_leapfrog"] + fr["elastic"] + fr["gravity"] - fr["external_work"]
    assert np.ptp(total) < 1e-9 * fr["kinetic"][0]


def test_global_damping_decay(x64):
    mat, body = free_body()
    gamma = 20.0
    sc = jd.Scene([mat], [body], run=jd.Run(precision="float64", global_damping=gamma))
    model = jd.build(sc)
    p = model.params()
    _, fr, _ = run_frames(model, p, model.init_state(p), 20, 10, 10)
    v = fr["velocity"][:, 0, 0]
    ratio = v[1:] / v[:-1]
    np.testing.assert_allclose(ratio, (1 - gamma * model.dt) ** 10, rtol=1e-9)
    # the energy lost is booked as dissipated
    total = fr["kinetic_leapfrog"] + fr["elastic"] + fr["dissipated"]
    assert np.ptp(total) / fr["kinetic"][0] < 5 * gamma * model.dt
