"""Granular terms beyond the paper's Eq. 5 (optional, compiled only when a scene uses
them): the Cundall-Strack tangential spring with history, grain rotations and the
rolling resistance of LAMMPS granular ``rolling sds``.

Conventions as in :mod:`jaxdem.contacts`: ``n`` is the unit vector from j to i (for a
wall: the wall's normal towards the particle), forces act on i and their opposite on
j. A grain is a sphere of radius R; its contact point with j lies at -R_i n from its
centre, so

    v_c = (v_i - v_j) - (R_i w_i + R_j w_j) x n      (contact-point slip velocity)
    T_i = -R_i n x F,   T_j = -R_j n x F              (torques of the contact force F)

and F . v_c = F . dv + T_i . w_i + T_j . w_j: the torques do exactly the work the
slip velocity implies. Rolling: v_r = R_eff (w_i - w_j) x n, R_eff = R_i R_j /
(R_i + R_j) (R at a wall), and the rolling "force" F_r gives the couple
T_i = R_eff n x F_r = -T_j, of power F_r . v_r.

Spring-dashpot-slider (:func:`spring_slider`), one law for the tangential and the
rolling history: the stored displacement s is first turned into the current tangent
plane keeping its length (the contact plane rotates with the grains), then advanced
by the slip over the last step, s += v dt; the trial force F = -k s - g v is capped at
the Coulomb limit mu |F_n|, and when it slides the spring alone carries the capped
force, s = -F / k (Cundall & Strack 1979). LAMMPS granular resets s = -(F + g v) / k
instead, which leaves the dashpot's share in the spring: with a strong dashpot it
stretches the spring against the force and stores energy that only a later slip
releases. With
leapfrog velocities v_{n-1/2} (Eq. 11), s is the displacement at x_n. A contact that
opens forgets its s.

The stored energy k |s|^2 / 2 of the springs is elastic energy; the runner books the
rest of their work as dissipation (:meth:`jaxdem.model.Model.step`).
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from .contacts import dot3, safe_norm


def cross(a, b):
    """a x b along a last axis of length 3, by components (fast on CPU, see dot3)."""
    return jnp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                      a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                      a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def tangential(w, n):
    """The part of w in the plane normal to the unit vector n."""
    return w - dot3(w, n)[..., None] * n


def _col(a):
    """a scalar or a per-pair array, as a column that broadcasts against (..., 3)."""
    return jnp.asarray(a)[..., None]


def spring_slider(s, n, vel, dt, k, g, limit, active):
    """One step of a spring-dashpot-slider in the tangent plane of n.

    s: stored displacement [m] (from the last step); vel: the tangential velocity
    [m/s] over the last step; k [N/m], g [N s/m]: spring and dashpot; limit: the
    Coulomb cap [N] (mu |F_n|); active: the contact is closed. Returns (force, new s,
    stored energy k |s|^2 / 2). Where not active, all are zero."""
    L0, _ = safe_norm(s)
    sp = tangential(s, n)
    Lp, ok = safe_norm(sp)
    s = sp * jnp.where(ok, L0 / jnp.where(ok, Lp, 1.0), 1.0)[..., None] + vel * dt
    f = -_col(k) * s - _col(g) * vel
    fa, moving = safe_norm(f)
    slide = moving & (fa > limit)
    f = f * jnp.where(slide, limit / jnp.where(moving, fa, 1.0), 1.0)[..., None]
    s = jnp.where(slide[..., None], -f / _col(k), s)
    on = active[..., None]
    s = jnp.where(on, s, 0.0)
    f = jnp.where(on, f, 0.0)
    return f, s, 0.5 * k * dot3(s, s)


def slip_velocity(dv, n, wi, wj, Ri, Rj):
    """v_c = dv - (R_i w_i + R_j w_j) x n: the velocity of i's contact point relative
    to j's."""
    return dv - cross(_col(Ri) * wi + _col(Rj) * wj, n)


def wall_slip_velocity(dv, n, w, R):
    """v_c = dv - R w x n at a wall (dv: velocity relative to the wall)."""
    return dv - cross(_col(R) * w, n)


def contact_torques(f, n, Ri, Rj):
    """Torques (T_i, T_j) of the contact force f (on i; -f on j) applied at the
    contact point: T = -R n x f for both grains."""
    t = -cross(n, f)
    return _col(Ri) * t, _col(Rj) * t


def lookup_pairs(a, b, qa, qb):
    """Slot of each query pair (qa, qb) in the list (a, b) sorted by (a, b) (the
    canonical contact list, :func:`jaxdem.neighbors.canonical`), or -1 where it is
    absent. A lower-bound binary search with a fixed number of halvings, as a
    ``fori_loop`` of static length (a ``scan``: no while_loop, so it can sit in a
    reverse-differentiated scan; it moves no floats). Unrolled, its gathers made a
    large part of the step's compile time."""
    m = a.shape[0]

    def halve(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) // 2
        am, bm = a[jnp.minimum(mid, m - 1)], b[jnp.minimum(mid, m - 1)]
        less = (mid < m) & ((am < qa) | ((am == qa) & (bm < qb)))
        return jnp.where(less, mid + 1, lo), jnp.where(less, hi, mid)

    lo, _ = lax.fori_loop(0, max(1, int(m).bit_length()), halve,
                          (jnp.zeros(qa.shape, jnp.int32), jnp.full(qa.shape, m, jnp.int32)))
    at = jnp.minimum(lo, m - 1)
    found = (lo < m) & (a[at] == qa) & (b[at] == qb)
    return jnp.where(found, at, -1)
