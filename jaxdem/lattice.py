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
