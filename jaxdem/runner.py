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
from .cache import StoredProgram, model_key, use_compilation_cache
from .checks import check_memory
from .config import scene_from_dict, scene_to_dict, scene_to_toml
from .errors import SceneError
from .io import (ENERGY_KEYS, H5_ERRORS, ResultWriter, damaged, holding, lock_holder, lock_path, read_checkpoint,
                 read_resumable)
from .build import built, frame_count, reaction_samples
from .health import HealthMonitor, describe as describe_violation
from .interrupt import Interrupted, signal_name, stop_on_interrupt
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


def _plan(model: Model) -> dict:
    """Steps of a run: ``n_blocks`` frame intervals (:func:`frame_count`) of ``spf``
    steps, each of ``spf / spr`` reaction samples of ``spr`` steps, so the last frame
    is at n_blocks x spf x dt = t_end. An estimated dt divides the reaction interval
    (:func:`jaxdem.build.fit_dt`, and that the frame interval:
    :func:`jaxdem.build.reaction_samples`); a given run.dt must divide the frame
    interval (refused by name otherwise), its reaction samples are the whole number of
    steps nearest run.reaction_interval that divides a frame's."""
    run, dt = model.scene.run, model.dt
    n_blocks, frame_interval = frame_count(run)
    per_frame = frame_interval / dt
    spf = max(1, round(per_frame))
    if abs(per_frame - spf) > 1e-6 * spf:
        k = max(1, math.ceil(per_frame))
        raise SceneError("run.dt", run.dt, f"a time step that divides run.frame_interval "
                         f"({frame_interval:g} s) into whole steps, so that the last frame is at "
                         f"run.t_end: e.g. {frame_interval / k:.6g} s ({k} steps), \"auto\" (fitted "
                         "to the interval) or another run.frame_interval")
    spr = _nearest_divisor(spf, reaction_samples(run)[1] / dt)
    per_chunk = max(1, run.chunk_steps // spf)
    # the blocks of the one chunk program (Model.chunk's n_frames); a short run: all
    # of them and its last frame in one call
    chunk_blocks = min(per_chunk, n_blocks + 1)
    return dict(n_steps=n_blocks * spf, spf=spf, spr=spr, n_blocks=n_blocks, per_chunk=per_chunk,
                chunk_blocks=chunk_blocks)


def _nearest_divisor(n: int, x: float) -> int:
    """The divisor of ``n`` nearest ``x`` (the smaller of two as near)."""
    ds = {d for i in range(1, math.isqrt(n) + 1) if n % i == 0 for d in (i, n // i)}
    return min(ds, key=lambda d: (abs(d - x), d))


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
    dropped. ``params`` (a :class:`~jaxdem.state.Params`) replaces the scene's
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
        model = built(scene)   # validated above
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
    nan = isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
    return None if a == b or nan else (path, a, b)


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
        if f.name == "nbrs" or v is None:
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
          for f in dataclasses.fields(State) if f.name != "nbrs"}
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
    return State(nbrs=nbrs, **kw)


def _nonfinite(x, v):
    x, v = np.asarray(x), np.asarray(v)
    return ~(np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(v), axis=-1))


def _locate_nonfinite(model: Model, params, state, n_steps: int):
    """Step from ``state`` one step at a time to find the first step whose state is
    not finite and its first bad particle: (step, particle, x, v, "state") or None."""
    bad = _nonfinite(state.x, state.v)
    if bad.any():
        i = int(np.argmax(bad))
        return int(state.step), i, np.asarray(state.x)[i], np.asarray(state.v)[i], "state"
    step = jax.jit(lambda p, s, topo: model.step(p, model.derived(p, topo), s)[0])
    s, topo = state, model.topology()
    for _ in range(n_steps):
        s = step(params, s, topo)
        bad = _nonfinite(s.x, s.v)
        if bad.any():
            i = int(np.argmax(bad))
            return int(s.step), i, np.asarray(s.x)[i], np.asarray(s.v)[i], "state"
    return None


def _frame_nonfinite(frames: dict, m: int, k: int, step: int):
    """Member ``m``'s first particle whose frame ``k`` (at ``step``) is not finite, as
    (step, particle, x, v, "frame"), or None: where the frames go non-finite before the
    state does (a velocity past the float range in v_n = (v_{n-1/2} + v_{n+1/2}) / 2),
    the state's search finds nothing in the chunk."""
    x, v = np.asarray(frames["position"])[m, k], np.asarray(frames["velocity"])[m, k]
    bad = _nonfinite(x, v)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    return step, i, x[i], v[i], "frame"


def _health_error(v, frames_kept, out, member: str = "") -> HealthError:
    kept = f"{frames_kept} good frames kept" + (f" in {out}" if out is not None else "")
    return HealthError(f"health check failed{member} {describe_violation(v)}; {kept} (run.health = "
                       "\"warn\" to go on; check run.dt, the materials and the loads)",
                       violation=v, frames_kept=frames_kept)


def _nonfinite_error(model, where, frames_kept, out, fallback_step, frame_step=None,
                     member: str = "") -> SimulationError:
    dt = model.dt
    kept = f"{frames_kept} good frames kept" + (f" in {out}" if out is not None else "")
    if frame_step is not None and (where is None or frame_step < where[0]):
        kept += (f" (the frames from step {frame_step} on hold non-finite values already, "
                 "e.g. a velocity past the float range)")
    if where is None:
        s = fallback_step
        return SimulationError(f"non-finite state{member} in the chunk from step {s} (t = {s * dt:.6g} s); "
                               f"{kept}", step=s, frames_kept=frames_kept)
    s, i, x, v, what = where   # what: "state" or "frame"
    b = int(model.a["body"][i])
    name = model.scene.bodies[b].name
    local = int(model.a["source_index"][i])   # its row in the body's input (Body.order)
    vec = lambda a: "[" + ", ".join(f"{c:.4g}" for c in a) + "]"
    return SimulationError(
        f"non-finite {what}{member} at step {s} (t = {s * dt:.6g} s): first bad particle {i} "
        f"(particle {local} of body {name!r}) has position {vec(x)} m and velocity {vec(v)} m/s; "
        f"{kept} (check run.dt, the materials and the loads)",
        step=s, particle=i, body=name, frames_kept=frames_kept)


class OneRun:
    """A single run as the chunk driver (:func:`drive`) sees it: a batch of one member.
    The driver works on host arrays with a leading member axis ([S, F, ...] frames,
    ``time`` [F]; [S, K, B, 3] reactions); :meth:`stored` drops it again for the
    file and the :class:`Result`. :class:`jaxdem.sweep.Members` is the same interface
    for S members with their own parameters, vmapped and sharded."""

    batched = False
    resume_command = "jaxdem run --resume"

    def __init__(self, model: Model, plan: dict, params, out):
        self.model, self.plan, self.params, self.out = model, plan, params, out
        self.saves = out is not None   # checkpoints
        self._chunk = None   # made at the first chunk: the file is opened (and refused) first

    # ---------------------------------------------------------------- device
    def start(self, capacity):
        return self.model.init_state(self.params, neighbor_capacity=capacity)

    def chunk(self, state, active: int):
        if self._chunk is None:
            model, plan, k = self.model, self.plan, self.plan["chunk_blocks"]

            def run_chunk(p, s, topo, active):
                return model.chunk(p, s, k, plan["spf"], plan["spr"], topo, active)

            key = lambda: model_key(model, k, plan["spf"], plan["spr"])
            self._chunk, self._topology = StoredProgram(run_chunk, key), model.topology()
        return self._chunk(self.params, state, self._topology, active)

    def blown(self, state) -> np.ndarray:
        """[S]: the members whose state is not finite."""
        return np.array([_nonfinite(state.x, state.v).any()])

    def overflowed(self, state) -> np.ndarray:
        """[S]: the members whose contact list overflowed."""
        return np.array([bool(state.nbrs.did_buffer_overflow)])

    def grow(self, state):
        """The state with a larger contact list (the springs follow their pairs), and
        a line saying by how much."""
        nbrs = self.model.contact_list.grow(state.nbrs)
        note = (f"room {state.nbrs.idx.shape[1]} -> {nbrs.idx.shape[1]} pairs, cell room "
                f"{state.nbrs.cell_list_capacity} -> {nbrs.cell_list_capacity}")
        return self.model.with_neighbors(state, nbrs), note

    def member(self, state, m: int):
        """(params, state) of member m alone, to step it one step at a time."""
        return self.params, state

    def member_params(self):
        return [self.params]

    def where(self, m: int) -> str:
        return ""

    # ---------------------------------------------------------------- host
    def host(self, frames, reac=None):
        """A chunk's frames and reactions on the host, with the member axis."""
        return self.batch(frames), None if reac is None else np.asarray(reac)[None]

    def batch(self, frames: dict) -> dict:
        """Frames as stored (:meth:`stored`) with the member axis again."""
        return {k: (np.asarray(v) if k == "time" else np.asarray(v)[None]) for k, v in frames.items()}

    def stored(self, frames: dict, reac):
        """Frames and reactions as the file and the result hold them."""
        return {k: (v if k == "time" else v[0]) for k, v in frames.items()}, reac[0]

    def joined(self, parts: list[dict]) -> dict:
        keys = [k for k in parts[0] if all(k in f for f in parts)]   # the last frame: no probe
        return {k: np.concatenate([f[k] for f in parts]) for k in keys}

    def no_reactions(self, n_boundaries: int):
        return np.zeros((1, 0, n_boundaries, 3))

    def checkpoint(self, state):
        return _state_arrays(state)

    def restore(self, arrays, meta):
        return _restore_state(self.model, arrays, meta)

    def writer(self):
        m = self.model
        return ResultWriter(self.out, attrs=_attrs(m), particles=_particles(m, self.params),
                            bonds={"pairs": m.a["pairs"], "r_e": m.a["r_e"]},
                            boundary_names=m.boundary_names, group_names=m.group_names)

    def resumable(self) -> dict:
        """The latest checkpoint of ``out`` that reads back whole and what was written
        before it (:func:`jaxdem.io.read_resumable`)."""
        return read_resumable(self.out, self.model.boundary_names, self.model.group_names)

    def reopen(self, saved: dict):
        """The writer that goes on with ``out`` from ``saved`` (reopened in place, or
        rebuilt from what was read when its last writer did not close it)."""
        return ResultWriter.resume(self.out, saved)


@dataclass
class Driven:
    """What :func:`drive` returns: the frames and reactions kept (each a list of
    chunks, as :meth:`OneRun.stored` gives them), the final state, the counts."""

    frames: list
    reactions: list
    reaction_times: list
    state: object
    reallocations: int
    overflows: list
    complete: bool
    first_chunk_time: float
    resumed_from: int
    timings: dict
    health: dict


def _first_violation(monitors, frames: dict, record_only: bool = False):
    """(violation, member) of the earliest failing frame over the members, or None."""
    found = []
    for m, mon in enumerate(monitors):
        fr = {k: (v if k == "time" else v[m]) for k, v in frames.items()}
        v = mon.check(fr, record_only=record_only)
        if v is not None:
            found.append((v.frame, m, v))
    if not found:
        return None
    _, m, v = min(found, key=lambda t: t[:2])
    return v, m


def _health_attrs(monitors, stopped: bool) -> dict:
    """The verdict for the file: the first member that failed (every member when there
    is one), which member that is in a batch."""
    failed = [m for m, mon in enumerate(monitors) if mon.first is not None]
    m = failed[0] if failed else 0
    out = monitors[m].attrs(stopped=stopped)
    if len(monitors) > 1:
        out["health_scenario"] = m
        out["health_scenarios_failed"] = len(failed)
    return out


def _cut(frames: dict, stop: int) -> dict:
    """Frames (member axis first, ``time`` without) up to frame ``stop``."""
    return {k: (a[:stop] if k == "time" else a[:, :stop]) for k, a in frames.items()}


class _Loop:
    """One driven run (:func:`drive`): the state, the file and what is kept so far."""

    def __init__(self, run, *, progress, max_reallocations, capacity, resume, max_chunks, clock, label):
        self.run, self.model, self.plan, self.out = run, run.model, run.plan, run.out
        self.max_reallocations, self.max_chunks = max_reallocations, max_chunks
        self.clock = clock or PhaseClock()
        self.t0 = time.perf_counter()
        self.frames, self.reac, self.reac_t = [], [], []
        self.done = self.reallocs = self.resumed_from = self.chunks = 0
        self.first_chunk, self.overflows, self.redone = 0.0, [], -1
        self.complete = self.health_stop = False
        self.writer, self.thermo_kept = None, None
        if resume:
            self._reopen()
        else:
            self._start(capacity)
        self.monitors = [HealthMonitor.of_model(self.model, p) for p in run.member_params()]
        if resume:   # the balance's reference and the verdict so far, from the frames kept
            _first_violation(self.monitors, run.batch(self.frames[0]), record_only=True)
        self._progress(progress, label)

    def _reopen(self):
        run, plan, out = self.run, self.plan, self.out
        saved = run.resumable()   # the latest checkpoint that reads back whole
        x0 = saved.get("particles", {}).get("initial_position")
        if x0 is not None:
            _check_same_particles(out, x0, self.model.a["position"])
        ck = saved["checkpoint"]
        meta = ck["meta"]
        for key in ("spf", "spr", "n_blocks"):
            if int(meta.get(key, -1)) != plan[key]:
                raise SceneError("--resume", str(out), f"a checkpoint of this run ({key} is "
                                 f"{meta.get(key)} in the file, {plan[key]} here: another device or jaxdem?)")
        self.state = run.restore(ck["arrays"], meta)
        self.done, self.reallocs = int(meta["blocks_done"]), int(meta["reallocations"])
        self.frames, self.reac, self.reac_t = [saved["frames"]], [saved["reactions"]], [saved["reaction_time"]]
        self.resumed_from = int(meta["n_frames"])
        self.thermo_kept = saved.get("thermo")
        self.writer = _open_writer(out, lambda: run.reopen(saved), "--resume")

    def _start(self, capacity):
        model = self.model
        if self.out is not None:
            self.writer = _open_writer(self.out, self.run.writer)
        if capacity is None and model.features.contacts:
            capacity = max(model.n, int(model.contact_list.count_pairs(model.a["position"])
                                        * model.contact_list.capacity_multiplier))
        self.state = self.run.start(capacity)

    def _progress(self, progress, label):
        plan, model = self.plan, self.model
        self.show = progress if progress is not None else (sys.stderr.isatty() and plan["n_steps"] >= 20000)
        self.thermo = Thermo(0 if self.run.batched else model.scene.run.log_interval, model.dt)
        if self.thermo_kept is not None:
            self.thermo.resume(self.thermo_kept)
        self.bar = None
        if self.show:
            from tqdm import tqdm
            self.bar = tqdm(total=plan["n_steps"], initial=self.done * plan["spf"], unit="step",
                            desc=label or model.scene.name, file=sys.stderr)
            self.thermo.write = lambda line: self.bar.write(line, file=sys.stderr)

    # ---------------------------------------------------------------- keeping
    def counts(self) -> tuple[int, int]:
        return sum(len(f["time"]) for f in self.frames), sum(len(r) for r in self.reac_t)

    def store(self, frames, reac, reac_t):
        fr, re = self.run.stored(frames, reac)
        self.frames.append(fr)
        self.reac.append(re)
        self.reac_t.append(reac_t)
        if self.writer is not None:
            _guard(self.writer, lambda: self.writer.append(fr, reac_t, re), self.run.resumable)

    def store_thermo(self):
        """Append the thermo rows just printed to the file (/thermo, :mod:`jaxdem.thermo`)."""
        rows = self.thermo.take()
        if rows is not None and self.writer is not None:
            _guard(self.writer, lambda: self.writer.append_thermo(rows), self.run.resumable)

    def check_health(self, frames, reac, reac_t):
        """Stop (keeping the frames before the failing one) on a violation, if asked."""
        found = _first_violation(self.monitors, frames)
        if found is None or self.monitors[0].mode != "stop":
            return
        v, m = found
        if frames is not None and reac is not None:
            n_r = v.frame * (self.plan["spf"] // self.plan["spr"])
            self.store(_cut(frames, v.frame), reac[:, :n_r], reac_t[:n_r])
        self.health_stop = True
        raise _health_error(v, self.counts()[0], self.out, self.run.where(m))

    # ---------------------------------------------------------------- chunks
    def check_start(self):
        blown = self.run.blown(self.state)
        if blown.any():
            m = int(np.argmax(blown))
            where = _locate_nonfinite(self.model, *self.run.member(self.state, m), 0)
            raise _nonfinite_error(self.model, where, 0, self.out, 0, member=self.run.where(m))

    def step(self):
        """One chunk of ``active`` blocks: run it, redo it on overflow, check it, keep it."""
        run, plan, clock = self.run, self.plan, self.clock
        active = min(plan["chunk_blocks"], plan["n_blocks"] - self.done)
        tc = time.perf_counter()
        clock.lap()
        stepping0 = clock.seconds["stepping"]
        new_state, frames, reac = run.chunk(self.state, active)
        blown = run.blown(new_state)
        clock.lap("stepping")   # the chunk's compilation goes to "compile"
        chunk_time = clock.seconds["stepping"] - stepping0
        if self.overflowed(new_state, blown):
            return
        # the frames of blocks 0..active (the last one when this chunk ends the run)
        frames, reac = run.host(frames, reac)
        frames = _cut(frames, frames_kept(plan, self.done, active))
        reac = reac[:, :active * (plan["spf"] // plan["spr"])]
        if self.first_chunk == 0.0:
            self.first_chunk = time.perf_counter() - tc
        s0 = self.done * plan["spf"]
        reac_t = (s0 + np.arange(reac.shape[1]) * plan["spr"] + 0.5 * (plan["spr"] - 1)) * self.model.dt
        bad = np.any(_nonfinite(frames["position"], frames["velocity"]), axis=-1)   # [S, F]
        if bad.any() or blown.any():
            self.failed(frames, reac, reac_t, bad, blown, active)
        self.check_health(frames, reac, reac_t)   # jaxdem.health: energy, containment, overlaps
        self.commit(new_state, frames, reac, reac_t, active, chunk_time)

    def overflowed(self, new_state, blown) -> bool:
        """Grow the contact list and say so when the chunk overflowed it (then it is
        redone). A state gone non-finite overflows the list too: redo once with more
        room, then report the non-finite state rather than grow the list for ever."""
        if not self.model.features.contacts or (blown.any() and self.redone == self.done):
            return False
        over = self.run.overflowed(new_state)
        if not over.any():
            return False
        self.redone = self.done
        self.reallocs += 1
        if self.reallocs > self.max_reallocations:
            raise SimulationError(f"the contact list overflowed {self.reallocs} times; "
                                  "the particles may have exploded (check run.dt)")
        step = self.done * self.plan["spf"]
        self.overflows.append((step, np.flatnonzero(over).tolist()))
        self.state, note = self.run.grow(self.state)
        if self.show:
            print(f"jaxdem: contact list overflow in the chunk from step {step}: {note}; "
                  "redoing the chunk", file=sys.stderr)
        return True

    def failed(self, frames, reac, reac_t, bad, blown, active):
        """A chunk that went non-finite: keep its good frames (or stop at an earlier
        failed health check), find the first bad step and particle, raise."""
        spf, n_sub = self.plan["spf"], self.plan["spf"] // self.plan["spr"]
        m = int(np.argmax(bad.any(axis=1))) if bad.any() else int(np.argmax(blown))
        keep = int(bad.any(axis=0).argmax()) if bad.any() else bad.shape[1]
        good = _cut(frames, keep)
        if keep:   # an earlier sign of the blow-up
            self.check_health(good, reac, reac_t)
        r = reac[:, :keep * n_sub]
        fin = np.all(np.isfinite(r), axis=(0, 2, 3))
        nr = int(np.argmin(fin)) if not fin.all() else r.shape[1]
        self.store(good, r[:, :nr], reac_t[:nr])
        s0 = self.done * spf
        where = _locate_nonfinite(self.model, *self.run.member(self.state, m), active * spf)
        if where is None and bad.any():   # the frames went non-finite first: name their particle
            where = _frame_nonfinite(frames, m, keep, s0 + keep * spf)
        raise _nonfinite_error(self.model, where, self.counts()[0], self.out, s0,
                               s0 + keep * spf if bad.any() else None, member=self.run.where(m))

    def commit(self, new_state, frames, reac, reac_t, active, chunk_time):
        """Keep a good chunk: its frames, then the checkpoint of its final state."""
        run, plan, writer = self.run, self.plan, self.writer
        if run.saves:   # on every process of a batch: its state is gathered from all
            arrays, meta = run.checkpoint(new_state)
        if writer is not None:
            _check_space(writer, self.counts()[0], frames, reac, arrays)
        self.store(frames, reac, reac_t)
        rate = active * plan["spf"] * self.model.n / max(chunk_time, 1e-12)
        self.thermo.log(run.stored(frames, reac)[0], self.monitors[0].energy_error, rate)
        self.store_thermo()
        self.state = new_state
        self.done += active
        self.chunks += 1
        if writer is not None:
            n_fr, n_re = self.counts()
            meta.update(blocks_done=self.done, reallocations=self.reallocs, n_frames=n_fr,
                        n_reactions=n_re, spf=plan["spf"], spr=plan["spr"], n_blocks=plan["n_blocks"],
                        n_thermo=self.thermo.count)
            _guard(writer, lambda: writer.write_checkpoint(arrays, meta), run.resumable)
        self.clock.lap("output", particle_steps=active * plan["spf"] * self.model.n * len(self.monitors))
        if self.bar is not None:
            self.bar.update(active * plan["spf"])

    def last_frame(self):
        """The frame at t_end, unless the last chunk observed it: a chunk of no steps."""
        if self.counts()[0] < self.plan["n_blocks"] + 1:
            last = _cut(self.run.host(self.run.chunk(self.state, 0)[1])[0], 1)
            self.check_health(last, None, None)
            none = self.run.no_reactions(len(self.model.reaction_names))
            self.store(last, none, np.zeros(0))
            self.thermo.log(self.run.stored(last, none)[0], self.monitors[0].energy_error)
            self.store_thermo()
        self.complete = True
        self.clock.lap("output")

    def close(self, finished: bool):
        self.timings = self.clock.summary()
        if self.bar is not None:
            self.bar.close()
        writer = self.writer
        if writer is not None and not writer.failed:   # (a failed writer has abandoned its file)
            try:
                writer.close(wall_time=time.perf_counter() - self.t0, reallocations=self.reallocs,
                             complete=self.complete, **self.timings,
                             **_health_attrs(self.monitors, self.health_stop))
            except H5_ERRORS as e:
                if finished:   # the file failed only now: report it (else the first error stands)
                    raise _write_error(writer, e, self.run.resumable) from None

    def kept(self) -> str:
        """What the file keeps, were the run to stop now (:mod:`jaxdem.interrupt`)."""
        out = self.out
        if out is None:
            return "no file is written"
        return f"{out} keeps its last checkpoint: continue with `{self.run.resume_command} {out}`"

    def interrupted(self, signum: int) -> Interrupted:
        """The Interrupted of a run stopped after a chunk by the stop signal ``signum``
        (:mod:`jaxdem.interrupt`)."""
        n, step = self.counts()[0], self.done * self.plan["spf"]
        out = self.out
        where = f" in {out}: continue with `{self.run.resume_command} {out}`" if out is not None else ""
        return Interrupted(f"interrupted ({signal_name(signum)}) at step {step} "
                           f"(t = {step * self.model.dt:.6g} s); {n} frames kept{where}",
                           frames_kept=n, signum=signum)


def drive(run, *, progress, max_reallocations: int, capacity=None, resume: bool = False,
          max_chunks: int | None = None, clock: PhaseClock | None = None, label: str = "",
          stop=None) -> Driven:
    """The chunk loop of every run, single or batched (``run``: :class:`OneRun` or
    :class:`jaxdem.sweep.Members`): chunk -> overflow check (grow, redo) -> non-finite
    and health checks -> store -> checkpoint -> progress, then the last frame. One
    compiled program serves every chunk and the last frame (``active`` blocks of
    ``plan["chunk_blocks"]`` step). ``resume`` continues ``run.out`` from its
    checkpoint, bit for bit. ``stop`` (:func:`jaxdem.interrupt.stop_on_interrupt`): a
    stop signal (Ctrl-C; SIGTERM in the command line) ends the run after the chunk it
    came in, once its checkpoint is written, with :class:`jaxdem.interrupt.Interrupted`."""
    loop = _Loop(run, progress=progress, max_reallocations=max_reallocations, capacity=capacity,
                 resume=resume, max_chunks=max_chunks, clock=clock, label=label)
    n_blocks, finished = run.plan["n_blocks"], False
    try:
        if not resume:
            loop.check_start()
        while loop.done < n_blocks and (max_chunks is None or loop.chunks < max_chunks):
            loop.step()
            if stop is not None:
                stop.kept = loop.kept()
                if stop.requested and loop.done < n_blocks:
                    break   # a stop signal: the chunk and its checkpoint are written
        if loop.done >= n_blocks:
            loop.last_frame()
        finished = True
    finally:
        loop.close(finished)
    if not loop.complete and stop is not None and stop.requested:
        raise loop.interrupted(stop.signum)
    return Driven(frames=loop.frames, reactions=loop.reac, reaction_times=loop.reac_t, state=loop.state,
                  reallocations=loop.reallocs, overflows=loop.overflows, complete=loop.complete,
                  first_chunk_time=loop.first_chunk, resumed_from=loop.resumed_from,
                  timings=loop.timings, health=_health_attrs(loop.monitors, False))


def _simulate(model: Model, out, progress, params, max_reallocations, capacity, resume=False,
              max_chunks=None, clock=None, stop=None) -> Result:
    t0 = time.perf_counter()
    plan = _plan(model)
    params = model.params() if params is None else params
    out = Path(out) if out is not None else None
    run = OneRun(model, plan, params, out)
    d = drive(run, progress=progress, max_reallocations=max_reallocations, capacity=capacity,
              resume=resume, max_chunks=max_chunks, clock=clock, stop=stop)
    frames = run.joined(d.frames)
    nb = len(model.reaction_names)
    reac = np.concatenate(d.reactions) if d.reactions else np.zeros((0, nb, 3))
    reac_t = np.concatenate(d.reaction_times) if d.reaction_times else np.zeros(0)
    reactions = {name: {"time": reac_t, "force": reac[:, b]} for b, name in enumerate(model.reaction_names)}
    return Result(model=model, frames=frames, reactions=reactions, state=d.state,
                  path=out, n_steps=plan["n_steps"],
                  wall_time=time.perf_counter() - t0, first_chunk_time=d.first_chunk_time,
                  reallocations=d.reallocations, complete=d.complete, resumed_from=d.resumed_from,
                  timings=d.timings, health=d.health)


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
                f"space, then `{writer.resume_command} {writer.path}`)" if n_frames else
                "nothing was written to it yet (free space, then run the scene again)")
        raise OutputError(f"cannot write {writer.path}: No space left on device ({free} bytes free, "
                          f"the next chunk needs about {need}); {kept}")


def _write_error(writer, e, resumable) -> OutputError:
    """The OutputError of a failed write (its writer has abandoned the file): what the
    file keeps, read back as a resumed run reads it (``resumable``)."""
    path = writer.path
    try:
        n = int(resumable()["checkpoint"]["meta"]["n_frames"])
        kept = (f"the {n} frames up to its last checkpoint are kept in it (free space, then "
                f"`{writer.resume_command} {path}`)")
    except SceneError as err:
        kept = f"it cannot be resumed: {err.expected}"
    return OutputError(f"cannot write {path}: {_reason(e)}; {kept}")


def _guard(writer, fn, resumable):
    """Run a write; its failure (the writer abandons the file) becomes an OutputError
    that says what the file keeps."""
    try:
        fn()
    except H5_ERRORS as e:    # h5py raises RuntimeError when a flush fails
        raise _write_error(writer, e, resumable) from None


def _attrs(model: Model) -> dict:
    info = model.dt_info
    return {"jaxdem_version": __version__, "scene": scene_to_toml(model.scene), "dt": model.dt,
            "precision": model.precision, "units": "SI", "dt_limit": info["limit"],
            "dt_limited_by": info["limited_by"],
            "material_names": [m.name for m in model.scene.materials],
            "body_names": [b.name for b in model.scene.bodies],
            "boundary_names": list(model.boundary_names) or [""],
            **({"group_names": list(model.group_names)} if model.group_names else {})}


def _check_same_particles(out, stored, built) -> None:
    """Refuse to resume a run whose particles the scene no longer makes (a random body's
    insertion or a positions file that changed since): the stored scene names the
    particles, not their coordinates."""
    built = np.asarray(built, np.float64)
    if stored.shape != built.shape:
        raise SceneError("--resume", str(out), f"a result of these particles: {stored.shape[0]} in "
                         f"the file, {built.shape[0]} made by the scene here")
    bad = np.flatnonzero(np.any(stored != built, axis=1))
    if len(bad):
        i = int(bad[0])
        raise SceneError("--resume", str(out), f"a result of these particles: particle {i} starts at "
                         f"{stored[i].tolist()} in the file, {built[i].tolist()} as the scene makes it "
                         "here (a random body's insertion or a positions file changed)")


def _particles(model: Model, params) -> dict:
    return {"radius": model.a["radius"], "mass": model.mass(params),
            "material": model.a["material"], "body": model.a["body"],
            "initial_position": model.a["position"], "source_index": model.a["source_index"]}
