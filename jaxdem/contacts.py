"""Pair forces: bonds, granular contacts with the tangential force of Eq. 5, and the
pair dashpot of Eq. 10.

Every function here is vectorised over pairs. Conventions: ``dx = x_i - x_j``,
``dv = v_i - v_j``, ``n = dx / |dx|``; the returned force acts on particle i and its
opposite on j.

Normal force of a contact: P = -dPhi/dr - c (dv . n), with Phi the contact potential
of :mod:`jaxdem.potential` and c = 2 lambda_d sqrt(m_eff k) the dashpot of Eq. 10,
k = A E' / r_e, m_eff = m_i m_j / (m_i + m_j). P is clipped at zero: a contact never
pulls (MODEL.md, "Damping, loads, boundaries").

Tangential force, Eq. 5: T = -t * min(eta |u_t|, mu_d |P|), t = u_t / |u_t|, u_t the
relative tangential velocity, eta = 2 zeta_t sqrt(m_eff k) (zeta_t the material's
friction_viscosity_ratio). The viscous branch holds at small slip speed, the Coulomb
branch above |u_t| = mu_d |P| / eta.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import potential
from .coefficients import damper, stiffness


def relative_position(x0, u, i, j):
    """x_i - x_j from reference positions and displacements: (x0_i - x0_j) + (u_i - u_j).
    The first difference is a constant of the pair, so its float rounding does not
    change from step to step (no round-off heating of stiff bonds)."""
    return (x0[i] - x0[j]) + (u[i] - u[j])


def bond_vectors(x0, u, v, i, j):
    """(x0_i - x0_j, u_i - u_j, v_i - v_j), from one gather per side of the packed
    (N, 9) block [x0, u, v]: the reference vector and the displacement difference of a
    bond apart, for its strain without cancellation (:func:`jaxdem.potential.bond_stretch`),
    their sum the arithmetic of :func:`relative_position`. The fracture test and the
    bond term make the identical gather, which XLA's common-subexpression pass merges."""
    s = jnp.concatenate([x0, u, v], axis=1)
    d = s[i] - s[j]
    return d[:, 0:3], d[:, 3:6], d[:, 6:9]


def pair_vectors(x0, u, v, i, j):
    """(x_i - x_j, v_i - v_j) with the arithmetic of :func:`relative_position`, from the
    gather of :func:`bond_vectors`."""
    d0, du, dv = bond_vectors(x0, u, v, i, j)
    return d0 + du, dv


def dot3(a, b):
    """a . b along a last axis of length 3, written out by component: XLA on CPU
    vectorises this over the pairs, while a reduction over an axis of 3 runs about 5x
    slower (docs/performance.md)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def safe_norm(dx, mask=None):
    """|dx| along the last axis, with a finite gradient where dx = 0."""
    r2 = dot3(dx, dx)
    ok = r2 > 0 if mask is None else (r2 > 0) & mask
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    return jnp.where(ok, r, 0.0), ok


def normal_and_friction(p_el, active, k, dv, n, c_coef, eta_coef, mu, *, damping, friction):
    """Total contact force on i from the repulsive elastic magnitude ``p_el``.

    Returns (force (.., 3), its dissipative part (.., 3): all but the elastic term). ``c_coef`` and ``eta_coef`` are
    2 lambda_d sqrt(m_eff) and 2 zeta_t sqrt(m_eff); multiplied by sqrt(k) they give
    the dashpot and the Eq. 5 viscosity. Only the terms switched on are traced.
    """
    p = p_el
    vn = dot3(dv, n)
    if damping:
        with jax.named_scope("pair_damping"):
            p = p - damper(c_coef, k) * vn
    p = jnp.where(active, jnp.maximum(p, 0.0), 0.0)
    f = p[..., None] * n
    if friction:
        with jax.named_scope("friction_eq5"):
            ut = dv - vn[..., None] * n
            ut_abs, moving = safe_norm(ut)
            eta = damper(eta_coef, k)
            coulomb = mu * p / jnp.where(moving, ut_abs, 1.0)
            gain = jnp.where(moving, jnp.minimum(eta, coulomb), 0.0)
            f = f - jnp.where(active, gain, 0.0)[..., None] * ut
    return f, f - jnp.where(active, p_el, 0.0)[..., None] * n


def contact_pairs(dx, dv, rbar, ae, alpha, c_coef, eta_coef, mu, mask, *, damping, friction):
    """Granular contact (compression only) between unbonded particles.

    Returns (force on i, energy, dissipative part of the force), zero where ``mask`` is False.
    """
    r, ok = safe_norm(dx, mask)
    n = dx / jnp.where(ok, r, 1.0)[..., None]
    r_use = jnp.where(ok, r, 2.0 * rbar)
    p_el = -potential.contact_force(r_use, rbar, alpha, ae)
    energy = jnp.where(ok, potential.contact_energy(r_use, rbar, alpha, ae), 0.0)
    active = ok & (r_use < 2.0 * rbar)
    k = stiffness(ae, 2.0 * rbar)
    f, f_diss = normal_and_friction(p_el, active, k, dv, n, c_coef, eta_coef, mu,
                                    damping=damping, friction=friction)
    return f, energy, f_diss


def bond_geometry(d0, du, ref, r_e, mask=None):
    """(x_i - x_j = d0 + du, its length r (r_e where it is 0), the stretch u = (r - r_e) / r_e
    of :func:`jaxdem.potential.bond_stretch` (0 where r = 0), r > 0 and ``mask``) of
    bonds from d0 = x0_i - x0_j and du = u_i - u_j of the step's inputs and ``ref``, the
    reference bond vectors X_i - X_j of which r_e is the length
    (:attr:`jaxdem.derive.BondData.dX`). The displacement from the reference is
    (d0 - ref) + du: in the step x0 is the reference configuration and d0 - ref is
    exactly 0 (one subtraction, the same as derive's), so the strain carries the
    rounding of du only; positions given otherwise (x0 = x, u = 0) are exact too, with
    the rounding of x_i - x_j. ``ref`` None: d0."""
    dx = d0 + du
    r, ok = safe_norm(dx, mask)
    r_use = jnp.where(ok, r, r_e)
    ref, w = (d0, du) if ref is None else (ref, (d0 - ref) + du)
    return dx, r_use, jnp.where(ok, potential.bond_stretch(ref, w, r_use, r_e), 0.0), ok


def bond_pairs(d0, du, dv, r_e, rbar, ae, alpha, c_coef, mask, *, damping, soft=None, ref=None):
    """Bonded pair: the potential of Eqs. 3-4 in tension and compression, plus the
    dashpot of Eq. 10 on the normal relative velocity, for the bond vector d0 + du
    (x0_i - x0_j and u_i - u_j; ``ref`` the reference bond vectors: the strain without
    cancellation, :func:`bond_geometry`). ``soft`` = (eps_c, band) uses the smooth damage surrogate
    (:func:`jaxdem.potential.soft_bond_force`). Returns (force on i, energy,
    dissipative part of the force)."""
    dx, r_use, u, ok = bond_geometry(d0, du, ref, r_e, mask)
    n = dx / jnp.where(ok, r_use, 1.0)[..., None]
    if soft is None:
        dphi = potential.bond_force(r_use, r_e, rbar, alpha, ae, u)
        energy = jnp.where(ok, potential.bond_energy(r_use, r_e, rbar, alpha, ae, u), 0.0)
    else:
        with jax.named_scope("damage_surrogate"):
            dphi = potential.soft_bond_force(r_use, r_e, rbar, alpha, ae, *soft, u)
            energy = jnp.where(ok, potential.soft_bond_energy(r_use, r_e, rbar, alpha, ae, *soft, u), 0.0)
    fmag = jnp.where(ok, -dphi, 0.0)
    fd = jnp.zeros_like(fmag)
    if damping:
        with jax.named_scope("pair_damping"):
            vn = dot3(dv, n)
            fd = jnp.where(ok, -damper(c_coef, stiffness(ae, r_e)) * vn, 0.0)
    return (fmag + fd)[..., None] * n, energy, fd[..., None] * n
