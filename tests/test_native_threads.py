"""The fused CPU kernels split over threads (jaxdem/native/parallel.h) against the same
kernels on one thread.

Reference: the one-thread kernel (one part: the serial loops), itself checked against
the pure-JAX terms in tests/test_native.py. Split into parts, a kernel sums the same
per-pair terms regrouped: each part's own rows first, then the other parts' halos in
part order; the energies and reactions as per-part sums in double, added in part
order. So a threaded result differs from the one-thread result by the rounding of a
regrouped sum, a few ulps of the largest term: 1e-12 of the largest value of an output
(float64) leaves room for that (observed below 5e-15). Integer outputs (bond status,
bonds broken, the contact list) are equal exactly. For a given thread count the
partition and the order of every sum are fixed, so two calls agree bitwise. 2 and 3
threads are checked (3 is more than this 2-core machine has: the parts then queue on
the threads there are, which must still be right). Each input is large enough to be
split into that many parts (``NV.parts``); smaller ones stay on one thread.
"""
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import native as NV
from jaxdem.errors import SceneError

THREADS = (2, 3)
#: of the largest value of an output: a regrouped float64 sum (see the module docstring)
TOL = 1e-12


def test_thread_count_switch(monkeypatch):
    """JAXDEM_THREADS sets the default count; without it the CPUs the process may use;
    a bad value is a SceneError naming it; set_threads validates its argument and
    using_threads restores the count before it."""
    monkeypatch.setenv("JAXDEM_THREADS", "3")
    assert NV.default_threads() == 3
    monkeypatch.delenv("JAXDEM_THREADS")
    assert NV.default_threads() == len(__import__("os").sched_getaffinity(0))
    for bad in ("0", "-2", "two", "1.5"):
        monkeypatch.setenv("JAXDEM_THREADS", bad)
        with pytest.raises(SceneError, match="JAXDEM_THREADS"):
            NV.default_threads()
    monkeypatch.delenv("JAXDEM_THREADS")
    before = NV.threads()
    with NV.using_threads(5):
        assert NV.threads() == 5
        with NV.using_threads(1):
            assert NV.threads() == 1
        assert NV.threads() == 5
    assert NV.threads() == before
    for bad in (0, -1, 2.0, True, "2"):
        with pytest.raises(SceneError, match="threads"):
            NV.set_threads(bad)
    assert NV.threads() == before


pytestmark_native = pytest.mark.skipif(not NV.available(), reason="no C++ compiler: pure-JAX path only")


def _cloud(n=3375, spacing=1.9, seed=0):
    """A jittered lattice of n grains (R = 0.01) and its pairs closer than 3 R, sorted
    by (i, j) as the contact list is."""
    rng = np.random.default_rng(seed)
    R = 0.01
    k = int(np.ceil(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    x = g * spacing * R + rng.uniform(-0.1, 0.1, (n, 3)) * R
    pairs = cKDTree(x).query_pairs(3 * R, output_type="ndarray")
    return x, pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))], rng


def _same(a, b, tol=TOL):
    """Equal to tol of the largest |b| (integers and booleans: exactly)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    if not np.issubdtype(b.dtype, np.floating):
        np.testing.assert_array_equal(a, b)
        return
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    assert np.max(np.abs(a - b), initial=0.0) <= tol * scale, (np.max(np.abs(a - b)), scale)


def _compare(call, work, tol=TOL, exact=()):
    """``call()`` at 1 thread against 2 and 3 threads (each split into that many parts:
    ``work`` items), and twice at each count, bitwise. The outputs at the positions
    ``exact`` (of the result's leaves) must equal the one-thread ones bitwise too."""
    with NV.using_threads(1):
        one = jax.device_get(call())
    for t in THREADS:
        with NV.using_threads(t):
            assert NV.parts(work) == t, (t, work)
            got = jax.device_get(call())
            again = jax.device_get(call())
        for k, (a, b, c) in enumerate(zip(jax.tree.leaves(got), jax.tree.leaves(one), jax.tree.leaves(again))):
            _same(a, b, tol)
            if k in exact:
                np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a, c)   # the same count: the same bits
    return one


@pytestmark_native
def test_contact_kernel_threaded_equals_one_thread(x64):
    """Contacts (dashpot, Eq. 5 friction, bond-masked slots, padding, the virial) over a
    sorted list, and over the same list shuffled (the halos then span most rows)."""
    x, pairs, rng = _cloud()
    n, P = len(x), len(pairs)
    cap = P + 100
    mat = rng.integers(0, 2, n).astype(np.int32)
    R = np.where(mat == 0, 0.01, 0.0095)
    mass = 2500 * 4 / 3 * np.pi * R ** 3 * (1 + mat)
    tab = np.stack([np.array([[1e7, 2e7], [2e7, 5e7]]), np.full((2, 2), 0.6), np.full((2, 2), 0.25),
                    np.full((2, 2), 0.2), np.full((2, 2), 0.1), np.array([[0.5, 0.3], [0.3, 0.4]])])
    nb = P // 3
    slot = jnp.asarray(np.where(np.arange(cap) < nb, np.arange(cap), -1).astype(np.int32))
    intact = jnp.asarray(rng.integers(0, 2, nb).astype(bool))
    f = jnp.asarray
    args = (f(x), f(rng.normal(0, 1e-4, (n, 3))), f(rng.normal(0, 0.1, (n, 3))))
    rest = (f(R), f(mass), f(mat), f(tab.reshape(6, 4)), slot, intact)
    flags = NV.DAMPING | NV.FRICTION | NV.EXCLUSIVE
    call = jax.jit(lambda idx: NV.contacts(flags, *args, idx, *rest, virial=True))
    for order in (np.arange(P), rng.permutation(P)):
        idx = np.full((2, cap), n, np.int32)
        idx[:, :P] = pairs[order].T
        F, Fd, e, W = _compare(lambda: call(jnp.asarray(idx)), P)
        assert float(e) > 0 and np.max(np.abs(Fd)) > 1e-3 * np.max(np.abs(F))   # they touch, damp


@pytestmark_native
def test_bond_kernel_threaded_equals_one_thread(x64):
    """Bonds with the dashpot and the fracture test (some break, some in the barrier),
    x0 - x0 given and gathered."""
    x, pairs, rng = _cloud(spacing=2.0)
    n, nb = len(x), len(pairs)
    i, j = jnp.asarray(pairs[:, 0], jnp.int32), jnp.asarray(pairs[:, 1], jnp.int32)
    r_e = jnp.asarray(np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1))
    one = jnp.ones(nb)
    ae, c = 3e5 * one, 2e-3 * one
    w = jnp.asarray(rng.random(nb) < 0.9)
    u, v, x0 = (jnp.asarray(a) for a in (rng.normal(0, 2e-3, (n, 3)), rng.normal(0, 0.1, (n, 3)), x))
    d0 = jnp.transpose(x0[i] - x0[j])
    kd = c * jnp.sqrt(ae / r_e)
    flags = NV.DAMPING | NV.FRACTURE
    for gather in (False, True):
        call = jax.jit(lambda: NV.bonds(flags, x0, u, v, i, j, r_e, 0.01 * one, ae, 0.25 * one, c, w,
                                        0.05 * one, kd, d0, gather))
        F, Fd, e, on, broken = _compare(call, nb)
        assert 0 < int(broken) < nb and float(e) > 0


@pytestmark_native
def test_walls_kernel_threaded_equals_one_thread(x64):
    """Five planes (a box's floor and sides, tilted) and a moving box inside, with
    dashpot and friction and the virial, against particles filling the box."""
    x, _, rng = _cloud(n=17576)
    n = len(x)
    lo, hi = x.min(0) + 0.004, x.max(0) - 0.004   # the outer layers overlap the planes
    planes = [(lo, (0.02, 0.0, 1.0)), (lo, (1.0, 0.03, 0.0)), (hi, (-1.0, 0.0, 0.02)),
              (lo, (0.0, 1.0, -0.02)), (hi, (0.01, -1.0, 0.0))]
    centre = 0.5 * (lo + hi)
    wp = np.zeros((6, 16))
    for b, (point, normal) in enumerate(planes):
        wp[b, 0:3], wp[b, 6:9] = point, np.asarray(normal) / np.linalg.norm(normal)
    wp[5, 0:3], wp[5, 6:9] = centre, (0.05, 0.04, 0.06)
    wp[:, 9:12] = rng.normal(0, 0.2, (6, 3))
    wp[:, 12:16] = [1e8, -1.0, -1.0, 0.3]
    cfg = tuple(("plane", True, True) for _ in planes) + (("box", True, True),)
    mat = rng.integers(0, 2, n).astype(np.int32)
    R = np.where(mat == 0, 0.01, 0.009)
    mass = 2500 * 4 / 3 * np.pi * R ** 3
    mp = np.array([[1e7, 3e7], [0.6, 0.8], [0.25, 0.2], [0.2, 0.1], [0.1, 0.2]])
    f = jnp.asarray
    call = jax.jit(lambda: NV.walls(cfg, f(x), f(rng.normal(0, 1e-4, (n, 3))), f(rng.normal(0, 0.1, (n, 3))),
                                    f(R), f(mass), f(mat), f(mp), f(wp), virial=True))
    F, Fd, react, sc, W = _compare(call, n * len(cfg) // 8)
    assert np.all(np.max(np.abs(react), axis=1) > 0)   # every boundary pushes


@pytestmark_native
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_granular_kernels_threaded_equal_one_thread(precision):
    """The granular kernels (extras.cc: tangential springs with history, spins, rolling
    springs; dashpots, bond-masked slots, padding) on a packed bed of 17576 grains, the
    contacts over its sorted list (about 1.6e5 slots) and six boundaries (five planes,
    one of them with Eq. 5 friction instead of the spring, and a moving box), from
    springs of random length, some past their Coulomb cap and some within it. The
    springs of each slot and of each particle at each boundary are computed by the one
    part that owns them: equal bitwise at every count. Forces, torques, energies and
    reactions are regrouped sums: float64 to 1e-12 of the largest value (as above;
    observed 1.3e-14), float32 to 1e-5 (a regrouped float32 sum differs by a few ulps,
    6e-8 each, of its largest term; observed 5.9e-8)."""
    with jax.enable_x64(precision == "float64"):
        _granular_kernels(precision)


def _granular_kernels(precision):
    dt_ = jnp.float64 if precision == "float64" else jnp.float32
    tol = TOL if precision == "float64" else 1e-5
    G = NV.GranularFlag
    x, pairs, rng = _cloud(n=17576)
    n, P = len(x), len(pairs)
    cap = P + 100
    mat = rng.integers(0, 2, n).astype(np.int32)
    R = np.where(mat == 0, 0.01, 0.0095)
    mass = 2500 * 4 / 3 * np.pi * R ** 3 * (1 + mat)
    full = lambda a: np.broadcast_to(np.asarray(a, float), (2, 2))
    tab = np.stack([full([[1e7, 2e7], [2e7, 5e7]]), full(0.6), full(0.25), full(0.2), full(0.1),
                    full([[0.5, 0.3], [0.3, 0.4]]), full(0.3), full(0.2), full(0.05)]).reshape(9, 4)
    nb = P // 3
    slot = np.where(np.arange(cap) < nb, np.arange(cap), -1).astype(np.int32)
    intact = rng.integers(0, 2, nb).astype(bool)
    idx = np.full((2, cap), n, np.int32)
    idx[:, :P] = pairs.T
    # spring lengths 1e-5..1e-1 m: the Coulomb cap of a pair is reached near 1e-3 m
    spring = lambda *shape: rng.normal(0, 1, shape) * 10.0 ** rng.uniform(-5, -1, shape[:-1] + (1,))
    f = lambda a: jnp.asarray(a, dt_)
    x0, u, v, om = f(x), f(rng.normal(0, 1e-4, (n, 3))), f(rng.normal(0, 0.1, (n, 3))), f(rng.normal(0, 10, (n, 3)))
    rest = (f(R), f(mass), jnp.asarray(mat))
    flags = G.DAMPING | G.FRICTION | G.EXCLUSIVE | G.HISTORY | G.ROTATIONS | G.ROLLING
    contacts = jax.jit(lambda: NV.granular_contacts(flags, x0, u, v, om, jnp.asarray(idx), *rest, f(tab),
                                                    jnp.asarray(slot), jnp.asarray(intact), f(spring(cap, 3)),
                                                    f(spring(cap, 3)), 1e-5))
    F, Fd, Tq, e, es, st, sr = _compare(contacts, P, tol, exact=(5, 6))
    held = lambda s: np.any(s != 0, axis=-1)
    assert held(st).sum() > n and held(sr).sum() > n and not held(st)[P:].any()   # in touch; padding none
    assert float(e) > 0 and float(es) > 0 and np.max(np.abs(Tq)) > 0

    lo, hi = x.min(0) + 0.004, x.max(0) - 0.004   # the outer layers overlap the planes
    planes = [(lo, (0.02, 0.0, 1.0)), (lo, (1.0, 0.03, 0.0)), (hi, (-1.0, 0.0, 0.02)),
              (lo, (0.0, 1.0, -0.02)), (hi, (0.01, -1.0, 0.0))]
    B = len(planes) + 1
    wp = np.zeros((B, 16))
    for b, (point, normal) in enumerate(planes):
        wp[b, 0:3], wp[b, 6:9] = point, np.asarray(normal) / np.linalg.norm(normal)
    wp[5, 0:3], wp[5, 6:9] = 0.5 * (lo + hi), (0.05, 0.04, 0.06)
    wp[:, 9:12] = rng.normal(0, 0.2, (B, 3))
    wp[:, 12:16] = [1e8, -1.0, -1.0, 0.3]
    every = int(G.DAMPING | G.FRICTION | G.HISTORY | G.ROTATIONS | G.ROLLING)
    wf = np.array([every, int(G.DAMPING | G.FRICTION | G.ROTATIONS), every, every, every, every | int(G.BOX)],
                  np.int32)
    mp = np.array([[1e7, 3e7], [0.6, 0.8], [0.25, 0.2], [0.2, 0.1], [0.1, 0.2], [0.3, 0.25], [0.2, 0.3],
                   [0.05, 0.1]])
    walls = jax.jit(lambda: NV.granular_walls(wf, x0, u, v, om, *rest, f(mp), f(wp), f(spring(B, n, 3)),
                                              f(spring(B, n, 3)), 1e-5))
    F, Fd, Tq, react, sc, st, sr = _compare(walls, n * B // 8, tol, exact=(5, 6))
    assert all(held(st[b]).any() for b in (0, 2, 3, 4, 5)) and not held(st[1]).any()   # plane 1: Eq. 5
    assert np.all(np.max(np.abs(react), axis=1) > 0) and np.max(np.abs(Tq)) > 0 and float(sc[3]) > 0


@pytestmark_native
def test_list_build_threaded_equals_one_thread():
    """The contact list (jaxdem.native.pairs): the same pairs in the same order, with
    room for all and with too little (the first ones and the full count)."""
    x, pairs, _ = _cloud()
    n = len(x)
    for cap in (len(pairs) + 50, len(pairs) // 2):
        call = jax.jit(lambda: NV.pairs(jnp.asarray(x, jnp.float32), 0.03, cap))
        idx, count = _compare(call, 4 * n)
        assert int(count) == len(pairs) and (np.asarray(idx)[0, -1] == n) == (cap > len(pairs))


def _bed_and_block():
    """A granular bed (20 x 20 x 6 grains, Eq. 5 friction, dashpots) on a floor between
    planes, and a bonded block (12 x 12 x 10, r_infl = 4 R) falling onto it at 3 m/s:
    contacts over a list, bonds that break, and walls, each large enough to split into
    three parts."""
    R = 0.005
    grain = jd.Material("grain", density=2500.0, young=1e7, friction=0.5, damping_ratio=0.2)
    rock = jd.Material("rock", density=2400.0, young=5e7, tensile_strength=2e4, friction=0.4,
                       damping_ratio=0.1, r_infl=4.0)
    bed = jd.Body("bed", "grain", lattice="cubic", lo=(0, 0, 0), hi=(0.2, 0.2, 0.06), radius=R)
    block = jd.Body("block", "rock", lattice="cubic", lo=(0.04, 0.04, 0.0605), hi=(0.16, 0.16, 0.1605),
                    radius=R, velocity=(0.0, 0.0, -3.0))
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e8, friction=0.3),
             jd.Plane("x0", point=(0, 0, 0), normal=(1, 0, 0), young=1e8),
             jd.Plane("x1", point=(0.2, 0.2, 0), normal=(-1, 0, 0), young=1e8)]
    return jd.Scene([grain, rock], [bed, block], walls,
                    run=jd.Run(precision="float64", gravity=(0, 0, -9.81), contact_steps=0))


@pytestmark_native
def test_run_threaded_equals_one_thread(x64):
    """A whole run (300 steps: the block strikes the bed, bonds break, the bed settles)
    at 1, 2 and 3 threads, and twice at 2 (bitwise: deterministic), one compiled
    program (the count is read when the kernels run). The threaded runs equal the
    one-thread run to rounding grown over the run: displacements to 1e-15 m, velocities
    to 1e-11 m/s (observed 3e-18 m and 4e-14 m/s, against |u| 3e-3 m and |v| 0.75 m/s),
    the same bonds broken (about a third of them)."""
    model = jd.build(_bed_and_block())
    assert model.native
    p = model.params()
    s0 = model.init_state(p)
    topo = model.topology()
    step = jax.jit(model.run, static_argnums=2).lower(p, s0, 300, topo).compile()
    with NV.using_threads(1):
        one = jax.device_get(step(p, s0, topo))
    assert int(np.sum(~one.intact)) > 0 and model.n_bonds >= 3 * 4096   # the impact broke bonds
    with NV.using_threads(3):
        assert NV.parts(model.n_bonds) == 3
    for t in THREADS:
        with NV.using_threads(t):
            got = jax.device_get(step(p, s0, topo))
            if t == 2:
                again = jax.device_get(step(p, s0, topo))
                for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(again)):
                    np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(got.intact, one.intact)
        assert np.max(np.abs(got.u - one.u)) <= 1e-15
        assert np.max(np.abs(got.v - one.v)) <= 1e-11
