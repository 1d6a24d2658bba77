"""Particle arrangements for the virtual tests, in units of the particle diameter d.

Each arrangement is a periodic cell: positions (n, 3) inside the cube [0, L)^3 of
edge L, equal spheres of diameter 1. ``cubic`` and ``fcc`` are the lattices of
:mod:`jaxdem.lattice` (volume per particle d^3 and d^3/sqrt 2); ``random`` is a dense
random packing made by removing the overlaps of random points in a periodic box
(packing fraction ``phi``, below random close packing so that no two spheres
overlap).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..lattice import CELL_VOLUME

ARRANGEMENTS = ("cubic", "fcc", "random")


@dataclass(frozen=True)
class Cell:
    """A periodic cell of equal spheres of diameter 1: positions (n, 3) in [0, L)^3."""

    kind: str
    position: np.ndarray
    L: float

    @property
    def volume(self) -> float:
        return self.L ** 3


def lattice_cell(kind: str) -> Cell:
    """The smallest periodic cube of a lattice with nearest-neighbour distance 1."""
    if kind == "cubic":
        return Cell("cubic", np.zeros((1, 3)), 1.0)
    if kind == "fcc":
        a = np.sqrt(2.0)
        basis = 0.5 * a * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1]], float)
        return Cell("fcc", basis, a)
    raise ValueError(f"unknown lattice {kind!r}")


def random_packing(n: int = 256, phi: float = 0.6, seed: int = 0) -> Cell:
    """A random packing of ``n`` spheres of diameter 1 at packing fraction ``phi``.

    Random points in a periodic cube, then L-BFGS on the soft overlap energy
    sum (1 - r)^2 over pairs with r < 1 until no pair overlaps by more than 1e-9
    (a jammed state needs phi ~ 0.64; below it the minimum has zero energy)."""
    L = (n * np.pi / 6.0 / phi) ** (1.0 / 3.0)
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(0, L, (n, 3)).ravel()
    iu = np.triu_indices(n, 1)

    def energy(flat):
        x = flat.reshape(n, 3)
        dx = x[:, None, :] - x[None, :, :]
        dx -= L * np.round(dx / L)
        r = np.sqrt(np.sum(dx * dx, -1) + np.eye(n))
        ov = np.where(r < 1.0, 1.0 - r, 0.0)
        np.fill_diagonal(ov, 0.0)
        e = 0.5 * np.sum(ov ** 2)
        g = -np.sum((ov / r)[:, :, None] * dx, axis=1) * 2.0
        return e, g.ravel()

    x = x0
    for _ in range(20):
        res = minimize(energy, x, jac=True, method="L-BFGS-B",
                       options={"maxiter": 5000, "gtol": 1e-14, "ftol": 1e-16})
        x = res.x
        xx = x.reshape(n, 3)
        dx = xx[iu[0]] - xx[iu[1]]
        dx -= L * np.round(dx / L)
        if np.min(np.linalg.norm(dx, axis=1)) > 1.0 - 1e-9:
            break
        x = x * 1.0  # another round from where it stopped
    else:
        raise RuntimeError(f"random_packing: overlaps remain at phi = {phi}")
    pos = np.mod(x.reshape(n, 3), L)
    return Cell("random", pos, float(L))


def make_cell(kind: str, *, n_random: int = 256, phi: float = 0.6, seed: int = 0) -> Cell:
    if kind == "random":
        return random_packing(n_random, phi, seed)
    return lattice_cell(kind)


def cell_volume_per_particle(cell: Cell) -> float:
    """Volume per particle [d^3]: the lattice cell, or L^3 / n for a packing."""
    if cell.kind in CELL_VOLUME:
        return float(CELL_VOLUME[cell.kind])
    return cell.volume / len(cell.position)
