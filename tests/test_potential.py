"""The pair potential of Eqs. 3-4 and its no-penetration barrier.

References: autodiff (force = -dPhi/dr), values worked by hand from Eq. 3, and the
analytic shape of the barrier chosen in MODEL.md / jaxdem.potential."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import jax
import jax.numpy as jnp

from jaxdem import coefficients as K
from jaxdem import potential as P


def test_strain_and_force_by_hand(x64):
    # Eq. 3 with r_e = 20 mm, r = 21 mm: u = 0.05, eps = 0.05 + 0.05^2/2 = 0.05125.
    assert float(P.bar_strain(0.021, 0.020)) == pytest.approx(0.05125, rel=1e-12)
    # F = A E' eps with A E' = 100 N: 5.125 N (tension positive).
    assert float(P.bar_energy(0.021, 0.020, 100.0)) == pytest.approx(100 * 0.02 * (0.05**2 / 2 + 0.05**3 / 6), rel=1e-12)
    assert float(P.bond_force(0.021, 0.020, 0.01, 0.25, 100.0)) == pytest.approx(5.125, rel=1e-12)
    # compression by 1 mm: u = -0.05, eps = -0.05 + 0.00125 = -0.04875
    assert float(P.contact_force(0.019, 0.01, 0.25, 100.0)) == pytest.approx(-4.875, rel=1e-12)
    # A0 = pi (d_i + d_j)^2 / 8 and the series modulus 2 E1 E2 / (E1 + E2)
    assert float(K.reference_area(0.02, 0.02)) == pytest.approx(np.pi * 0.04**2 / 8, rel=1e-12)
    assert float(K.series_modulus(30e9, 200e9)) == pytest.approx(2 * 30 * 200 / 230 * 1e9, rel=1e-12)


def test_zero_force_at_reference(x64):
    for r_e in (0.02, 0.0283, 0.04):  # first, second and fourth cubic shells at d = 20 mm
        assert abs(float(P.bond_force(r_e, r_e, 0.01, 0.25, 1e5))) < 1e-12
    assert float(P.contact_force(0.02, 0.01, 0.25, 1e5)) == 0.0
    assert float(P.contact_force(0.025, 0.01, 0.25, 1e5)) == 0.0  # no tension in a contact


@settings(max_examples=60, deadline=None)
@given(r=st.floats(0.0052, 0.05), r_e=st.floats(0.02, 0.045), alpha=st.floats(0.05, 0.6),
       ae=st.floats(1.0, 1e6))
def test_force_is_minus_gradient(r, r_e, alpha, ae):
    # autodiff reference: dPhi/dr of the energy equals the analytic force everywhere,
    # barrier and linear continuation included (float64, rel 1e-9: round-off only).
    with jax.enable_x64(True):
        rbar = 0.01
        g = jax.grad(P.bond_energy)(r, r_e, rbar, alpha, ae)
        f = P.bond_force(r, r_e, rbar, alpha, ae)
        assert float(g) == pytest.approx(float(f), rel=1e-9, abs=1e-9 * ae)
        gc = jax.grad(P.contact_energy)(r, rbar, alpha, ae)
        fc = P.contact_force(r, rbar, alpha, ae)
        assert float(gc) == pytest.approx(float(fc), rel=1e-9, abs=1e-9 * ae)


def test_barrier_is_c1_where_it_starts_and_diverges(x64):
    rbar, alpha, ae = 0.01, 0.25, 1e4
    delta = alpha * rbar
    r_b = 2 * rbar - delta          # s = s_b = delta: the barrier starts here
    r_0 = 2 * rbar - 2 * delta      # s = 0: minimum allowed distance
    for h in (1e-6, 1e-8):
        assert float(P.barrier_energy(r_b - h, 2 * rbar, rbar, alpha, ae)) < 1e3 * h * h * ae
        assert abs(float(P.barrier_force(r_b - h, 2 * rbar, rbar, alpha, ae))) < 10 * h * ae / delta
    assert float(P.barrier_energy(r_b + 1e-6, 2 * rbar, rbar, alpha, ae)) == 0.0
    # divergence as s -> 0: energy ~ K_b s_b^2 / s grows 10x per decade of s
    s = delta * np.array([1e-1, 1e-2 * 1.001])
    e = np.array([float(P.barrier_energy(r_0 + si, 2 * rbar, rbar, alpha, ae)) for si in s])
    assert e[1] / e[0] > 8.0
    # stays repulsive and finite past r0 (linear continuation)
    f = float(P.barrier_force(r_0 - 1e-4, 2 * rbar, rbar, alpha, ae))
    assert np.isfinite(f) and f < -1e3 * ae * delta / (2 * rbar)


def test_bond_compression_equals_contact_near_touching(x64):
    # with r_e = 2 rbar a bond and a contact share the compressive branch (same A E')
    r = jnp.linspace(0.016, 0.0199, 7)
    np.testing.assert_allclose(P.bond_force(r, 0.02, 0.01, 0.25, 50.0),
                               P.contact_force(r, 0.01, 0.25, 50.0), rtol=1e-12)
