"""The smooth damage surrogate (Material.damage_band): a bond's tensile
force fades to zero over the strain band [(1 - band) eps_c, eps_c] so that gradients
through fracture exist.

References: autodiff of the surrogate's own energy (force = -dPhi/dr), a fine
trapezoidal quadrature of the force (the energy), central finite differences of a run
through bond breakage (float64), and the sharp criterion (the bias, which must shrink
with the band)."""
import dataclasses

import numpy as np

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import potential as P
from jaxdem.io import total_energy
from conftest import run_frames


def test_surrogate_force_energy_and_smoothness(x64):
    r_e, rbar, ae, ec, band = 0.02, 0.01, 3.0, 1e-3, 0.3
    r = jnp.linspace(r_e * (1 - 2e-3), r_e * (1 + 1.3e-3), 4001)
    e = P.soft_bond_energy(r, r_e, rbar, 0.25, ae, ec, band)
    f = P.soft_bond_force(r, r_e, rbar, 0.25, ae, ec, band)
    g = jax.vmap(jax.grad(lambda q: P.soft_bond_energy(q, r_e, rbar, 0.25, ae, ec, band)))(r)
    assert float(jnp.max(jnp.abs(g - f))) < 1e-12 * float(jnp.max(jnp.abs(f)))
    # the energy is the integral of the force (trapezoid on 4001 points: error ~1e-7)
    trap = np.concatenate([[0.0], np.cumsum(0.5 * (np.asarray(f)[1:] + np.asarray(f)[:-1]) * np.diff(np.asarray(r)))])
    en = np.asarray(e) - float(e[0])
    assert np.max(np.abs(en - trap)) < 1e-6 * np.max(np.abs(en))
    eps = np.asarray(P.bar_strain(r, r_e))
    sharp = np.asarray(P.bond_energy(r, r_e, rbar, 0.25, ae))
    below, above = eps <= (1 - band) * ec, eps >= ec
    np.testing.assert_allclose(np.asarray(e)[below], sharp[below], rtol=1e-12, atol=1e-30)  # Eq. 4 below the band
    assert np.ptp(np.asarray(e)[above]) < 1e-15 * float(np.max(e))   # constant once broken
    assert np.all(np.asarray(f)[above] == 0.0) and np.all(np.asarray(f)[eps > 0] >= 0)  # fades, never pushes
    # C1: the force and its slope are continuous at both ends of the band
    h = lambda s: P.softening(s, ec, band)
    dh = jax.grad(h)
    for s in ((1 - band) * ec, ec):
        assert abs(float(h(s * (1 - 1e-9))) - float(h(s * (1 + 1e-9)))) < 1e-8
        assert abs(float(dh(s * (1 - 1e-7)))) * ec < 1e-5 and abs(float(dh(s * (1 + 1e-7)))) * ec < 1e-5


def pair(band, ft=5e4):
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=ft, r_infl=2.0, damage_band=band)
    body = jd.Body("pair", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=0.01)
    # plain bonds: the bounds below were measured on the lone bond's own area (the
    # surface correction would double it: run.surface_correction)
    return jd.build(jd.Scene([mat], [body], run=jd.Run(precision="float64", dt=2e-7, surface_correction=False)))


V0 = np.array([[-1.0, 0, 0], [1.0, 0, 0]])   # 2 m/s apart: the bond breaks after ~250 steps


def final_speed(model, n=600):
    p0 = model.params()
    nbrs = model.init_state(p0).nbrs   # the contact list, allocated outside jit

    def f(ft):
        p = dataclasses.replace(p0, tensile_strength=jnp.atleast_1d(ft))
        st = model.run(p, model.init_state(p, nbrs, velocity=V0), n, model.topology())
        return st.v[1, 0] - st.v[0, 0]
    return f


def test_gradient_through_fracture_matches_finite_differences(x64):
    # d(final separation speed)/d f_t through a bond that breaks: with the surrogate
    # the gradient exists and equals central FD (h = 5 Pa of 5e4, truncation ~1e-8);
    # the sharp criterion gives no gradient (the break is a step function)
    f = final_speed(pair(0.2))
    g = float(jax.jit(jax.grad(f))(5e4))
    fj = jax.jit(f)                              # one compilation for both FD points
    fd = (float(fj(5e4 + 5.0)) - float(fj(5e4 - 5.0))) / 10.0
    assert g < 0 and abs(g - fd) < 1e-4 * abs(fd)      # a stronger bond absorbs more
    assert float(jax.jit(jax.grad(final_speed(pair(0.0))))(5e4)) == 0.0


def test_bias_shrinks_with_the_band_and_energy_balances(x64):
    # the surrogate's bond breaks with less work than the sharp one (its force fades
    # over the band), so the fragments fly apart faster: the bias shrinks with the band
    v_sharp = float(final_speed(pair(0.0))(5e4))
    bias = [float(final_speed(pair(b))(5e4)) - v_sharp for b in (0.4, 0.2, 0.1)]
    assert bias[0] > bias[1] > bias[2] > 0
    assert bias[2] < 0.02 * v_sharp
    # energy: the bond's energy at the break is booked as fracture; total_energy holds
    model = pair(0.2)
    p = model.params()
    _, fr, _ = run_frames(model, p, model.init_state(p, velocity=V0), 30, 20, 20)
    assert not fr["bond_intact"][-1].any() and fr["bond_intact"][0].all()
    e = total_energy(fr)
    assert fr["fracture"][-1] > 0.05 * fr["kinetic_leapfrog"][0]
    # measured 3e-6 of the kinetic energy (the O(dt^2) leapfrog error in the band, where
    # the softening force varies fastest)
    assert np.max(np.abs(e - e[0])) < 1e-5 * fr["kinetic_leapfrog"][0]


def test_surrogate_compiled_only_when_on(x64):
    for band, present in ((0.0, False), (0.2, True)):
        model = pair(band)
        p = model.params()
        st = model.init_state(p)
        low = jax.jit(lambda p, s, t: model.run(p, s, 2, t)).lower(p, st, model.topology()).as_text(debug_info=True)
        assert ("/damage_surrogate/" in low) is present
