"""``jaxdem bench --suite runs``: what a user waits for. Each built-in scene is run as
a user runs it, ``jaxdem run <scene>`` in a fresh process (import, build, compile,
stepping, output: the whole command), three times:

- **cold**: empty caches (a new ``$JAXDEM_CACHE_DIR``: the fused kernels are built by
  the C++ compiler and every XLA program is compiled);
- **cold XLA**: the kernels built, the XLA compilation cache empty (what a first run
  costs once the package has been used);
- **warm**: both caches filled by the runs before (every later run of the scene, with
  any parameter values).

Each row gives the wall time of the command and the run's own split
(:mod:`jaxdem.timing`: build, compile, stepping, output, read from the result file),
next to the step-only time: ``Model.run`` of the same number of steps of the same
model in one compiled ``lax.scan`` (no frames, no output), which is what the rest of
``jaxdem bench`` measures. The sweep row runs ``jaxdem sweep`` twice on a warm cache,
the second time with other values: the second compiles nothing."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

#: (label, command arguments after ``jaxdem``) of each end-to-end case
RUNS = (
    ("demo", ["run", "demo"]),
    ("demo, contact_steps = 0", ["run", "demo", "--set", "run.contact_steps=0"]),
    ("beam-impact v0 = 4, 30 ms", ["run", "beam-impact", "--set", "hammer.velocity=4",
                                   "--set", "run.t_end=0.03"]),
    ("granular-cutting", ["run", "granular-cutting"]),
)
SWEEP = ["sweep", "beam-impact", "--set", "run.t_end=0.004", "--set", "run.frame_interval=0.002"]
SWEEP_VALUES = ("hammer.velocity=2,4,6,8", "hammer.velocity=3,5,7,9")
TIMES = ("time_build", "time_compile", "time_stepping", "time_output", "time_other", "time_total")


def _command(args, out: Path, cache: Path, timeout: float) -> dict:
    """One ``jaxdem`` command in a fresh process: its wall time and the result file's
    timing attributes."""
    env = dict(os.environ, JAXDEM_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "jaxdem.cli", *args, "--out", str(out), "--overwrite",
                        "--quiet"], capture_output=True, text=True, timeout=timeout, env=env)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        return {"wall_s": wall, "error": (p.stderr or p.stdout)[-1500:]}
    row = {"wall_s": wall}
    with h5py.File(out, "r") as f:
        a = f.attrs
        for k in TIMES + ("step_rate",):
            if k in a:
                row[k] = float(a[k])
        row["dt"] = float(a["dt"])
        row["frames"] = int(f["frames/time"].shape[0])
        row["n"] = int(f["particles/radius"].shape[0])
    return row


def steps_only(args) -> dict:
    """The step-only time of a ``run`` case: ``Model.run`` of the run's steps in one
    compiled call (the first call compiles and is discarded; the second is timed)."""
    code = f"""
import json, time, jax, dataclasses
import jaxdem as jd
from jaxdem.config import load_scene
from jaxdem.runner import _plan
from jaxdem.cache import COMPILER_OPTIONS
args = {args!r}
sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
scene = load_scene(args[1], sets)
with jax.enable_x64(scene.run.precision == "float64"):
    model = jd.build(scene)
    p = model.params()
    n = _plan(model)["n_steps"]
    cap = None
    if model.features.contacts:
        cap = 2 * max(model.n, int(model.contact_list.count_pairs(model.a["position"])
                                   * model.contact_list.capacity_multiplier))
    s = model.init_state(p, neighbor_capacity=cap)
    topo = model.topology()
    f = jax.jit(model.run, static_argnums=2, compiler_options=COMPILER_OPTIONS).lower(p, s, n, topo).compile()
    jax.block_until_ready(f(p, s, topo))
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(p, s, topo))
    el = time.perf_counter() - t0
    over = bool(out.nbrs.did_buffer_overflow) if model.features.contacts else False
print("@@" + json.dumps(dict(steps=n, n=model.n, seconds=el, overflowed=over)))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=3600)
    for line in p.stdout.splitlines():
        if line.startswith("@@"):
            return json.loads(line[2:])
    return {"error": (p.stderr or p.stdout)[-1500:]}


def end_to_end(log=print, timeout: float = 3600) -> dict:
    """The rows of every end-to-end case (see the module docstring)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="jaxdem-e2e-") as tmp:
        tmp = Path(tmp)
        for label, args in RUNS:
            cache = tmp / f"cache-{len(rows)}"
            row = {"case": label, "command": "jaxdem " + " ".join(args)}
            row["cold"] = _command(args, tmp / "cold.h5", cache, timeout)
            for sub in cache.iterdir() if cache.exists() else ():
                if sub.name in ("xla", "programs"):   # keep the built kernels, empty the program caches
                    for f in sub.rglob("*"):
                        if f.is_file():
                            f.unlink()
            row["cold_xla"] = _command(args, tmp / "cold_xla.h5", cache, timeout)
            row["warm"] = _command(args, tmp / "warm.h5", cache, timeout)
            row["steps_only"] = steps_only(args)
            rows.append(row)
            log(_line(row))
        cache = tmp / "cache-sweep"
        sweeps = []
        for values in SWEEP_VALUES:
            sweeps.append(_command(SWEEP + ["--param", values], tmp / "sweep.h5", cache, timeout))
        rows.append({"case": "sweep beam-impact, 4 velocities, 4 ms",
                     "command": "jaxdem " + " ".join(SWEEP + ["--param", SWEEP_VALUES[0]]),
                     "first": sweeps[0], "second_other_values": sweeps[1]})
        log(_line(rows[-1]))
    return {"rows": rows}


def _fmt(r: dict) -> str:
    if "error" in r:
        return "FAILED"
    return (f"{r['wall_s']:.1f} s (compile {r.get('time_compile', float('nan')):.1f}, "
            f"stepping {r.get('time_stepping', float('nan')):.1f})")


def _line(row: dict) -> str:
    if "first" in row:
        return f"{row['case']}: first {_fmt(row['first'])}, second {_fmt(row['second_other_values'])}"
    s = row["steps_only"]
    so = f"{s['seconds']:.2f} s" if "seconds" in s else "FAILED"
    return (f"{row['case']}: cold {_fmt(row['cold'])}, cold XLA {_fmt(row['cold_xla'])}, "
            f"warm {_fmt(row['warm'])}; steps only {so}")


def markdown(res: dict) -> str:
    """The table of docs/performance.md."""
    lines = ["| case | caches | wall [s] | build | compile | stepping | output | steps | Model.run of the steps [s] |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    g = lambda r, k: f"{r[k]:.2f}" if k in r else "–"
    for row in res["rows"]:
        if "first" in row:
            pairs = (("warm, first values", row["first"]), ("warm, other values", row["second_other_values"]))
            so = "–"
        else:
            pairs = (("cold", row["cold"]), ("cold XLA", row["cold_xla"]), ("warm", row["warm"]))
            s = row["steps_only"]
            so = f"{s['seconds']:.2f}" if "seconds" in s else "–"
        for name, r in pairs:
            steps = f"{s.get('steps', '–')}" if "first" not in row else "–"
            lines.append(f"| {row['case']} | {name} | {g(r, 'wall_s')} | {g(r, 'time_build')} | "
                         f"{g(r, 'time_compile')} | {g(r, 'time_stepping')} | {g(r, 'time_output')} | "
                         f"{steps} | {so} |")
    return "\n".join(lines)
