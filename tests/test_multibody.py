"""The optional non-central multibody term (jaxdem.multibody).

References: the term's own energy by autodiff (forces = -grad W), objectivity (a rigid
rotation stores no energy), the analytic isotropic shear phi G it adds to the Cauchy-
Born tensor of a Bravais lattice, leapfrog energy conservation (also through bond
fracture), the autodiff Hessian (stability limit), and the finite-specimen virtual
test against the periodic tensor. All float64 (x64 fixture)."""
import dataclasses
import re

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem.calibration import (elastic_tensor, fit_elastic, lattice_cell, make_cell, moduli,
                                periodic_bonds, specimen_model, specimen_neighbors, uniaxial)
from jaxdem.io import total_energy
from conftest import run_frames


def block(g=0.3, n=4, ft=np.inf, **run):
    mat = jd.Material("solid", density=2300.0, young=3e10, tensile_strength=ft, r_infl=4.0,
                      area_factor=0.15, multibody_shear=g)
    h = 0.07 * n
    body = jd.Body("block", "solid", lattice="cubic", lo=(0, 0, 0), hi=(h, h, h), radius=0.035)
    return jd.Scene([mat], [body], run=jd.Run(precision="float64", **run))


def test_forces_are_minus_gradient_and_objective(x64):
    model = jd.build(block(n=3))
    assert model.features.multibody
    p = model.params()
    d = model.derived(p)
    st = model.init_state(p)
    rng = np.random.default_rng(0)
    x0 = np.asarray(st.x)

    def energy(u):
        return model.forces(p, d, jnp.asarray(x0), jnp.zeros_like(st.x), 0.0, st.intact, st.nbrs,
                            u=u)[1].elastic

    u = jnp.asarray(rng.normal(size=x0.shape) * 2e-4)
    F = model.forces(p, d, jnp.asarray(x0), jnp.zeros_like(st.x), 0.0, st.intact, st.nbrs, u=u)[0]
    G = -jax.jit(jax.grad(energy))(u)
    scale = float(jnp.max(jnp.abs(G)))
    assert float(jnp.max(jnp.abs(F - G))) < 1e-10 * scale
    # the energy is objective, so its forces carry no net force or torque
    x = x0 + np.asarray(u)
    assert np.abs(np.asarray(F).sum(0)).max() < 1e-9 * scale
    assert np.abs(np.cross(x - x.mean(0), np.asarray(F)).sum(0)).max() < 1e-9 * scale * 0.21
    # a rigid rotation by 40 degrees: no energy, no force (to rounding of the 1e6 N scale)
    th = np.radians(40.0)
    Rm = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1.0]])
    c = x0.mean(0)
    ur = jnp.asarray((x0 - c) @ Rm.T + c - x0)
    Fr, aux = model.forces(p, d, jnp.asarray(x0), jnp.zeros_like(st.x), 0.0, st.intact, st.nbrs, u=ur)
    assert abs(float(aux.multibody_energy)) < 1e-18 * float(energy(u)) + 1e-20
    assert float(jnp.max(jnp.abs(Fr))) < 1e-8 * scale


def test_periodic_tensor_gains_the_isotropic_shear_phi_g(x64, kind="cubic"):
    # for a Bravais lattice F_p = I + eps exactly, so the term adds 2 phi G dev:
    # C11 += 4/3 phi G, C12 -= 2/3 phi G, C44 += phi G with G = g E', phi = N pi/6 / V
    pb = periodic_bonds(lattice_cell(kind), 4.0)
    g, ep = 0.2, 3e9
    C0 = np.asarray(elastic_tensor(pb, 0.3, -0.5, ep))
    C1 = np.asarray(elastic_tensor(pb, 0.3, -0.5, ep, multibody_shear=g))
    G = pb.n_sites * np.pi / 6 / pb.volume * g * ep
    D = np.zeros((6, 6))
    D[:3, :3] = -2 / 3 * G
    D[range(3), range(3)] = 4 / 3 * G
    D[range(3, 6), range(3, 6)] = G
    np.testing.assert_allclose(C1 - C0, D, atol=1e-12 * np.abs(C0).max())


def test_energy_conserved_with_multibody(x64):
    # undamped, unbroken: the leapfrog conserves kinetic_leapfrog + elastic to O(dt^2);
    # at 0.1 x the estimated limit the drift of the central-bond block is ~3e-9
    model = jd.build(block())
    sc = dataclasses.replace(model.scene, run=dataclasses.replace(model.scene.run,
                                                                  dt=0.1 * model.dt_info["limit"]))
    model = jd.build(sc)
    p = model.params()
    v0 = np.random.default_rng(1).normal(size=(model.n, 3)) * 0.01
    st = model.init_state(p, velocity=v0 - v0.mean(0))
    _, fr, _ = run_frames(model, p, st, 40, 50, 50)
    tot = fr["kinetic_leapfrog"] + fr["elastic"]
    assert np.max(np.abs(tot - tot[0])) < 1e-6 * tot[0]


def test_fracture_booking_balances_the_multibody_energy(x64):
    # a block torn apart by an initial stretching velocity: bonds break and the multibody
    # energy of their particles jumps; the booking of jaxdem.fracture.released_multibody keeps
    # total_energy (io.total_energy) constant. Without it the error is the jump itself.
    sc = block(g=0.5, ft=3e6)
    model = jd.build(sc)
    model = jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=0.2 * model.dt_info["limit"])))
    p = model.params()
    x = np.asarray(model.a["position"])
    v = np.zeros_like(x)
    v[:, 2] = 5.0 * (x[:, 2] - x[:, 2].mean()) / 0.28         # 5 m/s across the block
    _, fr, _ = run_frames(model, p, model.init_state(p, velocity=v), 30, 20, 20)
    broken = ~fr["bond_intact"][-1]
    assert 0.3 * broken.size < broken.sum() < 0.9 * broken.size   # a partial fracture
    e = total_energy(fr)
    assert fr["fracture"][-1] > 0.1 * fr["kinetic_leapfrog"][0]
    # measured: 2e-6 of the fracture energy (float64, 0.2 x the limit)
    assert np.max(np.abs(e - e[0])) < 1e-4 * fr["fracture"][-1]


def test_stable_dt_bound_holds_with_multibody(x64, g=0.5):
    # reference: 2 / omega_max of M^-1/2 K M^-1/2, K the autodiff Hessian of the energy
    # (the central-bond case is tests/test_timestep.py)
    model = jd.build(block(g=g, n=3))
    p = model.params()
    d = model.derived(p)
    st = model.init_state(p)

    def energy(xf):
        return model.forces(p, d, xf.reshape(-1, 3), jnp.zeros_like(st.x), 0.0, st.intact,
                            st.nbrs)[1].elastic

    K = np.asarray(jax.jit(jax.hessian(energy))(st.x.reshape(-1)))
    mi = np.repeat(1 / np.sqrt(np.asarray(d.mass)), 3)
    exact = 2 / np.sqrt(np.linalg.eigvalsh(mi[:, None] * K * mi[None, :]).max())
    est = model.dt_info["limit"]
    assert 0.3 * exact <= est <= exact


def test_multibody_compiled_only_when_on(x64):
    # the term sits under jax.named_scope("multibody"), visible in the lowered program
    for g, present in ((0.0, False), (0.3, True)):
        model = jd.build(block(g=g, n=3))
        p = model.params()
        st = model.init_state(p)
        low = jax.jit(lambda p, s, t: model.run(p, s, 2, t)).lower(p, st, model.topology()).as_text(debug_info=True)
        # the scope opens a location name ("multibody/...") or nests in one (".../multibody/...")
        assert bool(re.search(r'[/"]multibody/', low)) is present
        assert model.features.multibody is present


def test_specimen_with_multibody_matches_the_periodic_tensor(x64):
    # the finite-specimen test runs the dynamics' forces; the periodic tensor runs the
    # cell energy: both must see the same term (core of a 6^3 block: E 1 %, nu 0.005,
    # the surface tolerances of the central-bond test)
    a, g = 0.12, 0.13
    ref = moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 4.0), a, 0.0, 3e10, multibody_shear=g))
    mat = jd.Material("m", density=2300.0, young=3e10, area_factor=a, multibody_shear=g,
                      tensile_strength=1e6, r_infl=4.0)
    model, vc = specimen_model("cubic", 6, mat)
    nb = specimen_neighbors(model)
    r = jax.jit(lambda p: uniaxial(model, p, vc, nbrs=nb))(model.params())   # compiled: eager cg is slow
    assert abs(float(r["E"]) / float(ref["E_axis"]) - 1) < 0.01
    assert abs(float(r["nu"]) - float(ref["nu_axis"])) < 0.005
    # and the term matters here: central bonds alone give nu = 0.2217 on this lattice
    assert float(ref["nu_axis"]) < 0.2


def test_multibody_fit_reaches_nu_below_the_central_limit(x64, factor=0.5):
    # targets made by the forward model from known (a, g) at p = 0, where central bonds
    # alone give nu = 0.2217 on the cubic lattice; from a start 50 % off in (a, g) (the
    # central-bond fit is tested from both sides in tests/test_calibration.py) the
    # fit reaches E within 0.5 % and nu within 0.005, and its gradient matches FD
    pb = periodic_bonds(lattice_cell("cubic"), 4.0)
    a_true, g_true = 0.12, 0.13
    m = moduli(elastic_tensor(pb, a_true, 0.0, 30e9, multibody_shear=g_true))
    E_t, nu_t = float(m["E_axis"]), float(m["nu_axis"])
    assert nu_t < 0.19
    f = fit_elastic("cubic", 4.0, E_t, nu_t, multibody=True, bar_modulus=30e9,
                    start=(factor * a_true, factor * g_true))
    m = moduli(elastic_tensor(pb, f.area_factor, 0.0, f.bar_modulus, multibody_shear=f.multibody_shear))
    assert abs(float(m["E_axis"]) / E_t - 1) < 0.005 and abs(float(m["nu_axis"]) - nu_t) < 0.005
    assert f.iterations < 100 and f.grad_check["max_rel_diff"] < 1e-6
    # less anisotropic than the central-bond fit of a similar nu (Zener 0.5625 at 0.18)
    assert 0.8 < f.moduli["zener"] < 0.9


def test_term_keeps_a_random_packing_isotropic_while_lowering_nu(x64):
    # a random dense packing is isotropic with central bonds (nu ~ 1/4, Zener ~ 1 up to
    # the sample's own anisotropy); the term adds an isotropic shear, so nu falls below
    # 0.2 and the Zener ratio moves toward 1, never away (reference: central bonds)
    pb = periodic_bonds(make_cell("random", n_random=32, seed=0), 4.0)
    m0 = moduli(elastic_tensor(pb, 1.0, 0.0, 1.0))
    m1 = moduli(elastic_tensor(pb, 1.0, 0.0, 1.0, multibody_shear=2.0))
    assert abs(float(m0["nu_hill"]) - 0.25) < 0.01 and float(m1["nu_hill"]) < 0.2
    assert abs(float(m1["zener"]) - 1) <= abs(float(m0["zener"]) - 1)
    # above the central value the term cannot help: the message gives the range
    with pytest.raises(jd.SceneError, match=r"poisson = 0.3.*with the multibody term"):
        fit_elastic("random", 4.0, 30e9, 0.3, multibody=True, cell=make_cell("random", n_random=32, seed=0))


def test_negative_multibody_shear_is_refused():
    with pytest.raises(jd.SceneError, match=r"materials\.solid\.multibody_shear = -0\.1"):
        jd.build(block(g=-0.1, n=2))


def test_calibrated_multibody_concrete_file_reproduces_e_and_nu(x64):
    # calibration/concrete_multibody.toml (made by calibration/multibody_study.py):
    # recomputed here from its parameters with the periodic tensor, within the issue's
    # 2 % / 0.01 (its specimen values are in the file: E +0.18 %, nu 0.1796, f_t 2.700 MPa)
    from pathlib import Path
    from jaxdem.calibration import read_material
    mat = read_material(Path(__file__).resolve().parents[1] / "calibration" / "concrete_multibody.toml",
                        "concrete_multibody")
    assert mat.multibody_shear > 0
    m = moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), mat.r_infl), mat.area_factor,
                              mat.area_exponent, mat.e_prime, multibody_shear=mat.multibody_shear))
    assert abs(float(m["E_axis"]) / 30e9 - 1) < 0.02 and abs(float(m["nu_axis"]) - 0.18) < 0.01
