"""Calibration: the periodic elastic tensor, the finite-specimen virtual
tests, the optax fits and their errors. All float64 (x64 fixture)."""
import dataclasses
import itertools

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem.calibration import (elastic_tensor, fit_elastic, lattice_cell, moduli, periodic_bonds,
                                reachable_nu, specimen_model, specimen_neighbors, uniaxial)
from jaxdem.calibration.arrangements import Cell
from jaxdem.calibration.fit import P_MAX
from jaxdem.calibration.specimen import STRAIN, _setup, measure, solve


def cauchy_born(kind, r_infl, a, p, e_prime):
    """Independent lattice sum: C_ijkl = (1/2V) sum_nb k r^2 n_i n_j n_k n_l over the
    neighbours of one site, k = a r^p (pi/2) E' / r (d = 1), Voigt-indexed."""
    if kind == "cubic":
        basis, cell, vol = np.zeros((1, 3)), 1.0, 1.0
    else:
        cell = np.sqrt(2.0)
        basis = 0.5 * cell * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1]], float)
        vol = cell ** 3 / 4
    rng = range(-4, 5)
    pts = np.array([np.array(s) * cell + b for s in itertools.product(rng, rng, rng) for b in basis])
    r = np.linalg.norm(pts, axis=1)
    nb = pts[(r > 1e-9) & (r <= r_infl / 2 * (1 + 1e-6))]
    C4 = np.zeros((3, 3, 3, 3))
    for v in nb:
        rr = np.linalg.norm(v)
        n = v / rr
        k = a * rr ** p * np.pi / 2 * e_prime / rr
        C4 += 0.5 / vol * k * rr ** 2 * np.einsum("i,j,k,l->ijkl", n, n, n, n)
    vo = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
    return np.array([[C4[i + j] for j in vo] for i in vo])


@pytest.mark.parametrize("kind,r_infl,p", [("cubic", 4.0, 0.0), ("cubic", 3.0, -1.3), ("fcc", 4.0, 0.7)])
def test_periodic_tensor_matches_cauchy_born_sum(x64, kind, r_infl, p):
    # reference: the direct lattice sum above; both are exact, so only rounding differs
    C = np.asarray(elastic_tensor(periodic_bonds(lattice_cell(kind), r_infl), 0.4, p, 2e9))
    np.testing.assert_allclose(C, cauchy_born(kind, r_infl, 0.4, p, 2e9), rtol=1e-10, atol=1e-6 * C.max())


def test_relaxation_vanishes_on_a_bravais_supercell(x64):
    # a 2x2x2 cubic supercell has internal (non-affine) degrees of freedom; by inversion
    # symmetry of a Bravais lattice they do not relax, so C equals the 1-site result
    g = np.array(list(itertools.product(range(2), repeat=3)), float)
    sup = Cell("cubic", g, 2.0)
    C8 = elastic_tensor(periodic_bonds(sup, 4.0), 0.3, -1.0, 1e9)
    C1 = elastic_tensor(periodic_bonds(lattice_cell("cubic"), 4.0), 0.3, -1.0, 1e9)
    np.testing.assert_allclose(C8, C1, rtol=1e-9, atol=1e-9 * float(C1.max()))


def test_central_isotropic_limit_and_cauchy_relation(x64):
    # Cauchy relation C12 = C44 for central forces; where the lattice is isotropic
    # (Zener ratio 1) nu must be 1/4: at r_infl = 5 the cubic lattice is within 1 %
    m = {k: float(v) for k, v in moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 5.0), 1, 0, 1)).items()}
    assert abs(m["C12"] - m["C44"]) < 1e-12 * m["C11"]
    assert abs(m["zener"] - 1) < 0.01 and abs(m["nu_axis"] - 0.25) < 0.0015


def test_specimen_approaches_periodic_tensor_as_it_grows(x64):
    # reference: the exact periodic E, nu; the finite block of plain bonds (no surface
    # completion) differs by its surface (missing bonds in a skin of depth r_infl R), an
    # error that must shrink with size (the completion: tests/test_members.py)
    mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.3, area_exponent=-1.0,
                      tensile_strength=1e6, r_infl=4.0)
    ref = moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 4.0), 0.3, -1.0, 1e9))
    E0, nu0 = float(ref["E_axis"]), float(ref["nu_axis"])
    errs = []
    for n in (4, 5, 6):
        model, vc = specimen_model("cubic", n, mat, surface_correction=False)
        p, nb = model.params(), specimen_neighbors(model)
        u, setup = jax.jit(lambda p: solve(model, p, nbrs=nb))(p)   # compiled: eager cg is slow
        sig, eps = measure(model, p, u, setup, vc)  # whole cross-section
        errs.append(abs(float(sig[2, 2] / eps[2, 2]) / E0 - 1))
    assert errs[0] > errs[1] > errs[2]
    # n = 6, measured in the core at least the bond reach (2 d) from the lateral faces
    core = _setup(model, STRAIN, 0.5, 2.0)[4]
    sig, eps = measure(model, p, u, setup[:1] + (core,) + setup[2:], vc)
    assert abs(float(sig[2, 2] / eps[2, 2]) / E0 - 1) < 0.01
    assert abs(float(-(eps[0, 0] + eps[1, 1]) / (2 * eps[2, 2])) - nu0) < 0.005


def test_specimen_gradient_matches_finite_differences(x64):
    # jax.grad through the cg solve (implicit differentiation) against central FD
    mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.3, tensile_strength=1e6, r_infl=4.0)
    model, vc = specimen_model("cubic", 4, mat)
    nb = specimen_neighbors(model)
    p0 = model.params()
    f = lambda q: uniaxial(model, dataclasses.replace(p0, area_exponent=jnp.atleast_1d(q)), vc,
                           nbrs=nb, margin=0.0, tol=1e-14)["nu"]
    q, h = 0.5, 1e-4
    g = float(jax.jit(jax.grad(f))(q))
    fj = jax.jit(f)                              # one compilation for both FD points
    fd = (float(fj(q + h)) - float(fj(q - h))) / (2 * h)
    assert abs(g - fd) < 1e-5 * abs(fd)  # FD truncation O(h^2) ~ 1e-8 relative; cg tol 1e-14


@pytest.mark.parametrize("factor", [1.5, 0.5])
def test_fit_from_a_start_50_percent_off(x64, factor):
    # targets made by the forward model from known parameters; the fit must reach them
    # within the tolerances (E 0.5 %, nu 0.005) and its gradient must match FD
    pb = periodic_bonds(lattice_cell("cubic"), 4.0)
    a_true, p_true = 0.3, -1.5
    m = moduli(elastic_tensor(pb, a_true, p_true, 30e9))
    E_t, nu_t = float(m["E_axis"]), float(m["nu_axis"])
    f = fit_elastic("cubic", 4.0, E_t, nu_t, bar_modulus=30e9, start=(factor * a_true, factor * p_true))
    check = moduli(elastic_tensor(pb, f.area_factor, f.area_exponent, f.bar_modulus))
    assert abs(float(check["E_axis"]) / E_t - 1) < 0.005
    assert abs(float(check["nu_axis"]) - nu_t) < 0.005
    assert f.iterations < 100
    assert f.grad_check["max_rel_diff"] < 1e-6


def test_unreachable_poisson_names_the_range(x64):
    pb = periodic_bonds(lattice_cell("fcc"), 4.0)
    lo, hi, _, _ = reachable_nu(pb, "axis")
    with pytest.raises(jd.SceneError) as e:
        fit_elastic("fcc", 4.0, 30e9, 0.18)
    msg = str(e.value)
    assert "poisson = 0.18" in msg and f"[{lo:.4f}, {hi:.4f}]" in msg
    # the range is the range of nu(p) at the ends and inside of p in [-P_MAX, P_MAX]
    inside = np.asarray(jax.vmap(lambda p: moduli(elastic_tensor(pb, 1.0, p, 1.0))["nu_axis"])(
        jnp.linspace(-P_MAX, P_MAX, 7)))
    assert lo <= inside.min() + 1e-9 and inside.max() <= hi + 1e-9 and 0.18 < lo
    with pytest.raises(jd.SceneError, match="r_infl = 2.0"):
        fit_elastic("cubic", 2.0, 30e9, 0.2)  # nearest-neighbour cubic: no shear stiffness


def test_model_bond_stiffness_uses_area_exponent(x64):
    # reference: A_ij E' = a (r_e / d)^p pi (d_i + d_j)^2 / 8 E' written out here
    def scene(p):
        mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.4, area_exponent=p,
                          tensile_strength=1e6, r_infl=4.0)
        body = jd.Body("b", "m", lattice="cubic", lo=(0, 0, 0), hi=(0.06, 0.06, 0.06), radius=0.01)
        return jd.Scene([mat], [body], run=jd.Run(precision="float64", surface_correction=False))
    m0, m1 = jd.build(scene(0.0)), jd.build(scene(-2.0))
    ae0 = np.asarray(m0.derived(m0.params()).bond.ae)
    ae1 = np.asarray(m1.derived(m1.params()).bond.ae)
    A0 = np.pi * 0.04 ** 2 / 8
    assert np.array_equal(ae0, np.full_like(ae0, 0.4 * A0 * 1e9))  # p = 0: the paper's A = a A0
    np.testing.assert_allclose(ae1, 0.4 * A0 * 1e9 * (m1.a["r_e"] / 0.02) ** -2.0, rtol=1e-14)
    assert m1.dt_info["limit"] > m0.dt_info["limit"]  # softer far bonds: a longer stable step


def test_tension_strength_scales_with_critical_strain_and_fit_hits_target(x64):
    from jaxdem.calibration import fit_strength, tension_to_failure
    mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.3, tensile_strength=1e6, r_infl=4.0)
    model, vc = specimen_model("cubic", 4, mat, n_z=8)
    p = model.params()
    ft, it, gc, rec = fit_strength(model, p, vc, 7e5, margin=0.0)
    s1 = rec["events"][rec["peak_event"]]["stress"]  # strength at f_t = 1e6
    s3, _, rec3 = tension_to_failure(model, dataclasses.replace(p, tensile_strength=jnp.array([ft])), vc,
                                     margin=0.0)
    # the re-run from intact reaches the target; gradient of the fit loss matches FD
    assert abs(float(s3) / 7e5 - 1) < 1e-6 and gc["max_rel_diff"] < 1e-5
    # linear-brittle bonds at small strain: the strength is linear in eps_c (to O(eps)),
    # and the damage sequence of the re-run is the same
    assert abs(float(s3) / s1 - ft / 1e6) < 1e-5 * ft / 1e6
    assert rec3["peak_event"] == rec["peak_event"]
