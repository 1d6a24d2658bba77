"""Lattice generators: cubic and FCC blocks filling a region.

References: lattice geometry (coordination 6 / 12 at distance d, neighbours of the
second shell), and the cell-mass model (bulk density equals rho)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jaxdem as jd
from jaxdem.lattice import lattice_points


@pytest.mark.parametrize("kind,coordination", [("cubic", 6), ("fcc", 12)])
def test_nearest_neighbours(kind, coordination):
    d = 0.02
    pts = lattice_points(kind, (0, 0, 0), (0.3, 0.3, 0.3), d)
    tree = cKDTree(pts)
    centre = np.argmin(np.linalg.norm(pts - 0.15, axis=1))
    near = tree.query_ball_point(pts[centre], 1.0001 * d)
    assert len(near) - 1 == coordination
    dist, _ = tree.query(pts, k=2)
    assert np.allclose(dist[:, 1], d)              # no two particles closer than d
    r = d / 2
    assert pts.min() >= r - 1e-12 and pts.max() <= 0.3 - r + 1e-12  # spheres inside the region


@pytest.mark.parametrize("kind", ["cubic", "fcc"])
def test_cell_mass_gives_bulk_density(kind):
    mat = jd.Material("c", density=2300.0, young=3e10, tensile_strength=2.7e6, r_infl=4.0)
    L = 0.6
    body = jd.Body("b", "c", lattice=kind, lo=(0, 0, 0), hi=(L, L, L), radius=0.01)
    p = body.particles(mat)
    mass = 2300.0 * p["volume"].sum()
    # number density 1 / V_cell away from the faces: mass / volume -> rho up to the
    # unfilled surface layer (< one spacing on each face -> a few %)
    assert mass / (2300.0 * L**3) == pytest.approx(1.0, abs=0.12)
    inner = np.all((p["position"] > 0.1) & (p["position"] < 0.5), axis=1).sum()
    assert inner * p["volume"][0] == pytest.approx(0.4**3, rel=0.05)
