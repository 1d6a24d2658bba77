"""Members a few particles across as stiff as their calibrated material: the surface
completion of the bonds (jaxdem.bonds.bond_completion, run.surface_correction)."""
import itertools
from pathlib import Path

import numpy as np
import pytest

import jax

import jaxdem as jd
from jaxdem.bonds import bond_completion
from jaxdem.calibration import read_material, specimen_model, specimen_neighbors, uniaxial

CALIBRATION = Path(__file__).resolve().parents[1] / "calibration"


def _tensor(vectors, weights):
    """sum_b w_b r_b^2 n n n n over bond vectors (the central-bond elastic tensor of a
    site, up to k / 2V, with k = 1 per bond)."""
    n = vectors / np.linalg.norm(vectors, axis=1)[:, None]
    r2 = np.sum(vectors * vectors, axis=1)
    return np.einsum("b,bi,bj,bk,bl->ijkl", weights * r2, n, n, n, n)


def test_completion_restores_each_particles_bulk_tensor():
    # reference: the brute-force neighbourhood of a bulk site (every lattice vector
    # within r_infl R). A particle that keeps one of each pair +-v must get, from its
    # weighted bonds, exactly the bulk tensor; a bond between two complete particles
    # keeps weight 1; every weight is 1 or 2.
    g = np.array(list(itertools.product(range(5), range(5), range(6))), float)
    pairs, _ = jd.bonds.find_bonds(g, np.full(len(g), 0.5), np.zeros(len(g), int), np.zeros(len(g), int),
                                   np.array([4.0]), np.array([True]))
    w = bond_completion(g, np.full(len(g), 0.5), pairs, np.ones(len(g), bool))
    assert set(np.unique(w)) == {1.0, 2.0}
    rng = range(-2, 3)
    bulk = np.array([v for v in itertools.product(rng, rng, rng) if 0 < np.dot(v, v) <= 4 + 1e-9], float)
    T_bulk = _tensor(bulk, np.ones(len(bulk)))
    sites = {tuple(p) for p in g}
    restored = complete = 0
    for p in range(len(g)):
        at_i, at_j = pairs[:, 0] == p, pairs[:, 1] == p
        vec = np.concatenate([g[pairs[at_i, 1]] - g[p], g[pairs[at_j, 0]] - g[p]])
        wp = np.concatenate([w[at_i, 0], w[at_j, 1]])
        half = all(tuple(g[p] + v) in sites or tuple(g[p] - v) in sites for v in bulk)
        if half:
            np.testing.assert_allclose(_tensor(vec, wp), T_bulk, rtol=0, atol=1e-12 * T_bulk.max())
            restored += 1
        if len(vec) == len(bulk):
            complete += 1
            assert np.all(wp == 1.0)
    assert restored > complete > 0        # face particles restored as well as the bulk ones
    both = (w[:, 0] == 1) & (w[:, 1] == 1)
    ends_complete = np.isin(pairs, [p for p in range(len(g)) if np.sum(pairs == p) == len(bulk)]).all(1)
    assert np.all(both[ends_complete])


def test_explicit_bodies_and_the_switch_keep_the_plain_bonds(x64):
    mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.4, tensile_strength=1e6, r_infl=4.0)
    lat = jd.Body("b", "m", lattice="cubic", lo=(0, 0, 0), hi=(0.08, 0.06, 0.06), radius=0.01)
    pos = jd.lattice.lattice_points("cubic", (0, 0, 0), (0.08, 0.06, 0.06), 0.02)
    exp = jd.Body("b", "m", lattice="explicit", positions=pos, radius=0.01)
    def ae(body, on):
        m = jd.build(jd.Scene([mat], [body], run=jd.Run(precision="float64", surface_correction=on)))
        return np.asarray(m.derived(m.params()).bond.ae)
    plain = 0.4 * np.pi * 0.04 ** 2 / 8 * 1e9                 # a A0 E', p = 0
    assert np.all(ae(lat, False) == plain) and np.all(ae(exp, True) == plain)
    on = ae(lat, True)
    assert np.all(np.isin(on / plain, [1.0, 1.5, 2.0])) and np.any(on > plain)
    with pytest.raises(jd.SceneError, match="run.surface_correction"):
        jd.Run(surface_correction="yes").validate()


@pytest.mark.parametrize("n", [4, 6])
def test_bar_axial_modulus_is_the_calibrated_young_modulus(x64, n):
    # reference: the target E of calibration/concrete.toml (periodic fit exact to 1e-7).
    # E = sigma_zz / eps_zz of the static stretch of an n x n x 12 bar, whole section,
    # middle half of the length (the virial stress over (n d)^2); within 2 % (measured:
    # 0.998 at n = 4, 1.002 at n = 6; with plain bonds 0.912 and 0.940, calibration/members.json)
    mat = read_material(CALIBRATION / "concrete.toml", "concrete")
    model, vc = specimen_model("cubic", n, mat, n_z=12, surface_correction=True)
    nb = specimen_neighbors(model)
    E = float(jax.jit(lambda p: uniaxial(model, p, vc, nbrs=nb, margin=0.0))(model.params())["E"])
    assert abs(E / mat.young - 1) < 0.02
