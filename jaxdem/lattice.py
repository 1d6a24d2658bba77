"""Particle arrangements that fill a region: cubic and FCC lattices.

Particles of a compact solid stand for the lattice cell they occupy (MODEL.md,
"Particles and pairs"): a cubic lattice of spacing d = 2R has cell volume d^3, an FCC
lattice of touching spheres (nearest distance d) has cell volume d^3 / sqrt(2).
"""
from __future__ import annotations

import numpy as np

# Volume per particle of each lattice, in units of d^3.
CELL_VOLUME = {"cubic": 1.0, "fcc": 1.0 / np.sqrt(2.0)}


def lattice_points(kind: str, lo, hi, spacing: float) -> np.ndarray:
    """Centres of a `kind` lattice with nearest-neighbour distance `spacing` whose
    spheres (diameter `spacing`) lie inside the axis-aligned region [lo, hi].

    The first centre sits at lo + spacing/2, so the spheres touch the region's faces.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    r = spacing / 2.0
    tol = 1e-9 * spacing
    if kind == "cubic":
        a = spacing
        basis = np.zeros((1, 3))
    elif kind == "fcc":
        a = spacing * np.sqrt(2.0)  # conventional cube edge of FCC with NN distance d
        basis = 0.5 * a * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1]], float)
    else:
        raise ValueError(f"unknown lattice {kind!r}")
    start = lo + r
    n = np.floor((hi - r - start + tol) / a).astype(int) + 2
    grid = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    pts = (start + grid[:, None, :] * a + basis[None, :, :]).reshape(-1, 3)
    keep = np.all((pts >= start - tol) & (pts <= hi - r + tol), axis=1)
    pts = pts[keep]
    # deterministic, spatially coherent order (z, then y, then x)
    order = np.lexsort((pts[:, 0], pts[:, 1], pts[:, 2]))
    return pts[order]


def spatial_order(points, cell: float) -> np.ndarray:
    """The permutation that sorts ``points`` by the cubic cell of edge ``cell`` that
    holds each (the lowest point at the centre of the first cell), in rows: z, then y, then
    x, the order of the lattices; stable within a cell. Points near in space end up
    near in memory, so the gathers of the pair kernels hit the cache
    (``Body.order = "spatial"``). Rows beat a Morton curve here: on the bonded block
    at 1e5, given in random order, a Morton order runs 19.1 ms a step against 17.5 ms
    in rows (docs/performance.md, "Particle order")."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    # the lowest point at a cell's centre: a lattice of spacing ``cell`` puts its points
    # at centres, not on faces, where rounding would split a row between two cells
    c = np.floor((p - p.min(axis=0)) / float(cell) + 0.5).astype(np.int64)
    return np.lexsort((c[:, 0], c[:, 1], c[:, 2]))
