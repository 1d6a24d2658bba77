"""Small bond strains in float32 (Eq. 3, jaxdem.potential.bond_stretch).

A bond's strain is computed from its reference vector d0 = X_i - X_j and displacement
difference du = u_i - u_j, u = (2 d0.du + du.du) / ((r + r_e) r_e), not from the
difference r - r_e of two rounded lengths, which keeps only eps32 / eps of a strain eps
(eps32 = 6e-8: ~6 % at 1e-6). References: the r-form strain of the same configuration
in float64 (its own rounding, 1e-16 / eps, is below 1e-8 of the strain here), finite
differences in float64, and the energy of a free, undamped block, which the leapfrog
keeps to ~1e-7 in float64.
"""
import types

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jaxdem import native as NV
from jaxdem import terms as T
from jaxdem.benchmarks.strain_drift import drift
from jaxdem.derive import BondData, Derived
from jaxdem.inverse import bond_strain

#: float32 against float64: 1e-3 of the strain (observed 1.5e-6, 7e-6, 1.9e-5 at 1e-5,
#: 1e-6, 1e-7, the rounding of du under the common displacement; the r-form's error is
#: eps32 / eps: observed 1e-2, 0.11, 1)
STRAIN_TOL = 1e-3
STRAINS = (1e-5, 1e-6, 1e-7)
AE = 1e5   # A E' [N]
LENGTHS = (2e-3, 0.07, 1.3)   # r_e [m]


def _directions():
    rng = np.random.default_rng(1)
    d = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (1, -2, 0.5)] + list(rng.normal(size=(3, 3)))
    d = np.asarray(d, np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _bonds(eps):
    """Separate bonds (particles 2b, 2b + 1) of every direction and length, centred away
    from the origin, stretched by about ``eps`` along the bond plus a transverse part
    (0.3 sqrt(eps) r_e: a rotation that adds ~0.045 eps through du.du), on a common
    displacement 20 |du| (a moving body). Returns float32 (x0, u) and the float64
    reference strain of the float32 configuration (r-form, float64)."""
    rng = np.random.default_rng(2)
    x0, u = [], []
    for k, (n, L) in enumerate([(n, L) for n in _directions() for L in LENGTHS]):
        perp = np.cross(n, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        c = np.array([0.4, -0.25, 0.9]) + 0.1 * rng.normal(size=3)
        du = eps * L * n + 0.3 * np.sqrt(eps) * L * perp
        cu = 20 * np.linalg.norm(du) * rng.normal(size=3) / np.sqrt(3)
        x0 += [c + 0.5 * L * n, c - 0.5 * L * n]
        u += [cu + 0.5 * du, cu - 0.5 * du]
    x0, u = np.asarray(x0, np.float32), np.asarray(u, np.float32)
    X, U = x0.astype(np.float64), u.astype(np.float64)   # the same configuration
    d0, d = X[0::2] - X[1::2], (X[0::2] - X[1::2]) + (U[0::2] - U[1::2])
    r_e, r = np.linalg.norm(d0, axis=1), np.linalg.norm(d, axis=1)
    s = (r - r_e) / r_e
    return x0, u, s + 0.5 * s * s, d / r[:, None]


def _inputs(x0, u, native):
    """The bond term's model stand-in and Inputs: the reference bond vectors dX and
    r_e = |dX| as jaxdem.derive.bond_data computes them (in the working precision);
    ``native`` "d0": the kernel given x0_i - x0_j (a run's constant, no x0 gathered)."""
    x0, u = jnp.asarray(x0), jnp.asarray(u)
    nb = x0.shape[0] // 2
    i, j = jnp.arange(0, 2 * nb, 2, dtype=jnp.int32), jnp.arange(1, 2 * nb, 2, dtype=jnp.int32)
    d0 = x0[i] - x0[j]
    r_e = jnp.sqrt(d0[:, 0] * d0[:, 0] + d0[:, 1] * d0[:, 1] + d0[:, 2] * d0[:, 2])
    one = jnp.ones(nb, x0.dtype)
    bond = BondData(pairs=None, i=i, j=j, r_e=r_e, rbar=0.5 * r_e, ae=AE * one, alpha=0.25 * one,
                    c=0 * one, eps_c=jnp.inf * one, band=None, kd=0 * one,
                    d0=jnp.transpose(d0) if native == "d0" else None, dX=d0)
    d = Derived(mass=None, inv_mass=None, radius=None, material=None, volume=None, pair=None,
                f_load=None, f_ext=None, bond=bond)
    feats = types.SimpleNamespace(pair_damping=False, damage_band=False)
    model = types.SimpleNamespace(n=2 * nb, features=feats, native=bool(native))
    return model, T.Inputs(params=None, d=d, x0=x0, u=u, v=jnp.zeros_like(u), t=0.0,
                           intact=jnp.ones(nb, bool), nbrs=None)


TERMS = ["jax"] + (["kernel", "kernel-d0"] if NV.available() else [])


@pytest.mark.parametrize("eps", STRAINS)
def test_float32_bond_strain_matches_float64(eps):
    """Bonds of 8 orientations and 3 lengths (2 mm to 1.3 m) at strains 1e-5, 1e-6,
    1e-7: the strain the float32 bond term acts with (its force on i over A E', along
    the float64 bond direction), its energy, and inverse.bond_strain, by the JAX term
    and the fused kernel (d0 gathered and given), each within STRAIN_TOL of the
    float64 r-form strain of the same float32 configuration. The r-form in float32
    misses that tolerance at 1e-6 and 1e-7 (the cancellation this replaces)."""
    x0, u, ref, n = _bonds(eps)
    assert np.all(np.abs(ref / eps - 1) < 0.1)   # the strains are about eps
    e_ref = AE * np.linalg.norm(x0[0::2].astype(np.float64) - x0[1::2], axis=1) * (ref ** 2 / 2)
    with jax.enable_x64(False):
        for path in TERMS:
            model, inp = _inputs(x0, u, {"jax": False, "kernel": True, "kernel-d0": "d0"}[path])
            term = T.bonds if path == "jax" else T.bonds_kernel
            c = jax.jit(lambda inp: term(model, inp))(inp)
            assert c.force.dtype == jnp.float32
            F = np.asarray(c.force, np.float64)[0::2]
            got = -np.sum(F * n, axis=1) / AE
            err = np.max(np.abs(got / ref - 1))
            assert err < STRAIN_TOL, (path, eps, err)
            # the energy A E' r_e (u^2/2 + u^3/6): ~eps^2, twice the strain's relative error
            assert abs(float(c.elastic) / np.sum(e_ref) - 1) < 2 * STRAIN_TOL, (path, float(c.elastic))
            # at the reference configuration: no strain at all (d0.d0 - r_e^2 is not rounding)
            rest = jax.jit(lambda inp: term(model, inp))(T.Inputs(**{**vars(inp), "u": 0 * inp.u}))
            assert float(jnp.max(jnp.abs(rest.force))) == 0.0 and float(rest.elastic) == 0.0, path
        model, inp = _inputs(x0, u, False)
        got = np.asarray(bond_strain(model, inp.d, inp), np.float64)
        assert np.max(np.abs(got / ref - 1)) < STRAIN_TOL
        # the r-form of two float32 lengths
        X, U = jnp.asarray(x0), jnp.asarray(u)
        r = jnp.linalg.norm((X[0::2] - X[1::2]) + (U[0::2] - U[1::2]), axis=1)
        s = (r - inp.d.bond.r_e) / inp.d.bond.r_e
        old = np.asarray(s + 0.5 * s * s, np.float64)
        if eps <= 1e-6:
            assert np.max(np.abs(old / ref - 1)) > 10 * STRAIN_TOL


def test_bond_term_derivatives_match_finite_differences(x64):
    """float64: the bond term's force is minus the gradient of its energy in u, and the
    gradient and the jvp of the force (the stiffness, what the kernel term's derivatives
    are: terms.with_derivatives_of) match central finite differences, at strains from
    1e-6 to 1e-2 with transverse parts (du.du matters) and a compressed bond."""
    rng = np.random.default_rng(3)
    x0, u = [], []
    for k, s in enumerate((1e-6, 1e-4, 1e-2, -2e-2, 5e-3)):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        L = 0.05 * (1 + k)
        x0 += [k * np.ones(3) + 0.5 * L * n, k * np.ones(3) - 0.5 * L * n]
        du = s * L * n + 0.1 * abs(s) ** 0.5 * L * np.cross(n, rng.normal(size=3))
        u += [0.5 * du, -0.5 * du]
    x0, u = np.asarray(x0), np.asarray(u)
    model, inp = _inputs(x0, u, False)
    assert inp.u.dtype == jnp.float64

    def at(du):
        return T.bonds(model, T.Inputs(**{**vars(inp), "u": inp.u + du}))

    energy = jax.jit(lambda du: at(du).elastic)
    force = jax.jit(lambda du: at(du).force)
    zero = jnp.zeros_like(inp.u)
    g = np.asarray(jax.grad(energy)(zero))
    F = np.asarray(force(zero))
    np.testing.assert_allclose(-g, F, rtol=0, atol=1e-10 * np.max(np.abs(F)))
    # positions given as x0 = x, u = 0 (Model.forces without u): the same forces, from
    # (x_i - x_j - dX) (JAX and the kernel gathering x0)
    moved = T.Inputs(**{**vars(inp), "x0": inp.x0 + inp.u, "u": zero})
    for term in [T.bonds] + ([T.bonds_kernel] if NV.available() else []):
        np.testing.assert_allclose(np.asarray(term(model, moved).force), F, rtol=0,
                                   atol=1e-9 * np.max(np.abs(F)))
    h = 1e-9   # [m]: truncation ~h^2 E''', rounding ~1e-16 E / h, both far below 1e-6 of F
    fd = np.zeros_like(g)
    for a in range(u.shape[0]):
        for b in range(3):
            e = np.zeros_like(u)
            e[a, b] = h
            fd[a, b] = (float(energy(e)) - float(energy(-e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6 * np.max(np.abs(g)))
    t = jnp.asarray(rng.normal(size=u.shape)) * 1e-3
    dF = np.asarray(jax.jvp(force, (zero,), (t,))[1])
    fd = (np.asarray(force(h * t)) - np.asarray(force(-h * t))) / (2 * h)
    np.testing.assert_allclose(dF, fd, rtol=0, atol=1e-6 * np.max(np.abs(dF)))


#: the energy target, 1e-4 of the initial kinetic energy over 1e5 steps, scaled
#: linearly to the steps run here (the r-form's drift grew linearly: 13 % over 2e4
#: steps of this block)
DRIFT_TARGET, DRIFT_STEPS = 1e-4, 100_000


def test_free_block_energy_drift_float32():
    """A free, undamped 4 x 4 x 4 bonded block (564 bonds, no fracture, zero momentum
    and angular momentum) vibrating at bond strains of ~1e-5 in float32 keeps
    kinetic_leapfrog + elastic to DRIFT_TARGET x steps / DRIFT_STEPS of its kinetic
    energy (observed 5.7e-7 over 2e4 steps, as float64's 1.7e-7; the r-form strain
    gained 13 % over these steps). The full 1e5 steps:
    ``python -m jaxdem.benchmarks.strain_drift`` (docs/speed-accuracy.md)."""
    steps = 20_000   # 0.7 s of stepping; the build and the compile are the rest
    row = drift("float32", steps, 20, 1e-5)
    assert row["bonds"] == 564 and row["bonds_intact"] and row["steps"] == steps
    assert row["end_strain_max"] > 1e-6   # the block vibrates at the strains of the target
    assert row["drift"] < DRIFT_TARGET * steps / DRIFT_STEPS, row
