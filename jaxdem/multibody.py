"""The optional non-central term: a deviatoric multibody energy of bonded particles.

Central bonds (Eqs. 3-4) obey the Cauchy relation C12 = C44: an isotropic
arrangement of them has nu = 1/4 in 3D, whatever a(r_infl) is (docs/calibration.md).
A material such as concrete (nu = 0.18) needs a term that stiffens shear without
stiffening volume change. jaxdem adds, when a material's ``multibody_shear`` g > 0, the
energy of each bonded particle p

    W_p = V_p G_p s_p |dev E_p|^2,   G_p = g E'_p,   E_p = (F_p^T F_p - I) / 2,

where F_p = (sum_b w_b dx_b (x) dX_b) K_p^-1, K_p = sum_b w_b dX_b (x) dX_b is the
least-squares deformation gradient of p's intact bonds b (dX_b, dx_b: the bond vector at
bond formation and now; w_b = 1 while the bond is intact), V_p = 4/3 pi R_p^3 (the
sphere, whatever the body's mass model), G_p scaled by the completeness of p's bond
neighbourhood (:func:`setup`; 1 in the bulk) and
s_p = (det K_p / det K_p,0)^2 the damage fade: breaking bonds only shrinks K_p, so
s_p <= (lambda_min / lambda_min,0)^2, which cancels the 1 / lambda_min^2 growth of the
term's stiffness as K_p^-1 grows; the term never gets stiffer with damage (the stable
step of the intact solid stays stable) and is off once det K_p falls below DET_MIN of
its initial value, or from the start where the bonds do not span 3D. For a homogeneous strain eps of a lattice, F_p = I
+ eps and the term adds an isotropic shear modulus phi G (phi = sum V_p / volume):
C11 += 4/3 phi G, C12 -= 2/3 phi G, C44 += phi G, which lowers nu below 1/4 (like
the correspondence model of state-based peridynamics, and with the same aim as the
bond rotation springs of LAMMPS BPM).

W_p depends on the Green-Lagrange strain only, so it is objective: a rigid rotation
gives no force, and since the forces come from one energy they conserve linear and
angular momentum and (with the leapfrog) energy. They are pair forces along the
bonds' index pairs (not along the bond lines):

    f_b (on i, minus on j) = -w_b (P_i K_i^-1 + P_j K_j^-1) dX_b,   P = F S,
    S = 2 V G s dev E   (the second Piola-Kirchhoff stress times the volume).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

DET_MIN = 1e-3   # the term is off at a particle whose det K_p fell below this x its initial


def det3(A):
    """Determinants of a stack of 3 x 3 matrices (closed form: faster than LU on CPU)."""
    return (A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
            - A[..., 0, 1] * (A[..., 1, 0] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 0])
            + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0]))


def adjugate3(A):
    """Adjugates of a stack of 3 x 3 matrices: A^-1 = adj(A) / det(A)."""
    c = lambda r0, r1, c0, c1: A[..., r0, c0] * A[..., r1, c1] - A[..., r0, c1] * A[..., r1, c0]
    rows = [[c(1, 2, 1, 2), -c(0, 2, 1, 2), c(0, 1, 1, 2)],
            [-c(1, 2, 0, 2), c(0, 2, 0, 2), -c(0, 1, 0, 2)],
            [c(1, 2, 0, 1), -c(0, 2, 0, 1), c(0, 1, 0, 1)]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _outer_sum(a, b, w, i, j, n):
    o = w[:, None, None] * a[:, :, None] * b[:, None, :]
    z = jnp.zeros((n, 3, 3), a.dtype)
    return z.at[i].add(o, mode="drop").at[j].add(o, mode="drop")


def shape_tensor(dX, i, j, w, n):
    """K_p = sum_{b at p} w_b dX_b (x) dX_b [N, 3, 3]."""
    return _outer_sum(dX, dX, w, i, j, n)


class Constants(NamedTuple):
    """Per-run constants of the term: the reference bond vectors dX = X_i - X_j, det K_p
    of the full bond set and c_p V_p G_p [J] (:func:`setup`)."""

    dX: Any
    det0: Any
    vg: Any


def setup(dX, i, j, n, vol, shear, radius, group, n_groups, completion=None) -> Constants:
    """Per-particle constants: det K_p of the full bond set (the fade and activity
    reference; inf where the bonds do not span 3D) and c_p V_p G_p (``shear`` = g E' per
    particle [Pa]), with c_p = (tr K~_p / R_p^2) / max over p's ``group`` (material) of
    the same, K~_p = sum_b w_p(b) dX_b (x) dX_b with the bonds' surface completion
    weights at p (``completion`` (n_b, 2), :func:`jaxdem.bonds.bond_completion`; None:
    1): the completeness of p's neighbourhood as its bars see it. Without the surface
    correction c_p is about 1/2 on a free face, so that a surface particle loses its
    share of the term with its missing bonds, as its bars do (without it a free skin is
    relatively stiffer in shear and holds the core's lateral contraction back); with it
    the bars of a face particle are completed and c_p = 1 there too, so the term, like
    the bars, gives a member the bulk's stiffness."""
    ones = jnp.ones(i.shape, dX.dtype)
    K0 = shape_tensor(dX, i, j, ones, n)
    det0 = det3(K0)
    if completion is None:
        tr = jnp.trace(K0, axis1=1, axis2=2)
    else:   # each end's weight on its own share
        r2 = jnp.sum(dX * dX, axis=1)
        z = jnp.zeros(n, dX.dtype)
        tr = z.at[i].add(completion[:, 0] * r2, mode="drop").at[j].add(completion[:, 1] * r2, mode="drop")
    # a particle whose bonds do not span 3D (a chain, a plane) gets no term
    spans = det0 > 1e-6 * (jnp.trace(K0, axis1=1, axis2=2) / 3.0) ** 3
    t = tr / radius ** 2
    full = jax.ops.segment_max(t, group, num_segments=n_groups)
    c = t / jnp.where(full[group] > 0, full[group], 1.0)
    return Constants(dX=dX, det0=jnp.where(spans, det0, jnp.inf), vg=c * vol * shear)


def terms(dx, i, j, w, const: Constants, n, du=None):
    """(pair forces f [B, 3] on i (minus on j), energy per particle W [N]) of the term.

    ``dx``: current bond vectors x_i - x_j; ``w`` in [0, 1] the bond weights (intact
    flags); ``const`` from :func:`setup` (its ``dX`` the reference bond vectors).
    ``du``: the displacements from the reference, dx - dX (u_i - u_j in the step), from which the
    displacement gradient H = F - I = (sum_b w_b du_b (x) dX_b) K_p^-1 and
    E = (H + H^T + H^T H) / 2 are computed without the cancellation of F^T F - I (whose
    rounding, ~eps_work, is the whole of a 1e-6 strain in float32); without it
    H = (sum_b w_b dx_b (x) dX_b) K_p^-1 - I."""
    dX = const.dX
    K = shape_tensor(dX, i, j, w, n)
    ratio = det3(K) / const.det0
    active = ratio > DET_MIN
    eye = jnp.eye(3, dtype=dx.dtype)
    Kinv = jnp.where(active[:, None, None],
                     adjugate3(K) / jnp.where(active, ratio * const.det0, 1.0)[:, None, None], 0.0)
    if du is None:
        H = _outer_sum(dx, dX, w, i, j, n) @ Kinv - eye
    else:
        H = _outer_sum(du, dX, w, i, j, n) @ Kinv
    F = eye + H
    Ht = jnp.swapaxes(H, 1, 2)
    E = 0.5 * (H + Ht + Ht @ H)
    dev = E - jnp.trace(E, axis1=1, axis2=2)[:, None, None] / 3.0 * eye
    coef = jnp.where(active, const.vg * ratio * ratio, 0.0)
    W = coef * jnp.sum(dev * dev, axis=(1, 2))
    Q = F @ (2.0 * coef[:, None, None] * dev) @ Kinv          # P K^-1
    f = -w[:, None] * jnp.einsum("bkl,bl->bk", Q[i] + Q[j], dX)
    return f, W
