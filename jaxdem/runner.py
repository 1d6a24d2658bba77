"""The runner: chunks of leapfrog steps in ``lax.scan``, neighbour-list overflow
handled by reallocating and redoing the chunk, frames and boundary reactions written
to HDF5 as they are produced."""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import jax

from . import __version__
from .config import scene_to_toml
from .io import ENERGY_KEYS, ResultWriter
from .model import Model, build
from .scene import Scene


class SimulationError(RuntimeError):
    """A run that could not go on (non-finite state, an overflow that kept growing)."""


@dataclass
class Result:
    """What :func:`simulate` returns: the frames and reactions in memory (NumPy), the
    model, the final state, and timings."""

    model: Model
    frames: dict
    reactions: dict
    state: object
    path: Path | None = None
    n_steps: int = 0
    wall_time: float = 0.0
    first_chunk_time: float = 0.0
    reallocations: int = 0

    @property
    def energy(self) -> dict:
        return {k: self.frames[k] for k in ("time",) + ENERGY_KEYS}


def _plan(model: Model) -> dict:
    run, dt = model.scene.run, model.dt
    n_steps = max(1, int(round(run.t_end / dt)))
    frame_interval = run.frame_interval or run.t_end / 50
    spf = max(1, int(round(frame_interval / dt)))
    reaction_interval = run.reaction_interval or frame_interval / 10
    spr = max(1, min(spf, int(round(reaction_interval / dt))))
    spf = max(1, int(round(spf / spr))) * spr   # nearest multiple of the reaction interval
    n_blocks = int(math.ceil(n_steps / spf))
    per_chunk = max(1, run.chunk_steps // spf)
    return dict(n_steps=n_blocks * spf, spf=spf, spr=spr, n_blocks=n_blocks, per_chunk=per_chunk)


def simulate(scene: Scene, out: str | Path | None = None, *, precision: str | None = None,
             progress: bool | None = None, params=None, max_reallocations: int = 20,
             neighbor_capacity: int | None = None) -> Result:
    """Run ``scene`` to ``scene.run.t_end``.

    Frames are recorded every ``run.frame_interval`` and boundary reactions every
    ``run.reaction_interval`` (averaged over the interval); with ``out`` they are
    written to HDF5 after every chunk of ``run.chunk_steps`` steps. After each chunk
    the contact neighbour list is checked for overflow; on overflow it is reallocated
    with more room and the chunk is redone from its saved start, so no interaction is
    dropped. ``params`` (a :class:`~jaxdem.model.Params`) replaces the scene's
    parameters; ``precision`` overrides ``run.precision``; ``neighbor_capacity`` sets
    the initial room of the contact list in pairs (default: capacity_multiplier x the
    pairs found at the start, and at least one per particle).
    """
    if precision is not None:
        scene = dataclasses.replace(scene, run=dataclasses.replace(scene.run, precision=precision))
    scene.validate()
    with jax.enable_x64(scene.run.precision == "float64"):
        model = build(scene)
        return _simulate(model, out, progress, params, max_reallocations, neighbor_capacity)


def _simulate(model: Model, out, progress, params, max_reallocations, capacity) -> Result:
    t0 = time.perf_counter()
    plan = _plan(model)
    params = model.params() if params is None else params
    if capacity is None and model.features.contacts:
        capacity = max(model.n, int(model.contact_list.count_pairs(model.a["position"])
                                    * model.contact_list.capacity_multiplier))
    state = model.init_state(params, neighbor_capacity=capacity)
    chunk_fn = jax.jit(model.chunk, static_argnums=(2, 3, 4))
    observe_fn = jax.jit(lambda p, s: model.observe(p, model.derived(p), s))
    writer = None
    if out is not None:
        writer = ResultWriter(out, attrs=_attrs(model), particles=_particles(model, params),
                              bonds={"pairs": model.a["pairs"], "r_e": model.a["r_e"]},
                              boundary_names=model.boundary_names)
    frames_all, reac_all, reac_t_all = [], [], []
    show = progress if progress is not None else (sys.stderr.isatty() and plan["n_steps"] >= 20000)
    bar = None
    if show:
        from tqdm import tqdm
        bar = tqdm(total=plan["n_steps"], unit="step", desc=model.scene.name, file=sys.stderr)
    done, reallocs, first_chunk = 0, 0, 0.0
    dt = model.dt
    try:
        while done < plan["n_blocks"]:
            k = min(plan["per_chunk"], plan["n_blocks"] - done)
            tc = time.perf_counter()
            new_state, frames, reac = chunk_fn(params, state, k, plan["spf"], plan["spr"])
            if model.features.contacts and bool(new_state.nbrs.did_buffer_overflow):
                reallocs += 1
                if reallocs > max_reallocations:
                    raise SimulationError(f"the contact list overflowed {reallocs} times; "
                                          "the particles may have exploded (check run.dt)")
                nbrs = model.contact_list.grow(state.nbrs)
                if show:
                    print(f"jaxdem: contact list overflow in the chunk from step {done * plan['spf']}: "
                          f"room {state.nbrs.idx.shape[1]} -> {nbrs.idx.shape[1]} pairs, "
                          f"cell room {state.nbrs.cell_list_capacity} -> {nbrs.cell_list_capacity}; "
                          "redoing the chunk", file=sys.stderr)
                state = dataclasses.replace(state, nbrs=nbrs)
                continue
            frames = jax.tree_util.tree_map(np.asarray, frames)
            reac = np.asarray(reac)
            if first_chunk == 0.0:
                first_chunk = time.perf_counter() - tc
            s0 = done * plan["spf"]
            reac_t = (s0 + np.arange(len(reac)) * plan["spr"] + 0.5 * (plan["spr"] - 1)) * dt
            bad = ~np.all(np.isfinite(frames["position"]), axis=(1, 2))
            if bad.any() or not np.all(np.isfinite(np.asarray(new_state.x))):
                keep = int(np.argmax(bad)) if bad.any() else len(bad)
                good = jax.tree_util.tree_map(lambda a: a[:keep], frames)
                _store(writer, frames_all, reac_all, reac_t_all, good, reac[:0], reac_t[:0])
                raise SimulationError(
                    f"non-finite positions in the chunk starting at step {s0} "
                    f"(t = {s0 * dt:.6g} s); {sum(len(f['time']) for f in frames_all)} good frames kept")
            _store(writer, frames_all, reac_all, reac_t_all, frames, reac, reac_t)
            state = new_state
            done += k
            if bar is not None:
                bar.update(k * plan["spf"])
        last = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], observe_fn(params, state))
        nb = len(model.boundary_names)
        _store(writer, frames_all, reac_all, reac_t_all, last, np.zeros((0, nb, 3)), np.zeros(0))
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close(wall_time=time.perf_counter() - t0, reallocations=reallocs)
    frames = {k: np.concatenate([f[k] for f in frames_all]) for k in frames_all[0]}
    reac = np.concatenate(reac_all) if reac_all else np.zeros((0, len(model.boundary_names), 3))
    reac_t = np.concatenate(reac_t_all) if reac_t_all else np.zeros(0)
    reactions = {name: {"time": reac_t, "force": reac[:, b]} for b, name in enumerate(model.boundary_names)}
    return Result(model=model, frames=frames, reactions=reactions, state=state,
                  path=Path(out) if out is not None else None, n_steps=plan["n_steps"],
                  wall_time=time.perf_counter() - t0, first_chunk_time=first_chunk,
                  reallocations=reallocs)


def _store(writer, frames_all, reac_all, reac_t_all, frames, reac, reac_t):
    frames_all.append(frames)
    reac_all.append(reac)
    reac_t_all.append(reac_t)
    if writer is not None:
        writer.append(frames, reac_t, reac)


def _attrs(model: Model) -> dict:
    info = model.dt_info
    return {"jaxdem_version": __version__, "scene": scene_to_toml(model.scene), "dt": model.dt,
            "precision": model.precision, "units": "SI", "dt_limit": info["limit"],
            "dt_limited_by": info["limited_by"],
            "material_names": [m.name for m in model.scene.materials],
            "body_names": [b.name for b in model.scene.bodies],
            "boundary_names": list(model.boundary_names) or [""]}


def _particles(model: Model, params) -> dict:
    d = model.derived(params)
    return {"radius": model.a["radius"], "mass": np.asarray(d["mass"]),
            "material": model.a["material"], "body": model.a["body"],
            "initial_position": model.a["position"]}
