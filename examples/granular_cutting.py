"""The paper's Fig. 4: a blade cutting a granular bed.

Runs the built-in scene `granular-cutting` (or reads an existing result) and writes to
docs/figures/: the configurations at 10 cm and 20 cm of blade travel coloured by the
horizontal displacement, the blade's draft force against its travel, and the failure
line in the displacement field; plus a JSON summary.

    python examples/granular_cutting.py [--result examples/output/granular-cutting.h5]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import jaxdem as jd
from jaxdem.plot import _mpl, snapshot
from jaxdem.results import load

FIG = Path(__file__).resolve().parents[1] / "docs" / "figures"


def blade_geometry(res):
    b = next(t for t in res["scene"]["boundaries"] if t["name"] == "blade")
    v = np.asarray(b["velocity"])[0]
    return b, v, b.get("motion_start", 0.0), b.get("motion_end", np.inf)


def travel(res, t):
    b, v, t0, t1 = blade_geometry(res)
    return v * (np.clip(t, t0, t1) - t0)


def measures(res) -> dict:
    """Containment, draft force and the sheared wedge, from a cutting result."""
    fr = res["frames"]
    x, R = fr["position"], res["particles"]["radius"]
    b, v, t0, t1 = blade_geometry(res)
    c0, h = np.asarray(b["center"]), np.asarray(b["half_size"])
    walls = {t["name"]: t for t in res["scene"]["boundaries"] if t["type"] == "plane"}
    lo = np.array([walls["left"]["point"][0], walls["front"]["point"][1], walls["floor"]["point"][2]])
    hi = np.array([walls["right"]["point"][0], walls["back"]["point"][1], np.inf])
    out_of_bin = np.any((x < lo - 0.5 * R[None, :, None]) | (x > hi + 0.5 * R[None, :, None]), axis=2)
    trav = travel(res, fr["time"])
    centre = c0[None, :] + np.stack([trav, 0 * trav, 0 * trav], 1)
    q = np.abs(x - centre[:, None, :]) - h
    inside_blade = np.all(q < -0.5 * R[None, :, None], axis=2)   # centre more than R/2 inside the plate
    bd = res["boundaries"]["blade"]
    draft = -bd["force"][:, 0]                                   # the soil pushes the blade back
    trav_r = travel(res, bd["time"])
    k = len(fr["time"]) - 1
    face = c0[0] + h[0] + trav[k]
    top = x[0, :, 2].max()
    ux = fr["displacement"][k][:, 0] - fr["displacement"][np.searchsorted(fr["time"], t0)][:, 0]
    depth = (x[k][:, 2] > c0[2] - h[2])                          # the layer the blade cuts
    front = depth & (x[k][:, 0] > face) & (x[k][:, 0] < face + 0.1)
    far = depth & (x[k][:, 0] > face + 0.15)
    return {"frames": int(len(fr["time"])), "particles": int(x.shape[1]),
            "particles_out_of_bin_any_frame": int(out_of_bin.any(axis=0).sum()),
            "particles_inside_blade_any_frame": int(inside_blade.any(axis=0).sum()),
            "draft_before_contact_N": float(np.abs(draft[bd["time"] < t0]).max(initial=0.0)),
            "draft_at_travel_N": {f"{s:.2f}": float(np.mean(draft[np.abs(trav_r - s) < 0.005]))
                                  for s in (0.05, 0.10, 0.15, 0.20) if np.any(np.abs(trav_r - s) < 0.005)},
            "mean_ux_front_m": float(ux[front].mean()) if front.any() else float("nan"),
            "mean_ux_far_m": float(ux[far].mean()) if far.any() else float("nan"),
            "bed_top_m": float(top)}


def figures(res, out=FIG):
    plt = _mpl()
    out.mkdir(parents=True, exist_ok=True)
    fr = res["frames"]
    b, v, t0, t1 = blade_geometry(res)
    trav = travel(res, fr["time"])
    picks = [int(np.argmin(np.abs(trav - s))) for s in (0.10, 0.20)]
    vals = np.concatenate([fr["displacement"][k][:, 0] for k in picks])
    fig, axes = plt.subplots(2, 1, figsize=(6, 5), layout="constrained")
    for ax, k in zip(axes, picks):
        sc = snapshot(ax, res, k, "displacement_x", vmin=0, vmax=np.percentile(vals, 99), cmap="jet")
        c0, h = np.asarray(b["center"]), np.asarray(b["half_size"])
        ax.add_patch(plt.Rectangle((c0[0] - h[0] + trav[k], c0[2] - h[2]), 2 * h[0], 2 * h[2], color="k"))
        ax.set_title(f"blade travel {100 * trav[k]:.0f} cm (t = {fr['time'][k]:.2f} s)")
    fig.colorbar(sc, ax=axes.tolist(), label="horizontal displacement [m]")
    fig.savefig(out / "cutting_configurations.png", dpi=120)
    plt.close(fig)

    bd = res["boundaries"]["blade"]
    fig, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
    ax.plot(100 * travel(res, bd["time"]), -bd["force"][:, 0], lw=0.8)
    ax.set_xlabel("blade travel [cm]")
    ax.set_ylabel("draft force [N]")
    fig.savefig(out / "cutting_draft_force.png", dpi=120)
    plt.close(fig)

    # failure line: the contour of the horizontal displacement (averaged over y) that
    # separates the sheared wedge from the soil at rest, at the end of the travel
    k = picks[-1]
    x = fr["position"][k]
    ux = fr["displacement"][k][:, 0]
    gx = np.linspace(x[:, 0].min(), x[:, 0].max(), 60)
    gz = np.linspace(0, x[:, 2].max(), 30)
    X, Z = np.meshgrid(gx, gz)
    w = np.exp(-(((x[:, 0][None, None] - X[..., None]) ** 2 + (x[:, 2][None, None] - Z[..., None]) ** 2) / (2 * 0.015**2)))
    U = (w * ux).sum(-1) / np.maximum(w.sum(-1), 1e-12)
    dens = w.sum(-1)
    U = np.where(dens > 0.5, U, np.nan)
    fig, ax = plt.subplots(figsize=(8, 3.5), layout="constrained")
    cf = ax.contourf(X, Z, U, levels=20, cmap="jet")
    cs = ax.contour(X, Z, U, levels=[0.1 * trav[k]], colors="w", linewidths=2)
    ax.clabel(cs, fmt={cs.levels[0]: "failure line (u_x = 10% of travel)"}, fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    fig.colorbar(cf, ax=ax, label="u_x [m]")
    fig.savefig(out / "cutting_failure_line.png", dpi=120)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--result", default="examples/output/granular-cutting.h5")
    args = p.parse_args()
    path = Path(args.result)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        jd.simulate(jd.load_scene("granular-cutting"), path, progress=True)
    res = load(path)
    figures(res)
    m = measures(res)
    m["wall_time_s"] = float(res["attrs"].get("wall_time", float("nan")))
    (FIG / "cutting_summary.json").write_text(json.dumps(m, indent=2))
    print(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
