"""Random bodies (seeded random sequential insertion, jaxdem.packing.random_packing)
and particle positions read from CSV / NPY files.

References: brute-force pair distances (no two random grains overlap, every grain
inside its box), the count formula of a volume fraction, and the arrays written to the
files (read back exactly: CSV written with repr precision, NPY bit for bit)."""
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import packing
from jaxdem.config import load_scene, scene_from_dict, scene_to_dict

SAND = jd.Material("sand", density=1600.0, young=1e7)
BOX = dict(lo=(0.0, 0.0, 0.0), hi=(0.06, 0.05, 0.04))


def random_body(**kw):
    base = dict(name="g", material="sand", lattice="random", radius=0.003, count=150, seed=7, **BOX)
    base.update(kw)
    return jd.Body(**base)


def made(body):
    sc = jd.Scene([SAND], [body])
    sc.validate()
    return body.particles(SAND)


def assert_no_overlap_inside_box(pos, rad, lo, hi):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    gap = d - (rad[:, None] + rad[None])
    np.fill_diagonal(gap, np.inf)
    assert gap.min() >= 0.0                     # exact: a candidate closer than r_i + r_j is refused
    assert np.all(pos - rad[:, None] >= np.asarray(lo)) and np.all(pos + rad[:, None] <= np.asarray(hi))


def test_random_body_has_its_count_without_overlaps_and_is_fixed_by_its_seed():
    """150 equal grains (volume fraction 0.14 of the box): no pair closer than 2R
    (brute force over all pairs), every sphere inside the box, the same grains again
    for the same seed and others for another seed; the grains come out in rows (z,
    then y, then x cells of one diameter), as a lattice's."""
    p = made(random_body())
    pos, rad = p["position"], p["radius"]
    assert pos.shape == (150, 3) and np.all(rad == 0.003)
    assert_no_overlap_inside_box(pos, rad, BOX["lo"], BOX["hi"])
    again = made(random_body())["position"]
    assert np.array_equal(again, pos)
    other = made(random_body(seed=8))["position"]
    assert other.shape == pos.shape and not np.allclose(np.sort(other, 0), np.sort(pos, 0))
    cell = np.floor((pos - pos.min(0)) / 0.006 + 0.5).astype(int)
    key = (cell[:, 2] * 10**6 + cell[:, 1] * 10**3 + cell[:, 0])
    assert np.all(np.diff(key) >= 0)


def test_polydisperse_fraction_body():
    """radius = [r_min, r_max] and fraction = 0.2: count = round(0.2 V / <v>) with
    <v> = pi/3 (r_max^4 - r_min^4) / (r_max - r_min) the mean volume of a uniform
    radius; radii within the range, spread over it, no overlaps (radius sums, brute
    force); the filled fraction within 10 % of 0.2 (the sampling of ~190 radii: the
    standard error of the mean volume is ~3 %)."""
    lo, hi = (0.0, 0.0, 0.0), (0.06, 0.05, 0.04)
    body = random_body(radius=[0.002, 0.004], count=None, fraction=0.2)
    p = made(body)
    V = 0.06 * 0.05 * 0.04
    mean_v = np.pi / 3 * (0.004 ** 4 - 0.002 ** 4) / 0.002
    assert len(p["radius"]) == round(0.2 * V / mean_v) == body.random_count()
    assert p["radius"].min() >= 0.002 and p["radius"].max() <= 0.004
    assert p["radius"].max() - p["radius"].min() > 0.0015
    assert_no_overlap_inside_box(p["position"], p["radius"], lo, hi)
    phi = np.sum(4 / 3 * np.pi * p["radius"] ** 3) / V
    assert abs(phi - 0.2) < 0.02
    assert np.allclose(p["volume"], 4 / 3 * np.pi * p["radius"] ** 3)     # mass model: spheres


def test_a_random_body_that_cannot_be_filled_is_refused_with_what_was_reached():
    """0.34 of a box of 8 x 8 x 8 diameters: RSA with the box's walls jams below it (the
    walls keep centres a radius away); the refusal names bodies[0].count and says how
    many grains were placed."""
    d = 0.006
    n = int(0.34 * (8 * d) ** 3 / (np.pi / 6 * d ** 3))
    body = random_body(lo=(0, 0, 0), hi=(8 * d,) * 3, count=n)
    with pytest.raises(jd.SceneError) as e:
        jd.Scene([SAND], [body]).validate()
    assert e.value.field == "bodies[0].count" and e.value.value == n
    assert f"of {n} grains" in str(e.value) and "fewer grains or a larger box" in str(e.value)


def write_csv(path, pos, rad=None, header=None):
    cols = [pos] if rad is None else [pos, rad[:, None]]
    a = np.hstack(cols)
    with open(path, "w") as f:
        if header:
            f.write(header + "\n")
        for row in a:
            f.write(",".join(repr(float(x)) for x in row) + "\n")


def test_positions_from_csv_and_npy_relative_to_the_scene_file(tmp_path):
    """A scene file's ``positions = "grains.csv"`` is read from the file's folder: a CSV
    with a header naming id, x, y, z, radius (id ignored) gives the centres and radii
    written; an NPY of (n, 3) gives the centres, the radius from the body. The loaded
    scene holds arrays, so the dict a result stores reads back to the same particles
    once the file is gone."""
    rng = np.random.default_rng(0)
    pos = np.stack(np.meshgrid(*[np.arange(4) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = pos + rng.uniform(-1e-3, 1e-3, pos.shape)
    rad = rng.uniform(0.003, 0.004, len(pos))
    folder = tmp_path / "scene"
    folder.mkdir()
    write_csv(folder / "grains.csv", np.c_[np.arange(len(pos)), pos], rad, header="id,x,y,z,radius")
    # the id column first: the header names where x, y, z and radius are
    np.save(folder / "grains.npy", pos)
    toml = folder / "bed.toml"
    toml.write_text('[materials.sand]\ndensity = 1600.0\nyoung = 1e7\n\n'
                    '[[bodies]]\nname = "a"\nmaterial = "sand"\nlattice = "explicit"\npositions = "grains.csv"\n')
    sc = load_scene(toml)
    # the id column shifts nothing: x, y, z are taken by name
    b = sc.bodies[0]
    assert np.array_equal(b.positions, pos) and np.array_equal(b.radii, rad)
    toml.write_text(toml.read_text().replace("grains.csv", "grains.npy") + "radius = 0.003\n")
    b = load_scene(toml).bodies[0]
    assert np.array_equal(b.positions, pos) and b.radii is None and b.radius == 0.003
    stored = scene_to_dict(sc)
    (folder / "grains.csv").unlink()
    again = scene_from_dict(stored).bodies[0]
    assert np.array_equal(again.positions, pos) and np.array_equal(again.radii, rad)


def test_csv_without_header_and_whitespace(tmp_path):
    """Without a header the columns are x, y, z (3) or x, y, z, radius (4); whitespace
    separates as well as commas; ``#`` lines are comments."""
    pos = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.02, 0.01]])
    f = tmp_path / "p.csv"
    f.write_text("# centres [m]\n" + "\n".join(" ".join(repr(float(x)) for x in row) + " 0.005" for row in pos))
    got, rad = packing.read_positions(f)
    assert np.array_equal(got, pos) and np.array_equal(rad, [0.005] * 3)
    write_csv(f, pos)
    got, rad = packing.read_positions(f)
    assert np.array_equal(got, pos) and rad is None


def test_resume_of_a_csv_scene_needs_no_file_and_refuses_changed_particles(tmp_path):
    """A run of a CSV scene stopped after one chunk resumes from the result alone (the
    CSV deleted); a result whose stored initial positions the scene no longer makes
    is refused naming the particle (the guard for a changed insertion or file)."""
    import h5py
    pos = np.array([[0.0, 0.0, 0.005], [0.011, 0.0, 0.005], [0.0, 0.011, 0.005]])
    folder = tmp_path / "s"
    folder.mkdir()
    write_csv(folder / "g.csv", pos)
    (folder / "s.toml").write_text(
        '[run]\nt_end = 0.004\ndt = 5e-5\nchunk_steps = 20\nframe_interval = 0.001\n'
        'gravity = [0.0, 0.0, -9.81]\n[materials.sand]\ndensity = 1600.0\nyoung = 1e6\n'
        '[[bodies]]\nname = "a"\nmaterial = "sand"\nlattice = "explicit"\npositions = "g.csv"\n'
        'radius = 0.005\n[[boundaries]]\ntype = "plane"\nname = "floor"\npoint = [0.0, 0.0, 0.0]\n'
        'normal = [0.0, 0.0, 1.0]\nyoung = 1e6\n')
    out = tmp_path / "r.h5"
    sc = load_scene(folder / "s.toml")
    part = jd.simulate(sc, out, max_chunks=1)
    assert not part.complete
    (folder / "g.csv").unlink()
    with h5py.File(out, "r+") as f:
        good = f["particles/initial_position"][...]
        bad = good.copy()
        bad[1, 0] += 1e-3
        f["particles/initial_position"][...] = bad
    with pytest.raises(jd.SceneError) as e:
        jd.resume(out)
    assert e.value.field == "--resume" and "particle 1 starts at" in str(e.value)
    with h5py.File(out, "r+") as f:
        f["particles/initial_position"][...] = good
    res = jd.resume(out)
    assert res.complete and len(res.frames["time"]) == 5
