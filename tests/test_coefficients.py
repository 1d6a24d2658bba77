"""One home for the coefficients: the stiffness the stable-step estimate
(jaxdem.timestep) uses for each contact kind is the stiffness of the force the step
computes. Reference: the derivative of the step's own force (jax.jacfwd of
Model.forces, the pure-JAX terms, float64) at the pair's reference distance, where the
bar of Eq. 4 is linear (k = A E' / r_ref) and the barrier is off. Equal to 1e-8
(relative): a contact is evaluated a relative 1e-10 inside touching (at touching it is
off), where the large-displacement term u^2/2 changes the slope by that much; the
rest is float64 round-off."""
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import timestep

R = 0.01
MATS = [jd.Material("soft", density=2000.0, young=1e7, contact_area_factor=0.8, penetration_fraction=0.2),
        jd.Material("hard", density=7800.0, young=2e8, contact_area_factor=1.2, penetration_fraction=0.3),
        jd.Material("glued", density=2400.0, young=3e8, tensile_strength=1e6, r_infl=2.5, area_factor=0.7,
                    area_exponent=1.5)]


def _stiffness_of_force(model, i):
    """k = -dF_i / dx_i along the line of centres (the x axis), by forward-mode AD."""
    p = model.params()
    st = model.init_state(p)
    d = model.derived(p)

    def f(ux):
        u = jnp.zeros_like(st.x0).at[i, 0].set(ux)
        F, _ = model.forces(p, d, st.x0, jnp.zeros_like(st.x0), 0.0, st.intact, st.nbrs, u=u)
        return F[i, 0]
    return -float(jax.jacfwd(f)(0.0))


@pytest.mark.parametrize("a,b", [(0, 0), (0, 1), (1, 1)])
def test_contact_stiffness_of_estimate_is_the_force_stiffness(x64, a, b):
    """Grain-grain contact of every material pair (mixed E' in series, a_c by the mean)."""
    gap = 2 * R * (1 - 1e-10)
    bodies = [jd.Body("p", MATS[a].name, lattice="explicit", positions=[[0.0, 0, 0]], radius=R),
              jd.Body("q", MATS[b].name, lattice="explicit", positions=[[gap, 0, 0]], radius=R)]
    scene = jd.Scene(MATS[:2], bodies, [], run=jd.Run(precision="float64", dt=1e-7))
    model = jd.build(scene, native=False)
    k_force = _stiffness_of_force(model, 0)
    k_est = timestep.contact_stiffness(model.a["radius"], model.a["material"], model.a["params"])
    assert k_est[0, b] == pytest.approx(k_force, rel=1e-8)
    assert k_force == pytest.approx(K.stiffness(K.contact_ae(
        0.5 * (MATS[a].contact_area_factor + MATS[b].contact_area_factor),
        K.series_modulus(MATS[a].young, MATS[b].young), R, R), 2 * R), rel=1e-8)


@pytest.mark.parametrize("m", [0, 1])
def test_wall_stiffness_of_estimate_is_the_force_stiffness(x64, m):
    """Grain-plane contact (the mirror pair: k = a_c A0 E' / R, E' in series with the
    plane's E)."""
    body = jd.Body("p", MATS[m].name, lattice="explicit", positions=[[R * (1 - 1e-10), 0, 0]], radius=R)
    floor = jd.Plane("wall", point=(0, 0, 0), normal=(1, 0, 0), young=5e7)
    scene = jd.Scene([MATS[m]], [body], [floor], run=jd.Run(precision="float64", dt=1e-7))
    model = jd.build(scene, native=False)
    k_force = _stiffness_of_force(model, 0)
    k_est = timestep.wall_stiffness(model.a["radius"], model.a["material"], model.a["params"], 5e7)
    assert k_est[0] == pytest.approx(k_force, rel=1e-8)


def test_bond_stiffness_of_estimate_is_the_force_stiffness(x64):
    """A bond (area a (r_e / 2 rbar)^p A0, E' of its material) at its rest length."""
    pos = [[0.0, 0, 0], [2 * R, 0, 0]]
    body = jd.Body("bar", "glued", lattice="explicit", positions=pos, radius=R)
    scene = jd.Scene([MATS[2]], [body], [], run=jd.Run(precision="float64", dt=1e-7))
    model = jd.build(scene, native=False)
    assert model.n_bonds == 1
    k_force = _stiffness_of_force(model, 1)
    k_est = timestep.bond_stiffness(model.a["radius"], model.a["material"], model.a["pairs"],
                                    model.a["r_e"], model.a["params"])
    assert k_est[0] == pytest.approx(k_force, rel=1e-8)


def test_completed_bond_stiffness_of_estimate_is_the_force_stiffness(x64):
    """Two particles of a cubic lattice body: each end misses its opposite partner, so
    with the surface completion (jaxdem.bonds.bond_completion) the bond counts twice,
    in the force and in the estimate alike."""
    body = jd.Body("bar", "glued", lattice="cubic", lo=(0, 0, 0), hi=(4 * R, 2 * R, 2 * R), radius=R)
    scene = jd.Scene([MATS[2]], [body], [], run=jd.Run(precision="float64", dt=1e-7))
    model = jd.build(scene, native=False)
    assert model.n_bonds == 1 and model.a["completion"].tolist() == [[2.0, 2.0]]
    k_force = _stiffness_of_force(model, 1)
    k_est = timestep.bond_stiffness(model.a["radius"], model.a["material"], model.a["pairs"],
                                    model.a["r_e"], model.a["params"], model.a["completion"])
    plain = K.stiffness(K.bond_ae(0.7, 1.5, 2 * R, R, R, 3e8), 2 * R)
    assert k_est[0] == pytest.approx(k_force, rel=1e-8) and k_force == pytest.approx(2 * plain, rel=1e-8)
