"""Rigid boundaries (Eq. 10's F_b): infinite planes and finite axis-aligned boxes.

A boundary moves with a constant prescribed velocity V, so its reference point at
time t is p0 + V t. A particle of radius R at signed distance h from the boundary
surface meets it through the contact law with r_e = R (MODEL.md): the wall acts as
the mirror image of the particle, Phi_w(h) = Phi_c(2h) / 2 with the contact potential
Phi_c of a pair of radius R, so the wall stiffness is A E' / R, with
A = a pi (2 d)^2 / 8 and E' the series modulus of particle and wall. Each boundary
records the reaction it takes, R_b = -sum_i F_i,b.
"""
from __future__ import annotations

import jax.numpy as jnp

from . import potential
from .coefficients import stiffness
from .contacts import dot3, normal_and_friction, safe_norm


def plane_distance(x, point, normal):
    """Signed distance of centres x (N, 3) from the plane and the unit normal."""
    h = dot3(x - point, normal)
    return h, jnp.broadcast_to(normal, x.shape)


def box_distance(x, center, half_size):
    """Signed distance of centres x from the surface of the box (negative inside)
    and the outward unit normal at the closest surface point."""
    d = x - center
    q = jnp.abs(d) - half_size
    outside = jnp.maximum(q, 0.0)
    h_out, ok = safe_norm(outside)
    n_out = jnp.sign(d) * outside / jnp.where(ok, h_out, 1.0)[..., None]
    k = jnp.argmax(q, axis=-1)
    h_in = jnp.max(q, axis=-1)
    n_in = jnp.sign(d) * (jnp.arange(3) == k[..., None])
    is_out = jnp.any(q > 0, axis=-1)
    return jnp.where(is_out, h_out, h_in), jnp.where(is_out[..., None], n_out, n_in)


def wall_geometry(kind, rel, shape):
    """(h, n) of centres at ``rel`` (relative to the boundary's reference point) for a
    "plane" (``shape`` its normal) or a "box" (``shape`` its half size)."""
    zero = jnp.zeros(3, rel.dtype)
    if kind == "plane":
        return plane_distance(rel, zero, shape / jnp.linalg.norm(shape))
    return box_distance(rel, zero, shape)


def wall_forces(h, n, dv, radius, ae, alpha, c_coef, eta_coef, mu, *, damping, friction):
    """Force of one boundary on every particle, its elastic energy and the
    dissipative part of the force. ``dv`` is the particle velocity relative to the
    boundary."""
    h_use = jnp.where(h < radius, h, radius)
    p_el = -potential.contact_force(2.0 * h_use, radius, alpha, ae)
    energy = 0.5 * potential.contact_energy(2.0 * h_use, radius, alpha, ae)
    active = h < radius
    k = stiffness(ae, radius)
    f, f_diss = normal_and_friction(p_el, active, k, dv, n, c_coef, eta_coef, mu,
                                    damping=damping, friction=friction)
    return f, jnp.where(active, energy, 0.0), f_diss
