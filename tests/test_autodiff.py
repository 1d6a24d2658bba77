"""jit, vmap and grad through the pure run of a small scene (the function the runner
scans in chunks): a bonded block and a grain falling on a floor, with contacts,
bonds, damping and the contact neighbour list updated inside lax.scan.

Reference: central finite differences in float64 (relative 1e-5)."""
import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd


def scene():
    block = jd.Material("block", density=2000.0, young=2e6, tensile_strength=np.inf, r_infl=4.0,
                        area_factor=0.4, damping_ratio=0.1)
    grain = jd.Material("grain", density=2500.0, young=1e6, damping_ratio=0.2)
    bodies = [jd.Body("block", "block", lattice="cubic", lo=(0, 0, 0.0), hi=(0.04, 0.04, 0.04), radius=0.01,
                      velocity=(0, 0, -0.5)),
              jd.Body("grain", "grain", lattice="explicit", positions=[[0.02, 0.02, 0.058]], radius=0.01,
                      velocity=(0, 0, -1.0))]
    floor = jd.Plane("floor", point=(0, 0, -0.003), normal=(0, 0, 1), young=1e7)
    # the stability rule alone (contact_steps = 0): the test differentiates through a
    # bounce within N_STEPS steps, which the default's 10x smaller dt would not reach
    return jd.Scene([block, grain], bodies, [floor], run=jd.Run(precision="float64", gravity=(0, 0, -9.81),
                                                               contact_steps=0))


N_STEPS = 400


def final_height(model, p0, nbrs):
    def f(E):
        p = dataclasses.replace(p0, e_prime=p0.e_prime.at[0].set(E))
        st = model.run(p, model.init_state(p, nbrs=nbrs), N_STEPS)
        return jnp.mean(st.x[:, 2]) + st.x[-1, 2]
    return f


def test_grad_jit_vmap_through_run(x64):
    model = jd.build(scene())
    p0 = model.params()
    nbrs = model.init_state(p0).nbrs
    f = final_height(model, p0, nbrs)
    E = 2e6
    st = model.run(p0, model.init_state(p0), N_STEPS)
    assert not bool(st.nbrs.did_buffer_overflow)
    t = N_STEPS * model.dt
    z_free = 0.058 - 1.0 * t - 0.5 * 9.81 * t * t
    assert float(st.x[-1, 2]) > z_free + 0.02     # the grain has hit the block and bounced
    g = jax.grad(f)(E)
    h = 1e-4 * E
    fj = jax.jit(f)     # one compilation for every scalar evaluation below
    fd = (fj(E + h) - fj(E - h)) / (2 * h)
    assert abs(float(g)) > 0
    assert float(g) == pytest.approx(float(fd), rel=1e-5)
    assert float(fj(E)) == pytest.approx(float(f(E)), rel=1e-12)    # jit against eager
    Es = jnp.array([1.5e6, 2e6, 3e6])
    batch = jax.vmap(f)(Es)
    np.testing.assert_allclose(batch, [float(fj(e)) for e in Es], rtol=1e-12)
    gb = jax.vmap(jax.grad(f))(Es)
    assert float(gb[1]) == pytest.approx(float(g), rel=1e-10)


def test_simulate_accepts_params_and_matches_run(x64):
    sc = scene()
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=0.002, frame_interval=0.001))
    model = jd.build(sc)
    p = model.params()
    res = jd.simulate(sc, params=p)
    st = model.run(p, model.init_state(p), res.n_steps)
    np.testing.assert_allclose(res.frames["position"][-1], st.x, rtol=0, atol=1e-14)
