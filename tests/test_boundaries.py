"""A particle on a plane under gravity: the recorded reaction and the friction of Eq. 5.

References: static equilibrium (reaction = m g); Coulomb sliding (deceleration mu g);
the viscous branch of Eq. 5 (|u| decays as exp(-eta t / m), eta = 2 zeta_t sqrt(m k_w),
and exactly by (1 - eta dt / m) per leapfrog step)."""

import numpy as np
import pytest
from scipy.optimize import brentq

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import potential as P
from conftest import run_frames

R, RHO, E, EW, G = 0.01, 2500.0, 1.0e7, 1.0e8, 9.81


def resting_scene(mu=0.0, zeta=0.3, vx=0.0, zt=0.1):
    m = RHO * np.pi * (2 * R) ** 3 / 6
    ae = np.pi * (4 * R) ** 2 / 8 * K.series_modulus(E, EW)
    # equilibrium height: wall force of the contact law = m g (solved with brentq)
    h = brentq(lambda h: -float(P.contact_force(2 * h, R, 0.25, ae)) - m * G, 0.9 * R, R)
    mat = jd.Material("grain", density=RHO, young=E, damping_ratio=zeta, friction=mu,
                      friction_viscosity_ratio=zt)
    body = jd.Body("p", "grain", lattice="explicit", positions=[[0.0, 0.0, h]], radius=R, velocity=(vx, 0, 0))
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=EW, friction=mu)
    # the stability rule alone (contact_steps = 0): these tests check the resting
    # reaction and Eq. 5's friction, not a collision, and the default would take 36x the steps
    run = jd.Run(precision="float64", gravity=(0, 0, -G), contact_steps=0)
    return jd.Scene([mat], [body], [floor], run=run), m, ae / R


def test_plane_reaction_equals_weight(x64):
    sc, m, _ = resting_scene()
    model = jd.build(sc)
    p = model.params()
    _, fr, reac = run_frames(model, p, model.init_state(p), 40, 100, 10)
    assert reac.shape == (400, 1, 3)
    # after the start-up transient the averaged reaction is the weight, to 1e-6
    np.testing.assert_allclose(reac[-50:, 0, 2], -m * G, rtol=1e-6)
    np.testing.assert_allclose(reac[-50:, 0, :2], 0.0, atol=1e-12)


def test_coulomb_then_viscous_friction(x64):
    mu, v0, zt = 0.3, 0.1, 0.1
    sc, m, kw = resting_scene(mu=mu, zeta=0.3, vx=v0, zt=zt)
    model = jd.build(sc)
    p = model.params()
    dt = model.dt
    t_stop = v0 / (mu * G)
    n = int(1.2 * t_stop / dt)
    _, fr, _ = run_frames(model, p, model.init_state(p), n)
    t, u = fr["time"], fr["velocity"][:, 0, 0]
    eta = 2 * zt * np.sqrt(m * kw)
    u_star = mu * m * G / eta           # slip speed where Eq. 5 switches branch
    coul = (u > 5 * u_star) & (t > 20 * dt)
    slope = np.polyfit(t[coul], u[coul], 1)[0]
    assert slope == pytest.approx(-mu * G, rel=1e-3)    # Coulomb branch: mu g
    visc = (u < 0.5 * u_star) & (u > 1e-4 * u_star)
    assert visc.sum() > 20
    rate = -np.polyfit(t[visc], np.log(u[visc]), 1)[0]
    # viscous branch: the leapfrog with the force on v_{n-1/2} multiplies u by
    # (1 - eta dt / m) per step, i.e. the rate eta / m of the ODE to O(dt)
    assert rate == pytest.approx(-np.log(1 - eta * dt / m) / dt, rel=1e-3)
    assert rate == pytest.approx(eta / m, rel=eta * dt / m)
