"""Energy conservation of the leapfrog (Eq. 11) on an undamped, unbroken bonded block.

Reference: the exact invariance of a symplectic integrator's energy for linear forces
(kinetic energy sum m v_{n-1/2}.v_{n+1/2}/2, see Model.observe); what remains comes
from the anharmonic u^2/2 term of Eq. 3 and is O(dt^2)."""
import dataclasses

import numpy as np

import jaxdem as jd
from conftest import run_frames


def block_energy_error(dt_factor, n_base=10_000):
    mat = jd.Material("solid", density=2300.0, young=3e10, tensile_strength=np.inf,
                      r_infl=4.0, area_factor=0.4)
    body = jd.Body("block", "solid", lattice="cubic", lo=(0, 0, 0), hi=(0.28, 0.28, 0.28), radius=0.035)
    sc = jd.Scene([mat], [body], run=jd.Run(precision="float64"))
    limit = jd.build(sc).dt_info["limit"]
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=dt_factor * limit))
    model = jd.build(sc)
    rng = np.random.default_rng(0)
    v0 = rng.normal(size=(model.n, 3)) * 0.01
    p = model.params()
    n = int(round(n_base * 0.1 / dt_factor))
    state = model.init_state(p, velocity=v0 - v0.mean(axis=0))
    _, fr, _ = run_frames(model, p, state, 200, n // 200, n // 200)
    total = fr["kinetic_leapfrog"] + fr["elastic"]
    assert model.n_bonds == 564  # 4x4x4 cubic block, bonds to 2d inclusive (26 + 6 shells)
    assert fr["bond_intact"].all()
    return np.max(np.abs(total - total[0])) / total[0]


def test_energy_drift_and_dt_squared_scaling(x64):
    err = block_energy_error(0.1)     # 10^4 steps at 0.1 x the estimated limit
    assert err < 1e-6
    err_half = block_energy_error(0.05)  # same physical time, dt halved
    assert 3.0 < err / err_half < 5.0    # O(dt^2): about 4
