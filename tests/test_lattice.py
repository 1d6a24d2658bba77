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


def test_spatial_order_restores_a_shuffled_lattice():
    """Body.order = "spatial" sorts by the cell of one diameter that holds each
    particle, in rows (z, then y, then x). References: a jittered grid (spacing 2.2 R,
    jitter 0.05 R), shuffled, sorted with cells of the spacing, each point near its
    cell's centre, must come back in the grid's own order; and a cubic lattice of
    spacing 2 R (points exactly a cell apart, where rounding could split a row) sorted
    with cells of 2 R must keep the order lattice_points gives it."""
    from jaxdem.lattice import spatial_order
    R = 0.005
    g = np.stack(np.meshgrid(np.arange(9), np.arange(5), np.arange(7), indexing="ij"), -1).reshape(-1, 3)
    g = g[np.lexsort((g[:, 0], g[:, 1], g[:, 2]))]            # rows: z, then y, then x
    rng = np.random.default_rng(1)
    pos = (g + 0.5) * 2.2 * R + rng.uniform(-0.05, 0.05, g.shape) * R
    perm = rng.permutation(len(pos))
    order = spatial_order(pos[perm], 2.2 * R)
    np.testing.assert_array_equal(perm[order], np.arange(len(pos)))
    pts = lattice_points("cubic", (0, 0, 0), (0.09, 0.05, 0.07), 2 * R)
    np.testing.assert_array_equal(spatial_order(pts, 2 * R), np.arange(len(pts)))


def shuffled_grains(n_side, seed=0):
    """Grains on a jittered cubic grid (spacing 2.2 R, so none touch), in random order."""
    R = 0.005
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    pos = (g + 0.5) * 2.2 * R + rng.uniform(-0.05, 0.05, g.shape) * R
    return pos[rng.permutation(len(pos))], R


def test_spatial_order_is_the_same_physics(tmp_path):
    """A body of grains given in random order and the same body with order =
    "spatial": the sorted body holds the same particles (particles/source_index gives
    each one's input row), consecutive particles lie about a spacing apart instead of
    across the box, and the run is the same run: the grains fall on a floor and pack
    under gravity, and after 0.1 s (about 2000 steps, the column landed, 300 grain
    contacts) the positions agree to 1e-12 m (measured: 1e-17; float64, only the order
    of the force sums differs)."""
    pos, R = shuffled_grains(7)
    pos[:, 2] += 0.002

    def scene(order):
        mat = jd.Material("g", density=2500.0, young=1e6, damping_ratio=0.3, friction=0.4)
        body = jd.Body("grains", "g", lattice="explicit", positions=pos, radius=R, order=order)
        floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7)
        # the stability rule alone (contact_steps = 0): the order of the sums, not
        # collisions; the default would take 25x the steps
        run = jd.Run(t_end=0.1, frame_interval=0.01, precision="float64", gravity=(0, 0, -9.81),
                     contact_steps=0)
        return jd.Scene([mat], [body], [floor], run=run)

    given = jd.simulate(scene("given"))
    res = jd.simulate(scene("spatial"), out=tmp_path / "s.h5")
    from jaxdem.results import load
    particles = load(tmp_path / "s.h5")["particles"]
    src = particles["source_index"]
    assert sorted(src.tolist()) == list(range(len(pos)))
    np.testing.assert_array_equal(particles["initial_position"], pos[src])
    np.testing.assert_array_equal(res.model.a["source_index"], src)
    step = lambda x: np.median(np.linalg.norm(np.diff(x, axis=0), axis=1))
    assert step(pos[src]) < 1.5 * 2.2 * R and step(pos) > 3 * 2.2 * R
    xg, xs = given.frames["position"][-1], res.frames["position"][-1]
    assert np.max(np.abs(xg - pos)) > 1e-3        # they have moved
    r = np.linalg.norm(xg[:, None] - xg[None], axis=-1)
    assert np.count_nonzero(np.triu(r < 2 * R, 1)) > 100   # and landed on each other
    np.testing.assert_allclose(xs, xg[src], rtol=0, atol=1e-12)


def test_large_body_in_random_order_warns():
    """A body of 20000+ particles whose consecutive particles lie far apart gets a
    PerformanceWarning naming the field to set; the same body sorted, or on its grid
    order, does not."""
    import warnings
    from jaxdem.errors import PerformanceWarning
    pos, R = shuffled_grains(28)                  # 21952 grains
    mat = jd.Material("g", density=2500.0, young=1e6)

    def build(p, order="given"):
        body = jd.Body("grains", "g", lattice="explicit", positions=p, radius=R, order=order)
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            jd.build(jd.Scene([mat], [body]))
        return [x for x in w if issubclass(x.category, PerformanceWarning)]

    w = build(pos)
    assert len(w) == 1 and 'bodies[0].order = "spatial"' in str(w[0].message)
    assert build(pos, "spatial") == []
    cell = np.round(pos / (2.2 * R) - 0.5)         # the grid's rows: z, then y, then x
    assert build(pos[np.lexsort((cell[:, 0], cell[:, 1], cell[:, 2]))]) == []
