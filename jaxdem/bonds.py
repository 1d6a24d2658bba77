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
from scipy.spatial import cKDTree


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


def break_bonds(intact, strain, eps_c):
    """Irreversible fracture: a bond stays intact only while eps < eps_c."""
    return intact & (strain < eps_c)
