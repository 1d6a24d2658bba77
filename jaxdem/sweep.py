"""Batched sweeps: many scenes that differ in array-valued parameters, run as one
vmapped, compiled program, sharded over every JAX device (and process).

    res = jaxdem.sweep(scene, {"hammer.velocity": [2, 4, 6, 8]}, "sweep.h5")
    res.reactions["support_left"]["force"]          # [S, k, 3], one row per scenario

A sweep is the Cartesian product of the value lists given (the parameter table is
``res.parameters``). Only parameters that are arrays of the compiled model may vary
(:data:`SWEEPABLE`): material constants (``<material>.young``, ``.tensile_strength``,
``.friction``, ``.damping_ratio``, ...), a body's initial velocity (``hammer.velocity``;
it lives in the initial state), a boundary's stiffness, friction, damping, velocity and
motion times, ``run.gravity`` and ``run.global_damping``. Keys that change the
structure (particle counts, r_infl, the bond list, the neighbour grid, the time step)
are refused with a :class:`~jaxdem.errors.SceneError` naming the key. Where a
parameter switches a force term on for some members only (friction 0 -> 0.3), the
program compiles the union of the members' terms; a term switched on with a zero
coefficient adds exact zeros, so every member still equals its own single run.

All members share one time step: the scene's ``run.dt`` when it is given, else the
smallest of the members' estimated steps (then a member's single run, with its own
estimate, is not the same computation: give ``run.dt`` to compare).

Neighbour lists: every member has its own jax-md list, stacked along the scenario
axis with one shared capacity. Inside the batch the rebuild test is taken over the
members a device holds (all of them are rebuilt when one needs it; a rebuild only
adds or drops pairs beyond the contact distance, whose forces are exact zeros), so
the rebuild stays a real branch instead of the both-branches select that ``vmap``
makes of a batched ``lax.cond``. After every chunk, if any member overflowed, all
lists are reallocated with more room at their saved reference positions and the
chunk is redone for all members (as :func:`jaxdem.simulate` does for one run).

Sharding: the scenario axis is padded to a multiple of the device count and split
over a 1-D :class:`jax.sharding.Mesh` of ``jax.devices()`` with ``shard_map``; no
communication happens inside a chunk. Across processes started with
``jax.distributed.initialize`` the mesh spans every process's devices, results are
gathered with ``multihost_utils.process_allgather`` and process 0 writes the file.

HDF5 layout (``kind = "sweep"``, ``format_version`` as :mod:`jaxdem.io`):
``/parameters/<key>`` [S] or [S, 3] (values as given), attribute ``names``,
``/parameters/scenes`` (each member's TOML); ``/particles/{radius,material,body,
initial_position}`` [N] shared and ``/particles/mass`` [S, N]; ``/bonds``;
``/frames/time`` [F] and ``/frames/<field>`` [S, F, ...]; ``/energy/time`` [F] and
``/energy/<key>`` [S, F]; ``/boundaries/<name>/time`` [k] and ``force`` [S, k, 3].
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import tomli_w

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .cache import StoredProgram, model_key, use_compilation_cache
from .config import apply_override, scene_from_dict, scene_to_dict, scene_to_toml
from .errors import SceneError
from .interrupt import stop_on_interrupt
from .io import (ENERGY_KEYS, FRAME_KEYS, H5_ERRORS, ResultWriter, damaged, reaction_paths,
                 lock_holder, read_checkpoint, read_series)
from .build import Features, build, model_of
from .coefficients import MATERIAL_PARAMS
from .model import Model
from .neighbors import ContactList
from .runner import (RunRecord, _check_out, _nonfinite, _plan, _restore_state, _state_arrays, drive, frame_count,
                     held)
from .runner import _attrs as _run_attrs
from .scene import Scene
from .timing import PhaseClock

#: fields that may vary within a sweep, by group of the scene
SWEEPABLE = {
    "materials": tuple(p.key for p in MATERIAL_PARAMS),
    "bodies": ("velocity",),
    "boundaries": ("young", "friction", "damping_ratio", "friction_viscosity_ratio", "velocity",
                   "motion_start", "motion_end"),
    "plane": ("point", "normal"),
    "run": ("gravity", "global_damping"),
}
_WHY = {
    "materials": "r_infl sets the bond list",
    "bodies": "the lattice, extent, radius, positions and material set the particles",
    "boundaries": "a box's centre and size set the neighbour grid",
    "run": "the run settings (t_end, dt, intervals, precision, neighbour list) are shared "
           "by all members",
}


# ------------------------------------------------------------------------ keys
def resolve_key(d: dict, key: str) -> str:
    """The canonical form of a sweep key (``materials.<m>.<f>``, ``bodies.<b>.<f>``,
    ``boundaries.<b>.<f>``, ``run.<f>``); ``<name>.<field>`` finds a body, boundary
    or material of that name. Refuses keys that are not array-valued parameters."""
    parts = key.strip().split(".")
    groups = {"materials": list(d.get("materials", {})),
              "bodies": [t.get("name") for t in d.get("bodies", [])],
              "boundaries": [t.get("name") for t in d.get("boundaries", [])]}
    if parts[0] == "run" and len(parts) == 2:
        group, name, field = "run", None, parts[1]
    elif parts[0] in groups and len(parts) == 3:
        group, name, field = parts
        if name not in groups[group]:
            raise SceneError(key, name, f"a name of {group} in the scene: " + ", ".join(map(str, groups[group])))
    elif len(parts) == 2:
        name, field = parts
        hits = [g for g in ("bodies", "boundaries", "materials") if name in groups[g]]
        if not hits:
            raise SceneError(key, name, "a body, boundary or material of the scene: "
                             + ", ".join(str(n) for g in groups.values() for n in g))
        group = hits[0]
    else:
        raise SceneError(key, key, "run.<field>, <name>.<field> or materials|bodies|boundaries.<name>.<field>")
    allowed = SWEEPABLE[group]
    if group == "boundaries":
        t = next(t for t in d["boundaries"] if t.get("name") == name)
        if t.get("type") == "plane":
            allowed = allowed + SWEEPABLE["plane"]
    if field not in allowed:
        raise SceneError(key, field, f"an array-valued parameter that a sweep may vary ({', '.join(allowed)}); "
                         f"'{field}' changes the structure or is shared ({_WHY[group]}): run separate sweeps")
    return f"run.{field}" if group == "run" else f"{group}.{name}.{field}"


def _toml_value(v) -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


def _check_values(key, values):
    vals = list(values) if not isinstance(values, (str, bytes)) else None
    if not vals:
        raise SceneError(key, values, "a non-empty list of values")
    out = []
    for v in vals:
        a = np.asarray(v, dtype=object)
        ok = a.shape == () and isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
        ok = ok or (a.shape == (3,) and all(isinstance(x, (int, float, np.integer, np.floating)) for x in a))
        if not ok:
            raise SceneError(key, v, "a number or a vector [x, y, z]")
        out.append(np.asarray(v, np.float64).tolist())
    return out


def member_scenes(scene: Scene, grid) -> tuple[list[str], list[tuple], list[Scene]]:
    """(canonical keys, value combinations, member scenes) of a sweep over ``scene``:
    ``grid`` = {key: [values]} gives the Cartesian product of the lists; a list of
    dicts [{key: value, ...}, ...] (the same keys in each) gives those members."""
    d0 = scene_to_dict(scene)
    if isinstance(grid, dict) and grid:
        keys, lists = [], []
        for key, values in grid.items():
            canon = resolve_key(d0, key)
            if canon in keys:
                raise SceneError(key, values, f"a parameter given once ({canon} is already swept)")
            keys.append(canon)
            lists.append(_check_values(key, values))
        combos = list(itertools.product(*lists))
    elif isinstance(grid, (list, tuple)) and grid and all(isinstance(g, dict) and g for g in grid):
        raw = list(grid[0])
        keys = [resolve_key(d0, k) for k in raw]
        if len(set(keys)) < len(keys):
            raise SceneError("sweep", raw, "each parameter named once")
        combos = []
        for k, member in enumerate(grid):
            if set(member) != set(raw):
                raise SceneError(f"sweep[{k}]", sorted(member), "the same keys as sweep[0]: " + ", ".join(raw))
            combos.append(tuple(_check_values(key, [member[key]])[0] for key in raw))
    else:
        raise SceneError("sweep", grid, "a dict {parameter: [values, ...]} or a non-empty list of "
                         "dicts {parameter: value}")
    scenes = []
    for combo in combos:
        d = copy.deepcopy(d0)
        for k, v in zip(keys, combo):
            apply_override(d, f"{k}={_toml_value(v)}")
        scenes.append(scene_from_dict(d))
    return keys, combos, scenes


# ------------------------------------------------------------------ batch model
@jax.custom_batching.custom_vmap
def _batch_any(flag):
    """Identity for one member; under vmap, the OR over the batch (unbatched), so that
    a ``lax.cond`` on it stays a branch for the whole batch."""
    return flag


@_batch_any.def_vmap
def _batch_any_rule(axis_size, in_batched, flag):
    return jnp.any(flag), False


class BatchContactList(ContactList):
    """The scene's contact list whose update, inside a vmapped batch, rebuilds every
    member's list when one needs it (see the module docstring)."""

    def __init__(self, base: ContactList):
        # the base's functions, its unconditional rebuild (build()) included
        self.__dict__.update(base.__dict__)

    def update(self, x, nbrs, *, flag: bool = False):
        xs = x - jnp.asarray(self.origin, x.dtype)
        thr = jnp.asarray((self.skin / 2) ** 2, jnp.float32)
        need = jnp.any(jnp.sum((xs - nbrs.reference_position) ** 2, axis=-1) > thr)
        need = _batch_any(need)

        new = lax.cond(need, lambda nb: self.build(xs, nb), lambda nb: nb, nbrs)
        return (new, need) if flag else new


def _structure(m: Model) -> dict:
    a = m.a
    out = {k: a[k] for k in ("position", "radius", "volume", "material", "body", "pairs", "r_e", "load_body",
                             "group_share", "constraint_mask")}
    if m.contact_list is not None:
        cl = m.contact_list
        out["contact_list"] = np.array([cl.cutoff, cl.skin, *cl.origin, *cl.box])
    out["boundaries"] = np.array([hash(m.boundary_kinds)])
    return out


def batch_model(models: list[Model], keys, combos) -> Model:
    """One model for all members: member 0's structure, the union of their force
    terms, the shared time step and a batch-aware contact list. Refuses members whose
    structure differs, naming the swept keys that changed it."""
    base = _structure(models[0])
    for k, m in enumerate(models[1:], 1):
        s = _structure(m)
        for name, arr in base.items():
            if arr.shape != s[name].shape or not np.array_equal(arr, s[name]):
                changed = [key for key, a, b in zip(keys, combos[0], combos[k]) if a != b] or keys
                raise SceneError(changed[0], combos[k][keys.index(changed[0])],
                                 f"a value that keeps the structure of the scene; it changes the "
                                 f"{name.replace('_', ' ')} (e.g. tensile_strength 0 makes no bonds): "
                                 "run separate sweeps")
    f0 = models[0].features
    union = {}
    for fld in dataclasses.fields(Features):
        vals = [getattr(m.features, fld.name) for m in models]
        union[fld.name] = tuple(any(z) for z in zip(*vals)) if isinstance(vals[0], tuple) else any(vals)
    feats = Features(**union)
    dts = [m.dt for m in models]
    dt = min(dts)
    m0 = models[0]
    cl = BatchContactList(m0.contact_list) if f0.contacts else None
    info = min((m.dt_info for m in models), key=lambda i: i["limit"])
    return model_of(m0.scene, m0.a, feats, cl, info, dt, m0.native)


# ------------------------------------------------------------------ host <-> device
def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _pad(tree, s_pad):
    def f(a):
        a = np.asarray(a)
        if len(a) == s_pad:
            return a
        return np.concatenate([a, np.repeat(a[:1], s_pad - len(a), axis=0)])
    return jax.tree_util.tree_map(f, tree)


def _to_device(tree, sharding):
    """Host arrays with a leading scenario axis onto the mesh (every process gives the
    same global arrays; each keeps its shards)."""
    def f(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])
    return jax.tree_util.tree_map(f, tree)


def _to_host(tree):
    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils
    return multihost_utils.process_allgather(tree, tiled=True)


# ------------------------------------------------------------------ results
@dataclass
class SweepResult(RunRecord):
    """What :func:`sweep` returns: the parameter table, frames [S, F, ...] (``time``
    [F]), reactions {name: {time [k], force [S, k, 3]}}, the member scenes, timings,
    and ``overflows``: (first step of the redone chunk, scenarios that overflowed)."""

    names: list
    values: list
    scenes: list
    path: Path | None = None
    n_steps: int = 0
    wall_time: float = 0.0
    first_chunk_time: float = 0.0
    reallocations: int = 0
    overflows: list = dataclasses.field(default_factory=list)
    devices: int = 1
    processes: int = 1
    complete: bool = True
    resumed_from: int = 0
    timings: dict | None = None
    health: dict | None = None

    def member(self, k: int) -> dict:
        """Frames and reactions of scenario k, shaped as a single run's."""
        fr = {key: (v if key == "time" else v[k]) for key, v in self.frames.items()}
        re = {n: {"time": r["time"], "force": r["force"][k]} for n, r in self.reactions.items()}
        return {"frames": fr, "reactions": re}


class SweepWriter(ResultWriter):
    """Writer of one sweep's HDF5 file (layout in the module docstring); frame data
    grows along axis 1 and the file is flushed after every chunk. Checkpoints
    (:meth:`ResultWriter.write_checkpoint`) hold the members' states stacked; a failed
    write abandons the file (:class:`jaxdem.io.Writer`)."""

    xdmf = False
    resume_command = "jaxdem sweep --resume"

    def __init__(self, path, *, attrs, names, values, scenes, particles, bonds, boundary_names,
                 group_names=()):
        self._name(path, boundary_names, group_names)

        def make():
            self._head({**attrs, "kind": "sweep", "n_scenarios": len(values)})
            g = self.f.create_group("parameters")
            g.attrs["names"] = list(names)
            for j, name in enumerate(names):
                g.create_dataset(name, data=np.array([v[j] for v in values], np.float64))
            if all(np.ndim(x) == 0 for v in values for x in v):   # a plain table when all are scalars
                g.create_dataset("table", data=np.array(values, np.float64).reshape(len(values), len(names)))
            g.create_dataset("scenes", data=np.array(scenes, dtype=h5py.string_dtype()))
            self._body(particles, bonds)
        self._create(make)

    def _append(self, group, name, data, axis):
        data = np.asarray(data)
        g = self.f[group]
        if name not in g:
            shape = data.shape
            chunks = tuple(1 if a < axis else max(1, min(shape[a], 64)) if a == axis else max(1, shape[a])
                           for a in range(len(shape)))
            maxshape = tuple(None if a == axis or shape[a] == 0 else shape[a] for a in range(len(shape)))
            g.create_dataset(name, data=data, maxshape=maxshape, chunks=chunks)
        else:
            ds = g[name]
            n = ds.shape[axis]
            ds.resize(n + data.shape[axis], axis=axis)
            sl = [slice(None)] * data.ndim
            sl[axis] = slice(n, None)
            ds[tuple(sl)] = data

    def append(self, frames, reaction_time, reactions):
        """frames: {key: [S, k, ...]} with ``time`` [k]; reactions [S, k, B, 3]."""
        with self._writing():
            self._append("frames", "time", frames["time"], 0)
            self._append("energy", "time", frames["time"], 0)
            for k in FRAME_KEYS[1:]:
                if k in frames:
                    self._append("frames", k, frames[k], 1)
            for k in ENERGY_KEYS:
                self._append("energy", k, frames[k], 1)
            for b, path in enumerate(self.reaction_paths):
                self._append(path, "time", reaction_time, 0)
                self._append(path, "force", reactions[:, :, b, :], 1)
            self.f.flush()

    @classmethod
    def reopen(cls, path, n_frames: int, n_reactions: int, boundary_names, group_names=()) -> "SweepWriter":
        """Open an interrupted sweep to append to, cut back to ``n_frames`` frames and
        ``n_reactions`` reaction samples (time along axis 0, the rest along axis 1);
        ``writing`` is set, and flushed, before anything else is changed."""
        self = cls.__new__(cls)
        self._name(path, boundary_names, group_names)
        self.f = h5py.File(self.path, "r+")
        groups = [("frames", n_frames), ("energy", n_frames)]
        groups += [(path, n_reactions) for path in self.reaction_paths]
        with self._writing():
            self.f.attrs["writing"] = True
            self.f.flush()
            for group, count in groups:
                for name, ds in self.f[group].items():
                    axis = 0 if name == "time" else 1
                    if ds.shape[axis] > count:
                        ds.resize(count, axis=axis)
            self.f.attrs.modify("complete", False)
            self.f.flush()
        return self


def load_sweep(path) -> dict:
    """A sweep file as NumPy arrays: attrs, names, values (one tuple per scenario),
    parameters {key: [S] or [S, 3]}, scenes (TOML), particles, bonds, frames,
    energy, boundaries and groups (name -> {time [k], force [S, k, 3]}), thermo
    (:func:`jaxdem.io.read_series`). A file a sweep is writing
    (it holds the file's lock, :func:`jaxdem.io.lock_holder`) is read as of its last
    checkpoint, a consistent snapshot (``live`` True), as :func:`jaxdem.results.load`
    reads a single run's."""
    from .results import open_result

    live = lock_holder(path) is not None
    with open_result(path) as f:
        if f.attrs.get("kind") != "sweep":
            raise SceneError("result", str(path), "a sweep file (kind = 'sweep'), written by jaxdem sweep")
        out = {"attrs": dict(f.attrs), "path": Path(path), "live": live}
        g = f["parameters"]
        out["names"] = [str(n) for n in g.attrs["names"]]
        out["parameters"] = {n: g[n][()] for n in out["names"]}
        out["scenes"] = [s.decode() if isinstance(s, bytes) else str(s) for s in g["scenes"][()]]
        for grp in ("particles", "bonds"):
            out[grp] = {k: f[grp][k][()] for k in f[grp]}
        out.update(read_series(f, live))   # time along axis 0, the rest [S, frame, ...]
    S = int(out["attrs"]["n_scenarios"])
    out["values"] = [tuple(out["parameters"][n][k].tolist() for n in out["names"]) for k in range(S)]
    import tomllib
    out["scene"] = tomllib.loads(out["attrs"]["scene"])
    return out


def is_sweep_file(path) -> bool:
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("kind") == "sweep"
    except OSError:
        return False


# ------------------------------------------------------------------ the sweep
class Members:
    """The members of a sweep as the chunk driver (:func:`jaxdem.runner.drive`) sees
    them: one vmapped chunk program sharded over the devices, host arrays with the
    member axis first; the interface of :class:`jaxdem.runner.OneRun`."""

    batched = True
    resume_command = "jaxdem sweep --resume"

    def __init__(self, model, plan, params, velocities, keys, combos, scenes, out, devices):
        self.model, self.plan, self.out, self.velocities = model, plan, out, velocities
        self.params, self.keys, self.combos, self.scenes = params, keys, combos, scenes
        self.S = S = len(params)
        devs = list(jax.devices() if devices is None else devices)
        self.D = D = len(devs)
        self.S_pad = -(-S // D) * D
        self.mesh = Mesh(np.array(devs), ("s",))
        self.sharding = NamedSharding(self.mesh, P("s"))
        self._chunk = None   # made at the start: the file is opened (and refused) first
        # checkpoints gather the members from every process: all of them take part
        # when process 0 writes a file (the others are given no out)
        self.saves = out is not None
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils
            self.saves = bool(multihost_utils.broadcast_one_to_all(np.int32(self.saves)))

    def _programs(self):
        """The parameters on the devices and the two programs: the initial state and
        the chunk."""
        if self._chunk is not None:
            return
        model, plan, mesh, spec = self.model, self.plan, self.mesh, P("s")
        self.P_d = _to_device(_pad(_stack(self.params), self.S_pad), self.sharding)
        # the members share one topology: an argument replicated on every device, not
        # batched (one copy, not one per member) and not compiled in as constants
        self.T_d = _to_device(model.topology(), NamedSharding(mesh, P()))
        # and the initial positions and spins, which init_state would read from the model
        start = {"position": model.a["position"]}
        if model.features.rotations:
            start["omega"] = model.a["angular_velocity"]
        self.X_d = _to_device({k: jnp.asarray(a, model.dtype) for k, a in start.items()}, NamedSharding(mesh, P()))

        def init(p, v, nb, topo, x):
            one = lambda p1, v1, n1: model.init_state(p1, n1, velocity=v1, topology=topo, **x)
            return jax.vmap(one)(p, v, nb)

        sweep_start = jax.shard_map(init, mesh=mesh, in_specs=(spec, spec, spec, P(), P()), out_specs=spec,
                                    check_vma=False)
        sweep_start.__name__ = "sweep_start"
        key = functools.cache(self._key)   # one digest for both programs
        self._init = StoredProgram(sweep_start, key)
        # `active` of the k blocks step (the same for every member: a cond, not a select)
        k = plan["chunk_blocks"]
        members = lambda p, s, topo, active: jax.vmap(
            lambda p1, s1: model.chunk(p1, s1, k, plan["spf"], plan["spr"], topo, active))(p, s)
        sweep_chunk = jax.shard_map(members, mesh=mesh, in_specs=(spec, spec, P(), P()), out_specs=spec,
                                    check_vma=False)
        sweep_chunk.__name__ = "sweep_chunk"
        self._chunk = StoredProgram(sweep_chunk, key)

    def _key(self) -> bytes:
        """What the start and chunk programs are traced from
        (:func:`jaxdem.cache.model_key`): the members' parameters and initial velocities
        are their arguments, so neither the swept values nor the parameters and
        velocities of member 0 (the model's) are in it; a second sweep of other values
        runs the stored programs."""
        d = scene_to_dict(self.model.scene)
        for key in self.keys:
            apply_override(d, f"{key}=0")
        plan = self.plan
        return model_key(self.model, plan["chunk_blocks"], plan["spf"], plan["spr"], self.keys, self.S_pad,
                         self.D, scene=d, skip=("params", "velocity"))

    # ---------------------------------------------------------------- device
    def start(self, capacity):
        self._programs()
        m, dtype = self.model, self.model.dtype
        vel = _pad(np.stack([np.asarray(v, dtype) for v in self.velocities]), self.S_pad)
        nb = None
        if m.features.contacts:
            nb0 = m.contact_list.allocate(jnp.asarray(m.a["position"], dtype), capacity=capacity)
            nb = _to_device(jax.tree_util.tree_map(
                lambda a: np.repeat(np.asarray(a)[None], self.S_pad, axis=0), nb0), self.sharding)
        return self._init(self.P_d, _to_device(vel, self.sharding), nb, self.T_d, self.X_d)

    def chunk(self, state, active: int):
        return self._chunk(self.P_d, state, self.T_d, jnp.asarray(active, jnp.int32))

    def blown(self, state) -> np.ndarray:
        x, v = _to_host((state.x, state.v))
        return np.any(_nonfinite(x[:self.S], v[:self.S]), axis=-1)

    def overflowed(self, state) -> np.ndarray:
        return np.asarray(_to_host(state.nbrs.did_buffer_overflow))[:self.S]

    def grow(self, state):
        saved = _to_host(state.nbrs)
        grown = _grow(self.model.contact_list, saved)
        note = f"room {saved.idx.shape[-1]} -> {grown.idx.shape[-1]} pairs"
        if self.model.features.slots:   # the springs follow their particle pairs
            return _to_device(jax.vmap(self.model.with_neighbors)(_to_host(state), grown), self.sharding), note
        return dataclasses.replace(state, nbrs=_to_device(grown, self.sharding)), note

    def member(self, state, m: int):
        return self.params[m], jax.tree_util.tree_map(lambda a: np.asarray(a)[m], _to_host(state))

    def member_params(self):
        return self.params

    def where(self, m: int) -> str:
        return f" in scenario {m} ({dict(zip(self.keys, self.combos[m]))})"

    # ---------------------------------------------------------------- host
    def host(self, frames, reac=None):
        frames, reac = _to_host((frames, reac))
        fr = {k: (a[0] if k == "time" else a[:self.S]) for k, a in frames.items()}
        return fr, None if reac is None else reac[:self.S]

    def batch(self, frames: dict) -> dict:
        return frames

    def stored(self, frames: dict, reac):
        return frames, reac

    def joined(self, parts: list[dict]) -> dict:
        keys = [k for k in parts[0] if all(k in f for f in parts)]   # the last frame: no probe
        return {k: np.concatenate([f[k] for f in parts], axis=0 if k == "time" else 1) for k in keys}

    def no_reactions(self, n_boundaries: int):
        return np.zeros((self.S, 0, n_boundaries, 3))

    def checkpoint(self, state):
        return _state_arrays(_to_host(state))

    def restore(self, arrays, meta):
        """The checkpointed states of the members (stacked)."""
        self._programs()
        return _to_device(_restore_state(self.model, arrays, meta), self.sharding)

    def writer(self):
        m = self.model
        masses = np.stack([m.mass(p) for p in self.params])   # the members share the topology
        if jax.process_index() != 0:
            return None
        return SweepWriter(self.out, attrs=_attrs(m), names=self.keys, values=self.combos,
                           scenes=[scene_to_toml(s) for s in self.scenes],
                           particles={"radius": m.a["radius"], "mass": masses,
                                      "material": m.a["material"], "body": m.a["body"],
                                      "initial_position": m.a["position"],
                                      "source_index": m.a["source_index"]},
                           bonds={"pairs": m.a["pairs"], "r_e": m.a["r_e"]},
                           boundary_names=m.boundary_names, group_names=m.group_names)

    def resumable(self) -> dict:
        """The latest checkpoint of the sweep file and what was written before it (the
        keys of :func:`jaxdem.io.read_resumable` that a resume uses)."""
        try:
            with h5py.File(self.out, "r") as f:
                ck = read_checkpoint(f)
                if ck is None:
                    raise SceneError("--resume", str(self.out), "a sweep with a checkpoint (it stopped "
                                     "before its first chunk was written; run it again)")
                n_fr, n_re = int(ck["meta"]["n_frames"]), int(ck["meta"]["n_reactions"])
                fr = {k: (f["frames"][k][:n_fr] if k == "time" else f["frames"][k][:, :n_fr])
                      for k in FRAME_KEYS if k in f["frames"]}
                fr.update({k: f["energy"][k][:, :n_fr] for k in ENERGY_KEYS if k in f["energy"]})
                paths = reaction_paths(self.model.boundary_names, self.model.group_names)
                reac, reac_t = np.zeros((self.S, n_re, len(paths), 3)), np.zeros(n_re)
                for b, path in enumerate(paths):
                    g = f[path]
                    if "force" in g:
                        reac = reac.astype(g["force"].dtype)
                        reac[:, :, b] = g["force"][:, :n_re]
                        reac_t = g["time"][:n_re]
                if fr["time"].shape[0] != n_fr or reac_t.shape[0] != n_re:
                    raise ValueError(f"the frames or reactions end before the checkpoint ({n_fr} frames)")
        except H5_ERRORS as e:
            raise damaged(self.out, "its checkpoint or the frames before it", e) from None
        return {"checkpoint": ck, "frames": fr, "reactions": reac, "reaction_time": reac_t}

    def reopen(self, saved: dict):
        meta = saved["checkpoint"]["meta"]
        return SweepWriter.reopen(self.out, int(meta["n_frames"]), int(meta["n_reactions"]),
                                  self.model.boundary_names, self.model.group_names)


def _warn_no_thermo(run) -> None:
    """A sweep prints no thermo lines (single runs only): ``run.log_interval`` is not dropped in silence."""
    if run.log_interval:
        warnings.warn(f"run.log_interval = {run.log_interval}: a sweep prints no thermo lines (single "
                      "runs only); its members' energies and contacts are in the file's frames", stacklevel=3)


def sweep(scene: Scene, grid, out: str | Path | None = None, *, precision: str | None = None,
          progress: bool | None = None, devices=None, max_reallocations: int = 20,
          neighbor_capacity: int | None = None, overwrite: bool = True, resume: bool = False,
          max_chunks: int | None = None) -> SweepResult:
    """Run the Cartesian product of ``grid`` = {parameter: [values]} (or the members of
    a list of {parameter: value} dicts) over ``scene`` as
    one vmapped, compiled program sharded over ``devices`` (default: ``jax.devices()``,
    every process's). Returns a :class:`SweepResult`; with ``out`` also writes one
    HDF5 file (process 0), with a checkpoint of every member after each chunk.
    ``neighbor_capacity`` sets the initial room of the contact lists (as in
    :func:`jaxdem.simulate`); ``overwrite=False`` refuses an existing ``out``;
    ``resume`` continues the interrupted sweep in ``out`` bit for bit
    (:func:`resume_sweep` reads the scene and the members from the file);
    ``max_chunks`` stops after that many chunks, leaving a file to resume. The chunk
    loop is :func:`jaxdem.runner.drive`, the one of single runs: the members are
    checked for non-finite states and run health (``run.health``) as a run is."""
    use_compilation_cache()   # JAX's persistent cache, once per process (jaxdem.cache)
    clock = PhaseClock()
    if precision is not None:
        scene = dataclasses.replace(scene, run=dataclasses.replace(scene.run, precision=precision))
    scene.validate()
    frame_count(scene.run)
    _warn_no_thermo(scene.run)
    if max_chunks is not None and (isinstance(max_chunks, bool) or not isinstance(max_chunks, int)
                                   or max_chunks < 1):
        raise SceneError("max_chunks", max_chunks, "an integer >= 1")
    keys, combos, scenes = member_scenes(scene, grid)
    if out is not None:
        # the file stores member 0's scene (the model's) and the table of members
        _check_out(scenes[0], Path(out), resume, overwrite)
        if resume:
            _check_members(Path(out), keys, combos)
    elif resume:
        raise SceneError("resume", True, "a sweep file to resume (out)")
    with (held(out if jax.process_index() == 0 else None), jax.enable_x64(scene.run.precision == "float64"),
          stop_on_interrupt() as stop):
        models = [build(s) for s in scenes]
        model = batch_model(models, keys, combos)
        clock.lap("build")
        plan = _plan(model)
        dtype = model.dtype
        params = [dataclasses.replace(m.params(), dt=jnp.asarray(model.dt, dtype)) for m in models]
        run = Members(model, plan, params, [m.a["velocity"] for m in models], keys, combos, scenes,
                      Path(out) if out is not None else None, devices)
        t0 = time.perf_counter()
        d = drive(run, progress=(progress if jax.process_index() == 0 else False),
                  max_reallocations=max_reallocations, capacity=neighbor_capacity, resume=resume,
                  max_chunks=max_chunks, clock=clock, label=f"{model.scene.name} x{run.S}", stop=stop)
    frames = run.joined(d.frames)
    reac = np.concatenate(d.reactions, axis=1)
    reac_t = np.concatenate(d.reaction_times)
    reactions = {name: {"time": reac_t, "force": reac[:, :, b]} for b, name in enumerate(model.reaction_names)}
    return SweepResult(model=model, names=keys, values=combos, scenes=scenes, frames=frames,
                       reactions=reactions, state=d.state, path=run.out,
                       n_steps=plan["n_steps"], wall_time=time.perf_counter() - t0,
                       first_chunk_time=d.first_chunk_time, reallocations=d.reallocations,
                       overflows=d.overflows, devices=run.D, processes=jax.process_count(),
                       complete=d.complete, resumed_from=d.resumed_from, timings=d.timings,
                       health=d.health)


def stored_members(path) -> tuple[Scene, list[dict]]:
    """(member 0's scene, the members as [{key: value}]) of a sweep file: what
    :func:`sweep` needs to run that sweep again or resume it."""
    from .results import open_result
    with open_result(path) as f:
        if f.attrs.get("kind") != "sweep":
            raise SceneError("--resume", str(path), "a sweep file (kind = 'sweep'), written by jaxdem sweep")
        g = f["parameters"]
        names = [str(n) for n in g.attrs["names"]]
        cols = [g[n][()] for n in names]
        text = f.attrs["scene"]
    members = [{n: np.asarray(c[k]).tolist() for n, c in zip(names, cols)} for k in range(len(cols[0]))]
    return scene_from_dict(tomllib.loads(text)), members


def resume_sweep(path, **kw) -> SweepResult:
    """Continue the interrupted sweep stored in ``path`` (its scene and members are the
    ones in the file); keywords as :func:`sweep`."""
    scene, members = stored_members(path)
    return sweep(scene, members, path, resume=True, **kw)


def _check_members(out: Path, keys, combos) -> None:
    """Refuse to resume a sweep file over other members than ``keys`` x ``combos``."""
    _, members = stored_members(out)
    names = list(members[0])
    if names != list(keys) or len(members) != len(combos):
        raise SceneError("--resume", str(out), f"a sweep over the same members: the file has "
                         f"{len(members)} over {', '.join(names)}, here {len(combos)} over {', '.join(keys)}")
    for k, (mem, combo) in enumerate(zip(members, combos)):
        if [mem[n] for n in names] != [np.asarray(v).tolist() for v in combo]:
            raise SceneError("--resume", str(out), f"a sweep over the same members: scenario {k} is "
                             f"{mem} in the file, {dict(zip(keys, combo))} here")


def _grow(cl: ContactList, saved, growth: float = 2.0):
    """Larger lists for all members (host arrays, leading scenario axis), each built
    at its saved reference positions as :meth:`ContactList.grow` does, with one
    shared pair room and one shared cell room so that they stack."""
    S = saved.idx.shape[0]
    refs = [np.asarray(saved.reference_position[s]) + cl.origin for s in range(S)]
    old = int(saved.idx.shape[-1])
    cap = max([int(np.ceil(growth * old)), 16] + [int(np.ceil(1.5 * cl.count_pairs(r))) for r in refs])
    extra = max(1, int(saved.cell_list_capacity or 0))
    dtype = saved.reference_position.dtype
    lists = [cl.allocate(jnp.asarray(r, dtype), extra_capacity=extra, capacity=cap) for r in refs]
    cells = [nb.cell_list_capacity or 0 for nb in lists]
    if len(set(cells)) > 1:   # cell room int(max filling x multiplier) + extra: even it out
        top = max(cells)
        lists = [cl.allocate(jnp.asarray(r, dtype), extra_capacity=extra + top - c, capacity=cap)
                 for r, c in zip(refs, cells)]
    # each allocation makes new (equivalent) cell-list closures, static in the pytree:
    # give all members the first one's so that they stack
    lists = [dataclasses.replace(nb, cell_list_fn=lists[0].cell_list_fn, update_fn=lists[0].update_fn)
             for nb in lists]
    return _stack(lists)


def _attrs(model: Model) -> dict:
    """A single run's attributes (runner._attrs) and the devices and processes."""
    return {**_run_attrs(model), "devices": len(jax.devices()), "processes": jax.process_count()}


def parse_param(item: str) -> tuple[str, list]:
    """``key=v1,v2,...`` (each value read as TOML; vectors as [x, y, z]) of the CLI."""
    import tomllib

    if "=" not in item:
        raise SceneError("--param", item, "key=v1,v2,...")
    key, raw = item.split("=", 1)
    parts, depth, cur = [], 0, ""
    for ch in raw:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    vals = []
    for p in parts:
        try:
            vals.append(tomllib.loads(f"v = {p.strip()}")["v"])
        except tomllib.TOMLDecodeError:
            raise SceneError(f"--param {key.strip()}", p.strip(), "a number or [x, y, z]") from None
    return key.strip(), vals


# ------------------------------------------------------------------ figures
def _label(names, values) -> str:
    short = [n.split(".", 1)[1] if n.startswith(("materials.", "bodies.", "boundaries.")) else n for n in names]
    fmt = lambda v: f"{v:g}" if np.ndim(v) == 0 else "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return ", ".join(f"{s} = {fmt(v)}" for s, v in zip(short, values))


def sweep_figures(res: dict, out_dir: Path) -> list[Path]:
    """Figures of a loaded sweep file (``jaxdem plot sweep.h5``): the reaction of every
    boundary against time, one curve per scenario (the paper's Fig. 5c for the beam
    sweep over hammer.velocity), and the energy balance of every scenario."""
    from .io import total_energy
    from .plot import _mpl, _save

    plt = _mpl()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = res["path"].stem
    paths = []
    names = [n for n, b in res["boundaries"].items() if b["force"].shape[1]]
    labels = [_label(res["names"], v) for v in res["values"]]
    if names:
        fig, axes = plt.subplots(len(names), 1, figsize=(8, 3.2 * len(names)), squeeze=False,
                                 layout="constrained")
        for ax, name in zip(axes[:, 0], names):
            bd = res["boundaries"][name]
            F = bd["force"]                                     # [S, k, 3]
            c = int(np.argmax(np.abs(F).max(axis=(0, 1))))      # the component that carries it
            sign = -1.0 if -F[..., c].min() > F[..., c].max() else 1.0
            peak = np.abs(F[..., c]).max()
            scale, unit = (1e-3, "kN") if peak >= 1e3 else (1.0, "N")
            t = bd["time"]
            tscale, tunit = (1e3, "ms") if t[-1] < 1 else (1.0, "s")
            for k, lab in enumerate(labels):
                ax.plot(tscale * t, sign * scale * F[k, :, c], lw=0.9, label=lab)
            ax.set_xlabel(f"t [{tunit}]")
            ax.set_ylabel(f"{name}: {'-' if sign < 0 else ''}F_{'xyz'[c]} [{unit}]")
            ax.legend(fontsize=8)
        axes[0, 0].set_title(f"{res['scene'].get('name', '')}: boundary reactions, one curve per scenario"
                             if "scene" in res else "boundary reactions")
        paths.append(_save(fig, out_dir / f"{stem}_reactions.png", tight=False))
    e = res["energy"]
    fig, ax = plt.subplots(figsize=(8, 3.5), layout="constrained")
    for k, lab in enumerate(labels):
        tot = total_energy({key: v[k] for key, v in e.items() if key != "time"})
        ax.plot(e["time"], tot, lw=0.9, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy balance [J] (constant)")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / f"{stem}_energy_balance.png", tight=False))
    return paths
