"""JAX's persistent compilation cache for jaxdem's runs.

Most of a short run's time is XLA compiling its programs (the chunk of steps, the
start, the last frame). JAX can keep compiled programs on disk, so that a later
process running the same programs (same scene structure, sizes, precision, device,
jax version) loads them instead of compiling them again.
:func:`use_compilation_cache` switches that on, once per process, at the start of
:func:`jaxdem.simulate` and :func:`jaxdem.sweep` (never on ``import jaxdem``), in
``$JAXDEM_CACHE_DIR/xla`` (default ``~/.cache/jaxdem/xla``, beside the native
kernels' build). ``JAXDEM_COMPILATION_CACHE=0`` or ``jaxdem run|sweep
--no-compilation-cache`` leaves it off. A cache folder configured in JAX already
(``JAX_COMPILATION_CACHE_DIR``, ``jax.config.update("jax_compilation_cache_dir",
...)``) is left as it is, with its settings.

The folder holds one file per program and is not trimmed: delete it to reclaim the
space. Like JAX's own cache it is trusted code: do not share it with users you do
not trust.

Beside it, ``$JAXDEM_CACHE_DIR/programs`` keeps the lowered chunk and start programs
of runs and sweeps (:class:`StoredProgram`), so that a later process does not trace
them again either; it follows the same switch and is trusted code likewise (its files
are pickles).
"""
from __future__ import annotations

import os
import warnings
import weakref
from pathlib import Path

#: values of ``$JAXDEM_COMPILATION_CACHE`` that switch the cache off
OFF = ("0", "false", "no", "off")

#: programs that compile faster than this are not written (JAX's default is 1 s,
#: which keeps only the few large programs of a run; the small ones, a couple of
#: hundred per run, then compile again in every process)
MIN_COMPILE_TIME = 0.0

_decided = False
_path: Path | None = None


def cache_dir() -> Path:
    """The folder jaxdem gives JAX's compilation cache: ``<native cache>/xla``."""
    from .native import _cache_dir
    return _cache_dir() / "xla"


def use_compilation_cache(enabled: bool | None = None) -> Path | None:
    """Switch on JAX's persistent compilation cache for this process; the first
    call decides and later calls return its answer: the folder in use, or None when
    the cache is off. ``enabled=None`` follows ``$JAXDEM_COMPILATION_CACHE`` (on
    unless ``0``, ``false``, ``no`` or ``off``); ``False`` leaves it off (the CLI's
    ``--no-compilation-cache``). A folder already configured in JAX is kept and
    returned, whatever ``enabled`` says."""
    global _decided, _path
    if _decided:
        return _path
    _decided = True
    if enabled is None:
        enabled = os.environ.get("JAXDEM_COMPILATION_CACHE", "1").strip().lower() not in OFF
    import jax
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        _path = Path(configured) if jax.config.jax_enable_compilation_cache else None
        return _path
    if not enabled or not jax.config.jax_enable_compilation_cache:
        return None
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:   # else JAX warns on every compile
        warnings.warn(f"jaxdem: no compilation cache ({path}: {e.strerror or e})", RuntimeWarning)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ
            and jax.config.jax_persistent_cache_min_compile_time_secs == 1.0):   # JAX's default
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME)
    _path = path
    return path


#: XLA options of the programs of runs and sweeps (and of the benchmarks' Model.run):
#: no YNNPACK library fusions. XLA:CPU's default hands the energy books' reductions
#: (sum f_d . v over the particles) to YNNPACK, whose fused call took 3-8x as long as
#: XLA's own loop: 2.6 of the 5.2 ms of XLA work in a step of the bonded benchmark
#: block at N = 1e5 (the kernels' 36-44 ms beside it), 140-390 against 45 us at 1e4.
COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


# ------------------------------------------------------------ stored programs
#
# The persistent compilation cache saves XLA's compile, but a later process still
# traces the chunk program to a jaxpr and lowers it to StableHLO to find it there,
# which for a run's chunk is most of a warm run's compile phase (demo: about 1 s). A
# stored program is that lowered module itself (jax.export's serialized form), kept
# under a key of everything the tracing read, so that a second process running the
# same scene calls it without tracing: deserialize, then compile (the persistent
# cache's hit) and run.

def programs_dir() -> Path | None:
    """The folder of the stored programs, ``$JAXDEM_CACHE_DIR/programs`` (default
    ``~/.cache/jaxdem/programs``), while the compilation cache is on in this process
    (:func:`use_compilation_cache`); else None."""
    return None if _path is None else cache_dir().parent / "programs"


def _digest(obj, h) -> None:
    """Feed ``obj`` (dataclasses, dicts, sequences, arrays, scalars, functions) to the
    hash ``h``, its types and order included. Numbers are taken by value, whatever holds
    them: a tuple, a list or an array of the same numbers (and a NumPy scalar and a
    Python number) give the same digest, so that a scene read back from a result file
    has the key of the scene it was written from."""
    import dataclasses

    import numpy as np
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, (list, tuple, np.ndarray)) or (hasattr(obj, "__array__") and not isinstance(obj, (str, bytes))):
        try:
            a = np.asarray(obj)
        except ValueError:   # ragged: a sequence
            a = None
        if a is not None and a.dtype.kind in "biuf" and (a.size or isinstance(obj, np.ndarray)):
            a = a.astype({"b": np.bool_, "i": np.int64, "u": np.int64, "f": np.float64}[a.dtype.kind])
            h.update(f"array{a.shape}{a.dtype.str}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
            return
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__qualname__.encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _digest(getattr(obj, f.name), h)
    elif isinstance(obj, dict):
        h.update(b"dict")
        for k in sorted(obj, key=str):
            h.update(str(k).encode())
            _digest(obj[k], h)
    elif isinstance(obj, (list, tuple)):
        h.update(f"seq{len(obj)}".encode())
        for v in obj:
            _digest(v, h)
    elif callable(obj):
        h.update(f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".encode())
    else:
        h.update(f"{type(obj).__qualname__}:{obj!r}".encode())


_source_digest: bytes | None = None


def _sources() -> bytes:
    """A digest of jaxdem's own files (the code that traces a program) and of the
    versions and settings JAX lowers it with."""
    global _source_digest
    if _source_digest is None:
        import hashlib

        import jax
        import jaxlib
        root = Path(__file__).parent
        h = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
        for f in sorted(root.rglob("*")):
            if f.suffix in (".py", ".cc", ".h", ".toml") and "__pycache__" not in f.parts:
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
        _source_digest = h.digest()
    return _source_digest


def model_key(model, *extra, scene=None, skip=()) -> bytes:
    """A digest of what a program of ``model`` is traced from: its scene, its arrays
    (those read from files included), the terms the build chose, its time step and
    ``extra`` (the program's own static arguments). A program that takes some of these
    as arguments (a sweep's members' parameters) gives ``scene`` without them and the
    arrays to ``skip``."""
    import hashlib
    if scene is None and not skip:   # a run's programs share the model's digest
        if model not in _model_digests:
            _model_digests[model] = _model_digest(model, model.scene, ())
        base = _model_digests[model]
    else:
        base = _model_digest(model, scene, skip)
    h = hashlib.sha256(base)
    _digest(extra, h)
    return h.digest()


_model_digests: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _model_digest(model, scene, skip) -> bytes:
    import hashlib
    h = hashlib.sha256()
    arrays = {k: v for k, v in model.a.items() if k not in skip}
    _digest((scene, arrays, model.features, model.dt, model.terms, model.stress_terms, model.native), h)
    return h.digest()


def _is_nbrs(x) -> bool:
    from .jaxmd import partition
    return isinstance(x, partition.NeighborList)


def _plain(tree):
    """``tree`` (a program's result) with every :class:`jaxdem.state.State` as a dict of
    its fields and its neighbour list as a list of arrays: a structure that pickles
    (a neighbour list's own holds functions)."""
    import dataclasses

    import jax

    from .state import State
    if isinstance(tree, State):
        fields = {f.name: getattr(tree, f.name) for f in dataclasses.fields(tree) if f.name != "nbrs"}
        return {"__state__": fields, "__nbrs__": None if tree.nbrs is None else jax.tree.leaves(tree.nbrs)}
    if isinstance(tree, tuple):
        return tuple(_plain(t) for t in tree)
    return tree


def _unplain(tree, nbrs_tree):
    """The inverse of :func:`_plain`, the neighbour list of the structure ``nbrs_tree``."""
    import jax

    from .state import State
    if isinstance(tree, dict) and "__state__" in tree:
        nb = tree["__nbrs__"]
        return State(**tree["__state__"], nbrs=None if nb is None else jax.tree.unflatten(nbrs_tree, nb))
    if isinstance(tree, tuple):
        return tuple(_unplain(t, nbrs_tree) for t in tree)
    return tree


class StoredProgram:
    """``fn`` jitted, its lowered module kept on disk under :func:`programs_dir` while
    the compilation cache is on, for calls on concrete arrays; with the cache off, or
    called inside a trace, plainly ``jax.jit(fn)``. Both run the same module, so a
    program read back gives the results of the one traced, bit for bit.

    ``fn`` returns arrays in dicts, lists and tuples, and states
    (:class:`jaxdem.state.State`) whose neighbour list has the structure of the one
    among the arguments. ``key`` (bytes, or a function giving them, called at the first
    stored call) is a digest of what the tracing reads besides the arguments' shapes and
    types (:func:`model_key`): a program is stored under it and them, with the kernel
    libraries it calls."""

    def __init__(self, fn, key):
        import jax
        self.fn, self.key = fn, key
        self.name = fn.__name__
        self._jit = jax.jit(fn, compiler_options=COMPILER_OPTIONS)
        self._nested = jax.jit(fn)   # inside a trace (compiler options are for top-level programs)
        self._programs: dict = {}

    def __call__(self, *args):
        import jax
        folder = programs_dir()
        leaves, tdef = jax.tree.flatten(args)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._nested(*args)
        if folder is None or jax.process_count() > 1:   # (several processes: each lowers a part)
            return self._jit(*args)
        avals = tuple((a.shape, a.dtype, a.weak_type) for a in map(jax.typeof, leaves))
        if (tdef, avals) not in self._programs:   # the file's key, once per argument structure
            sig = self._signature(leaves, tdef)
            self._programs[tdef, avals] = self._read(folder / sig) or self._export(folder / sig, leaves, tdef, args)
        call, out_tree = self._programs[tdef, avals]
        if call is None:   # could not be exported: traced and compiled as usual
            return self._jit(*args)
        return _unplain(jax.tree.unflatten(out_tree, call(*leaves)), self._nbrs_tree(args))

    def lower(self, *args):
        """``jax.jit(fn).lower(*args)``: the program as it is traced (and stored)."""
        return self._jit.lower(*args)

    @staticmethod
    def _nbrs_tree(args):
        import jax
        nbrs = [x for x in jax.tree.leaves(args, is_leaf=_is_nbrs) if _is_nbrs(x)]
        return jax.tree.structure(nbrs[0]) if nbrs else None

    def _signature(self, leaves, tdef) -> str:
        import hashlib
        import re

        import jax
        if callable(self.key):
            self.key = self.key()
        h = hashlib.sha256(_sources() + self.key + self.name.encode())
        h.update(str(jax.config.jax_enable_x64).encode() + jax.default_backend().encode())
        h.update(str(len(jax.devices())).encode())
        h.update(re.sub(r"0x[0-9a-f]+", "", str(tdef)).encode())   # no object addresses
        for x in leaves:
            a = jax.typeof(x)
            h.update(f"{a.dtype}{a.shape}{getattr(a, 'weak_type', False)}".encode())
        return f"{self.name}-{h.hexdigest()[:32]}.bin"

    def _callable(self, exported):
        import jax

        def run(*leaves):
            return exported.call(*leaves)
        run.__name__ = run.__qualname__ = f"stored_{self.name}"   # as jax.monitoring's events name it
        return jax.jit(run, compiler_options=COMPILER_OPTIONS)

    def _read(self, path: Path):
        import pickle

        import jax.export
        try:
            stored = pickle.loads(path.read_bytes())
            from . import native
            native.load(stored["libraries"])
            return self._callable(jax.export.deserialize(bytearray(stored["program"]))), stored["tree"]
        except FileNotFoundError:
            return None
        except Exception as e:   # unreadable or from another build: made again
            warnings.warn(f"jaxdem: stored program {path.name} not used ({type(e).__name__}: {e})",
                          RuntimeWarning)
            return None

    def _export(self, path: Path, leaves, tdef, args):
        import pickle

        import jax
        import jax.export

        from . import native
        box, nbrs_tree = {}, self._nbrs_tree(args)

        def flat(*lv):
            out = self.fn(*jax.tree.unflatten(tdef, lv))
            nbrs = [x for x in jax.tree.leaves(out, is_leaf=_is_nbrs) if _is_nbrs(x)]
            if any(jax.tree.structure(nb) != nbrs_tree for nb in nbrs):
                raise ValueError("a neighbour list of another structure than the argument's")
            out, box["tree"] = jax.tree.flatten(_plain(out))
            return out
        flat.__name__ = self.name
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in native.ffi_targets()]
        # the arguments' shapes and types alone: host or device arrays, committed or not,
        # lower to the same module (which the persistent cache then finds)
        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in map(jax.typeof, leaves)]
        try:
            exported = jax.export.export(jax.jit(flat), disabled_checks=checks)(*specs)
            blob = pickle.dumps({"program": bytes(exported.serialize()), "tree": box["tree"],
                                 "libraries": native.loaded()})
        except Exception as e:   # e.g. a custom call of one's own: not stored
            warnings.warn(f"jaxdem: {self.name} not stored ({type(e).__name__}: {e})", RuntimeWarning)
            return None, None
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(blob)
            os.replace(tmp, path)   # atomic: another process may write the same program
        except OSError as e:   # the run goes on with the program in memory
            warnings.warn(f"jaxdem: {self.name} not stored ({path.parent}: {e.strerror or e})", RuntimeWarning)
            tmp.unlink(missing_ok=True)
        return self._callable(exported), box["tree"]
