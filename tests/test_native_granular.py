"""The fused kernels of the granular terms (jaxdem.terms.contacts_granular_kernel,
walls_granular_kernel: tangential springs with history, spins, torques, rolling
resistance) against the pure-JAX terms they replace (terms.contacts_granular, walls).

Reference: the pure-JAX terms, the laws of jaxdem.granular; the kernel terms take
their derivatives from them (terms.with_derivatives_of). A bed of twelve grains and a
bonded pair of another material stacked in a corner of a moving floor, a wall and a
box, under gravity, with random initial velocities and spins: pair and wall contacts
that stick and slide, roll, the bonded pair's slot masked. The two paths differ only by rounding (the order of the
force sums, the energies summed in double): in float64 one evaluation of the terms
agrees to 1e-12 of each result's largest value, a run of 300 steps to 1e-11 (observed
3e-13) and the gradient to 1e-10 (the same JAX arithmetic). float32: TOL32 below.
"""
import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import native as NV
from jaxdem import terms as T

pytestmark = pytest.mark.skipif(not NV.available(), reason="no C++ compiler: pure-JAX path only")

R = 0.01
# float32, of each result's largest value (eps 6e-8): the barrier's gap carries ~1e2
# ulps near its clamp (tests/test_native.py, CONTACT_TOL32); observed here 1.2e-7. A
# spring whose trial force lay within rounding of its Coulomb cap could slide in one
# path and stick in the other (s moves by g v / k, the dashpot's share); none does in
# this fixed state
TOL32 = 1e-5
BOX_Y = 3e-4   # the box's face (y) beside the bed
SPRINGS = ("contact_tangential", "contact_rolling", "wall_tangential", "wall_rolling")


def bed(precision="float64", small=False):
    """Grains (mu 0.5, mu_r 0.05) stacked in touch and a bonded pair (mu 0.3, mu_r 0.1,
    stiffer) resting on them, in the corner of a floor moving at 2 cm/s (mu 0.5), a
    wall (mu 0.5) and a box (mu 0.3), under gravity tilted towards the wall and the
    box. ``small``: a column of three grains against the floor and the wall only."""
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(2), np.arange(2), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    # in touch with each other, the floor, the wall and the box
    pos = (g * 2.0 * R + R + rng.uniform(-0.002, 0.002, (len(g), 3)) * R)[:3 if small else None]
    pos[:, 1] += BOX_Y
    mats = [jd.Material("g", density=2500.0, young=1e6, friction=0.5, damping_ratio=0.2, rolling_friction=0.3),
            jd.Material("c", density=2000.0, young=3e6, friction=0.3, damping_ratio=0.3, rolling_friction=0.5,
                        tensile_strength=np.inf, r_infl=2.5)]
    top = float(pos[:, 2].max()) + 2.0 * R
    bodies = [jd.Body("s", "g", lattice="explicit", positions=pos, radius=R),
              jd.Body("pair", "c", lattice="explicit", positions=[[1.5 * R, 2 * R, top], [3.5 * R, 2 * R, top]],
                      radius=R)]
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7, friction=0.5, velocity=(0.02, 0, 0)),
             jd.Plane("wall", point=(0, 0, 0), normal=(1, 0, 0), young=1e7, friction=0.5),
             jd.Box("box", center=(0.05, BOX_Y - 0.01, 0.05), half_size=(0.1, 0.01, 0.1), young=1e7, friction=0.3)]
    run = jd.Run(precision=precision, gravity=(-3.0, -2.0, -9.81), tangential="history", rotations=True,
                 dt=4e-5, contact_steps=0)
    if small:
        return jd.Scene(mats[:1], bodies[:1], walls[:2], run=run)
    return jd.Scene(mats, bodies, walls, run=run)


def _models(scene):
    native, pure = jd.build(scene), jd.build(scene, native=False)
    assert T.contacts_granular_kernel in native.terms and T.walls_granular_kernel in native.terms
    assert T.contacts_granular in pure.terms and T.walls in pure.terms
    return native, pure


def _start(model, p):
    """The bed's initial state: random velocities (0.1 m/s) and spins (10 rad/s), so
    that contacts slide and roll from the start."""
    rng = np.random.default_rng(5)
    nbrs = model.contact_list.allocate(model.a["position"], extra_capacity=20)
    return model.init_state(p, nbrs=nbrs, velocity=rng.normal(0, 0.02, (model.n, 3)),
                            omega=rng.normal(0, 0.5, (model.n, 3)))


@pytest.fixture(scope="module")
def runs():
    """300 steps of the bed on each path (float64): (native model, pure model, states)."""
    with jax.enable_x64(True):
        native, pure = _models(bed())
        out = {}
        for name, m in (("native", native), ("jax", pure)):
            p = m.params()
            out[name] = jax.jit(m.run, static_argnums=2)(p, _start(m, p), 300, m.topology())
        yield native, pure, out


def test_fused_run_equals_the_jax_run(runs):
    """Positions, velocities, spins, every spring and the energy books after 300 steps
    (float64): equal to 1e-11 of each one's largest value (observed 3e-13: the rounding
    differences of a step grow through the contacts' collisions). Every kind of contact is in
    touch at the end (springs nonzero at pairs, floor, wall and box) and the bonded
    pair's slot carries no spring (masked by its bond)."""
    native, _, out = runs
    a, b = out["native"], out["jax"]
    for k in ("x", "v", "omega", *SPRINGS, "dissipated", "boundary_work"):
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        scale = np.max(np.abs(y))
        assert scale > 0, k
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11 * scale, err_msg=k)
    touching = lambda s: np.any(np.asarray(s) != 0, axis=-1)
    for b_ in range(3):
        assert touching(b.wall_tangential[b_]).any() and touching(b.wall_rolling[b_]).any(), native.boundary_names[b_]
    assert touching(b.contact_tangential).sum() >= 6 and touching(b.contact_rolling).sum() >= 6
    idx = np.asarray(b.nbrs.idx)
    bonded = (idx[0] == 12) & (idx[1] == 13)
    assert bonded.sum() == 1 and not touching(b.contact_tangential)[bonded].any()
    assert bool(np.asarray(b.intact).all())


def _inputs(model, p, st, scale_springs=None, rng=None):
    """The step's Inputs at state ``st`` (its springs scaled by a random factor
    10^U(-2, 2) per slot and particle when ``scale_springs``: some pushed past their
    Coulomb cap, some drawn back inside it)."""
    d = model.derived(p)
    springs = T.Springs(contact_tangential=st.contact_tangential, contact_rolling=st.contact_rolling,
                        wall_tangential=st.wall_tangential, wall_rolling=st.wall_rolling)
    if scale_springs:
        springs = jax.tree_util.tree_map(
            lambda s: s * jnp.asarray(10.0 ** rng.uniform(-2, 2, s.shape[:-1] + (1,)), s.dtype), springs)
    slot = model.slot_bonds(st.nbrs.idx, d.bond.pairs)
    return model._inputs(p, d, st.x0, st.u, st.v, st.t, st.intact, st.nbrs, st.omega, springs, slot)


def _compare(kernel, reference, model, inp, tol):
    """Every field of the kernel term's Contribution against the reference's, to
    ``tol`` of the field's largest value."""
    got = jax.jit(lambda i: kernel(model, i))(inp)
    want = jax.jit(lambda i: reference(model, i))(inp)
    flat = lambda c: dict(jax.tree_util.tree_flatten_with_path(c)[0])
    g, w = flat(got), flat(want)
    assert g.keys() == w.keys()
    for k in w:
        x, y = np.asarray(g[k], np.float64), np.asarray(w[k], np.float64)
        scale = np.max(np.abs(y))
        np.testing.assert_allclose(x, y, rtol=0, atol=tol * scale + 1e-300, err_msg=jax.tree_util.keystr(k))
    return got, want


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_fused_terms_equal_the_jax_terms_sticking_and_sliding(runs, precision):
    """Both kernel terms against the JAX terms at the bed's state after 300 steps, its
    springs scaled at random so that contacts both stick and slide: force, dissipative
    part, torque, energies, powers, reactions and the new springs (float64 1e-12,
    float32 TOL32 of each one's largest value). That both regimes occur is checked on
    the kernel itself: with mu and mu_r x 1e6 (no cap) its new springs change in some
    touching slots (those capped) and not in others (those sticking)."""
    native, _, out = runs
    rng = np.random.default_rng(7)
    with jax.enable_x64(precision == "float64"):
        if precision == "float32":
            native = jd.build(bed("float32"))
            st = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a,
                                        out["native"])
        else:
            st = out["native"]
        p = native.params()
        inp = _inputs(native, p, st, scale_springs=True, rng=rng)
        tol = 1e-12 if precision == "float64" else TOL32
        got = {}
        for kernel, ref in ((T.contacts_granular_kernel, T.contacts_granular), (T.walls_granular_kernel, T.walls)):
            got[kernel] = _compare(kernel, ref, native, inp, tol)[0]
        assert float(jnp.max(jnp.abs(got[T.contacts_granular_kernel].torque))) > 0
        # no cap: friction and rolling friction (grains and walls) a million times larger
        big = dataclasses.replace(p, friction=p.friction * 1e6, rolling_friction=p.rolling_friction * 1e6,
                                  wall_friction=p.wall_friction * 1e6)
        inp_big = _inputs(native, big, st, scale_springs=True, rng=np.random.default_rng(7))
        for kernel, names in ((T.contacts_granular_kernel, ("contact_tangential", "contact_rolling")),
                              (T.walls_granular_kernel, ("wall_tangential", "wall_rolling"))):
            free = jax.jit(lambda i: kernel(native, i))(inp_big).springs
            for name in names:
                s, s_free = np.asarray(getattr(got[kernel].springs, name)), np.asarray(getattr(free, name))
                on = np.any(s != 0, axis=-1)
                capped = np.any(np.abs(s - s_free) > 1e-3 * np.abs(s_free), axis=-1) & on
                assert 0 < capped.sum() < on.sum(), (name, capped.sum(), on.sum())


def test_gradient_through_the_fused_terms_is_the_jax_gradient(x64):
    """d(final positions and spins)/d(mu, mu_r) through 100 steps of a column of three
    grains in a corner with every granular term (pair and wall springs, rolling,
    contacts in touch throughout), by jax.grad through the
    fused path and through the pure-JAX path: equal to 1e-10 relative (the fused terms'
    derivative rule is the JAX terms' jvp, so the two differ by rounding only), and
    nonzero."""
    native, pure = _models(bed(small=True))
    grads = []
    for m in (native, pure):
        p0 = m.params()
        st0 = _start(m, p0)

        def f(mu, mu_r):
            p = dataclasses.replace(p0, friction=p0.friction * mu, wall_friction=p0.wall_friction * mu,
                                    rolling_friction=p0.rolling_friction * mu_r)
            st = m.run(p, st0, 100, m.topology())
            return jnp.sum(st.x[:, 0] + st.x[:, 1]) + R * jnp.sum(st.omega)
        grads.append(np.asarray(jax.jit(jax.grad(f, argnums=(0, 1)))(1.0, 1.0)))
    g_native, g_jax = grads
    assert np.all(np.abs(g_jax) > 1e-8)
    np.testing.assert_allclose(g_native, g_jax, rtol=1e-10)
