"""Identify a(r_infl) of a bar's bonds from elastic-wave arrival times
(docs/inverse.md, "Identifications").

A bar of 40 bonded particles in a row (examples/inverse_scenes.bar: nearest-neighbour
bonds, E' = 1 GPa, rho = 2000 kg/m^3, R = 10 mm) is pushed at one end by a rigid piston
moving at V = 0.1 m/s: a compression front runs down the bar at c = d sqrt(k / m),
k = a E' A0 / d (Eqs. 3-4 with the bond area A = a A0), so the arrival times scale as
1 / sqrt(a) (a and E' enter only as the product a E': either one is identifiable, not
both). Measurement: the displacement history u_x(t) of 9 stations (particles 4, 8, ...,
36), every step, with the truth a = 0.8; noise: Gaussian on the displacement,
sigma_u = 2 % of the picking level (fixed seed). Arrival time of a station: the first
crossing of u = u* = V x 20 us, linearly interpolated between samples (continuous and
differentiable in the simulated displacements). Fit: z = log(a / a_truth) from 30 %
off (a = 0.56), L-BFGS (optax) on the arrival-time residuals / sigma_t; gradients in
reverse mode through the checkpointed rollout. Error the noise implies: the picking
error sigma_t ~ sigma_u / (du/dt at u*) is estimated from the misfit at the optimum
(s^2 = RSS / (m - 1), m stations) and propagated by Gauss-Newton, sqrt(s^2 (J^T J)^-1),
J = d t_arr / dz by forward mode (jax.jacfwd).

    python examples/identify_wave.py          # ~1 min on 2 cores; writes docs/inverse_results.json
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jaxdem as jd                                   # noqa: E402
from jaxdem import inverse as inv                     # noqa: E402
from inverse_scenes import bar, fit, save_result      # noqa: E402

A_TRUTH, START, V, N_PART = 0.8, 0.7, 0.1, 40
STATIONS = np.arange(4, N_PART, 4)
LEVEL = V * 20e-6                  # the picking level u* [m]
NOISE = 0.02                       # sigma_u / u*


def first_crossing(t, u, level):
    """Time at which ``u`` (samples at times ``t``) first reaches ``level``, linearly
    interpolated between the two samples around it: continuous in u, so its derivative
    exists wherever the crossing interval does not jump (a smooth travel-time pick)."""
    k = jnp.maximum(jnp.argmax(u >= level), 1)
    u0, u1 = u[k - 1], u[k]
    return t[k - 1] + (level - u0) / (u1 - u0) * (t[k] - t[k - 1])


def main():
    with jax.enable_x64(True):
        R = 0.01
        sc = bar(n=N_PART, R=R, E=1e9, a=A_TRUTH)
        piston = jd.Plane("piston", point=(-R - 1e-6, 0, 0), normal=(1, 0, 0), young=1e11,
                          velocity=(V, 0, 0))
        import dataclasses
        sc = dataclasses.replace(sc, boundaries=[piston])
        model = jd.build(sc)
        p0 = model.params()
        c = 2 * R * np.sqrt(A_TRUTH * 1e9 * np.pi * (2 * R) ** 2 / 2 / (2 * R) / (float(p0.density[0]) * model.a["volume"][0]))
        t_travel = (N_PART - 1) * 2 * R / c
        n_steps = int(np.ceil(1.6 * t_travel / model.dt))
        nbrs, topo = model.init_state(p0).nbrs, model.topology()
        rec = lambda p, d, s, aux: s.u[jnp.asarray(STATIONS), 0]
        times = model.dt * (1 + np.arange(n_steps))

        def displacement(a):
            p = inv.with_params(p0, area_factor=a)
            st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs), n_steps, topo, record=rec,
                                reduce="last", checkpoint="sqrt")
            return h, st                                      # [steps, stations]

        pick = jax.vmap(lambda u: first_crossing(jnp.asarray(times), u, LEVEL), in_axes=1)
        t0 = time.perf_counter()
        clean, st = jax.jit(displacement)(A_TRUTH)
        inv.check_neighbors(st)
        t_fwd = time.perf_counter() - t0
        sigma_u = NOISE * LEVEL
        noisy = clean + sigma_u * jax.random.normal(jax.random.PRNGKey(2), clean.shape, clean.dtype)
        t_clean, t_noisy = pick(clean), pick(noisy)
        slope = (clean[1:] - clean[:-1]) / model.dt
        print(f"{model.n} particles, dt {model.dt:.4g} s, {n_steps} steps; c(long-wave) {c:.1f} m/s, "
              f"travel {t_travel * 1e6:.1f} us; arrivals [us] {np.round(np.asarray(t_clean) * 1e6, 2)}")
        sig_t_nominal = sigma_u / V
        out = {"problem": "bar: a(r_infl) from elastic-wave arrival times", "particles": model.n,
               "steps": n_steps, "dt_s": model.dt, "stations": STATIONS.tolist(), "level_m": LEVEL,
               "noise_sigma_u_m": sigma_u, "nominal_sigma_t_s": sig_t_nominal,
               "arrival_times_s": np.asarray(t_clean).tolist(), "wave_speed_long_wave_m_s": float(c),
               "params": ["area_factor"], "truth": [A_TRUTH], "start": [START * A_TRUTH],
               "forward_compile_and_run_s": t_fwd}
        arrivals = jax.jit(lambda z: pick(displacement(A_TRUTH * jnp.exp(z[0]))[0]))
        for tag, data in (("no_noise", t_clean), ("noise", t_noisy)):
            res = lambda z: (pick(displacement(A_TRUTH * jnp.exp(z[0]))[0]) - data) / sig_t_nominal
            print(tag)
            r = fit(res, jnp.log(jnp.array([START])), max_iter=30)
            a = A_TRUTH * float(np.exp(r["z"][0]))
            J = jax.jacfwd(arrivals)(jnp.asarray(r["z"]))          # d t_arr / dz [s]
            m = len(STATIONS)
            rss = float(jnp.sum((arrivals(jnp.asarray(r["z"])) - data) ** 2))
            s_t = np.sqrt(rss / (m - 1)) if tag == "noise" else sig_t_nominal
            sd, _ = inv.gauss_newton_sigma(J, s_t)
            err = a / A_TRUTH - 1
            out[tag] = {"recovered": [a], "relative_error": [err], "picking_sigma_t_s": s_t,
                        "implied_sigma_relative": sd.tolist(),
                        "error_in_sigma": [float(np.log(a / A_TRUTH) / sd[0])],
                        "iterations": r["iterations"], "wall_s": r["wall_s"], "compile_s": r["compile_s"],
                        "final_loss": r["loss"]}
            print(f"  recovered a = {a:.6g} ({100 * err:+.4f} %); picking sigma_t {s_t * 1e6:.3f} us "
                  f"(nominal {sig_t_nominal * 1e6:.3f} us), implied sigma {100 * sd[0]:.4f} %; "
                  f"{r['iterations']} iterations, {r['wall_s']:.1f} s (+{r['compile_s']:.1f} s compile)")
        save_result("wave", out)


if __name__ == "__main__":
    main()
