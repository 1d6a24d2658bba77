"""Head-on collision of two equal spheres through the contact law (linear spring-dashpot
at small overlap).

References: the linear spring-dashpot solution, restitution exp(-pi z / sqrt(1 - z^2))
and contact time pi / (omega0 sqrt(1 - z^2)), omega0 = sqrt(k / m_eff),
k = a pi (4R)^2 / 8 * E' / (2R); and, for larger damping, the exact solution of the
same linear model with the no-attraction clip (contact ends where k x + c x' = 0),
solved in closed form and root-found with scipy."""
import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq

import jaxdem as jd
from conftest import run_frames, two_spheres

R, V, E, RHO = 0.01, 0.01, 1.0e7, 2500.0


def collide(zeta, steps_per_period=1000):
    sc = two_spheres(R=R, v=V, gap=0.0002, damping_ratio=zeta)
    k = np.pi * (4 * R) ** 2 / 8 * E / (2 * R)
    m_eff = RHO * np.pi * (2 * R) ** 3 / 6 / 2
    w0 = np.sqrt(k / m_eff)
    T = np.pi / (w0 * np.sqrt(1 - zeta**2))
    dt = T / steps_per_period
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=dt))
    model = jd.build(sc)
    p = model.params()
    n = int(1.5 * T / dt + 0.0002 / V / dt) + 10
    _, fr, _ = run_frames(model, p, model.init_state(p), n)
    x, v = fr["position"][:, :, 0], fr["velocity"][:, :, 0]
    r = x[:, 1] - x[:, 0]
    e = (v[-1, 1] - v[-1, 0]) / (2 * V)
    tc = np.count_nonzero(r < 2 * R) * dt
    return e, tc, T, w0, fr, (2 * R - r.min()) / R


@pytest.mark.parametrize("zeta", [0.05, 0.1])
def test_restitution_and_contact_time_small_damping(x64, zeta):
    e, tc, T, _, _, overlap = collide(zeta)
    assert overlap < 1e-3  # small overlap: the u^2/2 term of Eq. 3 is negligible
    # 3%: the tolerance; the no-attraction clip raises e by ~0.5% (z=0.05)
    # and ~2% (z=0.1) above the unclipped formula, the rest is discretisation (<0.1%).
    assert e == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=0.03)
    assert tc == pytest.approx(T, rel=0.03)


def clipped_restitution(zeta, w0):
    wd = w0 * np.sqrt(1 - zeta**2)
    x = lambda t: np.exp(-zeta * w0 * t) * np.sin(wd * t) / wd
    xd = lambda t: np.exp(-zeta * w0 * t) * (np.cos(wd * t) - zeta * w0 / wd * np.sin(wd * t))
    force = lambda t: w0 * w0 * x(t) + 2 * zeta * w0 * xd(t)   # k x + c x' (per unit m_eff v0)
    t_end = brentq(force, 0.5 * np.pi / wd, np.pi / wd)
    return -xd(t_end)


@pytest.mark.parametrize("zeta", [0.2, 0.3])
def test_restitution_matches_clipped_linear_model(x64, zeta):
    e, _, _, w0, _, _ = collide(zeta)
    # exact solution of the clipped linear model; 0.5% covers the O(dt) lag of the
    # dashpot on v_{n-1/2} at 1000 steps per contact and the u^2/2 nonlinearity.
    assert e == pytest.approx(clipped_restitution(zeta, w0), rel=5e-3)
    assert e > np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))


def test_elastic_collision_returns_kinetic_energy(x64):
    e, _, _, _, fr, _ = collide(0.0)
    ke = fr["kinetic"]
    assert abs(ke[-1] / ke[0] - 1) < 1e-6
    assert e == pytest.approx(1.0, abs=1e-6)
