"""Bonds and fracture: bonds made within r_infl, broken irreversibly at eps_c = f_t / E,
a broken pair acting as a contact.

References: the breaking rule evaluated by hand (NumPy) on every recorded step; the
contact law of jaxdem.potential for the broken pair; lattice shell counting."""
import numpy as np
import pytest

import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import potential as P
from conftest import run_frames

D = 0.02


def test_influence_shell_is_inclusive_with_tolerance():
    # cubic lattice, r_infl = 2d (4 R): shells at d, sqrt2 d, sqrt3 d and 2d -> 32
    # neighbours for an interior particle; 26 if the 2d shell were left out.
    for r_infl, expected in ((4.0, 32), (4.0 * (1 - 1e-3), 26), (2.0, 6), (2 * np.sqrt(2), 18)):
        mat = jd.Material("s", density=1000.0, young=1e9, tensile_strength=1e6, r_infl=r_infl)
        body = jd.Body("b", "s", lattice="cubic", lo=(0, 0, 0), hi=(5 * D, 5 * D, 5 * D), radius=D / 2)
        model = jd.build(jd.Scene([mat], [body]))
        centre = int(np.argmin(np.linalg.norm(model.a["position"] - 2.5 * D, axis=1)))
        assert np.count_nonzero(model.a["pairs"] == centre) == expected


def bar_scene(f_t=3e5, E=1e8):
    mat = jd.Material("s", density=2000.0, young=E, tensile_strength=f_t, r_infl=2.0)
    body = jd.Body("bar", "s", lattice="cubic", lo=(0, 0, 0), hi=(10 * D, D, D), radius=D / 2)
    return jd.Scene([mat], [body], run=jd.Run(precision="float64")), f_t / E


def test_bar_pulled_apart_breaks_at_critical_strain_and_never_heals(x64):
    sc, eps_c = bar_scene()
    model = jd.build(sc)
    assert model.n_bonds == 9
    p = model.params()
    v = np.zeros((model.n, 3))
    v[0, 0], v[-1, 0] = -1.0, 1.0      # pull the two end particles apart
    _, fr, _ = run_frames(model, p, model.init_state(p, velocity=v), 3000)
    intact, x = fr["bond_intact"], fr["position"]
    pairs, r_e = model.a["pairs"], model.a["r_e"]
    r = np.linalg.norm(x[:, pairs[:, 0]] - x[:, pairs[:, 1]], axis=-1)
    u = (r - r_e) / r_e
    strain = u + u * u / 2                          # Eq. 3 by hand
    # the rule, on every step: intact_n = intact_{n-1} and eps(x_n) < eps_c
    np.testing.assert_array_equal(intact[1:], intact[:-1] & (strain[1:] < eps_c))
    assert not intact[-1].all() and intact[0].all()
    assert np.all(intact[1:] <= intact[:-1])       # never heals
    # a broken bond's strain crossed eps_c at the step it broke
    n_break = np.argmax(~intact, axis=0)
    for b in np.flatnonzero(~intact[-1]):
        assert strain[n_break[b], b] >= eps_c > strain[n_break[b] - 1, b]


def test_broken_pair_resists_compression_as_a_contact(x64):
    sc, _ = bar_scene()
    model = jd.build(sc)
    p = model.params()
    d = model.derived(p)
    st = model.init_state(p)
    ae_c = K.reference_area(D, D) * 1e8         # contact_area_factor 1, E' = E
    for gap, sign in ((0.95, 1), (1.05, 0)):
        x = np.array(model.a["position"])
        x[1:, 0] += (gap - 1) * D                # move particles 1.. to distance gap*d from 0
        nb = model.contact_list.allocate(jnp.asarray(x))
        broken = jnp.zeros(model.n_bonds, bool).at[0].set(True)   # only bond (0, 1) broken
        F, _ = model.forces(p, d, jnp.asarray(x), jnp.zeros_like(st.v), 0.0, ~broken, nb)
        f01 = -float(P.contact_force(gap * D, D / 2, 0.25, ae_c))
        # particle 0 feels only pair (0, 1): a repulsive contact in compression, nothing in tension
        assert float(F[0, 0]) == pytest.approx(-sign * f01, rel=1e-12, abs=1e-12)
        if sign:
            assert f01 > 0
        F_int, _ = model.forces(p, d, jnp.asarray(x), jnp.zeros_like(st.v), 0.0,
                                jnp.ones(model.n_bonds, bool), nb)
        if not sign:   # the intact bond pulls in tension
            assert float(F_int[0, 0]) > 0
