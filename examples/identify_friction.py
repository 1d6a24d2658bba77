"""Identify the grain-grain friction mu_d (Eq. 5) from a blade's draft force
(docs/inverse.md, "Identifications").

The scene is the paper's granular cutting (Fig. 4) coarsened: 150 grains
(examples/inverse_scenes.small_cutting: a 10 x 3 x 5 cubic bed of d = 20 mm, rho = 855,
E = 2.76 MPa, lambda_d = 0.2; grain-wall friction 0.1, known), the blade cutting the top
2 layers at 0.5 m/s. Measurement: the draft force (minus the blade's x reaction),
averaged over 25-step intervals, over N_STEPS steps, with the truth mu_d = 0.1; noise:
Gaussian, sigma = 5 % of the mean draft (fixed seed). Fit: z = log(mu / 0.1) from 30 %
off (mu = 0.13), L-BFGS (optax) on the residuals / sigma; gradients in reverse mode
through the checkpointed rollout (a horizon short enough for gradients to be healthy,
docs/inverse.md "Gradient health"; ``--truncate W`` uses truncated windows instead).
Error the noise implies: Gauss-Newton, sigma sqrt((J^T J)^-1), J = d residual / dz by
forward mode.

    python examples/identify_friction.py [--steps 800] [--truncate W]   # ~3 min on 2 cores
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jaxdem as jd                                   # noqa: E402
from jaxdem import inverse as inv                     # noqa: E402
from inverse_scenes import fit, save_result, small_cutting  # noqa: E402

MU, START, EVERY, NOISE = 0.1, 1.3, 25, 0.05


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--truncate", type=int, default=None)
    args = ap.parse_args()
    n_steps = args.steps
    with jax.enable_x64(True):
        model = jd.build(small_cutting(mu=MU))
        p0 = model.params()
        nbrs, topo = model.init_state(p0, neighbor_capacity=8 * model.n).nbrs, model.topology()
        rec = inv.draft(model, "blade")

        def signal(mu, truncate=args.truncate):
            p = inv.with_params(p0, friction=mu)
            st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs), n_steps, topo, record=rec,
                                every=EVERY, checkpoint="sqrt", truncate=truncate)
            return h, st

        t0 = time.perf_counter()
        clean, st = jax.jit(signal)(MU)
        inv.check_neighbors(st)
        t_fwd = time.perf_counter() - t0
        sigma = NOISE * float(jnp.mean(clean))
        noisy = clean + sigma * jax.random.normal(jax.random.PRNGKey(3), clean.shape, clean.dtype)
        print(f"{model.n} grains, dt {model.dt:.4g} s, {n_steps} steps (blade travel "
              f"{0.5 * n_steps * model.dt * 100:.2f} cm); mean draft {float(jnp.mean(clean)):.4g} N, "
              f"peak {float(jnp.max(clean)):.4g} N; sigma {sigma:.4g} N")
        out = {"problem": "cutting: mu_d from the draft force history", "particles": model.n,
               "steps": n_steps, "dt_s": model.dt, "samples": int(clean.shape[0]), "truncate": args.truncate,
               "noise_sigma_N": sigma, "noise_fraction_of_mean": NOISE, "params": ["friction"],
               "truth": [MU], "start": [START * MU], "forward_compile_and_run_s": t_fwd}
        for tag, data in (("no_noise", clean), ("noise", noisy)):
            res = lambda z: (signal(MU * jnp.exp(z[0]))[0] - data) / sigma
            print(tag)
            r = fit(res, jnp.log(jnp.array([START])), max_iter=30)
            mu = MU * float(np.exp(r["z"][0]))
            # the exact (untruncated) jacobian, forward mode
            J = jax.jit(jax.jacfwd(lambda z: (signal(MU * jnp.exp(z[0]), None)[0] - data) / sigma))(
                jnp.asarray(r["z"]))
            sd, _ = inv.gauss_newton_sigma(J, 1.0)
            err = mu / MU - 1
            out[tag] = {"recovered": [mu], "relative_error": [err], "implied_sigma_relative": sd.tolist(),
                        "error_in_sigma": [float(np.log(mu / MU) / sd[0])], "iterations": r["iterations"],
                        "wall_s": r["wall_s"], "compile_s": r["compile_s"], "final_loss": r["loss"]}
            print(f"  recovered mu = {mu:.6g} ({100 * err:+.3f} %); implied sigma {100 * sd[0]:.3f} %; "
                  f"{r['iterations']} iterations, {r['wall_s']:.1f} s (+{r['compile_s']:.1f} s compile)")
        save_result("friction" if args.truncate is None else f"friction_truncated_{args.truncate}", out)


if __name__ == "__main__":
    main()
