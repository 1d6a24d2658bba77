"""The paper's cutting scene (Fig. 4, built-in ``granular-cutting``) with the paper's
Eq. 5 friction against the Cundall-Strack history spring with grain rotations.

Both runs use the built-in scene unchanged (1155 grains, mu = 0.1, the blade moving at
0.1 m/s from t = 0.3 s) except ``run.tangential`` / ``run.rotations`` and, when asked
(``--t-end``), a shorter run (a shorter blade travel). The draft force is minus the x
component of the blade's reaction (averaged over each 5 ms reaction interval).

Reported per model (docs/granular.json, entry "cutting"): the mean draft over the
cut (blade travel from 2 cm to the end, i.e. after the first contact transient) and
its peak, the draft at 5, 10, 15, 20 cm of travel (mean over +-5 mm of travel), the
height of the pile pushed ahead of the blade (highest grain top within 10 cm in front
of the blade face, at the end) against the initial bed top, and the run time.

    python examples/cutting_history.py [--t-end 2.3] [--analyse]

Results are kept in examples/output/cutting_<model>_<t_end>s.h5; the figure is
docs/figures/cutting_history.png.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import jaxdem as jd
from jaxdem.results import load

sys.path.insert(0, str(Path(__file__).resolve().parent))
from granular_cutting import blade_geometry, measures, travel  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures"
OUT = ROOT / "examples" / "output"
JSON = ROOT / "docs" / "granular.json"

MODELS = {"eq5": [], "history": ['run.tangential="history"', "run.rotations=true"]}


def result_path(model: str, t_end: float) -> Path:
    return OUT / f"cutting_{model}_{t_end:g}s.h5"


def run(model: str, t_end: float) -> Path:
    path = result_path(model, t_end)
    ov = MODELS[model] + [f"run.t_end={t_end}", f"blade.motion_end={t_end}"]
    sc = jd.load_scene("granular-cutting", overrides=ov)
    t0 = time.time()
    res = jd.simulate(sc, path, progress=False)
    print(f"{model}: {res.n_steps} steps of dt = {res.model.dt:.3g} s in {time.time() - t0:.0f} s "
          f"(wall_time {res.wall_time:.0f} s)", flush=True)
    return path


def summary(res) -> dict:
    bd = res["boundaries"]["blade"]
    draft = -bd["force"][:, 0]
    trav = travel(res, bd["time"])
    b, v, t0, t1 = blade_geometry(res)
    cut = (bd["time"] > t0) & (trav >= 0.02)
    m = measures(res)
    fr = res["frames"]
    x, rad = fr["position"], res["particles"]["radius"]
    c0, h = np.asarray(b["center"]), np.asarray(b["half_size"])
    k = len(fr["time"]) - 1
    face = c0[0] + h[0] + travel(res, fr["time"][k])
    front = (x[k][:, 0] > face) & (x[k][:, 0] < face + 0.10)
    far = x[k][:, 0] > face + 0.25
    return {"mean_draft_over_cut_N": float(draft[cut].mean()),
            "peak_draft_N": float(draft.max()),
            "travel_at_peak_m": float(trav[int(np.argmax(draft))]),
            "draft_at_travel_N": m["draft_at_travel_N"],
            "final_travel_m": float(trav[-1]),
            "pile_top_in_front_m": float((x[k][front, 2] + rad[front]).max()),
            "bed_top_far_m": float((x[k][far, 2] + rad[far]).max()) if far.any() else float("nan"),
            "bed_top_initial_m": float((x[0][:, 2] + rad).max()),
            "particles_out_of_bin_any_frame": m["particles_out_of_bin_any_frame"],
            "particles_inside_blade_any_frame": m["particles_inside_blade_any_frame"],
            "wall_time_s": float(res["attrs"].get("wall_time", float("nan"))),
            "dt_s": float(res["attrs"].get("dt", float("nan"))) if "dt" in res["attrs"] else None}


def figure(results: dict):
    from jaxdem.plot import _mpl, snapshot
    plt = _mpl()
    FIG.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(8, 7), layout="constrained")
    gs = fig.add_gridspec(3, 1, height_ratios=[1.3, 1, 1])
    ax = fig.add_subplot(gs[0])
    style = {"eq5": ("r", "Eq. 5 (paper)"), "history": ("b", "history + rotations")}
    for name, res in results.items():
        bd = res["boundaries"]["blade"]
        col, lab = style[name]
        ax.plot(100 * travel(res, bd["time"]), -bd["force"][:, 0], col, lw=0.6, alpha=0.8, label=lab)
    ax.set_xlabel("blade travel [cm]")
    ax.set_ylabel("draft force [N]")
    ax.legend(fontsize=8)
    ax.set_title("granular-cutting, mu = 0.1: draft force")
    vmax = max(np.percentile(r["frames"]["displacement"][-1][:, 0], 99) for r in results.values())
    for row, (name, res) in enumerate(results.items()):
        a = fig.add_subplot(gs[row + 1])
        fr = res["frames"]
        k = len(fr["time"]) - 1
        sc = snapshot(a, res, k, "displacement_x", vmin=0, vmax=vmax, cmap="jet")
        b, v, t0, t1 = blade_geometry(res)
        c0, h = np.asarray(b["center"]), np.asarray(b["half_size"])
        tr = travel(res, fr["time"][k])
        a.add_patch(plt.Rectangle((c0[0] - h[0] + tr, c0[2] - h[2]), 2 * h[0], 2 * h[2], color="k"))
        a.set_title(f"{style[name][1]}: travel {100 * tr:.0f} cm (t = {fr['time'][k]:.2f} s)", fontsize=9)
        a.set_xlim(-0.02, 0.67)
        a.set_ylim(0.0, 0.24)
        fig.colorbar(sc, ax=a, label="u_x [m]")
    fig.savefig(FIG / "cutting_history.png", dpi=120)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--t-end", type=float, default=2.3)
    p.add_argument("--analyse", action="store_true", help="only analyse existing results")
    p.add_argument("--only", nargs="*", default=None)
    args = p.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    names = args.only or list(MODELS)
    if not args.analyse:
        for name in names:
            run(name, args.t_end)
    results = {n: load(result_path(n, args.t_end)) for n in MODELS if result_path(n, args.t_end).exists()}
    figure(results)
    out = {n: summary(r) for n, r in results.items()}
    out["scene"] = (f"built-in granular-cutting, t_end = {results[next(iter(results))]['frames']['time'][-1]:.2f} s; "
                    "models differ only in run.tangential and run.rotations")
    data = json.loads(JSON.read_text()) if JSON.exists() else {}
    data["cutting"] = out
    JSON.write_text(json.dumps(data, indent=1))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
