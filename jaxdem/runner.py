"""The runner: chunks of leapfrog steps in ``lax.scan``, neighbour-list overflow
handled by reallocating and redoing the chunk, frames and boundary reactions written
to HDF5 as they are produced."""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

from . import __version__
from .cache import use_compilation_cache
from .checks import check_memory
from .config import scene_from_dict, scene_to_dict, scene_to_toml
from .errors import SceneError
from .io import (ENERGY_KEYS, H5_ERRORS, ResultWriter, damaged, holding, lock_holder, lock_path,
                 read_checkpoint, read_resumable)
from .build import build
from .health import HealthMonitor, describe as describe_violation
from .interrupt import Interrupted, stop_on_interrupt
from .model import Model, State
from .scene import Scene
from .thermo import Thermo
from .timing import PhaseClock


class SimulationError(RuntimeError):
    """A run that could not go on (non-finite state, an overflow that kept growing).
    ``step``, ``particle`` and ``body`` name where a non-finite state appeared;
    ``frames_kept`` counts the good frames kept (in memory and in the file)."""

    def __init__(self, message, *, step=None, particle=None, body=None, frames_kept=None):
        super().__init__(message)
        self.step, self.particle, self.body, self.frames_kept = step, particle, body, frames_kept


class HealthError(SimulationError):
    """A run stopped by a failed health check (``run.health = "stop"``,
    :mod:`jaxdem.health`): ``kind`` ("energy", "boundary", "extent", "overlap"),
    ``boundary``, ``quantity`` and ``value`` say what failed, ``step`` and ``particle``
    where; the frames before the first bad one are kept."""

    def __init__(self, message, *, violation, frames_kept):
        v = violation
        super().__init__(message, step=v.step, particle=v.particle, body=v.body, frames_kept=frames_kept)
        self.kind, self.boundary, self.quantity, self.value = v.kind, v.boundary, v.quantity, v.value
        self.violation = v


class OutputError(SimulationError):
    """The result file could not be written (disk full, file too large, file gone):
    every frame written before stays in it, and so does the last checkpoint."""


@dataclass
class RunRecord:
    """What a run returns, shared by :class:`Result` and :class:`jaxdem.sweep.SweepResult`:
    the model, the frames and reactions in memory (NumPy), the final state."""

    model: Model
    frames: dict
    reactions: dict
    state: object

    @property
    def energy(self) -> dict:
        return {k: self.frames[k] for k in ("time",) + ENERGY_KEYS}


@dataclass
class Result(RunRecord):
    """What :func:`simulate` returns: a :class:`RunRecord` and timings. ``complete`` is
    False for a run stopped by ``max_chunks`` (its file can be resumed);
    ``resumed_from`` is the number of frames a resumed run found in its file."""

    path: Path | None = None
    n_steps: int = 0
    wall_time: float = 0.0
    first_chunk_time: float = 0.0
    reallocations: int = 0
    complete: bool = True
    resumed_from: int = 0
    timings: dict | None = None   # jaxdem.timing.PhaseClock.summary: time_build, ..., step_rate
    health: dict | None = None    # jaxdem.health.HealthMonitor.attrs: the verdict, as in the file


def frame_count(run) -> tuple[int, float]:
    """(number of frame intervals, frame interval [s]) of a run: t_end must be a whole
    number of ``run.frame_interval`` (default t_end / 50; one longer than t_end is
    t_end), so that the last frame is at t_end. A t_end between two frames is refused
    rather than run on to the next frame or given a shorter last block, which would
    compile a second chunk program."""
    fi = min(run.frame_interval or run.t_end / 50, run.t_end)
    ratio = run.t_end / fi
    if not math.isfinite(ratio):
        raise SceneError("run.frame_interval", run.frame_interval,
                         f"an interval that gives a finite number of frames in run.t_end = {run.t_end:g} s")
    n = max(1, round(ratio))
    if abs(ratio - n) > 1e-6 * n:
        lo, hi = math.floor(ratio) * fi, math.ceil(ratio) * fi
        raise SceneError("run.t_end", run.t_end,
                         f"a whole number of run.frame_interval ({fi:g} s): {lo:g} or {hi:g}, "
                         "or set run.frame_interval (the last frame is at t_end)")
    return n, fi


def _plan(model: Model) -> dict:
    """Steps of a run: ``n_blocks`` frame intervals (:func:`frame_count`) of ``spf``
    steps, each of ``spf / spr`` reaction samples of ``spr`` steps. The last frame is
    at n_blocks x spf x dt: t_end when the frame interval is a whole number of
    reaction intervals of whole steps (a run.dt that divides them), else the nearest
    such time (an estimated dt: within (spr + 1) / 2 steps per frame)."""
    run, dt = model.scene.run, model.dt
    n_blocks, frame_interval = frame_count(run)
    spf = max(1, int(round(frame_interval / dt)))
    reaction_interval = run.reaction_interval or frame_interval / 10
    spr = max(1, min(spf, int(round(reaction_interval / dt))))
    spf = max(1, int(round(spf / spr))) * spr   # nearest multiple of the reaction interval
    per_chunk = max(1, run.chunk_steps // spf)
    # the blocks of the one chunk program (Model.chunk's n_frames); a short run: all
    # of them and its last frame in one call
    chunk_blocks = min(per_chunk, n_blocks + 1)
    return dict(n_steps=n_blocks * spf, spf=spf, spr=spr, n_blocks=n_blocks, per_chunk=per_chunk,
                chunk_blocks=chunk_blocks)


def frames_kept(plan: dict, done: int, active: int) -> int:
    """How many of a chunk's frames are the run's: those of its ``active`` blocks, and
    the last frame too when the chunk ends the run with a block to spare."""
    return active + (done + active == plan["n_blocks"] and active < plan["chunk_blocks"])


MAX_STEPS = 2 ** 31 - 1   # the step counter is int32


def simulate(scene: Scene, out: str | Path | None = None, *, precision: str | None = None,
             progress: bool | None = None, params=None, max_reallocations: int = 20,
             neighbor_capacity: int | None = None, resume: bool = False, overwrite: bool = True,
             max_chunks: int | None = None) -> Result:
    """Run ``scene`` to ``scene.run.t_end``.

    Frames are recorded every ``run.frame_interval`` and boundary reactions every
    ``run.reaction_interval`` (averaged over the interval); t_end must be a whole
    number of frame intervals (:func:`frame_count`: the last frame is at t_end, and a
    frame_interval longer than t_end is t_end). With ``out`` they are
    written to HDF5 after every chunk of ``run.chunk_steps`` steps, followed by a
    checkpoint of the whole state. After each chunk
    the contact neighbour list is checked for overflow; on overflow it is reallocated
    with more room and the chunk is redone from its saved start, so no interaction is
    dropped. ``params`` (a :class:`~jaxdem.model.Params`) replaces the scene's
    parameters; ``precision`` overrides ``run.precision``; ``neighbor_capacity`` sets
    the initial room of the contact list in pairs (default: capacity_multiplier x the
    pairs found at the start, and at least one per particle).

    ``resume``: continue the interrupted run in ``out`` from its last checkpoint (the
    scene must be the one stored in it; :func:`resume` reads it from the file); the
    continued run is bit for bit the uninterrupted one on the same device and
    precision. ``overwrite=False`` refuses an existing ``out`` (the CLI's default).
    ``max_chunks`` stops after that many chunks, leaving a file to resume.
    A non-finite state stops the run with a :class:`SimulationError` naming the step
    and the first bad particle; a failed write raises :class:`OutputError`; a failed
    health check (:mod:`jaxdem.health`: energy balance, containment, overlaps past the
    barrier) raises :class:`HealthError` or warns, as ``run.health`` says. All keep
    every good frame.
    """
    use_compilation_cache()   # JAX's persistent cache, once per process (jaxdem.cache)
    clock = PhaseClock()
    if precision is not None:
        scene = dataclasses.replace(scene, run=dataclasses.replace(scene.run, precision=precision))
    scene.validate()
    frame_count(scene.run)
    if max_chunks is not None and (isinstance(max_chunks, bool) or not isinstance(max_chunks, int)
                                   or max_chunks < 1):
        raise SceneError("max_chunks", max_chunks, "an integer >= 1")
    if out is not None:
        _check_out(scene, Path(out), resume, overwrite)
    elif resume:
        raise SceneError("resume", True, "a result file to resume (out)")
    with held(out), jax.enable_x64(scene.run.precision == "float64"), stop_on_interrupt() as stop:
        model = build(scene)
        clock.lap("build")
        if params is not None and float(params.dt) != model.dt:
            # model.dt sets the step count and the times of frames and reactions
            raise SceneError("params.dt", float(params.dt),
                             f"the scene's time step {model.dt!r} s (the step count and every "
                             "recorded time follow it): set run.dt in the scene instead")
        plan = _plan(model)
        if plan["n_steps"] > MAX_STEPS:
            raise SceneError("run.t_end", scene.run.t_end,
                             f"at most {MAX_STEPS} steps of dt = {model.dt:.4g} s "
                             f"({MAX_STEPS * model.dt:.4g} s)")
        check_memory(scene, n_frames=plan["n_blocks"] + 1,
                     frames_per_chunk=min(plan["per_chunk"], plan["n_blocks"]))
        return _simulate(model, out, progress, params, max_reallocations, neighbor_capacity,
                         resume, max_chunks, clock, stop)


def resume(path, **kw) -> Result:
    """Continue the interrupted run stored in ``path`` (the scene is the one in the
    file); keywords as :func:`simulate`."""
    return simulate(stored_scene(path), path, resume=True, **kw)


def stored_scene(path) -> Scene:
    """The scene a result file was written from."""
    from .results import open_result
    with open_result(path) as f:
        try:
            text = f.attrs["scene"]
            data = tomllib.loads(text)
        except (*H5_ERRORS, tomllib.TOMLDecodeError) as e:
            raise damaged(path, "its scene attribute", e) from None
    return scene_from_dict(data)


def _first_difference(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for k, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{path}[{k}]")
            if d:
                return d
        return None
    return None if a == b else (path, a, b)


def _held_error(out, holder: dict) -> SceneError:
    return SceneError("out", str(out), f"a file no other run is writing: process {holder['pid']} on "
                      f"{holder['host']} holds it (its lock {lock_path(out)}); let that run finish "
                      "or stop it, or write elsewhere (if no such run is going on, delete the lock)")


@contextlib.contextmanager
def held(out):
    """Hold ``out`` (:func:`jaxdem.io.holding`) while a run writes it; a run holding it
    already is refused with a :class:`SceneError` that names its process."""
    with contextlib.ExitStack() as stack:
        if out is not None:
            try:
                stack.enter_context(holding(out))
            except FileExistsError:
                raise _held_error(out, lock_holder(out) or {"pid": "?", "host": "?"}) from None
            except OSError:
                pass   # a folder jaxdem cannot write: _check_out or the writer says so
        yield


def _check_out(scene: Scene, out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse, before anything is built, an output path that cannot be used."""
    from .results import open_result
    holder = lock_holder(out)
    if holder is not None:   # another run is writing it (--overwrite would destroy it)
        raise _held_error(out, holder)
    if resume:
        with open_result(out) as f:
            version = int(f.attrs["format_version"])
            if version < 2:
                raise SceneError("--resume", str(out), f"a result with a checkpoint (format 2 or "
                                 f"later); this one is format {version}, written before checkpoints")
            try:
                # `complete` counts once the file was closed (`writing` cleared with it)
                done = bool(f.attrs.get("complete", False)) and not bool(f.attrs.get("writing", False))
                ck = read_checkpoint(f, arrays=False)
                stored = tomllib.loads(f.attrs["scene"])
            except (*H5_ERRORS, tomllib.TOMLDecodeError) as e:
                raise damaged(out, "its attributes or checkpoint flags", e) from None
            if done:
                raise SceneError("--resume", str(out), "an interrupted run; this one is complete")
            if ck is None:
                raise SceneError("--resume", str(out), "a result with a checkpoint (the run "
                                 "stopped before its first chunk was written; start it again)")
        # through the reader: a key added since (with its default) is not a difference
        diff = _first_difference(scene_to_dict(scene_from_dict(stored)), scene_to_dict(scene))
        if diff:
            raise SceneError("--resume", str(out), f"a result of the same scene: {diff[0]} is "
                             f"{diff[1]!r} in the file, {diff[2]!r} here")
        if not os.access(out, os.W_OK):
            raise SceneError("--resume", str(out), "a result file jaxdem may write (permission denied)")
        return
    if out.is_dir():
        raise SceneError("out", str(out), "a file path, not a folder")
    if out.exists() and not overwrite:
        raise SceneError("out", str(out), "a path with no result yet: pass --overwrite "
                         "(overwrite=True) to replace it, or --resume to continue it")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise SceneError("out", str(out), f"a path in an existing folder ({parent} does not exist)")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise SceneError("out", str(out), "a path jaxdem may write (permission denied)")


def _state_arrays(state) -> tuple[dict, dict]:
    """The state as NumPy arrays (the checkpoint), and the list's static sizes."""
    arrays, meta = {}, {}
    for f in dataclasses.fields(state):
        v = getattr(state, f.name)
        if f.name in ("nbrs", "topology") or v is None:   # topology: the model's, restored from it
            continue
        arrays[f.name] = np.asarray(v)
    nb = state.nbrs
    if nb is not None:
        arrays["nbrs_idx"] = np.asarray(nb.idx)
        arrays["nbrs_reference_position"] = np.asarray(nb.reference_position)
        arrays["nbrs_error"] = np.asarray(nb.error.code)
        meta["nbrs_max_occupancy"] = int(nb.max_occupancy)
        meta["nbrs_cell_list_capacity"] = -1 if nb.cell_list_capacity is None else int(nb.cell_list_capacity)
    return arrays, meta


def _restore_state(model: Model, arrays: dict, meta: dict) -> State:
    """The checkpointed state, bit for bit, with a neighbour list of the saved room."""
    kw = {f.name: (jnp.asarray(arrays[f.name]) if f.name in arrays else None)
          for f in dataclasses.fields(State) if f.name not in ("nbrs", "topology")}
    nbrs = None
    if model.features.contacts:
        from .jaxmd import partition
        base = model.contact_list.allocate(jnp.asarray(model.a["position"], model.dtype))
        cap = int(meta["nbrs_cell_list_capacity"])
        nbrs = dataclasses.replace(
            base, idx=jnp.asarray(arrays["nbrs_idx"]),
            reference_position=jnp.asarray(arrays["nbrs_reference_position"]),
            error=partition.PartitionError(jnp.asarray(arrays["nbrs_error"])),
            cell_list_capacity=None if cap < 0 else cap,
            max_occupancy=int(meta["nbrs_max_occupancy"]))
    return State(nbrs=nbrs, topology=model.topology(), **kw)


def _nonfinite(x, v):
    x, v = np.asarray(x), np.asarray(v)
    return ~(np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(v), axis=-1))


def _locate_nonfinite(model: Model, params, state, n_steps: int):
    """Step from ``state`` one step at a time to find the first step whose state is
    not finite and its first bad particle: (step, particle, x, v) or None."""
    bad = _nonfinite(state.x, state.v)
    if bad.any():
        i = int(np.argmax(bad))
        return int(state.step), i, np.asarray(state.x)[i], np.asarray(state.v)[i]
    step = jax.jit(lambda p, s: model.step(p, model.derived(p, s), s)[0])
    s = state
    for _ in range(n_steps):
        s = step(params, s)
        bad = _nonfinite(s.x, s.v)
        if bad.any():
            i = int(np.argmax(bad))
            return int(s.step), i, np.asarray(s.x)[i], np.asarray(s.v)[i]
    return None


def _health_error(v, frames_kept, out) -> HealthError:
    kept = f"{frames_kept} good frames kept" + (f" in {out}" if out is not None else "")
    return HealthError(f"health check failed {describe_violation(v)}; {kept} (run.health = "
                       "\"warn\" to go on; check run.dt, the materials and the loads)",
                       violation=v, frames_kept=frames_kept)


def _nonfinite_error(model, where, frames_kept, out, fallback_step, frame_step=None) -> SimulationError:
    dt = model.dt
    kept = f"{frames_kept} good frames kept" + (f" in {out}" if out is not None else "")
    if frame_step is not None and (where is None or frame_step < where[0]):
        kept += (f" (the frames from step {frame_step} on hold non-finite values already, "
                 "e.g. a velocity past the float range)")
    if where is None:
        s = fallback_step
        return SimulationError(f"non-finite state in the chunk from step {s} (t = {s * dt:.6g} s); "
                               f"{kept}", step=s, frames_kept=frames_kept)
    s, i, x, v = where
    b = int(model.a["body"][i])
    name = model.scene.bodies[b].name
    local = int(model.a["source_index"][i])   # its row in the body's input (Body.order)
    vec = lambda a: "[" + ", ".join(f"{c:.4g}" for c in a) + "]"
    return SimulationError(
        f"non-finite state at step {s} (t = {s * dt:.6g} s): first bad particle {i} "
        f"(particle {local} of body {name!r}) has position {vec(x)} m and velocity {vec(v)} m/s; "
        f"{kept} (check run.dt, the materials and the loads)",
        step=s, particle=i, body=name, frames_kept=frames_kept)


def _simulate(model: Model, out, progress, params, max_reallocations, capacity, resume=False,
              max_chunks=None, clock=None, stop=None) -> Result:
    t0 = time.perf_counter()
    clock = clock or PhaseClock()
    plan = _plan(model)
    params = model.params() if params is None else params
    out = Path(out) if out is not None else None
    frames_all, reac_all, reac_t_all = [], [], []
    done, reallocs, first_chunk, resumed_from = 0, 0, 0.0, 0
    writer = None
    if resume:   # the latest checkpoint that reads back whole, and the frames before it
        saved = read_resumable(out, model.boundary_names)
        ck = saved["checkpoint"]
        meta = ck["meta"]
        for k in ("spf", "spr", "n_blocks"):
            if int(meta.get(k, -1)) != plan[k]:
                raise SceneError("--resume", str(out), f"a checkpoint of this run ({k} is "
                                 f"{meta.get(k)} in the file, {plan[k]} here: another device or jaxdem?)")
        state = _restore_state(model, ck["arrays"], meta)
        done, reallocs = int(meta["blocks_done"]), int(meta["reallocations"])
        n_fr, n_re = int(meta["n_frames"]), int(meta["n_reactions"])
        frames_all, reac_all, reac_t_all = [saved["frames"]], [saved["reactions"]], [saved["reaction_time"]]
        resumed_from = n_fr
        writer = _open_writer(out, lambda: ResultWriter.resume(out, saved), "--resume")
    else:
        if out is not None:
            writer = _open_writer(out, lambda: ResultWriter(
                out, attrs=_attrs(model), particles=_particles(model, params),
                bonds={"pairs": model.a["pairs"], "r_e": model.a["r_e"]},
                boundary_names=model.boundary_names))
        if capacity is None and model.features.contacts:
            capacity = max(model.n, int(model.contact_list.count_pairs(model.a["position"])
                                        * model.contact_list.capacity_multiplier))
        state = model.init_state(params, neighbor_capacity=capacity)
    health = HealthMonitor.of_model(model, params)
    if resume:   # the balance's reference and the verdict so far, from the frames kept
        health.check(frames_all[0], record_only=True)
    health_stop = False

    def stop_health(v, frames, reac, reac_t):
        """Keep the frames before the failing one (v.frame) and raise the HealthError."""
        nonlocal health_stop
        if frames is not None:
            n_r = v.frame * (plan["spf"] // plan["spr"])
            _store(writer, frames_all, reac_all, reac_t_all,
                   jax.tree_util.tree_map(lambda a: a[:v.frame], frames), reac[:n_r], reac_t[:n_r])
        health_stop = True
        raise _health_error(v, counts()[0], out)

    # one program for every chunk: `active` of the chunk's k blocks step (the last
    # chunk's tail and the run's last frame are masked blocks of the same program)
    k = plan["chunk_blocks"]

    def run_chunk(p, s, active):
        return model.chunk(p, s, k, plan["spf"], plan["spr"], active)

    chunk_fn = jax.jit(run_chunk)
    show = progress if progress is not None else (sys.stderr.isatty() and plan["n_steps"] >= 20000)
    thermo = Thermo(model.scene.run.log_interval, model.dt)
    bar = None
    if show:
        from tqdm import tqdm
        bar = tqdm(total=plan["n_steps"], initial=done * plan["spf"], unit="step",
                   desc=model.scene.name, file=sys.stderr)
        thermo.write = lambda line: bar.write(line, file=sys.stderr)
    dt = model.dt
    n_sub = plan["spf"] // plan["spr"]
    complete, chunks, finished, redone = False, 0, False, -1
    counts = lambda: (sum(len(f["time"]) for f in frames_all), sum(len(r) for r in reac_t_all))
    try:
        if not resume and _nonfinite(state.x, state.v).any():
            raise _nonfinite_error(model, _locate_nonfinite(model, params, state, 0), 0, out, 0)
        while done < plan["n_blocks"]:
            if max_chunks is not None and chunks >= max_chunks:
                break
            active = min(k, plan["n_blocks"] - done)
            tc = time.perf_counter()
            clock.lap()
            stepping0 = clock.seconds["stepping"]
            new_state, frames, reac = chunk_fn(params, state, active)
            blown = bool(_nonfinite(new_state.x, new_state.v).any())
            clock.lap("stepping")   # the chunk's compilation goes to "compile"
            chunk_time = clock.seconds["stepping"] - stepping0
            # a state gone non-finite overflows the list too: redo once with more room,
            # then report the non-finite state rather than grow the list for ever
            if (model.features.contacts and bool(new_state.nbrs.did_buffer_overflow)
                    and not (blown and redone == done)):
                redone = done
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
                state = model.with_neighbors(state, nbrs)   # springs follow their pairs
                continue
            # the frames of blocks 0..active (the last one when this chunk ends the run)
            n_keep = frames_kept(plan, done, active)
            frames = jax.tree_util.tree_map(lambda a: np.asarray(a)[:n_keep], frames)
            reac = np.asarray(reac)[:active * n_sub]
            if first_chunk == 0.0:
                first_chunk = time.perf_counter() - tc
            s0 = done * plan["spf"]
            reac_t = (s0 + np.arange(len(reac)) * plan["spr"] + 0.5 * (plan["spr"] - 1)) * dt
            bad = np.any(_nonfinite(frames["position"], frames["velocity"]), axis=1)
            if bad.any() or blown:
                keep = int(np.argmax(bad)) if bad.any() else len(bad)
                good = jax.tree_util.tree_map(lambda a: a[:keep], frames)
                v = health.check(good) if keep else None   # an earlier sign of the blow-up
                if v is not None and health.mode == "stop":
                    stop_health(v, frames, reac, reac_t)
                r = reac[:keep * n_sub]
                fin = np.all(np.isfinite(r), axis=(1, 2))
                nr = int(np.argmin(fin)) if not fin.all() else len(r)
                _store(writer, frames_all, reac_all, reac_t_all, good, r[:nr], reac_t[:nr])
                where = _locate_nonfinite(model, params, state, active * plan["spf"])
                raise _nonfinite_error(model, where, counts()[0], out, s0,
                                       s0 + keep * plan["spf"] if bad.any() else None)
            v = health.check(frames)   # jaxdem.health: energy, containment, overlaps
            if v is not None and health.mode == "stop":
                stop_health(v, frames, reac, reac_t)
            if writer is not None:
                arrays, meta = _state_arrays(new_state)
                _check_space(writer, counts()[0], frames, reac, arrays)
            _store(writer, frames_all, reac_all, reac_t_all, frames, reac, reac_t)
            thermo.log(frames, health.energy_error, active * plan["spf"] * model.n / max(chunk_time, 1e-12))
            state = new_state
            done += active
            chunks += 1
            if writer is not None:
                n_fr, n_re = counts()
                meta.update(blocks_done=done, reallocations=reallocs, n_frames=n_fr, n_reactions=n_re,
                            spf=plan["spf"], spr=plan["spr"], n_blocks=plan["n_blocks"])
                _guard(writer, lambda: writer.write_checkpoint(arrays, meta))
            clock.lap("output", particle_steps=active * plan["spf"] * model.n)
            if bar is not None:
                bar.update(active * plan["spf"])
            if stop is not None and stop.requested and done < plan["n_blocks"]:
                break   # Ctrl-C (jaxdem.interrupt): the chunk and its checkpoint are written
        if done >= plan["n_blocks"]:
            if counts()[0] < plan["n_blocks"] + 1:   # the last frame: a chunk of no steps
                last = chunk_fn(params, state, 0)[1]
                last = jax.tree_util.tree_map(lambda a: np.asarray(a)[:1], last)
                v = health.check(last)
                if v is not None and health.mode == "stop":
                    stop_health(v, None, None, None)
                nb = len(model.boundary_names)
                _store(writer, frames_all, reac_all, reac_t_all, last, np.zeros((0, nb, 3)), np.zeros(0))
                thermo.log(last, health.energy_error)
            complete = True
            clock.lap("output")
        finished = True
    finally:
        timings = clock.summary()
        if bar is not None:
            bar.close()
        if writer is not None and not writer.failed:   # (a failed writer has abandoned its file)
            try:
                writer.close(wall_time=time.perf_counter() - t0, reallocations=reallocs,
                             complete=complete, **timings, **health.attrs(stopped=health_stop))
            except H5_ERRORS as e:
                if finished:   # the file failed only now: report it (else the first error stands)
                    raise _write_error(writer, e) from None
    if not complete and stop is not None and stop.requested:
        n = counts()[0]
        where = f" in {out}: continue with `jaxdem run --resume {out}`" if out is not None else ""
        raise Interrupted(f"interrupted (Ctrl-C) at step {done * plan['spf']} (t = "
                          f"{done * plan['spf'] * model.dt:.6g} s); {n} frames kept{where}", frames_kept=n)
    keys = [k for k in frames_all[0] if all(k in f for f in frames_all)]
    frames = {k: np.concatenate([f[k] for f in frames_all]) for k in keys}
    reac = np.concatenate(reac_all) if reac_all else np.zeros((0, len(model.boundary_names), 3))
    reac_t = np.concatenate(reac_t_all) if reac_t_all else np.zeros(0)
    reactions = {name: {"time": reac_t, "force": reac[:, b]} for b, name in enumerate(model.boundary_names)}
    return Result(model=model, frames=frames, reactions=reactions, state=state,
                  path=out, n_steps=plan["n_steps"],
                  wall_time=time.perf_counter() - t0, first_chunk_time=first_chunk,
                  reallocations=reallocs, complete=complete, resumed_from=resumed_from,
                  timings=timings, health=health.attrs())


def _open_writer(out: Path, make, field: str = "out"):
    try:
        return make()
    except H5_ERRORS as e:
        raise SceneError(field, str(out), f"a path jaxdem can write ({_reason(e)})") from None


def _reason(e: Exception) -> str:
    """The operating system's words for a failed write (h5py wraps them in HDF5's)."""
    text = getattr(e, "strerror", None) or " ".join(str(e).split())
    m = re.search(r"errno = (\d+), error message = '([^']*)'", str(e))
    if m:
        return f"{m.group(2)} [errno {m.group(1)}]"
    errno = getattr(e, "errno", None)
    return f"{text} [errno {errno}]" if errno else text


SPACE_RESERVE = 1 << 20   # bytes left free on the disk after a chunk's write


def _check_space(writer, n_frames, frames, reac, arrays) -> None:
    """Stop before a write the disk cannot hold: HDF5 updates its metadata in place,
    and a write that fails half way (ENOSPC) can leave the file unreadable. Twice the
    chunk's bytes plus the checkpoint, the XDMF views and SPACE_RESERVE must be free."""
    need = (2 * (sum(np.asarray(v).nbytes for v in frames.values()) + np.asarray(reac).nbytes
                 + sum(v.nbytes for v in arrays.values()))
            + 4096 * len(next(iter(frames.values()))) + SPACE_RESERVE)
    try:
        free = shutil.disk_usage(writer.path.resolve().parent).free
    except OSError:
        return
    if free < need:
        kept = (f"the {n_frames} frames and the checkpoint written before are kept in it (free "
                f"space, then `jaxdem run --resume {writer.path}`)" if n_frames else
                "nothing was written to it yet (free space, then run the scene again)")
        raise OutputError(f"cannot write {writer.path}: No space left on device ({free} bytes free, "
                          f"the next chunk needs about {need}); {kept}")


def _write_error(writer, e) -> OutputError:
    """The OutputError of a failed write (its writer has abandoned the file): what the
    file keeps, read back as a resumed run reads it."""
    path = writer.path
    try:
        n = int(read_resumable(path, writer.boundary_names)["checkpoint"]["meta"]["n_frames"])
        kept = (f"the {n} frames up to its last checkpoint are kept in it (free space, then "
                f"`jaxdem run --resume {path}`)")
    except SceneError as err:
        kept = f"it cannot be resumed: {err.expected}"
    return OutputError(f"cannot write {path}: {_reason(e)}; {kept}")


def _guard(writer, fn):
    """Run a write; its failure (the writer abandons the file) becomes an OutputError
    that says what the file keeps."""
    try:
        fn()
    except H5_ERRORS as e:    # h5py raises RuntimeError when a flush fails
        raise _write_error(writer, e) from None


def _store(writer, frames_all, reac_all, reac_t_all, frames, reac, reac_t):
    frames_all.append(frames)
    reac_all.append(reac)
    reac_t_all.append(reac_t)
    if writer is not None:
        _guard(writer, lambda: writer.append(frames, reac_t, reac))


def _attrs(model: Model) -> dict:
    info = model.dt_info
    return {"jaxdem_version": __version__, "scene": scene_to_toml(model.scene), "dt": model.dt,
            "precision": model.precision, "units": "SI", "dt_limit": info["limit"],
            "dt_limited_by": info["limited_by"],
            "material_names": [m.name for m in model.scene.materials],
            "body_names": [b.name for b in model.scene.bodies],
            "boundary_names": list(model.boundary_names) or [""]}


def _particles(model: Model, params) -> dict:
    return {"radius": model.a["radius"], "mass": model.mass(params),
            "material": model.a["material"], "body": model.a["body"],
            "initial_position": model.a["position"], "source_index": model.a["source_index"]}
