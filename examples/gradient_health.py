"""Gradient health in chaotic granular flow (docs/inverse.md, "Gradient health").

In the small cutting scene (examples/inverse_scenes.small_cutting: 150 grains, the
blade cutting the top 2 layers at 0.5 m/s) the objective is the mean draft force over
a horizon of H steps, D_H(mu) = mean_{t < H dt} F_draft(t), and its derivative with
respect to the grain-grain friction mu_d (Eq. 5). It is computed

* exactly (full back-propagation through time), and
* with truncated back-propagation windows of W steps (jaxdem.inverse.rollout(...,
  truncate=W): the gradient of the carried state is cut every W steps),

for H = 100 ... 3200 steps at once: the derivative of every recorded draft sample is
taken in forward mode (jax.jvp: one parameter, one pass; a window cut resets the
tangent, which is exactly truncated back-propagation) and D_H' is its running mean.
Each is averaged over an ensemble of K = 6 runs whose initial positions differ by
1 um (random, fixed seed), and compared with the smoothed finite-difference slope
(D_H(mu + h) - D_H(mu - h)) / 2h with h = 0.03 (30 % of mu), ensemble-averaged: the
slope of the ensemble-mean objective over a parameter range, the quantity an
identification needs. Writes docs/figures/gradient_health.png and the table in
docs/inverse_results.json ("gradient_health").

    python examples/gradient_health.py        # ~3 min on 2 cores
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
from inverse_scenes import save_result, small_cutting  # noqa: E402

MU, H_FD, K, EVERY, N_MAX = 0.1, 0.03, 6, 25, 3200
HORIZONS = (100, 200, 400, 800, 1600, 3200)
WINDOWS = (None, 400, 100)          # None: full back-propagation


def main():
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        model = jd.build(small_cutting(mu=MU))
        p0 = model.params()
        x_ref = jnp.asarray(model.a["position"])
        nbrs, topo = model.init_state(p0, neighbor_capacity=8 * model.n).nbrs, model.topology()
        xs = x_ref + 1e-6 * jax.random.normal(jax.random.PRNGKey(1), (K,) + x_ref.shape, x_ref.dtype)
        rec = inv.draft(model, "blade")

        def history(mu, x, truncate=None):
            p = inv.with_params(p0, friction=mu)
            st, h = inv.rollout(model, p, model.init_state(p, nbrs=nbrs, position=x), N_MAX, topo, record=rec,
                                every=EVERY, checkpoint=None, truncate=truncate)
            return h, st.nbrs.did_buffer_overflow

        fwd = jax.jit(jax.vmap(lambda mu, x: history(mu, x), in_axes=(None, 0)))
        h0, over = fwd(MU, xs)
        assert not bool(jnp.any(over)), "neighbour list overflow"
        hp, _ = fwd(MU + H_FD, xs)
        hm, _ = fwd(MU - H_FD, xs)
        n_s = np.array(HORIZONS) // EVERY
        cum = lambda h: np.cumsum(np.asarray(h), axis=-1)[..., n_s - 1] / n_s
        D0 = cum(h0)
        fd = (cum(hp) - cum(hm)) / (2 * H_FD)                         # [K, horizons]
        grads = {}
        for W in WINDOWS:
            tang = jax.jit(jax.vmap(lambda x: jax.jvp(lambda m: history(m, x, W)[0], (MU,), (1.0,))[1]))
            t0 = time.perf_counter()
            grads[W] = cum(tang(xs))
            print(f"window {W}: {time.perf_counter() - t0:.1f} s", flush=True)
        rows = []
        for k, H in enumerate(HORIZONS):
            row = {"horizon_steps": H, "horizon_s": H * model.dt, "blade_travel_m": 0.5 * H * model.dt,
                   "mean_draft_N": float(D0[:, k].mean()),
                   "fd_smoothed": float(fd[:, k].mean()), "fd_smoothed_spread": float(fd[:, k].std())}
            for W in WINDOWS:
                g = grads[W][:, k]
                tag = "full" if W is None else f"truncated_{W}"
                row[tag + "_mean"] = float(g.mean())
                row[tag + "_abs_mean"] = float(np.abs(g).mean())
                row[tag + "_spread"] = float(g.std())
                row[tag + "_bias_vs_fd"] = float(g.mean() - fd[:, k].mean())
            rows.append(row)
            print({k2: (round(v, 4) if isinstance(v, float) else v) for k2, v in row.items()}, flush=True)
        save_result("gradient_health", {"scene": "small cutting, 150 grains, blade 0.5 m/s", "mu": MU,
                                        "fd_step": H_FD, "ensemble": K, "dt_s": model.dt, "rows": rows,
                                        "wall_s": time.perf_counter() - t_start})

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    Hs = np.array(HORIZONS)
    for W, st in zip(WINDOWS, ("o-", "s-", "^-")):
        tag = "full" if W is None else f"truncated_{W}"
        ax[0].loglog(Hs, [r[tag + "_abs_mean"] for r in rows], st, label="full BPTT" if W is None else f"window {W} steps")
        ax[1].semilogx(Hs, [r[tag + "_mean"] for r in rows], st, label="full BPTT" if W is None else f"window {W} steps")
    ax[1].errorbar(Hs, [r["fd_smoothed"] for r in rows], [r["fd_smoothed_spread"] for r in rows], fmt="k--",
                   label=f"smoothed FD (h = {H_FD})")
    ax[0].set_xlabel("horizon [steps]")
    ax[0].set_ylabel("ensemble mean |dD/dmu| [N]")
    ax[1].set_xlabel("horizon [steps]")
    ax[1].set_ylabel("ensemble mean dD/dmu [N]")
    ax[1].set_yscale("symlog", linthresh=10)
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle("d(mean draft)/d(mu), small cutting scene")
    fig.tight_layout()
    out = Path(__file__).resolve().parents[1] / "docs" / "figures" / "gradient_health.png"
    fig.savefig(out, dpi=110)
    print("wrote", out)


if __name__ == "__main__":
    main()
