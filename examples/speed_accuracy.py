"""The speed/accuracy trade of the paper's two scenes (docs/speed-accuracy.md).

Runs the beam impact (v0 = 4 m/s) and the granular cutting scene, shortened to cover
the quantity of interest, and sweeps one setting at a time from a base case:

  resolution   the particle radius R of every body (geometry, r_infl in units of R and
               the calibrated a(r_infl) kept: the same material on a coarser or finer
               lattice), at dt = 0.9 x the stable limit, float32;
  time step    run.dt_safety (dt as a fraction of jaxdem's estimated stable limit)
               in {0.9, 0.5, 0.25} at the base radius, float32 (the beam also at the
               scene's own fixed dt = 5 us);
  precision    float32 against float64 at the base radius (dt_safety 0.9, 0.5, 0.25).

Recorded per run: the beam's peak support reaction (sum over the two supports of the
peak |F_z| of each, as in examples/beam_impact.py) or the blade's peak and mean draft
force over the travel window (-F_x of the blade, as in examples/granular_cutting.py),
particles, bonds, steps, dt, wall time (build included), the runner's first-chunk
time, the steady time per step of the remaining chunks, and the XLA compile time
(jax.monitoring). Every run is one process-sequential simulate() so that timings are
comparable; a wall-time budget skips (and records) the runs that no longer fit.

    python examples/speed_accuracy.py [--budget 1200] [--only beam|cutting]
    python examples/speed_accuracy.py --add         # only the runs missing from the JSON
    python examples/speed_accuracy.py --render      # plots + doc tables from the JSON
    python examples/speed_accuracy.py --smoke 3     # a check: 3 short runs under /tmp

Writes docs/figures/speed_accuracy.json, docs/figures/speed_accuracy_*.png and the
tables of docs/speed-accuracy.md (between the speed-accuracy:begin/end markers).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures"
JSON = FIG / "speed_accuracy.json"
DOC = ROOT / "docs" / "speed-accuracy.md"

EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
          "/jax/core/compile/backend_compile_duration")

# ------------------------------------------------------------------ the two scenes

BEAM = dict(v0=4.0, t_end=2.0e-3, frames=20, radius=0.035)
# radii that divide the beam (4.48 x 0.28 x 0.56 m) and the hammer (0.28 m) exactly,
# so the geometry is the same at every resolution: 2R = 0.14, 0.0933, 0.07, 0.0467, 0.035 m
BEAM_RADII = (0.07, 0.035 * 4 / 3, 0.035, 0.035 * 2 / 3, 0.0175)

CUT = dict(t_end=0.70, settle=0.3, speed=0.1, contact_travel=0.005, radius=0.01)
# 2R = 0.02 m is the coarsest diameter that fills the bed (0.66 x 0.10 x 0.14 m) exactly;
# 0.014 m fills its depth exactly and its length and width to 0.3 % and 2 %; 0.01 m exactly
CUT_RADII = (0.01, 0.007, 0.005)


HAMMER_X = (2.10, 2.38)


def hammer_aligned(radius, shift=0.0) -> bool:
    """Whether the hammer's particle columns stand on the beam's (both lattices start at
    their box's corner: the hammer's first column at HAMMER_X[0] + shift + R, the beam's
    at R + 2R k). If not, the hammer's particles sit over the hollows between the beam's
    top particles: a larger gap (12 mm instead of 1 mm at 2R = 9.3 cm) and oblique contacts."""
    f = (HAMMER_X[0] + shift) / (2 * radius)
    return abs(f - round(f)) < 1e-6


def beam_scene(radius, dt_safety, fixed_dt=False, shift=0.0):
    import jaxdem as jd
    over = [f"hammer.velocity={BEAM['v0']}", f"run.t_end={BEAM['t_end']}",
            f"run.frame_interval={BEAM['t_end'] / BEAM['frames']}", "run.chunk_steps=1",
            f"beam.radius={radius}", f"hammer.radius={radius}"]
    if shift:   # move the hammer along the beam so that its columns stand on the beam's
        over += [f"hammer.lo=[{HAMMER_X[0] + shift}, 0.0, 0.561]", f"hammer.hi=[{HAMMER_X[1] + shift}, 0.28, 0.841]"]
    sc = jd.load_scene("beam-impact", over)
    if not fixed_dt:   # the scene fixes dt = 5 us (the paper's); use dt_safety x the limit
        sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=None, dt_safety=dt_safety))
    return sc


def cut_scene(radius, dt_safety):
    import jaxdem as jd
    return jd.load_scene("granular-cutting", [
        f"run.t_end={CUT['t_end']}", "run.chunk_steps=1", f"run.dt_safety={dt_safety}",
        f"bed.radius={radius}"])


def beam_measure(res) -> dict:
    out, hist = {}, {}
    for name in ("support_left", "support_right"):
        r = res.reactions[name]
        fz = np.abs(np.asarray(r["force"])[:, 2])
        k = int(np.argmax(fz))
        out[name] = {"peak_N": float(fz[k]), "t_peak_s": float(r["time"][k])}
        hist[name] = fz
    t = np.asarray(res.reactions["support_left"]["time"])
    return {"peak_support_reaction_N": out["support_left"]["peak_N"] + out["support_right"]["peak_N"],
            "supports": out,
            "history": {"t_ms": np.round(1e3 * t, 5).tolist(),
                        "left_kN": np.round(1e-3 * hist["support_left"], 4).tolist()}}


def cut_measure(res) -> dict:
    r = res.reactions["blade"]
    t = np.asarray(r["time"])
    draft = -np.asarray(r["force"])[:, 0]
    trav = CUT["speed"] * (np.clip(t, CUT["settle"], np.inf) - CUT["settle"])
    win = trav >= CUT["contact_travel"]
    k = int(np.argmax(np.where(win, draft, -np.inf)))
    late = trav >= 0.02
    return {"peak_draft_N": float(draft[k]), "travel_at_peak_m": float(trav[k]),
            "mean_draft_N": float(draft[win].mean()),
            "mean_draft_2cm_on_N": float(draft[late].mean()),
            "draft_before_contact_max_N": float(np.abs(draft[trav < 1e-9]).max(initial=0.0)),
            "history": {"travel_cm": np.round(100 * trav, 4).tolist(), "draft_N": np.round(draft, 3).tolist()}}


# ------------------------------------------------------------------ one run

def one_run(scene_name, radius, dt_safety, precision, fixed_dt=False, shift=0.0) -> dict:
    import jax
    import jaxdem as jd
    from jaxdem.runner import _plan

    compile_s = [0.0]

    def listen(event, duration, **kw):
        if event in EVENTS:
            compile_s[0] += duration
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        sc = (beam_scene(radius, dt_safety, fixed_dt, shift) if scene_name == "beam"
              else cut_scene(radius, dt_safety))
        t0 = time.perf_counter()
        res = jd.simulate(sc, None, precision=precision, progress=False)
        total = time.perf_counter() - t0
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    m = res.model
    plan = _plan(m)
    first_steps = min(plan["per_chunk"], plan["n_blocks"]) * plan["spf"]
    # execution = everything but XLA tracing/lowering/compiling (the first chunk's program
    # and the final observation's are compiled inside simulate, so the runner's
    # first-chunk time alone does not hold all of the compile time)
    exec_s = total - compile_s[0]
    per_step = exec_s / plan["n_steps"]
    row = {"scene": scene_name, "radius_m": radius, "dt_safety": None if fixed_dt else dt_safety,
           "fixed_dt": fixed_dt, "precision": precision, "hammer_shift_m": shift,
           "particles": int(m.n), "bonds": int(m.n_bonds), "steps": int(plan["n_steps"]),
           "dt_s": float(m.dt), "dt_limit_s": float(m.dt_info["limit"]),
           "dt_fraction": float(m.dt / m.dt_info["limit"]), "dt_limited_by": str(m.dt_info["limited_by"]),
           "wall_total_s": total, "wall_simulate_s": float(res.wall_time),
           "build_s": total - float(res.wall_time),
           "first_chunk_s": float(res.first_chunk_time), "first_chunk_steps": int(first_steps),
           "rest_s": float(res.wall_time - res.first_chunk_time),
           "compile_s": compile_s[0], "exec_s": exec_s, "per_step_ms": 1e3 * per_step,
           "particle_steps_per_s": m.n / per_step,
           "reallocations": int(res.reallocations),
           "load_average_1min_after": float(__import__("os").getloadavg()[0])}
    row.update(beam_measure(res) if scene_name == "beam" else cut_measure(res))
    return row


def plan_runs(only=None) -> list[dict]:
    """The runs, cheap and essential first; (scene, radius, dt_safety, precision, fixed_dt, sweeps)."""
    b, c = BEAM["radius"], CUT["radius"]
    runs = [
        # base cases (shared by all three sweeps)
        ("beam", b, 0.9, "float32", False, ["resolution", "dt", "precision"]),
        ("cutting", c, 0.9, "float32", False, ["resolution", "dt", "precision"]),
        # beam: all cheap
        ("beam", b, 0.9, "float32", True, ["dt"]),
        ("beam", b, 0.5, "float32", False, ["dt"]),
        ("beam", b, 0.25, "float32", False, ["dt", "precision"]),
        ("beam", b, 0.9, "float64", False, ["precision"]),
        ("beam", b, 0.25, "float64", False, ["precision", "dt"]),
        ("beam", b, 0.5, "float64", False, ["precision"]),
        ("beam", BEAM_RADII[0], 0.9, "float32", False, ["resolution"]),
        ("beam", BEAM_RADII[1], 0.9, "float32", False, ["resolution"]),
        ("beam", BEAM_RADII[3], 0.9, "float32", False, ["resolution"]),
        ("beam", BEAM_RADII[4], 0.9, "float32", False, ["resolution"]),
        # cutting
        ("cutting", c, 0.9, "float64", False, ["precision"]),
        ("cutting", c, 0.5, "float32", False, ["dt"]),
        ("cutting", CUT_RADII[1], 0.9, "float32", False, ["resolution"]),
        ("cutting", c, 0.25, "float32", False, ["dt", "precision"]),
        ("cutting", CUT_RADII[2], 0.9, "float32", False, ["resolution"]),
        ("cutting", c, 0.25, "float64", False, ["precision", "dt"]),
        ("cutting", c, 0.5, "float64", False, ["precision"]),
        # 2R = 9.33 cm does not divide the hammer's position x = 2.10 m: its run above has
        # the hammer over the hollows of the beam's top layer; this one moves the hammer
        # by -R (4.7 cm off mid-span) so that its columns stand on the beam's
        ("beam", BEAM_RADII[1], 0.9, "float32", False, ["resolution"], -BEAM_RADII[1]),
    ]
    keys = ("scene", "radius_m", "dt_safety", "precision", "fixed_dt", "sweeps", "shift")
    rows = [dict(zip(keys, r + ((0.0,) if len(r) == 6 else ()))) for r in runs]
    return [r for r in rows if only is None or r["scene"] == only]


def estimate_s(r) -> float:
    """A rough cost guess (s) from the quick runs, used only to skip what cannot fit."""
    if r["scene"] == "beam":
        n = 2112 * (BEAM["radius"] / r["radius_m"]) ** 3
        steps = BEAM["t_end"] / (4.75e-6 * r["radius_m"] / BEAM["radius"] * r["dt_safety"] / 0.9)
        rate = 4.5e5
    else:
        n = 1155 * (CUT["radius"] / r["radius_m"]) ** 3
        steps = CUT["t_end"] / (7.7e-5 * r["radius_m"] / CUT["radius"] * r["dt_safety"] / 0.9)
        rate = 6e5
    return (2.0 if r["precision"] == "float64" else 1.0) * n * steps / rate + 20.0


def same(row, r) -> bool:
    return (row["scene"] == r["scene"] and abs(row["radius_m"] - r["radius_m"]) < 1e-12
            and row["dt_safety"] == (None if r["fixed_dt"] else r["dt_safety"])
            and row["precision"] == r["precision"] and row["fixed_dt"] == r["fixed_dt"]
            and abs(row.get("hammer_shift_m", 0.0) - r["shift"]) < 1e-12)


def study(budget: float, only=None, limit=None, add=False):
    import jax
    data = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                        "jax": jax.__version__, "backend": jax.default_backend(),
                        "cpus": __import__("os").cpu_count()},
            "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "settings": {"beam": {**BEAM, "radii_m": list(BEAM_RADII)},
                         "cutting": {**CUT, "radii_m": list(CUT_RADII)}, "budget_s": budget},
            "runs": [], "skipped": []}
    if add:   # keep the runs already in the JSON, run only the missing ones
        old = json.loads(JSON.read_text())
        data.update({k: old[k] for k in ("machine", "started", "runs", "skipped")})
        data["added"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        data["elapsed_before_add_s"] = old.get("elapsed_s", 0.0)
    t_start = time.perf_counter()
    for r in plan_runs(only)[:limit]:
        if add and any(same(row, r) for row in data["runs"]):
            continue
        used = time.perf_counter() - t_start
        key = f"{r['scene']} R={r['radius_m']:.4g} dt_safety={r['dt_safety']}"
        key += (" (fixed dt) " if r["fixed_dt"] else " ") + r["precision"]
        key += f" hammer shift {r['shift']:+.4g} m" if r["shift"] else ""
        if used + estimate_s(r) > budget:
            print(f"skip {key}: {used:.0f} s used, estimated {estimate_s(r):.0f} s", flush=True)
            data["skipped"].append({**r, "reason": f"budget: {used:.0f} s used of {budget:.0f}, "
                                    f"estimated {estimate_s(r):.0f} s"})
            continue
        print(f"run {key} ...", flush=True)
        try:
            row = one_run(r["scene"], r["radius_m"], r["dt_safety"], r["precision"], r["fixed_dt"], r["shift"])
        except Exception as e:   # a run that fails is recorded, not hidden
            print(f"  failed: {e!r}", flush=True)
            data["skipped"].append({**r, "reason": f"failed: {e!r}"})
            continue
        row["sweeps"] = r["sweeps"]
        q = (f"peak reaction {row['peak_support_reaction_N']:.1f} N" if r["scene"] == "beam" else
             f"peak draft {row['peak_draft_N']:.2f} N, mean {row['mean_draft_N']:.2f} N")
        print(f"  N={row['particles']} steps={row['steps']} dt={row['dt_s']:.3g} ({row['dt_fraction']:.3f} of limit) "
              f"wall {row['wall_total_s']:.1f} s (compile {row['compile_s']:.1f} s, {row['per_step_ms']:.2f} ms/step) {q}",
              flush=True)
        data["runs"].append(row)
        data["elapsed_s"] = time.perf_counter() - t_start + data.get("elapsed_before_add_s", 0.0)
        JSON.write_text(json.dumps(data, indent=1))
    data["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    data["elapsed_s"] = time.perf_counter() - t_start + data.get("elapsed_before_add_s", 0.0)
    JSON.write_text(json.dumps(data, indent=1))
    return data


# ------------------------------------------------------------------ analysis

QUANT = {"beam": [("peak_support_reaction_N", "peak support reaction [N]")],
         "cutting": [("peak_draft_N", "peak draft [N]"), ("mean_draft_N", "mean draft [N]")]}


def find(runs, **kw):
    hit = [r for r in runs if all(r.get(k) == v for k, v in kw.items())]
    return hit[0] if hit else None


def extrapolate(s, q):
    """q(s) = q0 + C s^p through three points (s descending): (p, q0), or None where the
    differences change sign (no monotone convergence to extrapolate)."""
    (s1, s2, s3), (q1, q2, q3) = s, q
    d1, d2 = q1 - q2, q2 - q3
    if d1 == 0 or d2 == 0 or (d1 > 0) != (d2 > 0):
        return None
    target = d1 / d2
    f = lambda p: (s1 ** p - s2 ** p) / (s2 ** p - s3 ** p) - target
    lo, hi = 0.05, 8.0
    if f(lo) * f(hi) > 0:
        return None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    c = d2 / (s2 ** p - s3 ** p)
    return p, q3 - c * s3 ** p


def analyse(data) -> dict:
    """Per sweep and scene: the runs in order, the reference, relative errors, costs."""
    runs = data["runs"]
    out = {}
    for scene in ("beam", "cutting"):
        base_r = BEAM["radius"] if scene == "beam" else CUT["radius"]
        sc = [r for r in runs if r["scene"] == scene]
        if not sc:
            continue
        sweeps = {}
        # resolution: float32, dt_safety 0.9, reference = the finest radius run
        res = sorted([r for r in sc if r["precision"] == "float32" and r["dt_safety"] == 0.9
                      and (scene != "beam" or hammer_aligned(r["radius_m"], r.get("hammer_shift_m", 0.0)))],
                     key=lambda r: -r["radius_m"])
        sweeps["resolution"] = (res, res[-1] if res else None)
        # dt: float32 at the base radius; reference = float64 at the smallest dt_safety if run
        dts = sorted([r for r in sc if r["precision"] == "float32" and r["radius_m"] == base_r],
                     key=lambda r: -r["dt_fraction"])
        ref = (find(sc, radius_m=base_r, precision="float64", dt_safety=0.25)
               or (dts[-1] if dts else None))
        sweeps["dt"] = (dts, ref)
        # precision: pairs at the same dt
        prs = sorted([r for r in sc if r["radius_m"] == base_r and not r["fixed_dt"]
                      and r["dt_safety"] in (0.9, 0.5, 0.25)],
                     key=lambda r: (-r["dt_safety"], r["precision"]))
        sweeps["precision"] = (prs, None)
        block = {}
        for name, (rows, ref) in sweeps.items():
            items = []
            for r in rows:
                it = {"radius_m": r["radius_m"], "hammer_shift_m": r.get("hammer_shift_m", 0.0), "dt_safety": r["dt_safety"], "fixed_dt": r["fixed_dt"],
                      "dt_fraction": r["dt_fraction"], "precision": r["precision"],
                      "particles": r["particles"], "steps": r["steps"], "wall_total_s": r["wall_total_s"],
                      "compile_s": r["compile_s"], "per_step_ms": r["per_step_ms"],
                      "exec_s": r["exec_s"], "first_chunk_s": r["first_chunk_s"], "rest_s": r["rest_s"]}
                for q, _ in QUANT[scene]:
                    it[q] = r[q]
                    rr = ref if name != "precision" else find(sc, radius_m=base_r, dt_safety=r["dt_safety"],
                                                              precision="float64", fixed_dt=False)
                    it[q + "_ref"] = rr[q] if rr else None
                    it[q + "_rel_err"] = (r[q] / rr[q] - 1.0) if rr and rr[q] else None
                items.append(it)
            block[name] = {"reference": None if ref is None else
                           {"radius_m": ref["radius_m"], "dt_safety": ref["dt_safety"], "precision": ref["precision"]},
                           "runs": items}
        # dt -> 0 from the float64 runs at dt_safety 0.9, 0.5, 0.25 (if all ran)
        f64 = [find(sc, radius_m=base_r, precision="float64", dt_safety=x, fixed_dt=False) for x in (0.9, 0.5, 0.25)]
        if all(f64):
            ext = {}
            for q, _ in QUANT[scene]:
                e = extrapolate([r["dt_fraction"] for r in f64], [r[q] for r in f64])
                ext[q] = None if e is None else {
                    "order": e[0], "value_dt_to_0": e[1],
                    "rel_err": [{"dt_fraction": r["dt_fraction"], "precision": r["precision"],
                                 "fixed_dt": r["fixed_dt"], "rel_err": r[q] / e[1] - 1.0}
                                for r in sorted([r for r in sc if r["radius_m"] == base_r],
                                                key=lambda r: (-r["dt_fraction"], r["precision"]))]}
            block["dt"]["extrapolated"] = ext
        # resolution: the change from each run to the next finer one
        rr = block["resolution"]["runs"]
        for q, _ in QUANT[scene]:
            for a, b in zip(rr, rr[1:]):
                a[q + "_change_to_next_finer"] = b[q] / a[q] - 1.0 if a[q] else None
        if scene == "beam":
            block["excluded"] = [{"radius_m": r["radius_m"], "hammer_shift_m": r.get("hammer_shift_m", 0.0),
                                  "particles": r["particles"], "peak_support_reaction_N": r["peak_support_reaction_N"],
                                  "wall_total_s": r["wall_total_s"],
                                  "reason": "the hammer's columns stand over the hollows of the beam's top layer "
                                            "(2R does not divide x = 2.10 m): a larger gap, oblique contacts"}
                                 for r in sc if not hammer_aligned(r["radius_m"], r.get("hammer_shift_m", 0.0))]
        out[scene] = block
    return out


# ------------------------------------------------------------------ plots and tables

def plots(data, an):
    from jaxdem.plot import _mpl
    plt = _mpl()
    runs = data["runs"]
    panels = [("beam", "peak_support_reaction_N"), ("cutting", "peak_draft_N"), ("cutting", "mean_draft_N")]

    def ylab(scene, q):
        return dict(QUANT[scene])[q].replace("[N]", "[kN]" if scene == "beam" else "[N]")

    def cost(ax, xs, rows):
        tw = ax.twinx()
        tw.plot(xs, [r["wall_total_s"] for r in rows], "s--", color="C3", label="wall (with compile)")
        tw.plot(xs, [r["exec_s"] for r in rows], "^:", color="C1", label="execution (wall - compile)")
        tw.set_ylabel("time [s]", color="C3")
        tw.legend(fontsize=7, loc="lower right")
        return tw

    # resolution
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
    for ax, (scene, q) in zip(axes, panels):
        rows = an.get(scene, {}).get("resolution", {}).get("runs", [])
        if not rows:
            ax.set_visible(False)
            continue
        sc = 1e-3 if scene == "beam" else 1.0
        n = [r["particles"] for r in rows]
        ax.plot(n, [sc * r[q] for r in rows], "o-", color="C0")
        for x, r in zip(n, rows):
            ax.annotate(f"2R={200 * r['radius_m']:.3g} cm", (x, sc * r[q]), textcoords="offset points",
                        xytext=(4, 4), fontsize=7)
        ax.set_xscale("log")
        ax.set_xlabel("particles")
        ax.set_ylabel(ylab(scene, q), color="C0")
        tw = cost(ax, n, rows)
        tw.set_yscale("log")
        ax.set_title(f"{scene}: resolution (dt = 0.9 x limit, float32)", fontsize=10)
    fig.savefig(FIG / "speed_accuracy_resolution.png", dpi=110)
    plt.close(fig)

    # time step
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
    for ax, (scene, q) in zip(axes, panels):
        blk = an.get(scene, {}).get("dt", {})
        rows = [r for r in blk.get("runs", []) if not r["fixed_dt"]]
        if not rows:
            ax.set_visible(False)
            continue
        sc = 1e-3 if scene == "beam" else 1.0
        xs = [r["dt_fraction"] for r in rows]
        ax.plot(xs, [sc * r[q] for r in rows], "o-", color="C0", label="float32")
        f64 = sorted([r for r in runs if r["scene"] == scene and r["precision"] == "float64"
                      and not r["fixed_dt"] and r["radius_m"] == rows[0]["radius_m"]], key=lambda r: -r["dt_fraction"])
        if f64:
            ax.plot([r["dt_fraction"] for r in f64], [sc * r[q] for r in f64], "D-", color="C2", ms=4, label="float64")
        fixed = [r for r in blk.get("runs", []) if r["fixed_dt"]]
        if fixed:
            ax.plot([r["dt_fraction"] for r in fixed], [sc * r[q] for r in fixed], "*", color="k", ms=9,
                    label="scene's own dt (5 us)")
        e = (blk.get("extrapolated") or {}).get(q)
        if e:
            ax.axhline(sc * e["value_dt_to_0"], color="0.5", ls=":", lw=1, label=f"dt -> 0 (p = {e['order']:.2f})")
        ax.set_xlabel("dt / estimated stable limit")
        ax.set_ylabel(ylab(scene, q), color="C0")
        ax.legend(fontsize=7, loc="upper left")
        cost(ax, xs, rows)
        ax.set_title(f"{scene}: time step (2R = {200 * rows[0]['radius_m']:.3g} cm)", fontsize=10)
    fig.savefig(FIG / "speed_accuracy_dt.png", dpi=110)
    plt.close(fig)

    # precision: bars
    fig, axes = plt.subplots(2, 3, figsize=(14, 6), layout="constrained")
    for j, (scene, q) in enumerate([("beam", "peak_support_reaction_N"), ("cutting", "peak_draft_N"),
                                    ("cutting", "mean_draft_N")]):
        rows = an.get(scene, {}).get("precision", {}).get("runs", [])
        if not rows:
            axes[0, j].set_visible(False)
            axes[1, j].set_visible(False)
            continue
        scale = 1e-3 if scene == "beam" else 1.0
        lab = [f"{r['precision']}\ndt {r['dt_safety']:g}x" for r in rows]
        col = ["C0" if r["precision"] == "float32" else "C2" for r in rows]
        f32 = [r for r in rows if r["precision"] == "float32" and r.get(q + "_rel_err") is not None]
        axes[0, j].bar([f"dt {r['dt_safety']:g}x" for r in f32], [100 * r[q + "_rel_err"] for r in f32], color="C0")
        axes[0, j].axhline(0, color="k", lw=0.6)
        axes[0, j].set_ylabel(f"float32 / float64 - 1 [%]")
        axes[0, j].set_title(f"{scene}: {dict(QUANT[scene])[q].split(' [')[0]}, float32 against float64", fontsize=10)
        axes[1, j].bar(lab, [r["compile_s"] for r in rows], color="0.75", label="compile")
        axes[1, j].bar(lab, [r["exec_s"] for r in rows], bottom=[r["compile_s"] for r in rows], color=col,
                       label="execution")
        axes[1, j].set_ylabel("wall time [s]")
        axes[1, j].legend(fontsize=7)
    fig.savefig(FIG / "speed_accuracy_precision.png", dpi=110)
    plt.close(fig)

    # histories of the resolution runs
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
    for r in sorted([r for r in runs if r["scene"] == "beam" and "resolution" in r["sweeps"]],
                    key=lambda r: -r["radius_m"]):
        axes[0].plot(r["history"]["t_ms"], r["history"]["left_kN"], lw=0.9,
                     label=f"2R = {200 * r['radius_m']:.3g} cm, N = {r['particles']}")
    axes[0].set_xlabel("t [ms]")
    axes[0].set_ylabel("left support reaction |F_z| [kN]")
    axes[0].set_title(f"beam, v0 = {BEAM['v0']:g} m/s")
    axes[0].legend(fontsize=8)
    for r in sorted([r for r in runs if r["scene"] == "cutting" and "resolution" in r["sweeps"]],
                    key=lambda r: -r["radius_m"]):
        axes[1].plot(r["history"]["travel_cm"], r["history"]["draft_N"], lw=0.9,
                     label=f"2R = {200 * r['radius_m']:.3g} cm, N = {r['particles']}")
    axes[1].set_xlabel("blade travel [cm]")
    axes[1].set_ylabel("draft force [N]")
    axes[1].set_title("granular cutting")
    axes[1].legend(fontsize=8)
    fig.savefig(FIG / "speed_accuracy_histories.png", dpi=110)
    plt.close(fig)


def pct(x):
    return "–" if x is None else f"{100 * x:+.2f} %"


def tables(data, an) -> str:
    L = []
    m = data["machine"]
    L.append(f"Machine: {m['platform']}, {m['cpus']} CPUs, jax {m['jax']} ({m['backend']}); "
             f"study started {data['started']}, {data.get('elapsed_s', float('nan')):.0f} s of wall time in all "
             f"(budget {data['settings']['budget_s']:.0f} s).")
    L.append("")
    for scene in ("beam", "cutting"):
        if scene not in an:
            continue
        qs = QUANT[scene]
        for sweep, title in (("resolution", "resolution (dt = 0.9 × limit, float32; error against the finest)"),
                             ("dt", "time step (base radius, float32; error against the reference below)"),
                             ("precision", "precision (base radius; error of float32 against float64 at the same dt)")):
            blk = an[scene][sweep]
            ref = blk["reference"]
            L.append(f"**{scene}, {title}**" + (f" — reference: 2R = {200 * ref['radius_m']:.3g} cm, "
                                                 f"dt_safety {ref['dt_safety']}, {ref['precision']}" if ref else ""))
            L.append("")
            head = "| 2R [cm] | dt / limit | precision | particles | steps |"
            for _, lab in qs:
                head += f" {lab} | error |"
            head += " wall [s] | compile [s] | execution [s] | ms/step | first chunk / rest [s] |"
            L.append(head)
            L.append("|" + "---:|" * (head.count("|") - 1))
            for r in blk["runs"]:
                sh = f" (hammer {100 * r['hammer_shift_m']:+.2f} cm)" if r.get("hammer_shift_m") else ""
                row = (f"| {200 * r['radius_m']:.3g}{sh} | {r['dt_fraction']:.3f}{' (scene dt)' if r['fixed_dt'] else ''} | "
                       f"{r['precision']} | {r['particles']} | {r['steps']} |")
                for q, _ in qs:
                    row += f" {r[q]:.1f} | {pct(r[q + '_rel_err'])} |"
                row += (f" {r['wall_total_s']:.1f} | {r['compile_s']:.1f} | {r['exec_s']:.1f} | "
                        f"{r['per_step_ms']:.2f} | {r['first_chunk_s']:.1f} / {r['rest_s']:.1f} |")
                L.append(row)
            L.append("")
            if sweep == "resolution":
                for q, lab in qs:
                    ch = ", ".join(f"{200 * a['radius_m']:.3g} → {200 * b['radius_m']:.3g} cm: {pct(a.get(q + '_change_to_next_finer'))}"
                                   for a, b in zip(blk["runs"], blk["runs"][1:]))
                    if ch:
                        L.append(f"Change of the {lab.split(' [')[0]} from one resolution to the next finer: {ch}.")
                        L.append("")
            ext = blk.get("extrapolated") if sweep == "dt" else None
            for q, lab in qs:
                e = (ext or {}).get(q)
                if e:
                    errs = ", ".join(f"{x['dt_fraction']:.3g}{' (scene dt)' if x['fixed_dt'] else ''} {x['precision']}: "
                                     f"{pct(x['rel_err'])}" for x in e["rel_err"])
                    L.append(f"Δt → 0 ({lab.split(' [')[0]}): q = q0 + C (Δt/limit)^p through the three float64 runs gives "
                             f"p = {e['order']:.2f}, q0 = {e['value_dt_to_0']:.1f} N; error against q0: {errs}.")
                    L.append("")
                elif ext is not None:
                    L.append(f"Δt → 0 ({lab.split(' [')[0]}): no extrapolation (the float64 runs do not converge monotonically).")
                    L.append("")
    for ex in an.get("beam", {}).get("excluded", []):
        L.append(f"Excluded from the beam's resolution sweep: 2R = {200 * ex['radius_m']:.3g} cm with the hammer "
                 f"at the scene's x (N = {ex['particles']}, peak {ex['peak_support_reaction_N']:.1f} N, "
                 f"{ex['wall_total_s']:.1f} s): {ex['reason']}.")
        L.append("")
    if data["skipped"]:
        L.append("Runs skipped or failed:")
        L.append("")
        for s in data["skipped"]:
            L.append(f"- {s['scene']} 2R = {200 * s['radius_m']:.3g} cm, dt_safety {s['dt_safety']}, "
                     f"{s['precision']}: {s['reason']}")
        L.append("")
    return "\n".join(L)


def render(data):
    an = analyse(data)
    data["analysis"] = an
    JSON.write_text(json.dumps(data, indent=1))
    plots(data, an)
    text = tables(data, an)
    begin, end = "<!-- speed-accuracy:begin -->", "<!-- speed-accuracy:end -->"
    if DOC.exists() and begin in DOC.read_text():
        doc = DOC.read_text()
        a, b = doc.index(begin) + len(begin), doc.index(end)
        DOC.write_text(doc[:a] + "\n" + text + "\n" + doc[b:])
    else:
        DOC.write_text(f"# Speed against accuracy\n\n{begin}\n{text}\n{end}\n")
    print(text)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=1200.0, help="wall-time budget of the study [s]")
    ap.add_argument("--only", choices=("beam", "cutting"))
    ap.add_argument("--render", action="store_true", help="only plots and tables from the JSON")
    ap.add_argument("--add", action="store_true", help="keep the JSON's runs, run only the missing ones")
    ap.add_argument("--smoke", type=int, default=0, metavar="N",
                    help="a check: the first N runs, a few steps each, written under /tmp")
    args = ap.parse_args()
    global FIG, JSON, DOC
    if args.smoke:
        BEAM["t_end"], CUT["t_end"] = 4e-4, 0.36
        FIG = Path("/tmp/speed_accuracy_smoke")
        JSON, DOC = FIG / "speed_accuracy.json", FIG / "speed-accuracy.md"
    FIG.mkdir(parents=True, exist_ok=True)
    data = (json.loads(JSON.read_text()) if args.render
            else study(args.budget, args.only, args.smoke or None, add=args.add))
    render(data)


if __name__ == "__main__":
    main()
