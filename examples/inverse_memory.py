"""Memory and time of reverse-mode gradients through a run, with and without
checkpointing (docs/inverse.md, "Memory and time of reverse mode").

Memory: XLA's compiled memory analysis (``jaxdem.inverse.compiled_memory``: the temp
bytes of the compiled program, where reverse mode keeps its residuals; deterministic,
nothing is run) of (a) the forward rollout, (b) its gradient with a plain scan and (c)
with sqrt(n)-step checkpointed segments, for n = 125 ... 8000 steps, in the small
cutting scene (examples/inverse_scenes.small_cutting: 150 grains, 6 boundaries,
friction) — d(mean draft)/d(mu, E'). Time: the wall time of one jitted forward run and
of one jitted gradient (after compilation, best of 3), their ratio, for the cutting
scene and the small beam. Writes docs/inverse.json.

    python examples/inverse_memory.py        # ~5 min on 2 cores
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jaxdem as jd                                   # noqa: E402
from jaxdem import inverse as inv                     # noqa: E402
from inverse_scenes import small_beam, small_cutting  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "inverse.json"


def best_time(f, *args, repeat=3):
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return min(ts)


def cutting_problem():
    model = jd.build(small_cutting())
    p0 = model.params()
    st0, topo = model.init_state(p0, neighbor_capacity=8 * model.n), model.topology()
    rec = inv.draft(model, "blade")

    def make(n, checkpoint):
        def f(theta, st):
            p = inv.with_params(p0, friction=theta[0], e_prime=theta[1])
            return jnp.mean(inv.rollout(model, p, st, n, topo, record=rec, every=25, checkpoint=checkpoint)[1])
        return f
    theta = jnp.array([0.1, 2.76e6])
    return model, st0, theta, make


def beam_problem():
    model = jd.build(small_beam())
    p0 = model.params()
    st0, topo = model.init_state(p0, neighbor_capacity=8 * model.n), model.topology()
    rec = inv.draft(model, "support_left", axis=2)

    def make(n, checkpoint):
        def f(theta, st):
            p = inv.with_params(p0, model, E={"concrete": theta[0]}, tensile_strength={"concrete": theta[1]})
            return jnp.mean(inv.rollout(model, p, st, n, topo, record=rec, every=5, checkpoint=checkpoint)[1] ** 2)
        return f
    return model, st0, jnp.array([30e9, 2.7e6]), make


def main():
    res = {"memory": [], "time": {}, "note": "temp_bytes: XLA memory_analysis().temp_size_in_bytes "
           "of the compiled function (CPU backend, float64); state bytes: the State pytree"}
    with jax.enable_x64(True):
        model, st0, theta, make = cutting_problem()
        state_bytes = sum(np.asarray(a).nbytes for a in jax.tree_util.tree_leaves(st0))
        res["cutting_scene"] = {"particles": model.n, "state_bytes": int(state_bytes), "dt_s": model.dt}
        print(f"cutting: {model.n} grains, state {state_bytes / 1e3:.1f} kB")
        for n in (125, 500, 2000, 8000):
            row = {"steps": n, "segment_steps": inv.segment_length(n, 25, "sqrt")}
            row["forward_temp_bytes"] = inv.compiled_memory(make(n, None), theta, st0)["temp_bytes"]
            row["grad_plain_temp_bytes"] = inv.compiled_memory(jax.grad(make(n, None)), theta, st0)["temp_bytes"]
            row["grad_sqrt_temp_bytes"] = inv.compiled_memory(jax.grad(make(n, "sqrt")), theta, st0)["temp_bytes"]
            res["memory"].append(row)
            print(row, flush=True)
        for name, prob, n in (("cutting", cutting_problem, 2000), ("beam", beam_problem, 300)):
            model, st0, theta, make = prob()
            fwd = jax.jit(make(n, None))
            g_plain = jax.jit(jax.grad(make(n, None)))
            g_sqrt = jax.jit(jax.grad(make(n, "sqrt")))
            jvp = jax.jit(lambda t, s: jax.jvp(lambda q: make(n, "sqrt")(q, s), (t,), (t,))[1])
            t = {"steps": n, "particles": model.n, "forward_s": best_time(fwd, theta, st0),
                 "grad_plain_s": best_time(g_plain, theta, st0), "grad_sqrt_s": best_time(g_sqrt, theta, st0),
                 "jvp_sqrt_s": best_time(jvp, theta, st0)}
            for k in ("grad_plain", "grad_sqrt", "jvp_sqrt"):
                t[k + "_over_forward"] = t[k + "_s"] / t["forward_s"]
            res["time"][name] = t
            print(name, t, flush=True)
    OUT.write_text(json.dumps(res, indent=1) + "\n")
    print("wrote", OUT)


if __name__ == "__main__":
    main()
