"""Differentiable rollouts (jaxdem.inverse): checkpointed gradients and gradient health.

References: central finite differences in float64 (relative 1e-4: the step h is chosen
where the FD truncation error, O(h^2 f'''), and its round-off, O(eps f / h), are both
below 1e-6 relative — measured agreement is 1e-7 to 1e-9), the un-checkpointed scan
(checkpointing recomputes the same float operations: equal to ~1e-10 relative), the
plain ``Model.run`` (the forward values, to round-off), forward mode against reverse mode
(jvp = grad, the same derivative by another algorithm: 1e-10), and XLA's
compiled memory analysis (deterministic) for the sub-linear memory of checkpointing."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import inverse as inv


def block_scene():
    """A bonded 2 x 2 x 2 block and a grain falling onto a floor, with damping (the
    scene of test_autodiff.py): contacts, bonds, a boundary reaction."""
    block = jd.Material("block", density=2000.0, young=2e6, tensile_strength=np.inf, r_infl=4.0,
                        area_factor=0.4, damping_ratio=0.1)
    grain = jd.Material("grain", density=2500.0, young=1e6, damping_ratio=0.2, friction=0.3)
    bodies = [jd.Body("block", "block", lattice="cubic", lo=(0, 0, 0.0), hi=(0.04, 0.04, 0.04), radius=0.01,
                      velocity=(0, 0, -0.5)),
              jd.Body("grain", "grain", lattice="explicit", positions=[[0.021, 0.02, 0.058]], radius=0.01,
                      velocity=(0, 0, -1.0))]
    floor = jd.Plane("floor", point=(0, 0, -0.003), normal=(0, 0, 1), young=1e7)
    # the stability rule alone (contact_steps = 0), as test_autodiff.py: gradients
    # through a fixed number of steps, not collision accuracy
    return jd.Scene([block, grain], bodies, [floor], run=jd.Run(precision="float64", gravity=(0, 0, -9.81),
                                                               contact_steps=0))


N = 300


def test_reaction_history_gradient_matches_fd(x64):
    # d/d(E' of the block, lambda_d of the grain, the grain's initial speed) of the mean
    # square floor reaction history and the dissipated energy, through contacts, bonds,
    # damping and the neighbour list, checkpointed in 10-step segments
    model = jd.build(block_scene())
    p0 = model.params()
    nbrs = model.init_state(p0).nbrs
    rec = inv.combine(r=inv.reaction(model, "floor", 2), e=inv.energies(model))

    def objective(theta):
        f = jnp.exp(theta)                    # log-factors
        p = inv.with_params(p0, model, e_prime={"block": 2e6 * f[0]}, damping_ratio={"grain": 0.2 * f[1]})
        v = jnp.asarray(model.a["velocity"]).at[-1, 2].set(-1.0 * f[2])
        st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs, velocity=v), N, model.topology(), record=rec,
                            every=10, checkpoint=7)
        return jnp.mean((h["r"] / 10.0) ** 2) + h["e"]["dissipated"][-1] * 10.0, (h, st)

    th = jnp.zeros(3)
    (val, (h, st)), g = jax.jit(jax.value_and_grad(objective, has_aux=True))(th)
    assert not bool(st.nbrs.did_buffer_overflow)
    assert h["r"].shape == (N // 10,) and float(jnp.min(h["r"])) < -1.0   # the block lands
    assert np.all(np.abs(np.asarray(g)) > 1e-3)
    f = jax.jit(lambda t: objective(t)[0])
    hstep = 1e-5
    fd = np.array([(float(f(th.at[k].add(hstep))) - float(f(th.at[k].add(-hstep)))) / (2 * hstep)
                   for k in range(3)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-4)


def pair(band, ft=5e4):
    """Two bonded particles torn apart at 2 m/s (test_damage_surrogate.py's pair)."""
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=ft, r_infl=2.0, damage_band=band,
                      damping_ratio=0.05)
    body = jd.Body("pair", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=0.01)
    return jd.build(jd.Scene([mat], [body], run=jd.Run(precision="float64", dt=2e-7)))


V0 = np.array([[-1.0, 0, 0], [1.0, 0, 0]])


def test_fracture_gradient_checkpoint_truncation_jvp(x64):
    # through bond breakage (the bond breaks after ~250 of 600 steps) with the damage
    # surrogate: d/df_t of the history of the smooth broken-bond count and of the
    # separation speed
    model = pair(0.2)
    p0 = model.params()
    st0 = model.init_state(p0, velocity=V0)
    nbrs = st0.nbrs
    rec = inv.combine(nb=inv.broken_bonds(model), v=inv.velocities([1], axis=0))

    def objective(ft, checkpoint="sqrt", truncate=None):
        p = inv.with_params(p0, tensile_strength=ft)
        st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs, velocity=V0), 600, model.topology(), record=rec,
                            every=20, checkpoint=checkpoint, truncate=truncate)
        return jnp.mean(h["nb"]) + jnp.mean(h["v"]), (h, st)

    ft = 5e4
    # checkpointed (24-step segments) with a traced truncation window W
    vg = jax.jit(jax.value_and_grad(lambda q, w: objective(q, truncate=w), has_aux=True))
    (val, (h, st)), g = vg(ft, 600)           # W = the horizon: nothing is cut
    np.testing.assert_allclose(np.asarray(st.x), np.asarray(model.run(p0, st0, 600, model.topology()).x), rtol=1e-12)
    assert float(h["nb"][0]) == 0.0 and float(h["nb"][-1]) == 1.0           # it breaks
    assert 0.0 < float(jnp.max(jnp.where((h["nb"] > 0) & (h["nb"] < 1), h["nb"], 0.0)))  # smoothly
    f = jax.jit(lambda q: objective(q, checkpoint=None)[0])
    fd = (float(f(ft + 5.0)) - float(f(ft - 5.0))) / 10.0
    assert float(g) < 0 and float(g) == pytest.approx(fd, rel=1e-4)     # a stronger bond breaks later
    # the plain scan's gradient (no checkpointing, no truncation): the same to round-off
    g_plain = jax.jit(jax.grad(lambda q: objective(q, checkpoint=None)[0]))(ft)
    assert float(g) == pytest.approx(float(g_plain), rel=1e-10)
    # a window shorter than the horizon: the same forward value, another gradient
    (vt, _), gt = vg(ft, 100)
    assert float(vt) == pytest.approx(float(val), rel=1e-14)
    assert abs(float(gt) - float(g)) > 1e-3 * abs(float(g))
    # forward mode through the checkpointed rollout
    jv = jax.jit(lambda q: jax.jvp(lambda x: objective(x)[0], (q,), (1.0,))[1])(ft)
    assert float(jv) == pytest.approx(float(g_plain), rel=1e-10)


def test_checkpointing_memory_is_sublinear(x64):
    # reverse-mode working memory (XLA's temp bytes) for 1600 steps: with sqrt(n)
    # segments (40 x 40 steps) under a quarter of the plain scan's, which keeps every
    # step's residuals (docs/inverse.md: measured x4 per x4 steps plain, x2 checkpointed)
    model = pair(0.2)
    p0 = model.params()
    st0 = model.init_state(p0, velocity=V0)

    def mem(ck):
        f = lambda p, s: inv.rollout(model, p, s, 1600, model.topology(), record=inv.velocities([1], axis=0),
                                     checkpoint=ck)[1].sum()
        return inv.compiled_memory(jax.grad(f), p0, st0)["temp_bytes"]
    plain, ck = mem(None), mem("sqrt")
    assert ck < plain / 4, (ck, plain)


def test_with_params_names_and_broadcast(x64):
    model = jd.build(block_scene())
    p = model.params()
    q = inv.with_params(p, model, E={"grain": 3e6}, friction=0.5, wall_young={"floor": 2e7})
    np.testing.assert_array_equal(q.young, [2e6, 3e6])
    np.testing.assert_array_equal(q.e_prime, [2e6, 3e6])
    np.testing.assert_array_equal(q.friction, [0.5, 0.5])
    assert float(q.wall_young[0]) == 2e7 and q.wall_young.dtype == p.wall_young.dtype
    with pytest.raises(ValueError):
        inv.rollout(model, p, model.init_state(p), 15, model.topology(), every=10)
