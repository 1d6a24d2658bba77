"""Benchmark: the four-velocity beam-impact sweep (the paper's Fig. 5c, v0 = 2, 4, 6, 8
m/s) as one batched jaxdem.sweep against four sequential jaxdem.simulate runs.

Each mode runs in a fresh Python process (so neither profits from the other's
compiled or cached programs). Wall time is split with jax.monitoring: the time JAX
spends tracing, lowering and compiling (jitted programs and the eager primitives of
the runner's initial step) is "compilation", the rest "execution" (stepping,
host transfers, HDF5 writes, neighbour-list allocation on the host).

    python examples/sweep_benchmark.py [--t-end 0.005] [--out docs/figures/sweep_benchmark.json]

Also writes the sweep file examples/output/beam_sweep.h5 and draws its Fig. 5c with
`jaxdem plot` (docs/figures/beam_sweep_reactions.png).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "examples" / "output"
EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
          "/jax/core/compile/backend_compile_duration")


def child(mode: str, t_end: float, velocities: list[float]) -> dict:
    import jax
    import numpy as np

    compile_s = [0.0]

    def listen(event, duration, **kw):
        if event in EVENTS:
            compile_s[0] += duration
    jax.monitoring.register_event_duration_secs_listener(listen)
    import jaxdem as jd

    OUT.mkdir(parents=True, exist_ok=True)
    rec = {"mode": mode, "t_end": t_end, "velocities": velocities, "devices": len(jax.devices()),
           "cpu_count": os.cpu_count(), "load_average_at_start": os.getloadavg()}
    peaks = {}
    t0 = time.perf_counter()
    if mode == "sequential":
        runs = []
        for v in velocities:
            sc = jd.load_scene("beam-impact", [f"hammer.velocity={v}", f"run.t_end={t_end}"])
            c0, t = compile_s[0], time.perf_counter()
            res = jd.simulate(sc, OUT / f"bench_v{v:g}.h5")
            wall = time.perf_counter() - t
            runs.append({"v0": v, "wall_s": wall, "compile_s": compile_s[0] - c0, "steps": res.n_steps})
            peaks[f"{v:g}"] = float(np.abs(res.reactions["support_left"]["force"][:, 2]).max())
            np.save(OUT / f"bench_v{v:g}_left.npy", res.reactions["support_left"]["force"])
        rec["runs"] = runs
        rec["steps_per_run"] = runs[0]["steps"]
        rec["particles"] = res.model.n
    else:
        sc = jd.load_scene("beam-impact", [f"run.t_end={t_end}"])
        res = jd.sweep(sc, {"hammer.velocity": velocities}, OUT / "beam_sweep.h5")
        rec["steps_per_run"] = res.n_steps
        rec["reallocations"] = res.reallocations
        rec["first_chunk_s"] = res.first_chunk_time
        for k, v in enumerate(velocities):
            F = res.reactions["support_left"]["force"][k]
            peaks[f"{v:g}"] = float(np.abs(F[:, 2]).max())
            ref = OUT / f"bench_v{v:g}_left.npy"
            if ref.exists():   # the sequential run's reaction (written by the other mode)
                r = np.load(ref)
                rec.setdefault("max_abs_diff_vs_sequential_N", {})[f"{v:g}"] = float(np.abs(F - r).max())
    rec["wall_s"] = time.perf_counter() - t0
    rec["compile_s"] = compile_s[0]
    rec["execution_s"] = rec["wall_s"] - rec["compile_s"]
    rec["peak_support_reaction_N"] = peaks
    return rec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=0.005)
    ap.add_argument("--velocities", default="2,4,6,8")
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures" / "sweep_benchmark.json"))
    ap.add_argument("--child", choices=("sequential", "batched"))
    args = ap.parse_args()
    vel = [float(v) for v in args.velocities.split(",")]
    if args.child:
        print(json.dumps(child(args.child, args.t_end, vel)))
        return
    results = {}
    for mode in ("sequential", "batched"):   # sequential first: batched compares to its reactions
        t = time.perf_counter()
        p = subprocess.run([sys.executable, __file__, "--child", mode, "--t-end", str(args.t_end),
                            "--velocities", args.velocities], capture_output=True, text=True, cwd=ROOT)
        if p.returncode:
            sys.exit(p.stderr)
        results[mode] = json.loads(p.stdout.strip().splitlines()[-1])
        results[mode]["process_wall_s"] = time.perf_counter() - t   # with Python + JAX start-up
        print(mode, json.dumps(results[mode], indent=1), file=sys.stderr)
    s, b = results["sequential"], results["batched"]
    results["speedup"] = {"overall": s["wall_s"] / b["wall_s"],
                          "execution_only": s["execution_s"] / b["execution_s"],
                          "compilation_only": s["compile_s"] / b["compile_s"]}
    Path(args.out).write_text(json.dumps(results, indent=2))
    from jaxdem.cli import main as cli
    cli(["plot", str(OUT / "beam_sweep.h5"), "--out-dir", str(ROOT / "docs" / "figures")])
    print(json.dumps(results["speedup"], indent=2))


if __name__ == "__main__":
    main()
