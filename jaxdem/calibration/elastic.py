"""The exact small-strain elastic tensor of a periodic particle arrangement.

Every bond (i, j) of the periodic cell, r_e <= r_infl * rbar (MODEL.md, "Two regimes"),
is the bar of Eqs. 3-4 with A_ij E' = a (r_e / d)^p A0 E', A0 = pi d^2 / 2 for two
spheres of diameter d (jaxdem.model.derived). Under a homogeneous strain eps of the
cell and displacements w of its particles the bond vector becomes
R = (I + eps) R0 + w_j - w_i and the cell energy is U(eps, w) = sum_b Phi_el(|R|).
The relaxed (Cauchy-Born with internal relaxation) tensor is, in Voigt notation,

    C = (1 / V) [U_ee - U_ew U_ww^-1 U_we]      (at eps = 0, w = 0),

exact for small strains; for a Bravais lattice the relaxation term vanishes and C is
the Cauchy-Born lattice sum C_ijkl = (1 / 2V) sum_nb k r_e^2 n_i n_j n_k n_l,
k = A E' / r_e. Lengths are in units of d (C does not depend on d).

With ``multibody_shear`` g the cell energy also holds the non-central term of
:mod:`jaxdem.multibody` (the same function the dynamics uses), V_p = pi / 6 and
G = g E' per site.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import jax
import jax.numpy as jnp

from .. import coefficients, multibody, potential
from .arrangements import Cell

VOIGT = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))


@dataclass(frozen=True)
class PeriodicBonds:
    """Bonds of a periodic cell: sites i, j, reference vectors R0 = x_j + L s - x_i."""

    i: np.ndarray
    j: np.ndarray
    R0: np.ndarray
    r_e: np.ndarray
    n_sites: int
    volume: float


def periodic_bonds(cell: Cell, r_infl: float, tol: float = 1e-6) -> PeriodicBonds:
    """All bonds of a periodic cell of spheres of diameter 1 (rbar = 1/2): pairs,
    images included, with r_e <= r_infl / 2 * (1 + tol), each counted once."""
    x, L, n = cell.position, cell.L, len(cell.position)
    r_cut = 0.5 * r_infl * (1 + tol)
    m = int(np.ceil(r_cut / L)) + 1
    rng = np.arange(-m, m + 1)
    shifts = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)
    I, J, R = [], [], []
    for s in shifts:
        d = x[None, :, :] + L * s - x[:, None, :]          # [i, j] -> x_j + L s - x_i
        r = np.linalg.norm(d, axis=-1)
        ok = (r <= r_cut) & (r > 1e-9)
        positive = tuple(s) > (0, 0, 0)
        ok &= np.triu(np.ones((n, n), bool), 1) | (np.eye(n, dtype=bool) & positive)
        ii, jj = np.nonzero(ok)
        I.append(ii), J.append(jj), R.append(d[ii, jj])
    R0 = np.concatenate(R)
    return PeriodicBonds(np.concatenate(I), np.concatenate(J), R0, np.linalg.norm(R0, axis=1),
                         n, float(cell.volume))


def voigt_strain(e6):
    """Symmetric strain tensor from Voigt (xx, yy, zz, 2yz, 2xz, 2xy)."""
    h = 0.5
    return jnp.array([[e6[0], h * e6[5], h * e6[4]],
                      [h * e6[5], e6[1], h * e6[3]],
                      [h * e6[4], h * e6[3], e6[2]]])


def bond_ae(r_e, area_factor, area_exponent, e_prime):
    """A_ij E' of bonds between spheres of diameter 1: a r_e^p (pi / 2) E'."""
    return area_factor * r_e ** area_exponent * coefficients.reference_area(1.0, 1.0) * e_prime


def cell_energy(pb: PeriodicBonds, ae, eps, w):
    """U(eps, w): the bar energy of Eq. 4 summed over the bonds of the cell."""
    R0 = jnp.asarray(pb.R0)
    wall = jnp.concatenate([jnp.zeros((1, 3), eps.dtype), w.reshape(-1, 3)])
    R = R0 @ (jnp.eye(3) + eps).T + wall[pb.j] - wall[pb.i]
    r = jnp.sqrt(jnp.sum(R * R, axis=-1))
    return jnp.sum(potential.bar_energy(r, jnp.asarray(pb.r_e), ae))


def multibody_energy(pb: PeriodicBonds, shear):
    """``extra(eps, w)``: the multibody energy of the cell's sites, with V G = (pi / 6)
    ``shear`` per site (``shear`` = g E')."""
    R0 = jnp.asarray(pb.R0)
    i, j, n = jnp.asarray(pb.i), jnp.asarray(pb.j), pb.n_sites
    vol = jnp.full(n, np.pi / 6.0, R0.dtype)
    const = multibody.setup(R0, i, j, n, vol, shear, jnp.full(n, 0.5, R0.dtype),
                            jnp.zeros(n, jnp.int32), 1)
    ones = jnp.ones(len(pb.i), R0.dtype)

    def extra(eps, w):
        wall = jnp.concatenate([jnp.zeros((1, 3), eps.dtype), w.reshape(-1, 3)])
        R = R0 @ (jnp.eye(3) + eps).T + wall[j] - wall[i]
        return jnp.sum(multibody.terms(R, i, j, ones, const, n)[1])
    return extra


def elastic_tensor(pb: PeriodicBonds, area_factor, area_exponent, e_prime, extra=None,
                   multibody_shear=None):
    """Relaxed 6x6 Voigt tensor [Pa] of the cell (differentiable in the parameters).

    ``multibody_shear`` (g, None: off) adds the non-central term of
    :mod:`jaxdem.multibody`; ``extra(eps, w) -> energy`` adds any further energy term.
    Particle 0 is held fixed (it removes the translations)."""
    ae = bond_ae(jnp.asarray(pb.r_e), area_factor, area_exponent, e_prime)
    nw = 3 * (pb.n_sites - 1)
    if multibody_shear is not None:
        mb, more = multibody_energy(pb, multibody_shear * e_prime), extra
        extra = mb if more is None else (lambda eps, w: mb(eps, w) + more(eps, w))

    def U(z):
        eps, w = voigt_strain(z[:6]), z[6:]
        u = cell_energy(pb, ae, eps, w)
        return u if extra is None else u + extra(eps, w)

    H = jax.hessian(U)(jnp.zeros(6 + nw, jnp.result_type(float)))
    C = H[:6, :6]
    if nw:
        C = C - H[:6, 6:] @ jnp.linalg.solve(H[6:, 6:], H[6:, :6])
    return C / pb.volume


def moduli(C) -> dict:
    """Engineering constants of a Voigt tensor C (jnp, differentiable).

    axis: uniaxial stress along z, E_axis = 1 / S_33 and nu_axis the mean lateral
    contraction -(S_13 + S_23) / (2 S_33) (S = C^-1). cubic averages C11, C12, C44 of the
    three axes, the Zener ratio 2 C44 / (C11 - C12) (1 = isotropic) and the Cauchy
    defect C12 - C44 (0 for central forces). hill: Voigt-Reuss-Hill isotropic E, nu."""
    S = jnp.linalg.inv(C)
    d = jnp.diagonal(C)
    c11, c44 = jnp.mean(d[:3]), jnp.mean(d[3:])
    c12 = (C[0, 1] + C[0, 2] + C[1, 2]) / 3.0
    s = jnp.diagonal(S)
    s12 = S[0, 1] + S[0, 2] + S[1, 2]
    kv = (3 * c11 + 6 * c12) / 9.0
    gv = (3 * c11 - 3 * c12 + 9 * c44) / 15.0
    kr = 1.0 / (jnp.sum(s[:3]) + 2 * s12)
    gr = 15.0 / (4 * jnp.sum(s[:3]) - 4 * s12 + 3 * jnp.sum(s[3:]))
    k, g = 0.5 * (kv + kr), 0.5 * (gv + gr)
    return {"E_axis": 1.0 / S[2, 2], "nu_axis": -(S[0, 2] + S[1, 2]) / (2 * S[2, 2]),
            "C11": c11, "C12": c12, "C44": c44, "zener": 2 * c44 / (c11 - c12),
            "cauchy_defect": c12 - c44, "K_hill": k, "G_hill": g,
            "E_hill": 9 * k * g / (3 * k + g), "nu_hill": (3 * k - 2 * g) / (2 * (3 * k + g))}
