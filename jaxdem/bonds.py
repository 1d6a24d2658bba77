"""Bonds of compact solids and their fracture (MODEL.md, "Two regimes, one potential").

Bonds are a fixed list made once from the initial configuration: every pair of
particles of one body whose distance r_e is within the influence radius
(r_e <= r_infl * rbar * (1 + tol), r_infl in units of the radius, rbar the mean radius;
a lattice shell exactly at r_infl is in). Each bond keeps its own r_e and
A0_ij = pi (d_i + d_j)^2 / 8. A bond acts in tension and compression through the
potential of Eqs. 3-4 and breaks, irreversibly, once its strain reaches the critical
strain eps_c = f_t / E; the pair then interacts as a contact.
"""
from __future__ import annotations

import numpy as np


def find_bonds(position, radius, body, material, r_infl, bondable, tol=1e-6):
    """Bonded pairs (i < j) of the initial configuration, found with a k-d tree.

    r_infl[m] and bondable[m] are per material; a bond needs both particles of one
    body and of bondable materials, and uses the smaller of the two influence radii.
    Returns (pairs (n_b, 2) int, r_e (n_b,) float64).
    """
    position = np.asarray(position, np.float64)
    if len(position) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    reach = float(np.max(r_infl[material] * radius)) * (1.0 + tol)
    from scipy.spatial import cKDTree   # imported by the scenes that bond (0.2-0.3 s)
    tree = cKDTree(position)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    i, j = pairs[:, 0], pairs[:, 1]
    r_e = np.linalg.norm(position[i] - position[j], axis=1)
    rbar = 0.5 * (radius[i] + radius[j])
    ratio = np.minimum(r_infl[material[i]], r_infl[material[j]])
    keep = (body[i] == body[j]) & bondable[material[i]] & bondable[material[j]]
    keep &= r_e <= ratio * rbar * (1.0 + tol)
    pairs = np.sort(pairs[keep], axis=1)
    r_e = r_e[keep]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order].astype(np.int64), r_e[order]


#: offsets are compared on a grid of this fraction of the particle diameter
_OFFSET_GRID = 1e-3


def _pack(q):
    """One int64 per row of int offsets (3 x 21 bits)."""
    q = q.astype(np.int64) + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def bond_completion(position, radius, pairs, lattice):
    """Per-end surface completion (n_b, 2) of the bonds: the weight w_p(b) of bond b's
    half at its end p (column 0: end i, 1: end j). w_p(b) = 2 where p's bond in the
    opposite direction (to the lattice site x_p - (x_q - x_p)) is missing, else 1; 1 for
    particles of a non-lattice body (``lattice`` False).

    The bulk neighbourhood of a Bravais lattice (cubic, FCC) is centrosymmetric, and a
    bond's contribution to a particle's elastic tensor sum_b k_b r_b^2 n (x) n (x) n (x) n
    is even in n: doubling the partner of each missing bond restores the tensor of every
    particle that keeps at least one of each pair +-v (on a free face, all; at an edge or
    corner of a section, all but the pairs cut on both sides). A bond's area is scaled by
    the mean of its two ends' weights (:func:`jaxdem.coefficients.bond_ae`), so that the
    energy of a homogeneous strain, sum_p (1/2) sum_{b at p} w_p(b) U_b, is the bulk
    value wherever the particles are so restored: a member is as stiff as the periodic
    tensor it was calibrated on, and a bond between two complete particles is unchanged.
    """
    pairs = np.asarray(pairs)
    w = np.ones((len(pairs), 2))
    if len(pairs) == 0:
        return w
    x = np.asarray(position, np.float64)
    i, j = pairs[:, 0], pairs[:, 1]
    d = 2.0 * np.asarray(radius, np.float64)
    # directed bonds (p -> q): the end p and the offset x_q - x_p on a grid of d_p
    p = np.concatenate([i, j])
    off = np.concatenate([x[j] - x[i], x[i] - x[j]])
    q = np.rint(off / (_OFFSET_GRID * d[p])[:, None])
    key_off = _pack(q)
    uniq, inv = np.unique(key_off, return_inverse=True)
    # the id of each offset's negation (-1 where no bond anywhere has it)
    neg = _pack(-q)
    pos = np.searchsorted(uniq, neg)
    found = (pos < len(uniq)) & (uniq[np.minimum(pos, len(uniq) - 1)] == neg)
    U = np.int64(len(uniq))
    have = p.astype(np.int64) * U + inv
    want = p.astype(np.int64) * U + np.where(found, pos, 0)
    missing = ~found | ~np.isin(want, have)
    missing &= np.asarray(lattice, bool)[p]
    w_dir = np.where(missing, 2.0, 1.0)
    return np.stack([w_dir[:len(pairs)], w_dir[len(pairs):]], axis=1)


def break_bonds(intact, strain, eps_c):
    """Irreversible fracture: a bond stays intact only while eps < eps_c."""
    return intact & (strain < eps_c)
