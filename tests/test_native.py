"""The fused CPU kernels' terms (jaxdem.terms.*_kernel) against the pure-JAX terms.

Reference: the pure-JAX terms the step sums without the kernels (jaxdem.terms.bonds,
contacts, walls: the laws of jaxdem.contacts, jaxdem.potential, jaxdem.boundaries),
the path autodiff and accelerators use; the kernel terms take their derivatives from
them. The two differ only by
rounding: the kernel multiplies by 1/r_e where the reference divides, and sums the
forces in the same pair order (its energies and reactions in double). In float64 1e-12
of the largest force leaves room for that (the observed differences are ~1e-15); the
float32 tolerances, CONTACT_TOL32 and WALL_TOL32, say why below. Whole runs are compared over a few hundred steps, where
rounding differences grow but stay far below 1e-9 m.
"""
import collections
import dataclasses
import functools
import types
import itertools
import operator
import re
import shutil
import subprocess

import numpy as np
import pytest
from scipy.spatial import cKDTree

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import native as NV
from jaxdem import terms as T
from jaxdem.derive import BondData, Derived, PairCoefficients

pytestmark = pytest.mark.skipif(not NV.available(), reason="no C++ compiler: pure-JAX path only")

# float32 tolerances of a kernel against its reference (float32 eps 6e-8; float64: 1e-12).
# Contacts, of the largest force: the gap of the barrier s = r - r_ref + 2 delta cancels
# to ~1e-2 of r near its clamp and carries there ~1e2 ulps of r (observed 1.5e-6).
CONTACT_TOL32 = 1e-5
# Walls, of each particle's own force: a light touch (h = 0.995 R, its force 0.5% of
# A E') carries the rounding of its gap, eps |x - x_b| ~ 4e-9 m at 0.07 m from the
# boundary's point, ~1e-4 of its force where the two round differently (observed 5e-5
# against the reference run op by op, 2e-7 against the jitted one).
WALL_TOL32 = 3e-4


# ------------------------------------------------------------------------------
# The terms called on raw arrays: the kernel term and the pure-JAX term of the same
# law, each given the same Inputs (the model a stand-in with the flags' features).
def _model(n, **features):
    ft = dict(pair_damping=False, pair_friction=False, exclusive=False, granular_terms=False,
              damage_band=False, rotations=False, wall_tables=False)
    ft.update(features)
    return types.SimpleNamespace(n=n, uniform=None, features=types.SimpleNamespace(**ft), native=True)


def _derived(radius, mass, material, **kw):
    return Derived(mass=mass, inv_mass=None, radius=radius, material=material, volume=None,
                   pair=kw.pop("pair", None), f_load=None, f_ext=None, **kw)


_Nbrs = collections.namedtuple("_Nbrs", "idx")   # the contact list's pairs (2, capacity)


def _contacts_inputs(flags, x0, u, v, idx, radius, mass, material, tables, slot, intact):
    nm = int(round(tables.shape[1] ** 0.5))
    pair = PairCoefficients(*(tables[k].reshape(nm, nm) for k in range(6)))
    model = _model(radius.shape[0], pair_damping=bool(flags & NV.DAMPING),
                   pair_friction=bool(flags & NV.FRICTION), exclusive=bool(flags & NV.EXCLUSIVE))
    nbrs = _Nbrs(idx)
    inp = T.Inputs(params=None, d=_derived(radius, mass, material, pair=pair), x0=x0, u=u, v=v, t=0.0,
                   intact=intact.astype(bool), nbrs=nbrs, slot_bond=slot)
    return model, inp


def _triple(c, x0):
    return c.force, jnp.zeros_like(x0) if c.dissipative is None else c.dissipative, c.elastic


def kernel_contacts(flags, *args):
    """(force, dissipative part, energy) of terms.contacts_kernel."""
    return _triple(T.contacts_kernel(*_contacts_inputs(flags, *args)), args[0])


def jax_contacts(flags, *args):
    """(force, dissipative part, energy) of terms.contacts."""
    return _triple(T.contacts(*_contacts_inputs(flags, *args)), args[0])


def _bonds_inputs(flags, x0, u, v, i, j, r_e, rbar, ae, alpha, c, w, eps_c, kd, d0):
    model = _model(x0.shape[0], pair_damping=bool(flags & NV.DAMPING))
    bond = BondData(pairs=None, i=i, j=j, r_e=r_e, rbar=rbar, ae=ae, alpha=alpha, c=c, eps_c=eps_c,
                    band=None, kd=kd, d0=d0 if d0.shape[-1] else None)
    inp = T.Inputs(params=None, d=_derived(None, None, None, bond=bond), x0=x0, u=u, v=v, t=0.0, intact=w,
                   nbrs=None, fracture_test=bool(flags & NV.FRACTURE))
    return model, inp


def kernel_bonds(flags, *args):
    """(force, dissipative part, energy, status after the fracture test, bonds it
    broke) of terms.bonds_kernel."""
    c = T.bonds_kernel(*_bonds_inputs(flags, *args))
    w = args[10]
    broken = jnp.sum(w & ~c.intact, dtype=jnp.int32) if c.n_broken is None else c.n_broken
    return (*_triple(c, args[0]), c.intact, broken)


def jax_bonds(flags, *args):
    """The same by the pure-JAX path, terms.bonds_tested (the step's fracture test, then
    terms.bonds)."""
    c = T.bonds_tested(*_bonds_inputs(flags, *args))
    broken = jnp.sum(args[10] & ~c.intact, dtype=jnp.int32) if c.n_broken is None else c.n_broken
    return (*_triple(c, args[0]), c.intact, broken)


#: the walls' inputs are taken at this time, with every boundary moving from t = 0 on:
#: its shift is its velocity times WALL_T
WALL_T = 0.01


_WallParams = collections.namedtuple("_WallParams", (
    "e_prime contact_area_factor penetration_fraction damping_ratio friction_viscosity_ratio wall_origin "
    "wall_shape wall_velocity wall_young wall_damping wall_viscosity wall_friction wall_motion"))


def _walls_inputs(cfg, x0, u, v, radius, mass, material, mp, wp):
    B = len(cfg)
    params = _WallParams(
        e_prime=mp[0], contact_area_factor=mp[1], penetration_fraction=mp[2], damping_ratio=mp[3],
        friction_viscosity_ratio=mp[4], wall_origin=wp[:, 0:3], wall_shape=wp[:, 6:9],
        wall_velocity=wp[:, 9:12], wall_young=wp[:, 12], wall_damping=wp[:, 13],
        wall_viscosity=wp[:, 14], wall_friction=wp[:, 15],
        wall_motion=jnp.stack([jnp.zeros(B, wp.dtype), jnp.full(B, jnp.inf, wp.dtype)], 1))
    model = _model(x0.shape[0], wall_damping=tuple(d for _, d, _ in cfg),
                   wall_friction=tuple(f for _, _, f in cfg))
    model.boundary_kinds = tuple(k for k, _, _ in cfg)
    model.boundary_names = tuple(f"b{k}" for k in range(B))
    inp = T.Inputs(params=params, d=_derived(radius, mass, material), x0=x0, u=u, v=v,
                   t=jnp.asarray(WALL_T, x0.dtype), intact=None, nbrs=None)
    return model, inp


def _walls_out(c):
    return c.force, c.dissipative, c.reactions, jnp.stack([c.elastic, c.boundary_power,
                                                           c.boundary_dissipation])


def kernel_walls(cfg, *args):
    """(force, dissipative part, reactions (B, 3), (energy, sum f . V_b, sum f_d . V_b))
    of terms.walls_kernel."""
    return _walls_out(T.walls_kernel(*_walls_inputs(cfg, *args)))


def jax_walls(cfg, *args):
    """The same by terms.walls."""
    return _walls_out(T.walls(*_walls_inputs(cfg, *args)))


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Both precisions of a kernel: float64 inside jax.enable_x64, float32 with x64
    off (how a float32 run calls the kernel)."""
    if request.param == "float64":
        with jax.enable_x64(True):
            yield jnp.float64
    else:
        with jax.enable_x64(False):
            yield jnp.float32


def _tol(dtype, tol32):
    return 1e-12 if dtype == jnp.float64 else tol32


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


def _contact_inputs(x, pairs, rng, dtype=jnp.float64):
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
    f = lambda a: jnp.asarray(a, dtype)
    return (f(x), f(u), f(v), jnp.asarray(idx), f(R), f(mass), jnp.asarray(mat), f(tab.reshape(6, 4)),
            jnp.asarray(slot), jnp.asarray(intact))


def _close(a, b, tol=1e-12, scale=None):
    """|a - b| <= tol * scale, the scale by default the largest |b|."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.max(np.abs(b))) if scale is None else scale, 1e-300)
    assert np.max(np.abs(a - b)) <= tol * scale, (np.max(np.abs(a - b)), scale)


CONTACT_FLAG_SETS = [functools.reduce(operator.or_, c, NV.ContactFlag(0))
                     for k in range(4) for c in itertools.combinations(NV.ContactFlag, k)]


@pytest.mark.parametrize("flags", CONTACT_FLAG_SETS, ids=lambda f: "+".join(m.name for m in f) or "none")
def test_contact_kernel_equals_reference(dtype, flags):
    """Contacts of Eqs. 3-5 and 10 (compression, barrier, dashpot, Eq. 5 friction,
    bond-masked slots, padding) by the kernel against jax_contacts, for every
    subset of ContactFlag and both precisions: force, dissipative part and energy, to
    1e-12 (float64) or CONTACT_TOL32 (float32) of the largest force. Each flag of the
    set changes the reference's force by more than 1e-3 of the largest here (observed
    8e-3 at least), so a kernel that ignored it would fail."""
    args = _contact_inputs(*_cloud(), dtype=dtype)
    ref_of = jax.jit(jax_contacts, static_argnums=0)
    got = jax.jit(kernel_contacts, static_argnums=0)(flags, *args)
    ref = ref_of(flags, *args)
    assert got[0].dtype == dtype and ref[0].dtype == dtype
    tol = _tol(dtype, CONTACT_TOL32)
    _close(got[0], ref[0], tol)
    # the dissipative part f - p_el n is a difference of forces: to tol of the force
    _close(got[1], ref[1], tol, scale=float(jnp.max(jnp.abs(ref[0]))))
    big = float(jnp.max(jnp.abs(ref[0])))
    if flags & (NV.DAMPING | NV.FRICTION):
        assert float(jnp.max(jnp.abs(ref[1]))) > 1e-3 * big
    else:   # no dissipative part: in either only the rounding of f - p_el n
        assert float(jnp.max(jnp.abs(ref[1]))) <= tol * big
    _close(got[2], ref[2], tol)
    assert float(ref[2]) > 0 and big > 0   # the cloud overlaps
    if dtype == jnp.float64:   # each flag acts on these inputs (their property: once is enough)
        for bit in flags:
            other = ref_of(flags & ~bit, *args)
            assert float(jnp.max(jnp.abs(ref[0] - other[0]))) > 1e-3 * big, bit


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
    kd = c * jnp.sqrt(ae / r_e)   # the kernel's dashpot coefficient (Derived's kd)
    for flags in (0, NV.DAMPING, NV.DAMPING | NV.FRACTURE):
        for dd in (d0, jnp.zeros((3, 0))):
            args = (x0, u, v, i, j, r_e, 0.01 * one, ae, 0.25 * one, c, w, 0.05 * one, kd, dd)
            got = jax.jit(kernel_bonds, static_argnums=0)(flags, *args)
            ref = jax.jit(jax_bonds, static_argnums=0)(flags, *args)
            for a, b in zip(got[:3], ref[:3]):
                _close(a, b)
            np.testing.assert_array_equal(got[3], ref[3])   # status after the test
            assert int(got[4]) == int(ref[4])               # and how many it broke
    broke = ~np.asarray(ref[3]) & np.asarray(w)
    assert broke.any() and np.asarray(ref[3]).any()   # the test broke some, kept some
    assert int(ref[4]) == int(broke.sum())


# the boundaries of the walls tests: four planes (the inner faces of a 1 m container,
# tilted normals) and four boxes inside it, far enough apart that a particle placed
# near one boundary is far from the others (behind no plane, in no other box)
WALL_PLANES = [((0.5, 0.5, 0.0), (0.05, -0.03, 1.0)), ((0.5, 0.5, 1.0), (0.02, 0.04, -1.0)),
               ((0.0, 0.5, 0.5), (1.0, 0.03, -0.02)), ((1.0, 0.5, 0.5), (-1.0, 0.05, 0.04))]
WALL_BOXES = [((0.3, 0.3, 0.5), (0.05, 0.04, 0.03)), ((0.7, 0.3, 0.5), (0.03, 0.05, 0.04)),
              ((0.3, 0.7, 0.5), (0.04, 0.03, 0.05)), ((0.7, 0.7, 0.5), (0.05, 0.05, 0.035))]
WALL_CONFIGS = list(itertools.product(("plane", "box"), (False, True), (False, True)))


def _wall_inputs(dtype, seed=3):
    """Particles of three materials (radii 0.008-0.012) about each boundary of
    WALL_PLANES and WALL_BOXES, displaced (u) and moving, and the boundaries shifted
    and moving: per plane gaps h from behind it (-0.3 R) through the barrier and a
    light touch (0.995 R) to near (1.05, 1.3 R) and far (2-8 R); per box particles
    deep inside, inside near a face, outside a face, an edge and a corner (touching or
    not) and far. The first 256 (200 far from every boundary, then the boxes') touch
    no plane, so that the kernel's vectorised gap pass of a plane skips that whole
    block of 256 and works on the partial block of the planes' particles after it.
    Returns (x0, u, v, radius, mass, material, mp, wp), wp (8, 16) the rows of
    WALL_PLANES (0-3) and WALL_BOXES (4-7)."""
    rng = np.random.default_rng(seed)
    groups, radii = [], []

    def radius(k):
        mat = rng.integers(0, 3, k)
        return mat, np.array([0.008, 0.01, 0.012])[mat] * rng.uniform(0.97, 1.03, k)

    wall_v = rng.normal(0, 0.3, (8, 3))   # the boundaries' velocities
    shift = wall_v * WALL_T               # and their displacement at t = WALL_T
    for b, (point, normal) in enumerate(WALL_PLANES):
        nrm = np.asarray(normal) / np.linalg.norm(normal)
        t1 = np.cross(nrm, [0.3, 0.5, 0.7])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(nrm, t1)
        h = np.array([-0.3, 0.21, 0.47, 0.69, 0.83, 0.91, 0.953, 0.99, 0.995, 1.05, 1.3, 2.0, 4.0, 8.0])
        mat, R = radius(len(h))
        a, c = rng.uniform(-0.05, 0.05, (2, len(h)))
        groups.append(np.asarray(point) + shift[b] + (h * R)[:, None] * nrm + a[:, None] * t1 + c[:, None] * t2)
        radii.append((mat, R))
    for b, (center, half) in enumerate(WALL_BOXES):
        half = np.asarray(half)
        # per particle, its distances (in R) outside the faces it is moved to, on
        # consecutive axes from a random one: none deep inside, one < 0 inside near a
        # face, one a face, two an edge, three a corner
        gaps = [[], [-0.3], [-0.5], [-0.2], [0.3], [0.6], [0.86], [0.97], [0.5, 0.5],
                [0.45, 0.4, 0.3], [1.2], [1.1, 1.1], [3.0], [4.0, 3.0, 2.0]]
        mat, R = radius(len(gaps))
        rows = []
        for q, out in enumerate(gaps):
            rel = rng.uniform(-0.5, 0.5, 3) * half   # inside, well away from the faces
            k = rng.integers(0, 3)
            for m, g in enumerate(out):
                ax = (k + m) % 3
                rel[ax] = rng.choice([-1.0, 1.0]) * (half[ax] + g * R[q])
            rows.append(rel)
        groups.append(np.asarray(center) + shift[4 + b] + np.array(rows))
        radii.append((mat, R))
    filler = rng.uniform(0.42, 0.58, (200, 3))   # the container's centre: far from all
    fmat, fR = radius(200)
    order = [8] + [4, 5, 6, 7] + [0, 1, 2, 3]   # the filler, the boxes', the planes' particles
    groups.append(filler)
    radii.append((fmat, fR))
    x = np.concatenate([groups[g] for g in order])
    mat = np.concatenate([radii[g][0] for g in order]).astype(np.int32)
    R = np.concatenate([radii[g][1] for g in order])
    n = len(x)
    u = rng.normal(0, 1e-4, (n, 3))
    x0 = x - u
    v = rng.normal(0, 0.5, (n, 3))
    mass = 2500 * 4 / 3 * np.pi * R ** 3 * np.array([1.0, 1.5, 0.8])[mat]
    mp = np.array([[1e7, 3e7, 5e7],        # E'
                   [0.6, 0.8, 0.5],        # contact area factor
                   [0.25, 0.2, 0.3],       # alpha
                   [0.2, 0.1, 0.3],        # damping ratio
                   [0.1, 0.2, 0.05]])      # viscosity ratio
    wp = np.zeros((8, 16))
    for b, (point, shape) in enumerate(WALL_PLANES + WALL_BOXES):
        shape = np.asarray(shape, float)
        wp[b, 0:3], wp[b, 3:6] = point, shift[b]
        wp[b, 6:9] = shape / np.linalg.norm(shape) if b < 4 else shape   # as terms.walls_kernel
        wp[b, 9:12] = wall_v[b]                                          # the boundary's velocity
        # young, damping and viscosity ratios (< 0: the material's), friction
        wp[b, 12:16] = [(1e8, 2e8, 5e7, 1e9)[b % 4], (-1.0, 0.35)[b % 2], (0.2, -1.0)[b % 2],
                        (0.3, 0.5, 0.2, 0.4)[b % 4]]
    f = lambda a: jnp.asarray(a, dtype)
    return f(x0), f(u), f(v), f(R), f(mass), jnp.asarray(mat), f(mp), f(wp)


def _rows_close(a, b, tol, scale_rows):
    """Per particle: max_k |a_ik - b_ik| <= tol * scale_i, scale_i the particle's own
    force magnitude (a deep overlap's barrier force does not hide the others')."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = np.max(np.abs(a - b), axis=1)
    bad = err > tol * scale_rows
    assert not bad.any(), (np.flatnonzero(bad)[:5], err[bad][:5], scale_rows[bad][:5])


def _check_walls(got, ref, dtype, cfg, wp):
    """The walls kernel's results ``got`` against the reference's ``ref``: forces and
    dissipative parts per particle to tol of the particle's force (the dissipative part
    is a difference of forces: f - p_el n), reactions and the three scalars to tol of
    the sum of the magnitudes they add up (float64: 1e-12; float32: WALL_TOL32, the
    kernel summing in double, the reference in float32)."""
    tol = _tol(dtype, WALL_TOL32)
    F, Fd, react, sc = (np.asarray(a, np.float64) for a in ref)
    row = np.maximum(np.max(np.abs(F), axis=1), np.max(np.abs(Fd), axis=1))
    scale = np.where(row > 0, row, 1e-300)
    _rows_close(got[0], F, tol, scale)
    _rows_close(got[1], Fd, tol, scale)
    assert np.all(np.asarray(got[0])[row == 0] == 0) and np.all(np.asarray(got[1])[row == 0] == 0)
    total = float(np.sum(row))
    _close(got[2], react, tol, scale=total)
    speed = float(np.max(np.linalg.norm(np.asarray(wp, np.float64)[:, 9:12], axis=1)))
    _close(got[3][0], sc[0], tol, scale=abs(float(sc[0])))
    _close(got[3][1:], sc[1:], tol, scale=total * speed)   # sums of f . V_b
    # the comparison is not vacuous: some particles touch and some do not, each
    # boundary pushes, the boundaries' motion does work, the dashpot and friction act
    touching = row > 0
    assert 5 <= touching.sum() < len(row) // 2, touching.sum()
    assert np.all(np.max(np.abs(react), axis=1) > 0) and sc[0] > 0 and sc[1] != 0
    if any(d or f for _, d, f in cfg):   # a sizeable part of some particle's force
        assert np.max(np.max(np.abs(Fd), axis=1) / scale) > 10 * WALL_TOL32 and sc[2] != 0
    else:   # no dissipative part: in either only the rounding of f - p_el n
        assert np.all(np.max(np.abs(Fd), axis=1) <= tol * scale)


@pytest.mark.parametrize("kind,damping,friction", WALL_CONFIGS)
def test_walls_kernel_equals_reference(dtype, kind, damping, friction):
    """One rigid boundary of each per-boundary config (plane or box, dashpot on or off,
    Eq. 5 friction on or off), moving and shifted, by the kernel term against
    jax_walls in both precisions: force, dissipative part, reaction and
    (energy, sum f . V_b, sum f_d . V_b), tolerances of _check_walls. Each of the
    config's terms changes some particle's force in the reference by more than 10
    WALL_TOL32 of it here (observed 1e-2 at least), so a kernel that ignored its flag
    would fail."""
    cfg = ((kind, damping, friction),)
    args = _wall_inputs(dtype)
    kern = jax.jit(kernel_walls, static_argnums=0)
    ref_of = jax.jit(jax_walls, static_argnums=0)
    for b in range(4) if kind == "plane" else range(4, 8):   # each plane or box of the scene
        a = (*args[:7], args[7][b:b + 1])
        got, ref = kern(cfg, *a), ref_of(cfg, *a)
        assert got[0].dtype == dtype and ref[0].dtype == dtype
        _check_walls(got, ref, dtype, cfg, a[7])
        if dtype == jnp.float64:   # (the inputs' property: once is enough)
            row = np.maximum(np.max(np.abs(np.asarray(ref[0])), axis=1), 1e-300)
            for on, off in ((damping, (kind, False, friction)), (friction, (kind, damping, False))):
                if on:
                    diff = np.max(np.abs(np.asarray(ref[0] - ref_of((off,), *a)[0])), axis=1)
                    assert np.max(diff / row) > 10 * WALL_TOL32, (b, off)


# four boundaries for one call, planes and boxes alternating, each differing from the
# next in every flag: (rows of _wall_inputs' wp, configs)
WALL_MIX = ([0, 4, 1, 5], (("plane", False, False), ("box", True, True), ("plane", True, False),
                           ("box", False, True)))


def test_walls_kernel_several_boundaries_at_once(dtype):
    """Four boundaries in one call (WALL_MIX: planes and boxes, the flags differing from
    one boundary to the next), kernel against jax_walls: each boundary reads
    its own flags, the boundaries' forces add up and each reaction is its own;
    tolerances of _check_walls."""
    rows, cfg = WALL_MIX
    args = _wall_inputs(dtype)
    args = (*args[:7], args[7][jnp.asarray(rows)])
    got = jax.jit(kernel_walls, static_argnums=0)(cfg, *args)
    ref = jax.jit(jax_walls, static_argnums=0)(cfg, *args)
    _check_walls(got, ref, dtype, cfg, args[7])


def test_kernels_sum_the_virial_of_the_reference(dtype):
    """The virial of a stress evaluation (Eq. 9's W_i = -sum_j f_ij (x) r_ij / 2 - sum_walls
    f_iw (x) r_iw, what the frames' stress is made of) by the contact kernel (every
    flag) and the walls kernel (WALL_MIX) against the pure-JAX terms' virial, to the
    force tolerances (CONTACT_TOL32, WALL_TOL32 of the largest entry in float32): the
    frames are observed with the kernels. A step (stress off) gets no virial."""
    flags = NV.DAMPING | NV.FRICTION | NV.EXCLUSIVE
    model, inp = _contacts_inputs(flags, *_contact_inputs(*_cloud(), dtype=dtype))
    inp = dataclasses.replace(inp, stress=True)
    got = jax.jit(lambda i: T.contacts_kernel(model, i).virial)(inp)
    ref = jax.jit(lambda i: T.contacts(model, i).virial)(inp)
    assert got.shape == ref.shape == (model.n, 3, 3) and float(jnp.max(jnp.abs(ref))) > 0
    _close(got, ref, _tol(dtype, CONTACT_TOL32))
    assert T.contacts_kernel(model, dataclasses.replace(inp, stress=False)).virial is None
    rows, cfg = WALL_MIX
    args = _wall_inputs(dtype)
    model, inp = _walls_inputs(cfg, *args[:7], args[7][jnp.asarray(rows)])
    inp = dataclasses.replace(inp, stress=True)
    got = jax.jit(lambda i: T.walls_kernel(model, i).virial)(inp)
    ref = jax.jit(lambda i: T.walls(model, i).virial)(inp)
    assert got.shape == ref.shape and float(jnp.max(jnp.abs(ref))) > 0
    _close(got, ref, _tol(dtype, WALL_TOL32))


def test_walls_jvp_equals_finite_difference_of_reference(x64):
    """The jvp of the walls kernel (its custom_jvp: the jvp of jax_walls)
    against a central finite difference of jax_walls, float64, a plane and a
    box with dashpot and friction (every term of the law), a random tangent of every float input (positions, displacements,
    velocities, radii, masses, material and boundary parameters). Step 1e-5 of the
    tangent (1e-8 m in position): no particle of _wall_inputs is that close to a kink
    (contact onset, barrier onset and clamp, Coulomb switch, the box's nearest face).
    Tolerance per output: 1e-6 of its largest tangent for the truncation (observed
    <1e-7) plus 4 eps of the largest value it is computed from (the force for the force
    and its dissipative part, the output itself otherwise) over the step, the rounding
    of the difference: the barrier forces of the deep overlaps (~1e7 N) round to ~1e-9,
    which the difference quotient turns into ~1e-4."""
    cfg = (("plane", True, True), ("box", True, True))
    x0, u, v, R, mass, mat, mp, wp = _wall_inputs(jnp.float64)
    wp = wp[jnp.asarray([0, 4])]
    rng = np.random.default_rng(8)
    prim = (x0, u, v, R, mass, mp, wp)
    tang = tuple(jnp.asarray(rng.normal(0, 1, p.shape)) * s for p, s in
                 zip(prim[:5], (1e-3, 1e-3, 0.5, 1e-4, 1e-3)))
    tang = tang + (jnp.asarray(rng.normal(0, 0.01, mp.shape)) * mp,
                   jnp.asarray(rng.normal(0, 0.01, wp.shape)) * (jnp.abs(wp) + 1e-3))
    kern = lambda *p: kernel_walls(cfg, *p[:5], mat, *p[5:])
    refn = jax.jit(lambda *p: jax_walls(cfg, *p[:5], mat, *p[5:]))
    out, dout = jax.jit(lambda p, t: jax.jvp(kern, p, t))(prim, tang)
    _check_walls(out, refn(*prim), jnp.float64, cfg, wp)   # the primal by the kernel
    eps = 1e-5
    plus = refn(*(p + eps * t for p, t in zip(prim, tang)))
    minus = refn(*(p - eps * t for p, t in zip(prim, tang)))
    big = lambda a: float(np.max(np.abs(np.asarray(a))))
    values = (big(out[0]), big(out[0]), big(out[2]), big(out[3]))
    for name, d, hi, lo, value in zip(("force", "dissipative", "reactions", "scalars"), dout, plus,
                                      minus, values):
        fd = (np.asarray(hi) - np.asarray(lo)) / (2 * eps)
        tol = 1e-6 * big(fd) + 4 * np.finfo(np.float64).eps * value / eps
        assert tol < 1e-3 * big(fd), name   # resolves an error of 0.1% of the tangent
        err = float(np.max(np.abs(np.asarray(d) - fd)))
        assert err <= tol, (name, err, tol)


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
    # the stability rule alone (contact_steps = 0): the kernels against the reference
    # over a fixed number of steps, in which the block must reach the bed
    return jd.Scene([grain, rock], [bed, block], [floor, side, blade],
                    run=jd.Run(precision=precision, gravity=(0, 0, -9.81), contact_steps=0))


def _pair(precision="float64"):
    scene = _scene(precision)
    fast, ref = jd.build(scene), jd.build(scene, native=False)
    assert fast.native and not ref.native and not ref.contact_list.native
    return fast, ref


def test_run_with_kernels_equals_pure_jax(x64):
    """The whole step (fracture test, bonds, masked contacts, walls, energy booking)
    with the kernels against the pure-JAX step, 300 steps, bonds breaking."""
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)
    a = jax.jit(fast.run, static_argnums=2)(p, s0, 300, fast.topology())
    b = jax.jit(ref.run, static_argnums=2)(p, ref.init_state(p), 300, ref.topology())
    assert int(jnp.sum(~a.intact)) > 0   # the impact broke bonds
    np.testing.assert_array_equal(np.asarray(a.intact), np.asarray(b.intact))
    assert float(jnp.max(jnp.abs(a.u - b.u))) < 1e-12
    assert float(jnp.max(jnp.abs(a.v - b.v))) < 1e-9
    assert float(b.boundary_work) != 0.0   # the blade did work
    for k in ("dissipated", "boundary_work", "fracture"):
        assert abs(float(getattr(a, k)) - float(getattr(b, k))) <= 1e-9 * max(1.0, abs(float(getattr(b, k))))


def test_gradient_and_vmap_through_kernels(x64):
    """grad and jvp go through the kernels' jvp rule (their pure-JAX reference): the
    gradient equals the pure-JAX model's (1e-8 relative: the same derivative, summed
    in another order); vmap calls the kernel per member, its values the pure-JAX
    model's (1e-9). The reference is one compiled vmap of value_and_grad of the
    pure-JAX model (JAX's own batching) over the three scales."""
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)

    def loss(model, e):
        q = dataclasses.replace(p, e_prime=p.e_prime * e)
        s = model.run(q, s0, 60, model.topology())
        return jnp.sum(s.u[:, 2] ** 2)
    scales = jnp.array([0.9, 1.0, 1.1])
    v_ref, g_ref = jax.jit(jax.vmap(jax.value_and_grad(lambda e: loss(ref, e))))(scales)
    g_fast = jax.jit(jax.grad(lambda e: loss(fast, e)))(1.0)
    assert abs(float(g_fast) - float(g_ref[1])) <= 1e-8 * abs(float(g_ref[1])) and float(g_ref[1]) != 0
    batch = jax.jit(jax.vmap(lambda e: loss(fast, e)))(scales[::2])
    np.testing.assert_allclose(np.asarray(batch), np.asarray(v_ref[::2]), rtol=1e-9)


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
    """The fracture energy of a step (jaxdem.fracture.released) booked from the list of bonds
    that broke (the fused path: jaxdem.native.gone) against the pass over every bond
    (the pure-JAX path), for 0, 1, a few, exactly the list's room and one more than it
    (the fused path then passes over every bond), at a deformed state: equal to 1e-12
    of the value (only the order of the sum differs)."""
    from jaxdem.fracture import released, released_room
    fast, ref = _pair()
    p = fast.params()
    s0 = fast.init_state(p)
    s = jax.jit(fast.run, static_argnums=2)(p, s0, 150, fast.topology())
    s = dataclasses.replace(s, intact=jnp.ones_like(s.intact))   # all intact before
    nb, room = fast.n_bonds, released_room(fast.n_bonds)
    assert room < nb
    rng = np.random.default_rng(5)
    d_fast, d_ref = fast.derived(p), ref.derived(p)
    book = lambda m, d, after, k: jax.jit(lambda s, a: released(m, p, d, s, a, jnp.int32(k)))(s, after)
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
    out by component). Reference: the exact value 0. (An r_e summed over the axis of
    3 differs from the step's r by an ulp on some bonds: residual forces up to 27 N in
    this scene.)"""
    scene = jd.load_scene("beam-impact")
    scene = dataclasses.replace(scene, bodies=[dataclasses.replace(b, velocity=(0.0, 0.0, 0.0))
                                               for b in scene.bodies])
    model = jd.build(scene)
    assert model.native and model.n_bonds > 20000 and scene.run.precision == "float32"
    p = model.params()
    st = model.init_state(p)

    def rest(p, s, topo):
        d = model.run_constants(model.derived(p, topo), s)
        return model.forces(p, d, s.x0, jnp.zeros_like(s.v), 0.0, s.intact, s.nbrs,
                            u=jnp.zeros_like(s.u), fracture_test=model.fused_fracture())
    F, aux = jax.jit(rest)(p, st, model.topology())
    assert float(jnp.max(jnp.abs(F))) == 0.0
    assert float(aux.elastic) == 0.0


@pytest.mark.skipif(shutil.which("objdump") is None, reason="no objdump to read the built library")
@pytest.mark.parametrize("tag", ["F32", "F64"])
def test_bond_kernel_first_pass_is_vectorised(tag):
    # The bond kernel's pass 1 is written branch free so that gcc vectorises it
    # (docs/performance.md, "Data layout"); a conditional that gcc cannot if-convert
    # (a product under a condition that might trap, a float-to-byte conversion under
    # one) makes it fall back to scalar code in silence, about 2x slower at float32.
    # Reference: the built library's machine code: each of the 8 flag variants of
    # bonds_pass1_f uses 256-bit (ymm) registers.
    lib = NV._compile("kernels", tag)
    asm = subprocess.run(["objdump", "-d", "-C", "--no-show-raw-insn", str(lib)], capture_output=True,
                         text=True, check=True).stdout
    ctype = "float" if tag == "F32" else "double"
    bodies = re.findall(rf"<[^\n]*bonds_pass1_f<{ctype}, (\d)>[^\n]*>:\n(.*?)\n\n", asm, flags=re.S)
    assert sorted(int(f) for f, _ in bodies) == list(range(8))
    scalar = [int(f) for f, body in bodies if "ymm" not in body]
    assert scalar == [], f"bonds_pass1_f<{ctype}, F> not vectorised for flag sets {scalar}"
