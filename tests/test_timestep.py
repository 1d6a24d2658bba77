"""The stable time-step estimate of the leapfrog (Eq. 11).

References: the exact stability limit of a single spring (2 / omega, omega^2 = 2k/m),
and the largest eigenvalue of M^-1/2 K M^-1/2 of a bonded block with K the Hessian of
the total potential energy by autodiff (brute force)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from conftest import run_frames


def pair_scene(dt=None, force=False):
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=np.inf, r_infl=2.0)
    body = jd.Body("pair", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=0.01)
    run = jd.Run(precision="float64", dt=dt, force_dt=force, contact_coordination=1)
    return jd.Scene([mat], [body], run=run)


def test_single_spring_limit_is_exact(x64):
    model = jd.build(pair_scene())
    m = 1000.0 * 0.02**3               # cubic cell mass
    # A E' / r_e of the one bond, twice its area: each end lacks the bond opposite to it
    # and counts this one twice (run.surface_correction, jaxdem.bonds.bond_completion);
    # the leapfrog's growth below checks that the force has this stiffness too
    k = 2.0 * np.pi * 0.04**2 / 8 * 1e7 / 0.02
    assert model.dt_info["limit"] == pytest.approx(2 / np.sqrt(2 * k / m), rel=1e-12)
    limit = model.dt_info["limit"]
    growth = {}
    for f in (0.98, 1.02):
        mdl = jd.build(pair_scene(dt=f * limit, force=True))
        p = mdl.params()
        v = np.zeros((2, 3))
        v[:, 0] = [-1e-4, 1e-4]
        _, fr, _ = run_frames(mdl, p, mdl.init_state(p, velocity=v), 7, 4, 4)
        r = np.linalg.norm(fr["position"][:, 1] - fr["position"][:, 0], axis=-1) - 0.02
        growth[f] = np.abs(r[4:]).max() / np.abs(r[1:4]).max()
    # 24 steps: bounded below the limit; above it the leapfrog amplifies every step
    # (|lambda| = |a| + sqrt(a^2 - 1) > 1, a = 1 - (omega dt)^2 / 2 < -1)
    assert growth[0.98] < 2.0
    assert growth[1.02] > 50.0


def test_block_estimate_is_safe_and_not_wasteful(x64):
    mat = jd.Material("c", density=2300.0, young=3e10, tensile_strength=np.inf, r_infl=4.0, area_factor=0.4)
    body = jd.Body("b", "c", lattice="cubic", lo=(0, 0, 0), hi=(0.21, 0.21, 0.21), radius=0.035)
    sc = jd.Scene([mat], [body], run=jd.Run(precision="float64"))
    model = jd.build(sc)
    p = model.params()
    d = model.derived(p)
    st = model.init_state(p)

    def energy(xf):
        _, aux = model.forces(p, d, xf.reshape(-1, 3), jnp.zeros_like(st.x), 0.0, st.intact, st.nbrs)
        return aux.elastic

    K = np.asarray(jax.jit(jax.hessian(energy))(st.x.reshape(-1)))
    minv = np.repeat(1 / np.sqrt(np.asarray(d.mass)), 3)
    w_max = np.sqrt(np.linalg.eigvalsh(minv[:, None] * K * minv[None, :]).max())
    exact = 2 / w_max
    est = model.dt_info["limit"]
    assert est <= exact                 # Gershgorin bound: never above the true limit
    assert est >= 0.3 * exact           # and not absurdly conservative
