"""Particle arrangements that are not lattices: random packings made by jaxdem, and
particle centres read from a file.

* :func:`random_packing`: non-overlapping spheres in an axis-aligned box by seeded
  random sequential insertion (RSA), the ``lattice = "random"`` body of a scene. Each
  pending grain draws a uniform candidate centre in the box (its sphere inside the
  box); a candidate that overlaps a grain already placed, or an earlier candidate of
  the same round, is dropped and the grain draws again. Radii are uniform in
  [r_min, r_max] (monodisperse when equal), drawn once and inserted largest first (a
  round draws for the next grains waiting only, 2048 or an eighth of them, so that
  grains far down the order do not take the room of larger ones still waiting).
  The result is deterministic for a seed (NumPy's ``default_rng(seed)``, PCG64) and
  returned in the lattices' row order (:func:`jaxdem.lattice.spatial_order`).
  RSA of equal spheres jams at a volume fraction of 0.384 in an unbounded space
  (Torquato, Uche & Stillinger 2006) and lower in a box, whose walls exclude a shell of
  centres; a request above :data:`MAX_FRACTION` is refused, one that the insertion
  does not reach within its attempts is refused with what it reached. This is a loose
  packing, every grain free of its neighbours: a *poured* bed is this packing placed
  above a floor and settled under gravity by the run itself (docs/granular.md,
  "A poured bed").
* :func:`read_positions`: an ``(n, 3)`` or ``(n, 4)`` array (x, y, z[, radius]) from a
  ``.csv`` (header optional) or ``.npy`` file, ``Body.positions = "file.csv"``.

Units are SI: positions and radii in m.
"""
from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import numpy as np

from .lattice import spatial_order

#: the largest volume fraction a random body may ask for (RSA's jamming limit, 0.384
#: in an unbounded space, is approached ever more slowly; a box reaches less)
MAX_FRACTION = 0.36
#: the most grains one random body may have (the insertion runs on the host)
MAX_GRAINS = 10 ** 7
#: candidate centres drawn per grain, at most, before the insertion gives up
ATTEMPTS_PER_GRAIN = 400
#: candidate centres drawn per round of the insertion, and the grains that draw them
#: (at least; an eighth of those waiting if more)
ROUND = 8192
WINDOW = 2048


class PackingError(ValueError):
    """The insertion could not place the grains asked for (``placed`` of ``count``)."""

    def __init__(self, placed: int, count: int, fraction: float, attempts: int):
        self.placed, self.count, self.fraction, self.attempts = placed, count, fraction, attempts
        super().__init__(f"placed {placed} of {count} grains (volume fraction {fraction:.3f}) "
                         f"after {attempts} candidate centres")


def mean_sphere_volume(r_min: float, r_max: float) -> float:
    """E[4/3 pi r^3] of r uniform in [r_min, r_max] [m^3]."""
    if r_max <= r_min:
        return 4.0 / 3.0 * math.pi * r_min ** 3
    return math.pi / 3.0 * (r_max ** 4 - r_min ** 4) / (r_max - r_min)


def count_for_fraction(lo, hi, r_min: float, r_max: float, fraction: float) -> int:
    """Grains of a random body given by its volume fraction: round(fraction V / <v>),
    V the box's volume and <v> the mean sphere volume (at least 1). The fraction the
    grains then fill differs from ``fraction`` by the sampling of the radii (none for
    equal radii)."""
    vol = float(np.prod(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    return max(1, int(round(fraction * vol / mean_sphere_volume(r_min, r_max))))


def random_packing(lo, hi, r_min: float, r_max: float, count: int, seed: int = 0,
                   attempts_per_grain: int = ATTEMPTS_PER_GRAIN) -> tuple[np.ndarray, np.ndarray]:
    """``count`` non-overlapping spheres inside the box [lo, hi] by random sequential
    insertion (module docstring): (centres (count, 3), radii (count,)) [m], or a
    :class:`PackingError` after ``attempts_per_grain * count`` candidates.

    The result is cached: a scene's validation and its build share one packing.
    """
    lo = tuple(float(x) for x in np.asarray(lo, np.float64))
    hi = tuple(float(x) for x in np.asarray(hi, np.float64))
    pos, rad, _ = _insert(lo, hi, float(r_min), float(r_max), int(count), int(seed),
                          int(attempts_per_grain))
    return pos.copy(), rad.copy()


@functools.lru_cache(maxsize=4)
def _insert(lo, hi, r_min, r_max, count, seed, attempts_per_grain):
    from scipy.spatial import cKDTree   # imported by the scenes that use it (0.2-0.3 s)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(lo), np.array(hi)
    if r_max > r_min:
        radii = np.sort(rng.uniform(r_min, r_max, count))[::-1].copy()   # largest first
    else:
        radii = np.full(count, r_min)
    placed_x = np.zeros((count, 3))
    placed_r = np.zeros(count)
    n_placed = 0
    pending = np.arange(count)        # grains not placed yet, in insertion order
    budget = attempts_per_grain * count
    drawn = 0
    tree = None
    tree_n = 0                        # grains in ``tree``; those after it are checked directly
    reach = 2.0 * r_max               # no two centres of touching grains are farther apart
    while len(pending):
        if drawn >= budget:
            frac = float(np.sum(4.0 / 3.0 * np.pi * placed_r[:n_placed] ** 3) / np.prod(hi - lo))
            raise PackingError(n_placed, count, frac, drawn)
        # a round: the next WINDOW pending grains (the largest: a smaller grain does
        # not take the room of a larger one that waits) draw candidate centres, uniform
        # in the box shrunk by the radius (several each once few remain: ROUND in all)
        active = pending[:max(WINDOW, len(pending) // 8)]
        per = max(1, min(ROUND // len(active), 256))
        grain = np.repeat(active, per)
        r = radii[grain]
        x = rng.uniform(lo + r[:, None], hi - r[:, None])
        drawn += len(grain)
        free = np.ones(len(grain), bool)
        # against the grains placed before this round
        if n_placed - tree_n > 256 or (tree is None and n_placed):
            tree, tree_n = cKDTree(placed_x[:n_placed]), n_placed
        if tree is not None:
            cand = np.flatnonzero(free)
            free[cand] = _clear_of(tree, placed_x[:tree_n], placed_r[:tree_n], x[cand], r[cand], r_max)
        if n_placed > tree_n:   # the few placed since the tree was built
            recent_x, recent_r = placed_x[tree_n:n_placed], placed_r[tree_n:n_placed]
            cand = np.flatnonzero(free)
            d = np.linalg.norm(x[cand, None, :] - recent_x[None], axis=-1)
            free[cand] = ~np.any(d < r[cand, None] + recent_r[None], axis=1)
        cand = np.flatnonzero(free)
        if len(cand) == 0:
            continue
        acc = _first_clear(x, r, grain, cand, reach)
        m = len(acc)
        placed_x[n_placed:n_placed + m] = x[acc]
        placed_r[n_placed:n_placed + m] = r[acc]
        n_placed += m
        pending = pending[~np.isin(pending, grain[acc])]
    order = spatial_order(placed_x, 2.0 * r_max)
    pos, rad = placed_x[order], placed_r[order]
    pos.setflags(write=False)
    rad.setflags(write=False)
    return pos, rad, drawn


def _first_clear(x, r, grain, cand, reach):
    """The candidates of a round that are placed: in order, a grain's first surviving
    candidate that overlaps no earlier placed candidate of the round."""
    from scipy.spatial import cKDTree   # imported by the scenes that use it (0.2-0.3 s)
    pairs = cKDTree(x[cand]).query_pairs(reach, output_type="ndarray")
    if len(pairs):
        a, b = cand[pairs[:, 0]], cand[pairs[:, 1]]
        hit = np.linalg.norm(x[a] - x[b], axis=1) < r[a] + r[b]
        first, second = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
        order = np.argsort(first, kind="stable")
        first, second = first[order], second[order]
        starts = np.searchsorted(first, cand, "left")
        ends = np.searchsorted(first, cand, "right")
    else:
        second = np.zeros(0, np.int64)
        starts = ends = np.zeros(len(cand), np.int64)
    blocked = np.zeros(len(x), bool)
    done = set()
    accepted = []
    for k, c in enumerate(cand):
        g = grain[c]
        if blocked[c] or g in done:
            continue
        accepted.append(c)
        done.add(g)
        blocked[second[starts[k]:ends[k]]] = True
    return np.array(accepted, np.int64)


def _clear_of(tree, px, pr, x, r, r_max, k: int = 8):
    """Whether each candidate sphere (x, r) overlaps none of the spheres (px, pr) in
    ``tree``: equal radii need the nearest centre only; otherwise the k nearest
    centres within r + r_max are tested, and all within that distance for the few
    candidates with k or more of them."""
    if len(x) == 0:
        return np.zeros(0, bool)
    if float(np.min(pr)) == r_max and float(np.min(r)) == r_max:
        d, _ = tree.query(x, k=1, distance_upper_bound=2.0 * r_max)
        return ~(d < 2.0 * r_max)
    kk = min(k, len(px))
    d, idx = tree.query(x, k=kk, distance_upper_bound=float(np.max(r)) + r_max)
    d, idx = d.reshape(len(x), kk), idx.reshape(len(x), kk)
    ok = idx < len(px)
    rr = np.where(ok, pr[np.minimum(idx, len(px) - 1)], 0.0)
    clear = ~np.any(ok & (d < r[:, None] + rr), axis=1)
    full = np.flatnonzero(clear & ok[:, -1]) if kk == k else np.zeros(0, np.int64)
    for i in full:   # crowded: every centre that could touch
        near = tree.query_ball_point(x[i], r[i] + r_max)
        clear[i] = not np.any(np.linalg.norm(px[near] - x[i], axis=1) < r[i] + pr[near])
    return clear


# ---------------------------------------------------------------------------------
# positions from a file

class PositionsFileError(ValueError):
    """A positions file that cannot be used; ``expected`` says what was expected."""

    def __init__(self, expected: str):
        self.expected = expected
        super().__init__(expected)


def read_positions(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Particle centres [m] from a ``.csv`` or ``.npy`` file, and their radii [m] if
    the file has a radius column (else None).

    CSV: comma- (or whitespace-) separated numbers, one particle a line; lines starting
    with ``#`` are comments. Without a header the columns are x, y, z and optionally
    the radius; with a header (a first line that is not numbers) the columns named
    ``x``, ``y``, ``z`` and ``radius`` (or ``r``) are taken, in any order, and others
    (an id, a material) are ignored. NPY: a float array of shape (n, 3) or (n, 4).
    Every value must be finite and every radius > 0 (a :class:`PositionsFileError`
    names the row and column otherwise).
    """
    p = Path(os.fspath(path))
    if p.suffix.lower() not in (".csv", ".npy"):
        raise PositionsFileError("a .csv or .npy file of particle centres (or an (n, 3) array)")
    if not p.is_file():
        raise PositionsFileError(f"a .csv or .npy file that exists ({p} does not exist)")
    stat = p.stat()
    pos, rad = _read(str(p.resolve()), stat.st_mtime_ns, stat.st_size)
    return pos.copy(), None if rad is None else rad.copy()


@functools.lru_cache(maxsize=16)
def _read(path, mtime_ns, size):
    if path.lower().endswith(".npy"):
        try:
            a = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise PositionsFileError(f"a .npy file of numbers NumPy can read ({e})") from None
        if a.dtype.kind not in "fiu":
            raise PositionsFileError(f"a .npy array of numbers (this one is {a.dtype})")
        a = a.astype(np.float64)
    else:
        a = _read_csv(path)
    if a.ndim != 2 or a.shape[1] not in (3, 4) or a.shape[0] == 0:
        raise PositionsFileError(f"a non-empty table of 3 columns x, y, z or 4 x, y, z, radius "
                                 f"(its shape is {a.shape})")
    bad = np.argwhere(~np.isfinite(a))
    if len(bad):
        i, k = bad[0]
        raise PositionsFileError(f"finite numbers (row {i} column {'xyzr'[k]} is {a[i, k]})")
    pos = a[:, :3].copy()
    rad = a[:, 3].copy() if a.shape[1] == 4 else None
    if rad is not None and np.any(rad <= 0):
        i = int(np.flatnonzero(rad <= 0)[0])
        raise PositionsFileError(f"radii > 0 (row {i} has radius {rad[i]})")
    for arr in (pos, rad):
        if arr is not None:
            arr.setflags(write=False)
    return pos, rad


def _read_csv(path) -> np.ndarray:
    """The x, y, z[, radius] columns of a CSV file (see :func:`read_positions`)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = [(k + 1, ln.strip()) for k, ln in enumerate(f)]
    lines = [(k, ln) for k, ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise PositionsFileError("a CSV with one particle a line (this one has no data)")
    sep = "," if "," in lines[0][1] else None

    def split(ln):
        return [c.strip() for c in (ln.split(sep) if sep else ln.split())]

    first = split(lines[0][1])
    try:
        [float(c) for c in first]
        use = list(range(len(first)))            # no header: every column
    except ValueError:                           # a header: the named columns
        col = {n.lower(): k for k, n in enumerate(first)}
        if not all(n in col for n in "xyz"):
            raise PositionsFileError("a header naming the columns x, y, z (and optionally radius); "
                                     f"it has {', '.join(first)}") from None
        rcol = col.get("radius", col.get("r"))
        use = [col["x"], col["y"], col["z"]] + ([rcol] if rcol is not None else [])
        lines = lines[1:]
    width = len(first)
    rows = []
    for k, ln in lines:
        cells = split(ln)
        if len(cells) != width:
            raise PositionsFileError(f"{width} columns on every line (line {k} has {len(cells)})")
        try:
            rows.append([float(cells[c]) for c in use])
        except ValueError:
            raise PositionsFileError(f"numbers in every column x, y, z, radius (line {k}: "
                                     f"{ln[:60]!r})") from None
    return np.array(rows, np.float64).reshape(len(rows), len(use))
