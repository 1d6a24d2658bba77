"""Whole-scene checks that run before anything is allocated or compiled
(:meth:`jaxdem.scene.Scene.validate` calls them after every field is checked):

* :func:`particle_counts`: the number of particles of every body, counted without
  making them (a lattice of 10^12 spheres is refused, not built);
* :func:`check_memory`: an estimate of the memory a run needs (device state, the
  contact list and its cell-list candidates, bonds, the frames of one chunk and the
  frames kept for the whole run) against the memory available, or ``run.max_memory``;
* :func:`check_geometry`: no two bodies overlap, no two particles overlap past the
  co-penetration limit of the contact law, and every particle starts on the particle
  side of every boundary (planes) or outside it (boxes).

Every failure is a :class:`~jaxdem.errors.SceneError` naming the field and the value.
"""
from __future__ import annotations

import math
import os

import numpy as np

from .errors import SceneError
from .lattice import CELL_VOLUME

# ---------------------------------------------------------------------------------
# particle counts


def _axis_count(start: float, offset: float, a: float, top: float, tol: float) -> int:
    """Number of k >= 0 with start + offset + k a <= top + tol (and >= start - tol)."""
    first = start + offset
    if first < start - tol or first > top + tol:
        return 0
    return int(math.floor((top + tol - first) / a)) + 1


def lattice_count(kind: str, lo, hi, spacing: float) -> int:
    """Exactly ``len(lattice_points(kind, lo, hi, spacing))``, without making them."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    r, tol = spacing / 2.0, 1e-9 * spacing
    if kind == "cubic":
        a, basis = spacing, np.zeros((1, 3))
    else:
        a = spacing * math.sqrt(2.0)
        basis = 0.5 * a * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1]], float)
    start, top = lo + r, hi - r
    return sum(math.prod(_axis_count(start[k], b[k], a, top[k], tol) for k in range(3))
               for b in basis)


def particle_counts(scene) -> list[int]:
    """Particles of every body of a scene whose fields are valid."""
    out = []
    for b in scene.bodies:
        if b.lattice == "explicit":
            out.append(int(np.shape(b.positions)[0]))
        elif b.lattice == "random":
            out.append(b.random_count())
        else:
            out.append(lattice_count(b.lattice, b.lo, b.hi, 2.0 * float(b.radius)))
    return out


# ---------------------------------------------------------------------------------
# memory

# Bytes per item of what a run holds, in units of the float size (4 or 8), counted
# from the arrays of jaxdem.model and jax-md's sparse neighbour list; temporaries of
# the compiled step are included as a multiple of the state. A rough upper bound.
PER_PARTICLE_FLOATS = 120      # state (x0, u, v), forces, stress (3x3), derived, temporaries
PER_BOND_FLOATS = 40           # i, j, r_e, areas, strains, forces and their temporaries
PER_PAIR_FLOATS = 30           # contact pair: idx, dx, dv, forces, friction terms
PER_CANDIDATE_BYTES = 28       # cell-list candidate: idx (int32), dR (3 floats), mask
FRAME_FLOATS = 18 + 1          # position, velocity, displacement (3 each), stress (9), broken


def available_memory() -> int:
    """Bytes the run may use: the accelerator's free memory, else MemAvailable."""
    try:
        import jax
        dev = jax.devices()[0]
        if dev.platform != "cpu":
            st = dev.memory_stats() or {}
            if "bytes_limit" in st:
                return int(st["bytes_limit"] - st.get("bytes_in_use", 0))
    except Exception:  # noqa: BLE001 - no device information: fall back to the host's
        pass
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


MAX_NEIGHBOURS = 1000.0   # cap of the per-particle estimates (mixed radii make them absurd)


def _neighbours_within(dist: float, spacing: float, cell_factor: float = 1.0) -> float:
    """Sites of a lattice of ``spacing`` (cell volume cell_factor spacing^3) within
    ``dist`` of a site: an upper-bound volume count, at most MAX_NEIGHBOURS."""
    if spacing <= 0 or not dist / spacing < 100.0:
        return MAX_NEIGHBOURS
    return min(MAX_NEIGHBOURS, 4.0 / 3.0 * math.pi * (dist / spacing) ** 3 / cell_factor)


def estimate_memory(scene, counts=None, *, n_frames: int | None = None,
                    frames_per_chunk: int | None = None) -> dict:
    """Estimated bytes of a run of ``scene``: ``device`` (state, bonds, contact list,
    the frames of one chunk) and ``host`` (the frames kept for the whole run and the
    result arrays). ``n_frames`` / ``frames_per_chunk`` default to what the scene
    implies without knowing dt (frames of the run, at most 51 with the default
    frame_interval)."""
    counts = particle_counts(scene) if counts is None else counts
    n_exact = int(sum(counts))
    n = min(n_exact, 10 ** 30)          # floats below: a count past 1e308 must not overflow
    run = scene.run
    fb = 8 if run.precision == "float64" else 4
    mats = scene.material_map()
    radii = []
    bonds = 0.0
    rmin = math.inf
    for b, k in zip(scene.bodies, counts):
        if k == 0:
            continue
        r_lo, r_hi = b.radius_bounds()
        radii.append(r_hi)
        rmin = min(rmin, r_lo)
        m = mats[b.material]
        if m.tensile_strength > 0:
            per = _neighbours_within((m.r_infl + 1.0) * r_hi, 2 * r_lo, CELL_VOLUME.get(b.lattice, 1.0))
            bonds += min(k, 10 ** 30) * per / 2.0
    rmax = max(radii) if radii else 0.0
    pairs = cand = 0.0
    if n > 1:
        skin = run.neighbor_skin if run.neighbor_skin is not None else rmin
        cut = 2 * rmax + skin
        per = max(1.0, _neighbours_within(cut + rmax, 2 * rmin) / 2.0)
        pairs = n * per * run.neighbor_capacity_multiplier
        per_cell = max(1.0, _neighbours_within(cut, 2 * rmin) * 3 / (4 * math.pi))
        cand = n * 27 * (per_cell * run.neighbor_capacity_multiplier + 1.0)
    if n_frames is None:
        fi = run.frame_interval or run.t_end / 50
        n_frames = int(min(math.ceil(run.t_end / fi) + 1, 2 ** 40))
    if frames_per_chunk is None:
        frames_per_chunk = min(n_frames, run.chunk_steps)
    # the optional granular terms (jaxdem.granular): spins, and the springs of each
    # contact slot and of each particle at each boundary (and their temporaries)
    rolling = run.rotations and any(m.rolling_friction > 0 for m in scene.materials)
    springs = (run.tangential == "history") + rolling
    n_walls = len(scene.boundaries) if isinstance(scene.boundaries, list) else 0
    granular = (n * 12 * run.rotations + springs * (pairs + n * n_walls) * 9) * fb
    frame = n * (FRAME_FLOATS + 3 * run.rotations) * fb + bonds + 16 * fb
    device = (n * PER_PARTICLE_FLOATS * fb + bonds * PER_BOND_FLOATS * fb
              + pairs * PER_PAIR_FLOATS * fb + cand * PER_CANDIDATE_BYTES
              + 2 * frames_per_chunk * frame + granular)
    host = n * 16 * 8 + bonds * 16 + n_frames * frame
    return {"particles": n_exact, "bonds": int(bonds), "pairs": int(pairs), "frames": n_frames,
            "frame_bytes": frame, "device": device, "host": host, "total": device + host}


def _gb(x):
    return f"{x / 1e9:.3g} GB"


def check_memory(scene, counts=None, **kw) -> dict:
    """Refuse a scene whose estimated memory exceeds ``run.max_memory`` (default: the
    memory available now), naming what makes it large."""
    est = estimate_memory(scene, counts, **kw)
    limit = scene.run.max_memory
    avail = float(limit) if limit is not None else float(available_memory())
    if est["total"] > avail:
        what = "run.max_memory" if limit is not None else "available"
        hint = ("reduce the bodies or the frames, or set run.max_memory (bytes) to allow more"
                if limit is None else "a smaller scene, fewer frames or a larger run.max_memory")
        frames = est["frames"] * est["frame_bytes"]
        if frames > 0.5 * est["total"]:
            fi = scene.run.frame_interval
            raise SceneError("run.frame_interval", fi,
                             f"fewer frames: {est['frames']} frames of {est['particles']} particles "
                             f"need about {_gb(est['total'])} in all, more than the {_gb(avail)} "
                             f"{what}; {hint}")
        raise SceneError("bodies", f"{est['particles']} particles",
                         f"a scene that fits in memory: about {_gb(est['total'])} estimated "
                         f"({est['particles']} particles, ~{est['bonds']} bonds, ~{est['pairs']} "
                         f"contact pairs), more than the {_gb(avail)} {what}; {hint}")
    return est


# ---------------------------------------------------------------------------------
# geometry

OVERLAP_TOLERANCE = 1e-6   # relative to R_i + R_j: lattice faces touch within rounding


def _box_distance(x, center, half):
    d = x - center
    q = np.abs(d) - half
    out = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.where(np.any(q > 0, axis=1), out, np.max(q, axis=1))


def check_geometry(scene, parts: list[dict]) -> None:
    """Overlaps between bodies and particles, and particles on the wrong side of the
    boundaries. ``parts``: :meth:`Body.particles` of every body."""
    mats = scene.material_map()
    alpha = np.concatenate([np.full(len(p["radius"]), mats[b.material].penetration_fraction)
                            for b, p in zip(scene.bodies, parts)])
    x = np.concatenate([p["position"] for p in parts])
    rad = np.concatenate([p["radius"] for p in parts])
    body = np.concatenate([np.full(len(p["radius"]), k) for k, p in enumerate(parts)])
    first = np.cumsum([0] + [len(p["radius"]) for p in parts])
    if len(x) > 1:
        from scipy.spatial import cKDTree
        ij = cKDTree(x).query_pairs(2 * float(rad.max()), output_type="ndarray")
        if len(ij):
            i, j = ij[:, 0], ij[:, 1]
            d = np.linalg.norm(x[i] - x[j], axis=1)
            touch = rad[i] + rad[j]
            cross = (body[i] != body[j]) & (d < touch * (1 - OVERLAP_TOLERANCE))
            # within one body: closer than the minimum distance of the contact law,
            # 2 rbar (1 - alpha), where its barrier is infinite
            deep = (body[i] == body[j]) & (d <= touch * (1 - 0.5 * (alpha[i] + alpha[j])))
            for bad, kind in ((cross, "cross"), (deep, "deep")):
                if bad.any():
                    k = int(np.flatnonzero(bad)[np.argmin((d / touch)[bad])])
                    a, b = int(body[i[k]]), int(body[j[k]])
                    pa, pb = int(i[k] - first[a]), int(j[k] - first[b])
                    if kind == "cross":
                        raise SceneError(
                            f"bodies[{b}]", scene.bodies[b].name,
                            f"a body that does not overlap bodies[{a}] ({scene.bodies[a].name!r}): "
                            f"its particle {pb} and particle {pa} of {scene.bodies[a].name!r} are "
                            f"{d[k]:.4g} m apart, less than the sum of their radii {touch[k]:.4g} m")
                    raise SceneError(
                        f"bodies[{a}].positions", scene.bodies[a].name,
                        f"particles that do not overlap past the co-penetration limit: particles "
                        f"{pa} and {pb} are {d[k]:.4g} m apart, radii sum {touch[k]:.4g} m "
                        f"(penetration_fraction {0.5 * (alpha[i[k]] + alpha[j[k]]):g})")
    for w, bd in enumerate(scene.boundaries):
        if bd.kind == "plane":
            nrm = np.asarray(bd.normal, np.float64)
            nrm = nrm / np.linalg.norm(nrm)
            h = (x - np.asarray(bd.point, np.float64)) @ nrm
            side = "on the side its normal points to"
        else:
            h = _box_distance(x, np.asarray(bd.center, np.float64), np.asarray(bd.half_size, np.float64))
            side = "outside it"
        bad = h < rad * (1 - alpha)
        if bad.any():
            k = int(np.argmax(bad))
            b = int(body[k])
            raise SceneError(
                f"bodies[{b}]", scene.bodies[b].name,
                f"particles {side} of boundaries[{w}] ({bd.name!r}): particle {k - first[b]} at "
                f"[{', '.join(f'{c:.4g}' for c in x[k])}] has its centre {h[k]:.4g} m from it, "
                f"radius {rad[k]:.4g} m (beyond the co-penetration limit, or behind it)")
