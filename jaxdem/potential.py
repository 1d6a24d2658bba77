"""The pair force potential of Brighenti, Carpinteri & Corbari (2015), Eqs. 3-4.

A pair (i, j) is a bar of cross-section A and modulus E' between the two centres.
With r the centre distance and r_e the reference (equilibrium) distance, Eq. 3 gives
the large-displacement strain

    u = (r - r_e) / r_e,        eps = u + u**2 / 2,

and the force along the line of centres, positive in tension, F = A E' eps. The
potential whose derivative is that force (Eq. 4, written on r, see MODEL.md) is

    Phi_el(r) = A E' r_e (u**2 / 2 + u**3 / 6),       dPhi_el/dr = A E' eps.

The no-penetration condition of Eq. 3 (E'(s) = c(s) E0, c -> inf as s -> 0) is a
separate barrier energy on the effective distance s = r - r0, with r0 = r_ref - 2 delta
the minimum allowed distance, delta = alpha * rbar the maximum co-penetration of each
particle and r_ref = min(r_e, 2 rbar) the touching distance (Fig. 2). The barrier

    Phi_b(s) = K_b (s_b - s)**2 / s      for s < s_b,   0 otherwise,

starts at s_b = delta (half of the allowed co-penetration used up), is C1 there
(value and slope vanish), and diverges as s -> 0. K_b = k_c s_b / 2 with
k_c = A E' / (2 rbar) the stiffness of a touching contact, so the barrier doubles the
pair stiffness where it starts. Below s_m = s_b / 100 the barrier continues linearly
(constant, very large repulsion), so a particle that jumps past r0 in one time step
is still pushed back rather than producing a NaN.

Small strains without cancellation. A bond's length r and its rest length r_e are
nearly equal at the strains of an elastic solid (1e-6 to 1e-4), and r - r_e of two
rounded lengths keeps only eps_work / eps of the strain (float32: two digits at 1e-5,
none at 1e-7). A bond's r - r_e is therefore computed from its reference vector
d0 = X_i - X_j (the bond vector at bond formation, |d0| = r_e) and the displacement
difference du = u_i - u_j (:class:`jaxdem.state.State` keeps x0 and u apart):

    r - r_e = (|d0 + du|^2 - |d0|^2) / (r + r_e) = (2 d0.du + du.du) / (r + r_e),

which has no cancellation (:func:`bond_stretch`); the strain, the force and the energy
of a bond take the stretch u from there (their ``stretch`` argument). Contacts have no
reference vector and keep the r-form (r_e = 2 rbar; their strains are overlaps of
1e-3 and more).

All functions are elementwise on arrays and differentiable; force = -dPhi/dr holds
exactly (tests check it by autodiff).
"""
from __future__ import annotations

import jax.numpy as jnp

BARRIER_LINEAR_FRACTION = 1e-2  # s_m / s_b, where the barrier turns linear


def _dot3(a, b):
    # written out by component, as contacts.dot3 (which imports this module)
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def bond_stretch(d0, du, r, r_e):
    """u = (r - r_e) / r_e of Eq. 3 for the bond vector d0 + du, r = |d0 + du| (> 0),
    without the cancellation of r - r_e: u = (2 d0.du + du.du) / ((r + r_e) r_e).

    ``d0`` (.., 3): the reference bond vector X_i - X_j, of which r_e is the length
    (:func:`jaxdem.derive.bond_data` computes r_e = |d0| in the working precision; the
    rounding of that length, |d0|^2 - r_e^2 ~ eps_work r_e^2, is taken as exactly 0, so
    that a bond of the reference configuration has u = 0 exactly and no prestrain of
    ~eps_work). ``du`` (.., 3): the displacement difference from it, x_i - x_j - d0
    (u_i - u_j in the step: :func:`jaxdem.contacts.bond_geometry`). Exact in real arithmetic for r_e = |d0|, and
    so are its derivatives (d(r - r_e)/d(du) = (d0 + du) / r); in floating point its
    relative error is a few eps_work whatever the strain, where (r - r_e) / r_e of two
    lengths has an absolute error of a few eps_work. With a large du it stays exact;
    only the gain over the r-form goes (a rigid motion is du = 0)."""
    q = _dot3(2.0 * d0 + du, du)   # = 2 d0.du + du.du, in 6 operations a component less
    return q / ((r + r_e) * r_e)


def length_stretch(r, r_e):
    """u = (r - r_e) / r_e from the two lengths (contacts, r_e = 2 rbar)."""
    return (r - r_e) / r_e


def strain_of_stretch(u):
    """The large-displacement bar strain of Eq. 3, eps = u + u^2/2."""
    return u + 0.5 * u * u


def bar_strain(r, r_e, stretch=None):
    """Large-displacement bar strain of Eq. 3: eps = u + u^2/2, u = (r - r_e)/r_e
    (``stretch``: that u, from :func:`bond_stretch`)."""
    return strain_of_stretch(length_stretch(r, r_e) if stretch is None else stretch)


def bond_strain(d0, du, r, r_e):
    """Eq. 3's strain of a bond from its reference vector d0 and its displacement
    difference du (:func:`bond_stretch`), r = |d0 + du|."""
    return strain_of_stretch(bond_stretch(d0, du, r, r_e))


def bar_energy(r, r_e, ae, stretch=None):
    """Elastic energy of the bar of Eq. 4, written on r: A E' r_e (u^2/2 + u^3/6).

    ``ae`` is the product A_ij * E'. Its derivative in r is ``ae * bar_strain``.
    ``stretch``: u given (:func:`bond_stretch`)."""
    u = length_stretch(r, r_e) if stretch is None else stretch
    return ae * r_e * (0.5 * u * u + u * u * u / 6.0)


def _barrier_geometry(r, r_ref, rbar, alpha):
    delta = alpha * rbar
    s = r - r_ref + 2.0 * delta  # effective distance (Fig. 2c), s = 0 at r = r0
    s_b = delta
    return s, s_b


def barrier_energy(r, r_ref, rbar, alpha, ae):
    """No-penetration barrier energy (Eq. 3's c(s) -> inf as s -> 0), zero for s >= s_b."""
    s, s_b = _barrier_geometry(r, r_ref, rbar, alpha)
    k_b = 0.5 * s_b * ae / (2.0 * rbar)
    s_m = BARRIER_LINEAR_FRACTION * s_b
    s_c = jnp.maximum(s, s_m)
    phi_c = k_b * (s_b - s_c) ** 2 / s_c
    dphi_m = -k_b * (s_b * s_b - s_m * s_m) / (s_m * s_m)
    phi = jnp.where(s < s_m, phi_c + dphi_m * (s - s_m), phi_c)
    return jnp.where(s < s_b, phi, 0.0)


def barrier_force(r, r_ref, rbar, alpha, ae):
    """dPhi_b/dr of :func:`barrier_energy` (negative: the barrier repels)."""
    s, s_b = _barrier_geometry(r, r_ref, rbar, alpha)
    k_b = 0.5 * s_b * ae / (2.0 * rbar)
    s_m = BARRIER_LINEAR_FRACTION * s_b
    s_c = jnp.maximum(s, s_m)
    d = -k_b * (s_b * s_b - s_c * s_c) / (s_c * s_c)
    return jnp.where(s < s_b, d, 0.0)


def bond_energy(r, r_e, rbar, alpha, ae, stretch=None):
    """Energy of a bonded pair: the bar of Eq. 4 plus the no-penetration barrier
    (``stretch``: the bar's u, :func:`bond_stretch`; the barrier reads r)."""
    r_ref = jnp.minimum(r_e, 2.0 * rbar)
    return bar_energy(r, r_e, ae, stretch) + barrier_energy(r, r_ref, rbar, alpha, ae)


def bond_force(r, r_e, rbar, alpha, ae, stretch=None):
    """dPhi/dr of :func:`bond_energy`; positive in tension (Eq. 3: F = A E' eps)."""
    r_ref = jnp.minimum(r_e, 2.0 * rbar)
    return ae * bar_strain(r, r_e, stretch) + barrier_force(r, r_ref, rbar, alpha, ae)


# ---- the optional smooth damage surrogate (Material.damage_band) ----------------------
# 5-point Gauss-Legendre on [-1, 1]: exact for polynomials of degree <= 9
_GL_X = (-0.9061798459386640, -0.5384693101056831, 0.0, 0.5384693101056831, 0.9061798459386640)
_GL_W = (0.2369268850561891, 0.4786286704993665, 0.5688888888888889, 0.4786286704993665,
         0.2369268850561891)


def softening(eps, eps_c, band):
    """h(eps) of the damage surrogate: 1 up to eps_s = (1 - band) eps_c, 0 from eps_c on,
    the C1 smoothstep 1 - (3t^2 - 2t^3), t = (eps - eps_s) / (band eps_c), between.
    band = 0 is the sharp criterion (h = 1 below eps_c)."""
    on = band > 0
    t = (eps - (1.0 - band) * eps_c) / jnp.where(on, band * eps_c, 1.0)
    t = jnp.clip(t, 0.0, 1.0)
    return jnp.where(on, 1.0 - t * t * (3.0 - 2.0 * t), 1.0)


def soft_bar_energy(r, r_e, ae, eps_c, band, stretch=None):
    """Energy of the softened bar, the integral of its force ae eps h(eps) dr: Eq. 4's
    energy up to eps_s, then the integral over the band, which is constant from eps_c
    on (the energy a breaking bond takes with it). In u = (r - r_e) / r_e the band's
    integrand r_e ae eps h is a polynomial of degree 8, integrated exactly by 5-point
    Gauss-Legendre. ``stretch``: u given (:func:`bond_stretch`)."""
    u = length_stretch(r, r_e) if stretch is None else stretch
    u_s = jnp.sqrt(1.0 + 2.0 * (1.0 - band) * eps_c) - 1.0
    u_c = jnp.sqrt(1.0 + 2.0 * eps_c) - 1.0
    u0 = jnp.minimum(u, u_s)
    base = ae * r_e * (0.5 * u0 * u0 + u0 * u0 * u0 / 6.0)
    half = 0.5 * (jnp.clip(u, u_s, u_c) - u_s)
    band_e = 0.0
    for x, w in zip(_GL_X, _GL_W):
        uu = u_s + half * (1.0 + x)
        ee = uu + 0.5 * uu * uu
        band_e = band_e + w * ee * softening(ee, eps_c, band)
    return base + ae * r_e * half * band_e


def soft_bond_energy(r, r_e, rbar, alpha, ae, eps_c, band, stretch=None):
    """:func:`bond_energy` with the softened bar."""
    r_ref = jnp.minimum(r_e, 2.0 * rbar)
    return (soft_bar_energy(r, r_e, ae, eps_c, band, stretch)
            + barrier_energy(r, r_ref, rbar, alpha, ae))


def soft_bond_force(r, r_e, rbar, alpha, ae, eps_c, band, stretch=None):
    """dPhi/dr of :func:`soft_bond_energy`: ae eps h(eps) plus the barrier."""
    r_ref = jnp.minimum(r_e, 2.0 * rbar)
    eps = bar_strain(r, r_e, stretch)
    return ae * eps * softening(eps, eps_c, band) + barrier_force(r, r_ref, rbar, alpha, ae)


def contact_energy(r, rbar, alpha, ae):
    """Energy of an unbonded (granular) pair: the bar of Eq. 4 with r_e = 2 rbar,
    active only in compression (r < 2 rbar), plus the barrier."""
    r_e = 2.0 * rbar
    el = jnp.where(r < r_e, bar_energy(r, r_e, ae), 0.0)
    return el + barrier_energy(r, r_e, rbar, alpha, ae)


def contact_force(r, rbar, alpha, ae):
    """dPhi/dr of :func:`contact_energy`; never positive (compression only)."""
    r_e = 2.0 * rbar
    el = jnp.where(r < r_e, ae * bar_strain(r, r_e), 0.0)
    return el + barrier_force(r, r_e, rbar, alpha, ae)
