"""Fused CPU pair kernels (XLA FFI custom calls).

XLA on the CPU runs a pair force as three passes over the pair list (gather the two
particles, evaluate the law, scatter-add to both), each with its (P, 3) temporaries;
that is most of the gap to LAMMPS (docs/performance.md). ``kernels.cc`` (the default
laws) and ``extras.cc`` (the optional granular terms of :mod:`jaxdem.granular`) do
the same work in one loop per list, with the laws they share in ``law.h``. Each
source is compiled on its own with the system C++ compiler, into one library per
float type (``-DJAXDEM_PRECISION``), when a run first needs it: the default laws of
the run's precision when a model is built (:func:`available`), the granular terms
and the other precision at their first call. Cached under ``$JAXDEM_CACHE_DIR`` or
``~/.cache/jaxdem``, keyed by the source, the headers, the compiler and its flags;
called from inside the compiled step through ``jax.ffi.ffi_call``.

Each kernel is the body of a kernel term of :mod:`jaxdem.terms`, whose derivatives
are those of the pure-JAX term beside it (:func:`jaxdem.terms.with_derivatives_of`):
``jvp``/``grad`` go through the very function the JAX path runs, and ``vmap`` calls
the kernel once per batch member. The kernels are used only on the CPU backend
(:func:`available`; the choice is :func:`jaxdem.build.build`'s), and the pure-JAX
terms where no compiler is found or ``JAXDEM_NATIVE=0``; tests compare the two.

Threads: every kernel but ``Gone`` (contacts, bonds, boundaries, the list build,
the granular contacts and boundaries) splits its work into
:func:`threads` parts (``JAXDEM_THREADS``, default the CPUs the process may use;
:func:`set_threads`) and runs them on XLA's own intra-op thread pool, the pair passes
with a private halo per part summed in part order (``parallel.h``): results are
deterministic for a given thread count and equal to the one-thread results to
round-off. Below a few thousand items a kernel stays on one thread.
"""
from __future__ import annotations

import contextlib
import ctypes
import enum
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp


#: the kernels of each source (a library of its own per float type): kernels.cc the
#: default laws and the contact list, extras.cc the granular terms (jaxdem.granular).
#: Each library holds the thread count of its kernels (:func:`set_threads` sets all).
LIBRARIES = {"kernels": ("Contacts", "Bonds", "Walls", "Pairs", "Gone"),
             "extras": ("GranularContacts", "GranularWalls")}
# the sources and the headers they include (hashed into every library's cache key):
# law.h the laws both use, parallel.h the threads, bindings.h the build split and FFI shorthands
SOURCES = tuple(Path(__file__).with_name(f"{name}.cc") for name in LIBRARIES)
HEADERS = tuple(sorted(Path(__file__).parent.glob("*.h")))
#: the objects a source is compiled as, in parallel (the JAXDEM_PART of bindings.h)
PARTS = 2
# -fno-math-errno, -fno-trapping-math: sqrt inline, and selects if-converted so the
# branch-free loops vectorise (gcc keeps a possibly trapping operation under its
# condition otherwise)
FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fopenmp-simd", "-std=c++17", "-shared", "-fPIC"]


class ContactFlag(enum.IntFlag):
    """The bits of the contact kernel's ``flags`` (``contact_flag`` in kernels.cc)."""
    DAMPING = 1     # the pair dashpot of Eq. 10
    FRICTION = 2    # the tangential force of Eq. 5
    EXCLUSIVE = 4   # an intact bond masks its slot of the contact list


class BondFlag(enum.IntFlag):
    """The bits of the bond kernel's ``flags`` (``bond_flag`` in kernels.cc). DAMPING
    has the value of ContactFlag.DAMPING: callers build either set from ``DAMPING``."""
    DAMPING = 1     # the bond dashpot
    FRACTURE = 2    # the fracture test (bonds.break_bonds) first
    HAS_D0 = 4      # x0 is the reference: d0 = x0_i - x0_j, no x0 gathered (:func:`bonds`' gather)


class WallFlag(enum.IntFlag):
    """The bits of the walls kernel's per-boundary flags (``wall_flag`` in kernels.cc)."""
    DAMPING = 1     # the dashpot of Eq. 10 against the boundary
    FRICTION = 2    # the tangential force of Eq. 5
    BOX = 4         # a box (else a plane)


class GranularFlag(enum.IntFlag):
    """The bits of the granular kernels' flags (``granular_flag`` in extras.cc): the
    contact kernel's ``flags`` and the walls kernel's per-boundary ints."""
    DAMPING = 1     # the dashpot of Eq. 10
    FRICTION = 2    # friction: Eq. 5, or with HISTORY the tangential spring
    EXCLUSIVE = 4   # an intact bond masks its slot of the contact list
    HISTORY = 8     # the tangential spring with history (run.tangential = "history")
    ROTATIONS = 16  # spins: the slip of the contact points and the torques
    ROLLING = 32    # the rolling spring (rolling resistance)
    BOX = 64        # the boundary is a box (else a plane)


# the names callers (jaxdem.model) combine into the contact and bond kernels' flags:
# DAMPING serves both, as BondFlag.DAMPING == ContactFlag.DAMPING (tests/test_native_flags.py)
DAMPING, FRICTION, EXCLUSIVE = ContactFlag.DAMPING, ContactFlag.FRICTION, ContactFlag.EXCLUSIVE
FRACTURE = BondFlag.FRACTURE   # the bond kernel makes the fracture test first
_SOURCE_OF = {name: source for source, names in LIBRARIES.items() for name in names}


def _cache_dir() -> Path:
    return Path(os.environ.get("JAXDEM_CACHE_DIR") or Path.home() / ".cache" / "jaxdem")


def _cpu_tag() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags")):
                    return line
    except OSError:
        pass
    return platform.processor()


def _compile(source: str, tag: str) -> Path:
    """The library of ``source`` (a key of :data:`LIBRARIES`) for the float type
    ``tag`` ("F32", "F64"), built unless the cache holds it."""
    return compile_source(Path(__file__).with_name(f"{source}.cc"), tag)


def compile_source(cc: str | Path, tag: str) -> Path:
    """The shared library of the C++ source ``cc`` for the float type ``tag`` ("F32",
    "F64"; ``JAXDEM_PRECISION`` 32 or 64), built as jaxdem's own kernels are (the flags
    :data:`FLAGS`, two objects at once, ``JAXDEM_PART`` 0 and 1; ``jaxdem/native`` on
    the include path, so a source may include ``bindings.h``, ``law.h`` and
    ``parallel.h``) and cached by the hash of the source, the headers, the compiler,
    the flags, jax's version and the CPU (docs/architecture.md, "Adding a kernel")."""
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if cxx is None:
        raise RuntimeError("no C++ compiler (g++, c++, clang++ or $CXX) found")
    cc = Path(cc)
    flags = [*FLAGS, f"-DJAXDEM_PRECISION={tag[1:]}"]
    src = b"".join(f.name.encode() + b"\0" + f.read_bytes() for f in (cc, *HEADERS))
    key = hashlib.sha256(src + " ".join([cxx, *flags, jax.__version__, _cpu_tag()]).encode()).hexdigest()[:16]
    out = _cache_dir() / f"jaxdem_kernels_{cc.stem}_{tag}_{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    # the two parts of the source's handlers (JAXDEM_PART, bindings.h) compiled at once, as
    # two objects, then linked: the build takes about half the time on two cores
    objs = [f"{tmp}.{part}.o" for part in range(PARTS)]
    try:
        include = ["-I", str(Path(__file__).parent), "-I", jax.ffi.include_dir()]   # (headers hashed above)
        jobs = [subprocess.Popen([cxx, *flags, f"-DJAXDEM_PART={part}", "-w", *include,
                                  "-c", str(cc), "-o", obj], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True) for part, obj in enumerate(objs)]
        errors = [job.communicate()[1] for job in jobs]
        for job, err in zip(jobs, errors):
            if job.returncode != 0:
                raise RuntimeError(f"compiling {cc.name} ({tag}) failed:\n{err[-2000:]}")
        res = subprocess.run([cxx, *flags, *objs, "-o", tmp], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"linking {cc.name} ({tag}) failed:\n{res.stderr[-2000:]}")
        os.replace(tmp, out)   # atomic: parallel test workers may compile at once
    finally:
        for f in (*objs, tmp):
            with contextlib.suppress(OSError):
                os.unlink(f)
    return out


#: the float types' tags of the libraries (:func:`_tag`)
TAGS = ("F32", "F64")


def _target(name: str, tag: str) -> str:
    """The custom-call target of kernel ``name`` for the float type ``tag``."""
    return f"jaxdem_{name}_{tag}"


def ffi_targets() -> list[str]:
    """The names of every custom-call target the library's kernels register."""
    return [_target(name, tag) for names in LIBRARIES.values() for name in names for tag in TAGS]


def loaded() -> list[tuple[str, str]]:
    """(source, tag) of every kernel library loaded and registered in this process."""
    return sorted(_loaded)


def load(libraries) -> None:
    """Load and register the libraries ``libraries`` ((source, tag) pairs, as
    :func:`loaded` gives them): what a program made in another process calls."""
    _load()
    for source, tag in libraries:
        _library(source, tag)


@functools.cache
def _library(source: str, tag: str):
    """Compile (once), load and register the library of ``source`` for ``tag``."""
    lib = ctypes.cdll.LoadLibrary(str(_compile(source, tag)))
    for name in LIBRARIES[source]:
        jax.ffi.register_ffi_target(_target(name, tag), jax.ffi.pycapsule(getattr(lib, f"Jaxdem{name}{tag}")),
                                    platform="cpu")
    # the thread count, which each library holds for its own kernels
    lib.JaxdemSetThreads.argtypes = [ctypes.c_int32]
    lib.JaxdemThreads.restype = ctypes.c_int32
    lib.JaxdemPartsFor.argtypes = [ctypes.c_int64]
    lib.JaxdemPartsFor.restype = ctypes.c_int32
    lib.JaxdemSetThreads(threads())
    _lib.append(lib)
    _loaded.add((source, tag))
    return lib


def _run_tag() -> str:
    """The float type of the present precision (float64 where x64 is on)."""
    return _tag(jax.dtypes.canonicalize_dtype(jnp.float64))


@functools.cache
def _load() -> str | None:
    """Compile (once) and register the default laws' kernels of the present precision
    (the others follow at their first call); None when they cannot be used (the
    reason is warned once)."""
    if os.environ.get("JAXDEM_NATIVE", "1") == "0":
        return None
    threads()   # first: a bad $JAXDEM_THREADS is an error, not a fallback
    try:
        _library("kernels", _run_tag())
    except Exception as exc:   # no compiler, no headers: the pure-JAX path still works
        warnings.warn(f"jaxdem native CPU kernels unavailable, using pure JAX ({exc})", RuntimeWarning)
        return None
    return "ok"


_loaded: set = set()     # (source, tag) of the libraries loaded
_lib: list = []          # the loaded libraries (kernels.cc first), each holding its kernels' thread count
_threads: list[int] = []  # set_threads's count (none: default_threads())


def default_threads() -> int:
    """``$JAXDEM_THREADS`` (an integer >= 1), else the CPUs this process may run on
    (``os.sched_getaffinity``: a process held to fewer CPUs uses fewer threads)."""
    env = os.environ.get("JAXDEM_THREADS", "").strip()
    if env:
        try:
            value = int(env)
        except ValueError:
            value = 0
        if value < 1:
            from ..errors import SceneError
            raise SceneError("JAXDEM_THREADS", env, "an integer >= 1 (the threads of the fused CPU kernels)")
        return value
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads() -> int:
    """The number of parts the fused kernels split their work into: :func:`set_threads`'s
    count, else :func:`default_threads`."""
    return _threads[-1] if _threads else default_threads()


def set_threads(n: int | None) -> int:
    """Split the fused kernels' work into ``n`` parts from the next kernel call on (no
    recompilation: the count is read by the kernels when they run); None: back to
    :func:`default_threads`. More parts than cores is correct, only slower. Returns the
    count now in force."""
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            from ..errors import SceneError
            raise SceneError("threads", n, "an integer >= 1 (the threads of the fused CPU kernels)")
        _threads[:] = [int(n)]
    else:
        _threads.clear()
    count = threads()
    for lib in _lib:
        lib.JaxdemSetThreads(count)
    return count


@contextlib.contextmanager
def using_threads(n: int | None):
    """:func:`set_threads` ``n`` inside the block, the count before it restored after."""
    before = list(_threads)
    try:
        yield set_threads(n)
    finally:
        _threads[:] = before
        for lib in _lib:
            lib.JaxdemSetThreads(threads())


def parts(work: int) -> int:
    """The number of parts a kernel splits ``work`` items into at the present count (at
    most :func:`threads`, each part at least ``kMinPart`` items of parallel.h): the
    items are pairs (contacts), bonds, particles x boundaries / 8 (walls) and 4 x
    particles (the list build). 1 where the kernels are not loaded."""
    return int(_lib[0].JaxdemPartsFor(int(work))) if _load() is not None else 1


def available() -> bool:
    """Whether the fused kernels can be used here (CPU backend, compiled, not disabled)."""
    return jax.default_backend() == "cpu" and _load() is not None


def _tag(dtype) -> str:
    return TAGS[1] if jnp.dtype(dtype) == jnp.float64 else TAGS[0]


def _call(name, outs, *args, **attrs):
    _load()
    # the float type of the first argument (a kernel of flags alone: the run's)
    tag = _tag(args[0].dtype) if jnp.issubdtype(args[0].dtype, jnp.floating) else _run_tag()
    _library(_SOURCE_OF[name], tag)
    attrs = {k: np.int64(int(v)) for k, v in attrs.items()}   # IntFlag members as plain ints
    return jax.ffi.ffi_call(_target(name, tag), outs, vmap_method="sequential")(*args, **attrs)


@contextlib.contextmanager
def scopes(**terms):
    """Named scopes for the terms a kernel call computes (those set True), so that the
    lowered program shows which terms a step carries, as the pure-JAX path does."""
    with contextlib.ExitStack() as stack:
        for name, on in terms.items():
            if on:
                stack.enter_context(jax.named_scope(name))
        yield


# ----------------------------------------------------------------- contacts
def contacts(flags, x0, u, v, idx, radius, mass, material, tables, slot, intact, virial=False):
    """Granular contacts over a contact list (:func:`jaxdem.terms.contacts`, fused):
    (force (N, 3), its dissipative part (N, 3), elastic energy). ``flags`` is a
    :class:`ContactFlag` set; ``tables`` (6, nm^2) holds the pair-type coefficients
    (jaxdem.derive.CONTACT_TABLE: E', contact area factor, alpha, lambda_d, zeta_t,
    mu_d); with ``EXCLUSIVE`` a slot whose bond (``slot``, -1 none) is intact is
    skipped. With ``virial`` a fourth result, the virial -sum_j f_ij (x) r_ij / 2 of each
    particle (N, 3, 3) (:func:`jaxdem.terms._virial`), else None. No derivative rule of
    its own: :func:`jaxdem.terms.contacts_kernel` gives it the JAX term's."""
    n, dt = radius.shape[0], x0.dtype
    outs = (jax.ShapeDtypeStruct((n, 3), dt), jax.ShapeDtypeStruct((n, 3), dt),
            jax.ShapeDtypeStruct((1,), dt), _virial_room(n, virial, dt))
    F, Fd, e, W = _call("Contacts", outs, x0, u, v, idx.astype(jnp.int32), radius, mass,
                        material.astype(jnp.int32), tables, slot.astype(jnp.int32),
                        intact.astype(bool), flags=flags)
    return F, Fd, e[0], (W.reshape(n, 3, 3) if virial else None)


def _virial_room(n: int, virial: bool, dtype):
    """The virial result of a kernel: (N, 9), or (0,) where none is wanted (the kernel
    sums it only when it has the room)."""
    return jax.ShapeDtypeStruct((n, 9) if virial else (0,), dtype)


# -------------------------------------------------------------------- bonds
def bonds(flags, x0, u, v, i, j, r_e, rbar, ae, alpha, c, w, eps_c, kd, d0, gather=False):
    """Bonds with the sharp criterion (:func:`jaxdem.terms.bonds`, fused; ``flags`` a
    :class:`BondFlag` set): with ``FRACTURE`` a bond intact before (``w``, bool) stays
    intact while its strain is below ``eps_c`` (:func:`jaxdem.bonds.break_bonds`); the
    intact ones act. Returns (force (N, 3), dissipative part (N, 3), energy of the
    intact bonds, status after the test (bool), number of bonds the test broke).
    ``kd`` (c sqrt(ae / r_e), the dashpot coefficient) and ``d0`` (3, nb), the
    reference bond vectors X_i - X_j (r_e = |d0|) of the strain without cancellation
    (:func:`jaxdem.contacts.bond_geometry`), are what the kernel takes precomputed.
    ``gather`` False: x0 is the reference configuration (d0 = x0_i - x0_j; no x0 is
    gathered); True: x0 is any positions, gathered, the displacement from the reference
    (x0_i - x0_j - d0) + (u_i - u_j)."""
    n, dt = x0.shape[0], x0.dtype
    if 3 * n >= 2**31:
        raise ValueError(f"bonds: {n} particles; the kernel's 32-bit offsets need 3 N < 2^31")
    outs = (jax.ShapeDtypeStruct((n, 8), dt), jax.ShapeDtypeStruct((1,), dt),
            jax.ShapeDtypeStruct(i.shape, jnp.bool_), jax.ShapeDtypeStruct((1,), jnp.int32))
    if d0.shape != (3,) + i.shape:
        raise ValueError(f"bonds: d0 has shape {d0.shape}, expected (3, {i.shape[0]})")
    has_d0 = BondFlag(0) if gather else BondFlag.HAS_D0
    G, e, on, broken = _call("Bonds", outs, x0, u, v, i.astype(jnp.int32), j.astype(jnp.int32),
                             r_e, rbar, ae, alpha, w.astype(bool), eps_c, kd, d0,
                             flags=BondFlag(flags) | has_d0)
    return G[:, 0:3], G[:, 4:7], e[0], on, broken[0]   # rows (F, 0, F_d, 0)


# -------------------------------------------------------------- boundaries
def wall_flags(cfg) -> np.ndarray:
    """The walls kernel's per-boundary :class:`WallFlag` ints ((B,) int32) of ``cfg``
    ((kind, dashpot, friction) per boundary)."""
    return np.array([(WallFlag.DAMPING if damp else 0) | (WallFlag.FRICTION if fric else 0)
                     | (WallFlag.BOX if kind == "box" else 0) for kind, damp, fric in cfg], np.int32)


def walls(cfg, x0, u, v, radius, mass, material, mp, wp, virial=False):
    """Every rigid boundary of ``cfg`` ((kind, dashpot, friction) per boundary;
    :func:`jaxdem.terms.walls`, fused): (force (N, 3), dissipative part (N, 3),
    reactions (B, 3), (elastic energy, sum f . V_b, sum f_d . V_b)). ``mp`` (5, nm)
    holds E', contact area factor, alpha, damping and viscosity ratios per material;
    ``wp`` (B, 16) origin, shift, shape (unit normal or half size), velocity, E,
    damping, viscosity, friction per boundary. With ``virial`` a fifth result, the
    virial -sum_walls f_iw (x) r_iw of each particle (N, 3, 3), else None."""
    n, dt = x0.shape[0], x0.dtype
    wf = wall_flags(cfg)
    outs = (jax.ShapeDtypeStruct((n, 3), dt), jax.ShapeDtypeStruct((n, 3), dt),
            jax.ShapeDtypeStruct((len(cfg), 3), dt), jax.ShapeDtypeStruct((3,), dt),
            _virial_room(n, virial, dt))
    *out, W = _call("Walls", outs, x0, u, v, radius, mass, material.astype(jnp.int32), mp, wp,
                    jnp.asarray(wf))
    return (*out, W.reshape(n, 3, 3) if virial else None)


# ------------------------------------------------------- granular terms
def _opt(a, dtype):
    """An optional array argument: ``a``, or an empty one that the kernel does not read."""
    return jnp.zeros((0,), dtype) if a is None else a


def granular_contacts(flags, x0, u, v, omega, idx, radius, mass, material, tables, slot, intact,
                      s_t, s_r, dt):
    """Granular contacts with the optional terms of :mod:`jaxdem.granular`
    (:func:`jaxdem.terms.contacts_granular`, fused; ``flags`` a :class:`GranularFlag`
    set): (force (N, 3), its dissipative part (N, 3), torque (N, 3) or None without
    ROTATIONS, elastic energy of the normal law, the springs' stored energy, the
    tangential springs (capacity, 3) after the step or None without HISTORY and
    FRICTION, the rolling springs or None without ROLLING). ``tables`` (9, nm^2): the
    rows of jaxdem.derive.CONTACT_TABLE, then k_t / k_n, k_r / k_n and mu_r (zeros
    where unused); ``omega``, ``s_t``, ``s_r``: the spins and the springs of the last
    step (None where unused); ``dt`` the step [s]. No derivative rule of its own:
    :func:`jaxdem.terms.contacts_granular_kernel` gives it the JAX term's."""
    flags = GranularFlag(flags)
    n, cap, dt_ = radius.shape[0], idx.shape[1], x0.dtype
    hist = GranularFlag.HISTORY in flags and GranularFlag.FRICTION in flags
    rot, roll = GranularFlag.ROTATIONS in flags, GranularFlag.ROLLING in flags
    room = lambda on, *shape: jax.ShapeDtypeStruct(shape if on else (0,), dt_)
    outs = (room(True, n, 3), room(True, n, 3), room(rot, n, 3), room(True, 2), room(hist, cap, 3),
            room(roll, cap, 3))
    F, Fd, T, e, st, sr = _call("GranularContacts", outs, x0, u, v, _opt(omega, dt_), idx.astype(jnp.int32),
                                radius, mass, material.astype(jnp.int32), tables, slot.astype(jnp.int32),
                                intact.astype(bool), _opt(s_t, dt_), _opt(s_r, dt_),
                                jnp.reshape(jnp.asarray(dt, dt_), (1,)), flags=flags)
    return F, Fd, T if rot else None, e[0], e[1], st if hist else None, sr if roll else None


def granular_walls(wf, x0, u, v, omega, radius, mass, material, mp, wp, s_t, s_r, dt):
    """Every rigid boundary with the optional terms of :mod:`jaxdem.granular`
    (:func:`jaxdem.terms.walls`, fused): (force (N, 3), dissipative part (N, 3), torque
    (N, 3) or None, reactions (B, 3), (elastic energy, sum f . V_b, sum f_d . V_b, the
    springs' energy), tangential springs (B, N, 3) or None, rolling springs or None).
    ``wf`` (B,) the :class:`GranularFlag` ints of each boundary (the tangential springs
    are carried when any has HISTORY, the rolling ones when any has ROLLING); ``mp``
    (8, nm) E', contact area factor, alpha, damping and viscosity ratios, k_t / k_n,
    k_r / k_n and mu_r per material; ``wp`` (B, 16) as :func:`walls`'."""
    wf = np.asarray(wf, np.int32)
    n, B, dt_ = x0.shape[0], len(wf), x0.dtype
    anyf = lambda bit: bool(np.any(wf & int(bit)))
    hist, rot, roll = anyf(GranularFlag.HISTORY), anyf(GranularFlag.ROTATIONS), anyf(GranularFlag.ROLLING)
    room = lambda on, *shape: jax.ShapeDtypeStruct(shape if on else (0,), dt_)
    outs = (room(True, n, 3), room(True, n, 3), room(rot, n, 3), room(True, B, 3), room(True, 4),
            room(hist, B, n, 3), room(roll, B, n, 3))
    F, Fd, T, react, sc, st, sr = _call("GranularWalls", outs, x0, u, v, _opt(omega, dt_), radius, mass,
                                        material.astype(jnp.int32), mp, wp, jnp.asarray(wf),
                                        _opt(s_t, dt_), _opt(s_r, dt_), jnp.reshape(jnp.asarray(dt, dt_), (1,)))
    return F, Fd, T if rot else None, react, sc, st if hist else None, sr if roll else None


def gone(before, after, room: int):
    """The bonds that broke in a step (``before & ~after``): the first ``room`` of their
    indices in order, padded with 0 ((room,) int32), and how many broke (more than
    ``room``: the list holds the first ones). What :func:`jaxdem.fracture.released`
    books in a step where bonds break, instead of a pass over every bond."""
    outs = (jax.ShapeDtypeStruct((int(room),), jnp.int32), jax.ShapeDtypeStruct((1,), jnp.int32))
    idx, count = _call("Gone", outs, jnp.asarray(before, bool), jnp.asarray(after, bool))
    return idx, count[0]


# ------------------------------------------------------------ contact list
def pairs(x, cutoff, capacity: int):
    """Every pair i < j with |x_i - x_j| < ``cutoff``, sorted by (i, j) and padded with
    N to ``capacity`` slots ((2, capacity) int32), and the number of pairs found (more
    than ``capacity``: the list overflowed and holds the first ones). The kernel of
    :meth:`jaxdem.neighbors.ContactList.update`'s rebuild: the same list as jax-md's
    cell list in canonical order. Integer output, no derivative (``x`` is taken
    through ``stop_gradient``)."""
    x = jax.lax.stop_gradient(x)
    outs = (jax.ShapeDtypeStruct((2, int(capacity)), jnp.int32), jax.ShapeDtypeStruct((1,), jnp.int32))
    idx, count = _call("Pairs", outs, x, jnp.asarray([cutoff], x.dtype))
    return idx, count[0]
