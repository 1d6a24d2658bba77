"""The fused CPU pair kernels (jaxdem.native) against their pure-JAX reference.

Reference: the same pair laws in pure JAX (jaxdem.contacts, jaxdem.potential), the
path autodiff and accelerators use. In float64 the two differ only by rounding: the
kernel multiplies by 1/r_e where the reference divides, and sums the forces in the
same pair order; 1e-12 of the largest force leaves room for that (the observed
differences are ~1e-15). Whole runs are compared over a few hundred steps, where
rounding differences grow but stay far below 1e-9 m.
"""
import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import native as NV

pytestmark = pytest.mark.skipif(not NV.available(), reason="no C++ compiler: pure-JAX path only")


def _cloud(n=600, seed=0, spacing=1.9):
    """A jittered lattice of touching and overlapping grains of two materials."""
    rng = np.random.default_rng(seed)
    R = 0.01
    k = int(np.ceil(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    x = g * spacing * R + rng.uniform(-0.1, 0.1, (n, 3)) * R
    pairs = cKDTree(x).query_pairs(3 * R, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return x, pairs, rng


def _contact_inputs(x, pairs, rng):
    n, P = len(x), len(pairs)
    cap = P + 40
    idx = np.full((2, cap), n, np.int32)
    idx[:, :P] = pairs.T
    mat = rng.integers(0, 2, n).astype(np.int32)
    R = np.where(mat == 0, 0.01, 0.0095)
    mass = 2500 * 4 / 3 * np.pi * R ** 3 * (1 + mat)
    tab = np.stack([np.array([[1e7, 2e7], [2e7, 5e7]]), np.full((2, 2), 0.6), np.full((2, 2), 0.25),
                    np.full((2, 2), 0.2), np.full((2, 2), 0.1), np.array([[0.5, 0.3], [0.3, 0.4]])])
    nb = P // 3
    slot = np.where(np.arange(cap) < nb, np.arange(cap), -1).astype(np.int32)   # the first third bonded
    intact = rng.integers(0, 2, nb).astype(bool)
    u = rng.normal(0, 1e-4, (n, 3))
    v = rng.normal(0, 0.1, (n, 3))
    f = lambda a: jnp.asarray(a, jnp.float64)
    return (f(x), f(u), f(v), jnp.asarray(idx), f(R), f(mass), jnp.asarray(mat), f(tab.reshape(6, 4)),
            jnp.asarray(slot), jnp.asarray(intact))


def _close(a, b, tol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    assert np.max(np.abs(a - b)) <= tol * scale, (np.max(np.abs(a - b)), scale)


@pytest.mark.parametrize("flags", [0, NV.DAMPING, NV.DAMPING | NV.FRICTION,
                                   NV.DAMPING | NV.FRICTION | NV.EXCLUSIVE])
def test_contact_kernel_equals_reference(x64, flags):
    """Contacts of Eqs. 3-5 and 10 (compression, barrier, dashpot, Eq. 5 friction,
    bond-masked slots, padding): force, dissipative part and energy."""
    args = _contact_inputs(*_cloud())
    got = jax.jit(NV.contacts, static_argnums=0)(flags, *args)
    ref = jax.jit(NV.contacts_reference, static_argnums=0)(flags, *args)
    _close(got[0], ref[0])
    if flags & (NV.DAMPING | NV.FRICTION):
        _close(got[1], ref[1])
    _close(got[2], ref[2])
    assert float(ref[2]) > 0 and float(jnp.max(jnp.abs(ref[0]))) > 0   # the cloud overlaps


def test_bond_kernel_equals_reference(x64):
    """Bonds of Eqs. 3-4 with the dashpot, strained both ways (some into the barrier),
    some broken before (w = 0), with and without the fracture test (eps < eps_c), with
    x0_i - x0_j given and gathered."""
    x, pairs, rng = _cloud(spacing=2.0)
    n = len(x)
    i, j = jnp.asarray(pairs[:, 0], jnp.int32), jnp.asarray(pairs[:, 1], jnp.int32)
    r_e = jnp.asarray(np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1))
    nb = len(pairs)
    one = jnp.ones(nb)
    ae, c = 3e5 * one, 2e-3 * one
    w = jnp.asarray(rng.integers(0, 2, nb), bool)
    u = jnp.asarray(rng.normal(0, 2e-3, (n, 3)))
    v = jnp.asarray(rng.normal(0, 0.1, (n, 3)))
    x0 = jnp.asarray(x)
    d0 = jnp.transpose(x0[i] - x0[j])
    kd = NV.bond_constants(r_e, ae, c)
    for flags in (0, NV.DAMPING, NV.DAMPING | NV.FRACTURE):
        for dd in (d0, jnp.zeros((3, 0))):
            args = (x0, u, v, i, j, r_e, 0.01 * one, ae, 0.25 * one, c, w, 0.05 * one, kd, dd)
            got = jax.jit(NV.bonds, static_argnums=0)(flags, *args)
            ref = jax.jit(NV.bonds_reference, static_argnums=0)(flags, *args)
            for a, b in zip(got[:3], ref[:3]):
                _close(a, b)
            np.testing.assert_array_equal(got[3], ref[3])   # status after the test
            assert int(got[4]) == int(ref[4])               # and how many it broke
    broke = ~np.asarray(ref[3]) & np.asarray(w)
    assert broke.any() and np.asarray(ref[3]).any()   # the test broke some, kept some
    assert int(ref[4]) == int(broke.sum())


def _scene(precision="float64"):
    """A small bonded block falling onto grains on a floor, a moving box pushing the
    grains: bonds, contacts (masked by intact bonds), Eq. 5 friction, dashpots,
    gravity, planes with and without friction and dashpot, a moving box."""
    grain = jd.Material("grain", density=2500.0, young=1e7, friction=0.5, damping_ratio=0.2)
    rock = jd.Material("rock", density=2400.0, young=5e7, tensile_strength=2e4, friction=0.4,
                       damping_ratio=0.1, r_infl=2.9)
    bed = jd.Body("bed", "grain", lattice="cubic", lo=(0, 0, 0.0), hi=(0.1, 0.1, 0.04), radius=0.01)
    block = jd.Body("block", "rock", lattice="cubic", lo=(0.02, 0.02, 0.0405), hi=(0.08, 0.08, 0.1005),
                    radius=0.01, velocity=(0.0, 0.0, -5.0))
    floor = jd.Plane("floor", point=(0, 0, -0.01), normal=(0, 0, 1), young=1e8, friction=0.3)
    side = jd.Plane("side", point=(-0.001, 0, 0), normal=(1, 0.1, 0), young=1e8, damping_ratio=0.0)
    blade = jd.Box("blade", center=(0.113, 0.05, 0.02), half_size=(0.01, 0.06, 0.03), young=1e9,
                   friction=0.2, velocity=(-2.0, 0.0, 0.0))
    return jd.Scene([grain, rock], [bed, block], [floor, side, blade],
                    run=jd.Run(precision=precision, gravity=(0, 0, -9.81)))


def _pair(precision="float64"):
    scene = _scene(precision)
    fast, ref = jd.build(scene), jd.build(scene)
    ref.native = False
    assert fast.native
    return fast, ref


def test_run_with_kernels_equals_pure_jax(x64):
    """The whole step (fracture test, bonds, masked contacts, walls, energy booking)
    with the kernels against the pure-JAX step, 300 steps, bonds breaking."""
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)
    a = jax.jit(fast.run, static_argnums=2)(p, s0, 300)
    b = jax.jit(ref.run, static_argnums=2)(p, ref.init_state(p), 300)
    assert int(jnp.sum(~a.intact)) > 0   # the impact broke bonds
    np.testing.assert_array_equal(np.asarray(a.intact), np.asarray(b.intact))
    assert float(jnp.max(jnp.abs(a.u - b.u))) < 1e-12
    assert float(jnp.max(jnp.abs(a.v - b.v))) < 1e-9
    assert float(b.boundary_work) != 0.0   # the blade did work
    for k in ("dissipated", "boundary_work", "fracture"):
        assert abs(float(getattr(a, k)) - float(getattr(b, k))) <= 1e-9 * max(1.0, abs(float(getattr(b, k))))


def test_gradient_and_vmap_through_kernels(x64):
    """grad and jvp go through the kernels' jvp rule (their pure-JAX reference): the
    gradient equals the pure-JAX model's; vmap calls the kernel per member."""
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)

    def loss(model, e):
        q = dataclasses.replace(p, e_prime=p.e_prime * e)
        s = model.run(q, s0, 60)
        return jnp.sum(s.u[:, 2] ** 2)
    g_fast = jax.grad(lambda e: loss(fast, e))(1.0)
    g_ref = jax.grad(lambda e: loss(ref, e))(1.0)
    assert abs(float(g_fast) - float(g_ref)) <= 1e-8 * abs(float(g_ref)) and float(g_ref) != 0
    batch = jax.jit(jax.vmap(lambda e: loss(fast, e)))(jnp.array([0.9, 1.1]))
    one = [float(jax.jit(lambda e: loss(ref, e))(e)) for e in (0.9, 1.1)]
    np.testing.assert_allclose(np.asarray(batch), one, rtol=1e-9)


def test_gone_lists_the_bonds_that_broke():
    """jaxdem.native.gone against NumPy's flatnonzero(before & ~after): the first
    ``room`` indices in order, zeros after them, and the full count, for lengths that
    are and are not multiples of the kernel's 8-flag words, a bond broken before the
    step (before False) that must not be listed, and a room too small."""
    rng = np.random.default_rng(4)
    for nb, room in ((13, 8), (1000, 64), (1000, 3), (4099, 500)):
        before = rng.random(nb) < 0.9
        after = before & (rng.random(nb) < 0.95)
        after[~before] = False
        ref = np.flatnonzero(before & ~after)
        idx, count = NV.gone(jnp.asarray(before), jnp.asarray(after), room)
        idx = np.asarray(idx)
        assert int(count) == len(ref) > 0
        k = min(room, len(ref))
        np.testing.assert_array_equal(idx[:k], ref[:k])
        assert np.all(idx[k:] == 0)


def test_released_energy_from_the_broken_list(x64):
    """The fracture energy of a step (Model._released) booked from the list of bonds
    that broke (the fused path: jaxdem.native.gone) against the pass over every bond
    (the pure-JAX path), for 0, 1, a few, exactly the list's room and one more than it
    (the fused path then passes over every bond), at a deformed state: equal to 1e-12
    of the value (only the order of the sum differs)."""
    from jaxdem.model import released_room
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)
    s = jax.jit(fast.run, static_argnums=2)(p, s0, 150)
    s = dataclasses.replace(s, intact=jnp.ones_like(s.intact))   # all intact before
    nb, room = fast.n_bonds, released_room(fast.n_bonds)
    assert room < nb
    rng = np.random.default_rng(5)
    d_fast, d_ref = fast.derived(p, s), ref.derived(p, s)
    book = lambda m, d, after, k: jax.jit(lambda s, a: m._released(p, d, s, a, None, jnp.int32(k)))(s, after)
    for k in (0, 1, 7, room, room + 1):
        after = np.ones(nb, bool)
        after[rng.choice(nb, k, replace=False)] = False
        after = jnp.asarray(after)
        a, b = float(book(fast, d_fast, after, k)), float(book(ref, d_ref, after, k))
        assert (a == 0.0) == (k == 0) and (b == 0.0) == (k == 0)
        assert abs(a - b) <= 1e-12 * abs(b), (k, a, b)


def test_bonded_lattice_at_rest_carries_no_force():
    """The paper's beam (float32, 2112 particles, 25k bonds, no gravity), every particle
    at rest in its initial place: with the fused kernels every bond force is exactly 0
    and so is the elastic energy, because Model.derived computes r_e with the same
    arithmetic as the step's |x_i - x_j| (x0_i - x0_j, then the dot product written
    out by component). Reference: the exact value 0. (Before session 6, derived
    summed over the axis of 3 and r_e differed from the step's r by an ulp on some
    bonds: residual forces up to 27 N in this scene.)"""
    scene = jd.load_scene("beam-impact")
    scene = dataclasses.replace(scene, bodies=[dataclasses.replace(b, velocity=(0.0, 0.0, 0.0))
                                               for b in scene.bodies])
    model = jd.build(scene)
    assert model.native and model.n_bonds > 20000 and scene.run.precision == "float32"
    p = model.params()
    st = model.init_state(p)

    def rest(p, s):
        d = model.run_constants(model.derived(p, s), s)
        return model.forces(p, d, s.x0, jnp.zeros_like(s.v), 0.0, s.intact, s.nbrs,
                            u=jnp.zeros_like(s.u), fracture_test=model.fused_fracture())
    F, aux = jax.jit(rest)(p, st)
    assert float(jnp.max(jnp.abs(F))) == 0.0
    assert float(aux["elastic"]) == 0.0
