"""The per-particle virial stress (Eq. 9's SPH reading of the pair forces).

References: a homogeneously stretched cubic lattice with nearest-neighbour bonds,
whose stress follows by hand: each bond along x carries F = A E' eps(u) and each
particle owns one x-bond of length d (1 + u) per reference cell volume d^3, so the
virial over the reference volume is F (1 + u) / d^2 exactly in the bulk (the
Kirchhoff stress J sigma; the Cauchy stress F / d^2 to first order in u)."""
import numpy as np

import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import potential as P
from jaxdem.stress import particle_stress

D = 0.02


def test_uniaxial_stretch_of_a_cubic_lattice(x64):
    mat = jd.Material("s", density=2000.0, young=1e9, tensile_strength=np.inf, r_infl=2.0)
    body = jd.Body("b", "s", lattice="cubic", lo=(0, 0, 0), hi=(7 * D, 7 * D, 7 * D), radius=D / 2)
    model = jd.build(jd.Scene([mat], [body], run=jd.Run(precision="float64")))
    p = model.params()
    u = 1e-3
    x = np.asarray(model.a["position"]) * np.array([1 + u, 1, 1])
    st = model.init_state(p, position=x)
    st = st.__class__(**{**st.__dict__, "v": jnp.zeros_like(st.v)})
    sig = np.asarray(particle_stress(model, p, st))
    F = float(P.bond_force(D * (1 + u), D, D / 2, 0.25, K.reference_area(D, D) * 1e9))
    centre = np.all(np.abs(np.asarray(model.a["position"]) - 3.5 * D) < 1.1 * D, axis=1)
    np.testing.assert_allclose(sig[centre, 0, 0], F * (1 + u) / D**2, rtol=1e-9)
    np.testing.assert_allclose(sig[centre][:, [1, 2], :][..., [1, 2]], 0.0, atol=1e-6 * F / D**2)
