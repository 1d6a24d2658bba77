"""The paper's Fig. 5: a steel hammer striking a plain concrete beam at mid-span.

Runs the built-in scene `beam-impact` and writes to docs/figures/:
  beam_wave.png       the early elastic wave (Fig. 5a), v0 = 2 m/s
  beam_failure.png    broken bonds at t = 0.125 s (Fig. 5b), v0 = 2 m/s
  beam_reactions.png  support reaction histories for v0 = 2, 4, 6, 8 m/s (Fig. 5c)
  beam_summary.json   wave speed, arrival times, peaks, broken bonds, break threshold

    python examples/beam_impact.py [--quick]     # --quick: shorter runs
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import jaxdem as jd
from jaxdem.plot import _mpl, snapshot
from jaxdem.results import load

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures"
OUT = ROOT / "examples" / "output"


def run(v0, t_end, tag, extra=()):
    path = OUT / f"beam_{tag}.h5"
    if not path.exists():
        sc = jd.load_scene("beam-impact", [f"hammer.velocity={v0}", f"run.t_end={t_end}", *extra])
        t = time.perf_counter()
        jd.simulate(sc, path, progress=True)
        print(f"{tag}: {time.perf_counter() - t:.0f} s")
    return load(path)


def geometry(res):
    x0 = res["particles"]["initial_position"]
    body = res["particles"]["body"]
    beam = x0[body == 0]
    hammer = x0[body == 1]
    sup = {t["name"]: t for t in res["scene"]["boundaries"]}
    impact = np.array([hammer[:, 0].mean(), hammer[:, 1].mean(), beam[:, 2].max()])
    s = sup["support_left"]
    support = np.asarray(s["center"]) + np.array([s["half_size"][0], 0, s["half_size"][2]])   # its inner top edge
    return beam, impact, support


def arrival(res, name="support_left", frac=0.1, t_impact=0.0):
    """First time the support reaction exceeds frac x its peak of the run."""
    bd = res["boundaries"][name]
    mag = np.abs(bd["force"][:, 2])
    k = int(np.argmax(mag > frac * mag.max()))
    return float(bd["time"][k] - t_impact)


def impact_time(res):
    """Time of first contact of hammer and beam: when the hammer starts to decelerate."""
    fr = res["frames"]
    vz = fr["velocity"][:, res["particles"]["body"] == 1, 2].mean(axis=1)
    k = int(np.argmax(np.abs(vz - vz[0]) > 0.01 * abs(vz[0])))
    return float(fr["time"][max(k - 1, 0)])


def wave_front(res, t_impact):
    """Measured P-wave speed: arrival time of the stress front at particles of the top
    layer at growing distance from the impact, fitted with a line."""
    fr = res["frames"]
    beam, impact, _ = geometry(res)
    body = res["particles"]["body"]
    x0 = res["particles"]["initial_position"]
    sel = np.flatnonzero((body == 0) & (np.abs(x0[:, 2] - beam[:, 2].min()) < 1e-6) & (np.abs(x0[:, 1] - beam[:, 1].min()) < 1e-6))
    p = -np.trace(fr["stress"][:, sel], axis1=2, axis2=3) / 3
    dist = np.linalg.norm(x0[sel] - impact, axis=1)
    thresh = 0.05 * np.abs(p).max()
    t_arr, d_arr = [], []
    for c in range(len(sel)):
        hit = np.flatnonzero(np.abs(p[:, c]) > thresh)
        if len(hit) and dist[c] > 0.6:
            t_arr.append(fr["time"][hit[0]] - t_impact)
            d_arr.append(dist[c])
    slope = np.polyfit(t_arr, d_arr, 1)[0]
    return float(slope), np.array(t_arr), np.array(d_arr)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    FIG.mkdir(parents=True, exist_ok=True)
    plt = _mpl()
    t_full = 0.02 if args.quick else 0.125
    t_hist = 0.01 if args.quick else 0.03
    summary = {}

    # early wave, fine frames
    wave = run(2.0, 0.0015, "wave", ["run.frame_interval=5e-5", "run.reaction_interval=1e-5"])
    t_imp = impact_time(wave)
    c_meas, ta, da = wave_front(wave, t_imp)
    beam, impact, support = geometry(wave)
    hammer = wave["particles"]["initial_position"][wave["particles"]["body"] == 1]
    edge = np.array([hammer[:, 0].min() - 0.035, impact[1], impact[2]])   # the hammer's near edge
    dist = float(np.hypot(edge[0] - support[0], edge[2] - support[2]))
    summary["impact_time_s"] = t_imp
    summary["p_wave_speed_measured_m_s"] = c_meas
    summary["hammer_edge_to_support_edge_m"] = dist
    summary["arrival_expected_s"] = dist / c_meas
    summary["arrival_measured_s"] = {f"{f:g} of peak": arrival(wave, frac=f, t_impact=t_imp)
                                     for f in (0.02, 0.1, 0.5)}
    fig, axes = plt.subplots(3, 1, figsize=(9, 5.5), layout="constrained")
    times = [t_imp + f * dist / c_meas for f in (0.25, 0.5, 0.9)]
    ks = [int(np.argmin(np.abs(wave["frames"]["time"] - t))) for t in times]
    vmax = np.percentile(np.abs(np.concatenate([-np.trace(wave["frames"]["stress"][k], axis1=1, axis2=2) / 3 for k in ks])), 99)
    for ax, k in zip(axes, ks):
        sc = snapshot(ax, wave, k, "pressure", vmin=-vmax, vmax=vmax, cmap="coolwarm")
    fig.colorbar(sc, ax=axes.tolist(), label="pressure -tr(sigma)/3 [Pa]")
    fig.savefig(FIG / "beam_wave.png", dpi=120)
    plt.close(fig)

    results = {}
    for v0 in (2.0, 4.0, 6.0, 8.0):
        results[v0] = run(v0, t_full if v0 == 2.0 else t_hist, f"v{v0:g}")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
    peaks = {}
    for v0, res in results.items():
        bd = res["boundaries"]["support_left"]
        keep = bd["time"] <= t_hist
        for ax in axes:
            ax.plot(1e3 * bd["time"][keep], -1e-3 * bd["force"][keep, 2], label=f"v0 = {v0:g} m/s", lw=0.9)
        peaks[f"{v0:g}"] = float(np.abs(bd["force"][keep, 2]).max())
    axes[0].set_xlim(0, 2.0)
    axes[0].set_title("first 2 ms")
    axes[1].set_title(f"first {1e3 * t_hist:g} ms")
    for ax in axes:
        ax.set_xlabel("t [ms]")
        ax.set_ylabel("support reaction (left) [kN]")
    axes[0].legend()
    fig.savefig(FIG / "beam_reactions.png", dpi=120)
    plt.close(fig)
    summary["peak_support_reaction_N"] = peaks

    # the same at v0 = 4 m/s with gravity: the beam rests on its supports under its
    # weight, lifts off after the first compressive pulse and lands again
    grav = run(4.0, t_hist, "v4_gravity", ["run.gravity=[0,0,-9.81]", "run.reaction_interval=5e-5"])
    bd = grav["boundaries"]["support_left"]
    fig, ax = plt.subplots(figsize=(7, 3.5), layout="constrained")
    ax.plot(1e3 * bd["time"], -1e-3 * bd["force"][:, 2], lw=0.9)
    ax.set_xlabel("t [ms]")
    ax.set_ylabel("support reaction (left) [kN]")
    ax.set_title("v0 = 4 m/s with gravity")
    fig.savefig(FIG / "beam_reaction_gravity.png", dpi=120)
    plt.close(fig)
    fz = -bd["force"][:, 2]
    t = bd["time"]
    k_off = int(np.argmax((t > 0.0005) & (fz <= 0)))
    k_land = k_off + int(np.argmax(fz[k_off:] > 0))
    summary["gravity_v4"] = {"lift_off_s": float(t[k_off]), "landing_s": float(t[k_land]),
                             "peak_after_landing_N": float(fz[bd["time"] > 0.005].max()),
                             "self_weight_per_support_N": float(0.5 * 9.81 * grav["particles"]["mass"][grav["particles"]["body"] == 0].sum())}

    res = results[2.0]
    fig, ax = plt.subplots(figsize=(9, 2.8), layout="constrained")
    sc = snapshot(ax, res, len(res["frames"]["time"]) - 1, "broken_bonds", cmap="magma_r")
    fig.colorbar(sc, ax=ax, label="broken bonds per particle")
    fig.savefig(FIG / "beam_failure.png", dpi=120)
    plt.close(fig)

    def broken(res):
        fr, x0 = res["frames"], res["particles"]["initial_position"]
        pairs = res["bonds"]["pairs"]
        gone = ~fr["bond_intact"][-1]
        mid = np.abs(0.5 * (x0[pairs[:, 0], 0] + x0[pairs[:, 1], 0]) - impact[0]) < 0.3
        bottom = 0.5 * (x0[pairs[:, 0], 2] + x0[pairs[:, 1], 2]) < beam[:, 2].min() + 0.15
        return {"all": int(gone.sum()), "midspan_bottom": int((gone & mid & bottom).sum())}

    summary["broken_bonds"] = {f"{v:g}": broken(r) for v, r in results.items()}
    low = {}
    for v0 in (0.25, 0.5, 1.0):
        low[f"{v0:g}"] = broken(run(v0, t_hist, f"v{v0:g}"))
    summary["broken_bonds_low_velocity"] = low
    summary["wall_time_s"] = {tag: float(load(OUT / f"beam_{tag}.h5")["attrs"]["wall_time"])
                              for tag in ("wave", "v2", "v4", "v6", "v8")}
    (FIG / "beam_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
