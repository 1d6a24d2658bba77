"""Contact neighbour lists (jax-md OrderedSparse) against an O(N^2) brute force, and
the overflow handling of the runner.

References: brute-force all-pairs sums of the contact law (jaxdem.potential) in NumPy
order; a run with ample capacity as the reference of a run started tiny."""
import dataclasses

import numpy as np
import pytest

import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import potential as P


def random_grains(n=300, seed=1, box=0.08):
    """n grains placed at random, each kept only if it overlaps no earlier one by more
    than 10 % of the radii sum (build() refuses co-penetration past the limit alpha)."""
    rng = np.random.default_rng(seed)
    pos, rad = [], []
    while len(pos) < n:
        x, r = rng.uniform(0, box, size=3), rng.uniform(0.004, 0.006)
        if not pos or np.all(np.linalg.norm(np.array(pos) - x, axis=1) >= 0.9 * (np.array(rad) + r)):
            pos.append(x)
            rad.append(r)
    pos, rad = np.array(pos), np.array(rad)
    mat = jd.Material("g", density=2500.0, young=1e7)
    body = jd.Body("g", "g", lattice="explicit", positions=pos, radii=rad)
    return jd.Scene([mat], [body], run=jd.Run(precision="float64", dt=1e-6)), pos, rad


def test_contacts_equal_brute_force(x64):
    sc, pos, rad = random_grains()
    model = jd.build(sc)
    p = model.params()
    st = model.init_state(p)
    F, aux = model.forces(p, model.derived(p), st.x, jnp.zeros_like(st.x), 0.0, st.intact, st.nbrs)
    # brute force over all N(N-1)/2 pairs
    i, j = np.triu_indices(len(pos), 1)
    dx = pos[i] - pos[j]
    r = np.linalg.norm(dx, axis=1)
    rbar = 0.5 * (rad[i] + rad[j])
    ae = np.asarray(K.reference_area(2 * rad[i], 2 * rad[j])) * 1e7
    f = -np.asarray(P.contact_force(jnp.asarray(r), jnp.asarray(rbar), 0.25, jnp.asarray(ae)))
    fv = np.where(r[:, None] < 2 * rbar[:, None], f[:, None] * dx / r[:, None], 0.0)
    F_ref = np.zeros_like(pos)
    np.add.at(F_ref, i, fv)
    np.add.at(F_ref, j, -fv)
    n_contacts = np.count_nonzero(r < 2 * rbar)
    assert n_contacts > 100
    scale = np.abs(F_ref).max()
    np.testing.assert_allclose(np.asarray(F), F_ref, rtol=0, atol=1e-12 * scale)
    e_ref = np.sum(np.asarray(P.contact_energy(jnp.asarray(r), jnp.asarray(rbar), 0.25, jnp.asarray(ae))))
    assert float(aux.elastic) == pytest.approx(e_ref, rel=1e-12)
    # the list holds exactly the pairs within cutoff + skin
    idx = np.asarray(st.nbrs.idx)
    listed = {tuple(sorted(p)) for p in idx.T if p[0] < len(pos)}
    cut = model.contact_list.cutoff + model.contact_list.skin
    assert listed == {(a, b) for a, b, rr in zip(i, j, r) if rr < cut}


def falling_column():
    # a 3 x 3 x 6 lattice of grains 1.5 diameters apart falls onto the floor and stacks:
    # no pair is in the list at the start, about 2N at the end. Symmetric and
    # frictionless, so round-off is not amplified chaotically.
    g = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
    pos = (g + 0.5) * 0.015 + np.array([0, 0, 0.002])
    mat = jd.Material("g", density=2500.0, young=1e6, damping_ratio=0.3)
    body = jd.Body("column", "g", lattice="explicit", positions=pos, radius=0.005)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7)
    # the stability rule alone (contact_steps = 0): list overflow and regrowth, not
    # collisions; the default would take 25x the steps
    run = jd.Run(t_end=0.15, frame_interval=0.01, precision="float64", gravity=(0, 0, -9.81),
                 chunk_steps=200, neighbor_skin=0.002, contact_steps=0)
    return jd.Scene([mat], [body], [floor], run=run)


def test_tiny_capacity_gives_the_ample_trajectory():
    tiny = jd.simulate(falling_column(), neighbor_capacity=0)
    ample = jd.simulate(falling_column(), neighbor_capacity=2000)
    # the ample run may still grow its cell list once as the column packs
    assert tiny.reallocations >= ample.reallocations + 2
    x_t, x_a = tiny.frames["position"], ample.frames["position"]
    # the column has landed and stacked: contacts everywhere at the end
    r = np.linalg.norm(x_a[-1][:, None] - x_a[-1][None], axis=-1)
    assert np.count_nonzero(np.triu(r < 0.01, 1)) > 40
    # same trajectory: the redone chunks see the same pairs; XLA may compile lists of
    # different length with different fused arithmetic (1 ulp), hence 1e-12 m, not 0
    np.testing.assert_allclose(x_t, x_a, rtol=0, atol=1e-12)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_native_list_build_equals_brute_force(precision, x64):
    """The rebuild kernel (jaxdem.native.pairs) against an exact all-pairs search
    (scipy cKDTree, float64) and against jax-md's cell list in canonical order: the same
    pairs i < j within the cut-off, sorted by (i, j), padded with N. A particle 1 km
    away (the grid must not grow with it), one with a NaN coordinate (in no pair), and
    a capacity too small (the count still says how many there are; the list holds the
    first ones). Pairs within 1e-5 of the cut-off in relative distance are left out of
    the comparison: float32 rounding may put them on either side."""
    from jax_md import partition, space
    from scipy.spatial import cKDTree
    from jaxdem import native as NV
    from jaxdem.neighbors import canonical
    if not NV.available():
        pytest.skip("no native kernels here")
    dt = jnp.float32 if precision == "float32" else jnp.float64
    rng = np.random.default_rng(3)
    n, cut = 2000, 0.025
    x = rng.uniform(0, 0.25, (n, 3))
    x[11] = [1000.0, -1000.0, 1000.0]
    xd = np.asarray(jnp.asarray(x, dt)).astype(np.float64)
    r = np.linalg.norm(xd[:, None] - xd[None], axis=-1)
    near = np.abs(r - cut) < 1e-5 * cut
    xq = xd.copy()
    xq[17] = [np.nan, 0.1, 0.1]
    ref = cKDTree(np.where(np.isfinite(xq), xq, 1e9)).query_pairs(cut, output_type="ndarray")
    ref = ref[np.lexsort((ref[:, 1], ref[:, 0]))]
    keep = lambda p: p[~near[p[:, 0], p[:, 1]]]
    idx, count = NV.pairs(jnp.asarray(xq, dt), cut, len(ref) + 50)
    idx, count = np.asarray(idx), int(count)
    assert abs(count - len(ref)) <= int(near.sum())
    np.testing.assert_array_equal(keep(idx[:, :count].T), keep(ref))
    assert np.all(idx[:, count:] == n)
    assert not np.any(idx[:, :count] == 17)
    small, c_small = NV.pairs(jnp.asarray(xq, dt), cut, 100)
    assert int(c_small) == count
    np.testing.assert_array_equal(np.asarray(small).T, idx[:, :100].T)
    # jax-md's list of the cloud (without the far and the NaN particle), in canonical order
    xc = xd.copy()
    xc[11] = [0.125, 0.125, 0.125]
    fn = partition.neighbor_list(space.free()[0], jnp.asarray([0.3] * 3), cut, dr_threshold=0.0,
                                 format=partition.NeighborListFormat.OrderedSparse)
    y = jnp.asarray(xc + 0.02, dt)   # inside jax-md's box
    r = np.linalg.norm(xc[:, None] - xc[None], axis=-1)
    near = np.abs(r - cut) < 1e-5 * cut
    nb = fn.allocate(y)
    jm = np.asarray(canonical(nb.idx, n))
    jm = jm[:, jm[0] < n].T
    got, _ = NV.pairs(y, cut, jm.shape[0] + 50)
    got = np.asarray(got)
    np.testing.assert_array_equal(keep(got[:, got[0] < n].T), keep(jm))


def test_native_allocation_equals_jax_md(x64):
    """On the CPU the first allocation of the contact list is the rebuild kernel's
    (jaxdem.native.pairs) instead of jax-md's dense cell-list search (3 s and 1 GB at
    N = 1e5). Reference: jax-md's allocation of the same scene, in canonical order. The
    same pairs, the same room (jax-md's rule: capacity_multiplier x the pairs found, plus
    N x extra_capacity; or the room asked for, never less than the pairs), and a run
    from either list gives the same state to 1e-12 m (XLA may fuse the two programs'
    arithmetic differently). Float64 positions, so no pair sits at the cut-off by
    rounding."""
    from jaxdem import native as NV
    from jaxdem.neighbors import canonical
    if not NV.available():
        pytest.skip("no native kernels here")
    sc, pos, _ = random_grains()
    model = jd.build(sc)
    cl = model.contact_list
    x = jnp.asarray(pos)
    ref = cl._fn.allocate(x - jnp.asarray(cl.origin))
    ref_idx = np.asarray(canonical(ref.idx, len(pos)))
    found = int(np.sum(ref_idx[0] < len(pos)))
    assert found > 300
    for kw, room in (({}, int(found * cl.capacity_multiplier)),
                     ({"extra_capacity": 2}, int(found * cl.capacity_multiplier + 2 * len(pos))),
                     ({"capacity": 5000}, 5000), ({"capacity": 10}, found)):
        nb = cl.allocate(x, **kw)
        assert nb.idx.shape == (2, room) and nb.max_occupancy == room, kw
        got = np.asarray(nb.idx)
        np.testing.assert_array_equal(got[:, :found], ref_idx[:, :found])
        assert np.all(got[:, found:] == len(pos))
        assert not bool(nb.did_buffer_overflow)
    assert ref.idx.shape[1] == int(found * cl.capacity_multiplier)
    p = model.params()
    nb_jm = dataclasses.replace(ref, idx=jnp.asarray(ref_idx))
    a = model.run(p, model.init_state(p, nbrs=nb_jm), 50, model.topology())
    b = model.run(p, model.init_state(p), 50, model.topology())
    assert float(jnp.max(jnp.abs(a.v))) > 0.0
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-12)
