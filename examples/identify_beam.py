"""Identify concrete's E and f_t from the support reaction history of a beam impact
(docs/inverse.md, "Identifications").

The scene is the paper's beam impact (Fig. 5) coarsened to 16 x 2 x 4 particles
(examples/inverse_scenes.small_beam), struck at 0.5 m/s so that bonds break (about 100
of 1060 within the record), with the damage surrogate on (band 0.9: the bond force fades
over [0.1, 1] eps_c, eps_c = f_t / E) so that the reaction depends smoothly on f_t (with
band 0.5 the misfit has ripples and a secondary minimum near E +32 %, f_t -15 %, where
L-BFGS stopped from the start E +30 %, f_t -30 %; docs/inverse.md). Synthetic measurement: the left support's vertical reaction (Eq. 10's boundary
term), averaged over 5-step intervals, for 250 steps (1.25 ms) with the truth
E = 30 GPa, f_t = 2.7 MPa; noise: Gaussian, sigma = 2 % of the peak reaction (fixed
seed). Fit: the log-parameters z = log(theta / theta_truth_nominal), from 30 % off
(both 30 % high), Adam (optax; learning rate 0.03 decaying 10x over 50 iterations,
the lowest-loss iterate kept) on the mean squared residual / sigma — L-BFGS stalls on
the misfit's small ripples (the bonds that cross the band within one step);
gradients by reverse mode through the checkpointed rollout (jaxdem.inverse.rollout).
Error the noise implies: the Gauss-Newton standard deviation sqrt(diag((J^T J)^-1)) of
z, J = d(residual / sigma) / dz by forward mode (jax.jacfwd).

    python examples/identify_beam.py          # ~8 min on 2 cores; writes docs/inverse_results.json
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
from inverse_scenes import fit, small_beam, save_result   # noqa: E402

TRUTH = np.array([30e9, 2.7e6])          # E [Pa], f_t [Pa]
START = np.array([1.3, 1.3])             # x truth: 30 % off
N_STEPS, EVERY, NOISE = 250, 5, 0.02


def main():
    with jax.enable_x64(True):
        model = jd.build(small_beam())
        p0 = model.params()
        nbrs, topo = model.init_state(p0, neighbor_capacity=8 * model.n).nbrs, model.topology()
        rec = inv.draft(model, "support_left", axis=2)       # minus the z reaction: > 0

        def signal(theta):
            p = inv.with_params(p0, model, E={"concrete": theta[0]},
                                tensile_strength={"concrete": theta[1]})
            st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs), N_STEPS, topo, record=rec,
                                every=EVERY, checkpoint="sqrt")
            return h, st

        t0 = time.perf_counter()
        clean, st = jax.jit(signal)(jnp.asarray(TRUTH))
        inv.check_neighbors(st)
        t_fwd = time.perf_counter() - t0
        sigma = NOISE * float(jnp.max(clean))
        noisy = clean + sigma * jax.random.normal(jax.random.PRNGKey(0), clean.shape, clean.dtype)
        print(f"{model.n} particles, {model.n_bonds} bonds, {N_STEPS} steps; peak reaction "
              f"{float(jnp.max(clean)):.4g} N, broken bonds {int((~st.intact).sum())}; sigma {sigma:.4g} N")
        out = {"problem": "beam impact: E and f_t from the support reaction history",
               "particles": model.n, "bonds": model.n_bonds, "steps": N_STEPS, "dt_s": model.dt,
               "samples": int(clean.shape[0]), "noise_sigma_N": sigma, "noise_fraction_of_peak": NOISE,
               "params": ["E", "f_t"], "truth": TRUTH.tolist(), "start": (START * TRUTH).tolist(),
               "forward_compile_and_run_s": t_fwd}
        for tag, data in (("no_noise", clean), ("noise", noisy)):
            res = lambda z: (signal(TRUTH * jnp.exp(z))[0] - data) / sigma
            print(tag)
            r = fit(res, jnp.log(START), max_iter=50, optimizer="adam", learning_rate=0.03)
            theta = TRUTH * np.exp(r["z"])
            J = jax.jit(jax.jacfwd(res))(jnp.asarray(r["z"]))
            sd, _ = inv.gauss_newton_sigma(J, 1.0)      # residuals already in units of sigma
            err = theta / TRUTH - 1
            out[tag] = {"recovered": theta.tolist(), "relative_error": err.tolist(),
                        "implied_sigma_relative": sd.tolist(), "error_in_sigma": (np.log(theta / TRUTH) / sd).tolist(),
                        "iterations": r["iterations"], "wall_s": r["wall_s"], "compile_s": r["compile_s"],
                        "final_loss": r["loss"]}
            print(f"  recovered E = {theta[0]:.5g} Pa ({100 * err[0]:+.3f} %), f_t = {theta[1]:.5g} Pa "
                  f"({100 * err[1]:+.3f} %); implied sigma {100 * sd[0]:.3f} %, {100 * sd[1]:.3f} %; "
                  f"{r['iterations']} iterations, {r['wall_s']:.1f} s (+{r['compile_s']:.1f} s compile)")
        save_result("beam", out)


if __name__ == "__main__":
    main()
