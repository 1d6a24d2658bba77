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
    """E' of the block -> (mean height + the grain's height after N_STEPS, (the
    grain's height, whether the contact list overflowed))."""
    def f(E):
        p = dataclasses.replace(p0, e_prime=p0.e_prime.at[0].set(E))
        st = model.run(p, model.init_state(p, nbrs=nbrs), N_STEPS, model.topology())
        return jnp.mean(st.x[:, 2]) + st.x[-1, 2], (st.x[-1, 2], st.nbrs.did_buffer_overflow)
    return f


def test_grad_jit_vmap_through_run(x64):
    """One compiled vmap of value_and_grad over three moduli against one compiled
    scalar function: the batch's values equal the scalar's (rtol 1e-12: the same
    float64 arithmetic, batched), and its gradient at E = 2 MPa the central finite
    difference of the scalar function (h = 1e-4 E: truncation O(h^2) and rounding
    about 1e-16 / 1e-4 relative, well inside 1e-5)."""
    model = jd.build(scene())
    p0 = model.params()
    f = final_height(model, p0, model.init_state(p0).nbrs)
    Es = jnp.array([1.5e6, 2e6, 3e6])
    (vals, (z_grain, overflow)), gs = jax.jit(jax.vmap(jax.value_and_grad(f, has_aux=True)))(Es)
    assert not bool(jnp.any(overflow))
    t = N_STEPS * model.dt
    z_free = 0.058 - 1.0 * t - 0.5 * 9.81 * t * t
    assert float(jnp.min(z_grain)) > z_free + 0.02     # the grain has hit the block and bounced
    fj = jax.jit(lambda E: f(E)[0])
    np.testing.assert_allclose(vals, [float(fj(e)) for e in Es], rtol=1e-12)
    E = 2e6
    h = 1e-4 * E
    fd = (fj(E + h) - fj(E - h)) / (2 * h)
    assert abs(float(gs[1])) > 0
    assert float(gs[1]) == pytest.approx(float(fd), rel=1e-5)


def test_simulate_accepts_params_and_matches_run(x64):
    sc = scene()
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=0.002, frame_interval=0.001))
    model = jd.build(sc)
    p = model.params()
    res = jd.simulate(sc, params=p)
    st = model.run(p, model.init_state(p), res.n_steps, model.topology())
    np.testing.assert_allclose(res.frames["position"][-1], st.x, rtol=0, atol=1e-14)
