"""A poured bed: 2,000 grains inserted at random above the floor of a bin and settled
under gravity (examples/poured-bed.toml, a ``lattice = "random"`` body).

Runs the scene (or reads an existing result) and writes docs/figures/poured_bed.png
(side views of the loose column at t = 0 and of the settled bed, a slab 2 d
thick through the middle coloured by each grain's contacts, the packing-fraction
profile, the kinetic energy and the contacts per grain against time) and
docs/figures/poured_bed_summary.json.

Measures of the settled bed (last frame):

* packing fraction profile phi(z): the volume of the spheres inside each horizontal
  slab of height R_mean / 2 (exact sphere-slab intersections) over the slab's volume
  in the bin (side walls included);
* bed height h: the median over 6 x 6 columns of the bin of the top (z + R) of the
  highest grain in each;
* bulk packing fraction: the sphere volume whose centres lie in the interior box
  (2 d from the side walls and the floor, 2 d below h) over its volume, and the mean
  of phi(z) over the same heights (walls included);
* contacts per grain Z: touching grain pairs (r < R_i + R_j) as 2 N_c / N, with and
  without the grain-wall contacts, and the rattlers (grains with no contact); Z(t)
  from the result's /frames/contacts (the same count at every frame);
* the largest overlap, a fraction of the mean diameter.

    python examples/poured_bed.py [--result examples/output/poured-bed.h5]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import jaxdem as jd
from jaxdem.plot import _mpl
from jaxdem.results import load

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures"
SCENE = ROOT / "examples" / "poured-bed.toml"
OUT = ROOT / "examples" / "output" / "poured-bed.h5"


def slab_fraction(z, R, area, dz, top):
    """phi(z) of spheres (centres at heights z, radii R) in slabs [k dz, (k+1) dz]
    of a bin of cross-section ``area``: exact sphere-slab volumes."""
    edges = np.arange(0.0, top + dz, dz)
    a = np.clip(edges[None, :-1] - z[:, None], -R[:, None], R[:, None])
    b = np.clip(edges[None, 1:] - z[:, None], -R[:, None], R[:, None])
    r2 = (R * R)[:, None]
    vol = np.pi * ((r2 * b - b ** 3 / 3) - (r2 * a - a ** 3 / 3))
    return 0.5 * (edges[:-1] + edges[1:]), vol.sum(0) / (area * dz)


def contacts(x, R, walls):
    """(grain-grain touching pairs, grain-wall contacts per grain)."""
    tree = cKDTree(x)
    pairs = tree.query_pairs(2 * R.max(), output_type="ndarray")
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    touch = pairs[d < R[pairs[:, 0]] + R[pairs[:, 1]]]
    gap = d - (R[pairs[:, 0]] + R[pairs[:, 1]])
    wall = np.zeros(len(x), int)
    for p, n in walls:
        wall += ((x - p) @ n < R)
    return touch, wall, gap


def bed_height(x, R, width, cols=6):
    top = x[:, 2] + R
    ij = np.minimum((x[:, :2] / (width / cols)).astype(int), cols - 1)
    k = ij[:, 0] * cols + ij[:, 1]
    highest = np.full(cols * cols, 0.0)
    np.maximum.at(highest, k, top)
    return float(np.median(highest))


def measures(res) -> dict:
    fr, part = res["frames"], res["particles"]
    R = part["radius"]
    d = 2 * float(R.mean())
    walls = [(np.asarray(b["point"]), np.asarray(b["normal"])) for b in res["scene"]["boundaries"]]
    W = float(next(b for b in res["scene"]["boundaries"] if b["name"] == "right")["point"][0])
    x0, x = fr["position"][0], fr["position"][-1]
    h = bed_height(x, R, W)
    zc, phi = slab_fraction(x[:, 2], R, W * W, R.mean() / 2, x0[:, 2].max() + R.max())
    _, phi0 = slab_fraction(x0[:, 2], R, W * W, R.mean() / 2, x0[:, 2].max() + R.max())
    inner = (np.all((x[:, :2] > 2 * d) & (x[:, :2] < W - 2 * d), axis=1)
             & (x[:, 2] > 2 * d) & (x[:, 2] < h - 2 * d))
    box = (W - 4 * d) ** 2 * (h - 4 * d)
    phi_inner = float(np.sum(4 / 3 * np.pi * R[inner] ** 3) / box)
    band = (zc > 2 * d) & (zc < h - 2 * d)
    touch, wall, gap = contacts(x, R, walls)
    n = len(x)
    per = np.bincount(touch.ravel(), minlength=n)
    e = res["energy"]
    ke = e["kinetic"]
    t = e["time"]
    peak = int(np.argmax(ke))
    settled = peak + np.flatnonzero(ke[peak:] < 1e-6 * ke[peak])
    z_t = 2.0 * fr["contacts"] / n if "contacts" in fr else None
    return {
        "grains": n, "mean_diameter_m": d, "bin_width_m": W,
        "initial_fraction": float(np.sum(4 / 3 * np.pi * R ** 3) / (W * W * (x0[:, 2].max() + R.max()))),
        "bed_height_m": h, "bed_height_d": h / d,
        "packing_fraction_interior": phi_inner, "grains_interior": int(inner.sum()),
        "packing_fraction_mean_profile": float(phi[band].mean()),
        "contacts_per_grain": float(2 * len(touch) / n),
        "contacts_per_grain_with_walls": float((2 * len(touch) + wall.sum()) / n),
        "contacts_per_grain_interior": float(per[inner].mean()),
        "rattlers": int(np.sum(per + wall == 0)),
        "max_overlap_d": float(max(0.0, -gap.min()) / d),
        "kinetic_energy_peak_J": float(ke[peak]), "time_kinetic_peak_s": float(t[peak]),
        "kinetic_energy_final_J": float(ke[-1]),
        "time_kinetic_below_1e-6_peak_s": float(t[settled[0]]) if len(settled) else None,
        "final_frame_contacts_per_grain": float(z_t[-1]) if z_t is not None else None,
        "contact_list_reallocations": int(res["attrs"].get("reallocations", 0)),
        "dt_s": float(res["attrs"]["dt"]),
        "_profile": (zc, phi, phi0), "_z_t": z_t,
    }


def figure(res, m, path):
    plt = _mpl()
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle
    fr, R = res["frames"], res["particles"]["radius"]
    e = res["energy"]
    W, d = m["bin_width_m"], m["mean_diameter_m"]
    fig, ax = plt.subplots(1, 4, figsize=(15, 5.2), gridspec_kw={"width_ratios": [1, 1, 1.1, 1.4]})
    top = fr["position"][0][:, 2].max() + R.max()
    walls = [(np.asarray(b["point"]), np.asarray(b["normal"])) for b in res["scene"]["boundaries"]]
    for a, k, title in ((ax[0], 0, "t = 0: random insertion"), (ax[1], -1, f"t = {fr['time'][-1]:.2f} s: settled")):
        x = fr["position"][k]
        touch, wall, _ = contacts(x, R, walls)
        z = np.bincount(touch.ravel(), minlength=len(x)) + wall
        cut = np.flatnonzero(np.abs(x[:, 1] - W / 2) < d)        # a slab 2 d thick through the middle
        pc = PatchCollection([Circle((x[i, 0], x[i, 2]), R[i]) for i in cut], cmap="plasma",
                             edgecolor="k", linewidth=0.3)
        pc.set_array(z[cut])
        pc.set_clim(0, 10)
        a.add_collection(pc)
        a.set_xlim(0, W)
        a.set_ylim(0, top)
        a.set_aspect("equal")
        a.set_title(title, fontsize=10)
        a.set_xlabel("x [m]")
    fig.colorbar(pc, ax=ax[1], fraction=0.08, label="contacts of the grain (walls included)")
    ax[0].set_ylabel("z [m]")
    ax[1].axhline(m["bed_height_m"], color="r", lw=0.8, ls="--")
    zc, phi, phi0 = m["_profile"]
    ax[2].plot(phi0, zc, color="0.6", label="t = 0")
    ax[2].plot(phi, zc, color="C0", label="settled")
    ax[2].axvline(m["packing_fraction_interior"], color="C3", lw=0.8, ls=":",
                  label=f"interior {m['packing_fraction_interior']:.3f}")
    ax[2].axhline(m["bed_height_m"], color="r", lw=0.8, ls="--", label="bed height")
    ax[2].set_ylim(0, top)
    ax[2].set_xlim(0, 0.75)
    ax[2].set_xlabel("packing fraction φ(z)")
    ax[2].legend(fontsize=8, loc="upper right")
    ax[3].semilogy(e["time"][1:], e["kinetic"][1:], color="C0")
    ax[3].set_xlabel("t [s]")
    ax[3].set_ylabel("kinetic energy [J]", color="C0")
    if m["_z_t"] is not None:
        b = ax[3].twinx()
        b.plot(fr["time"], m["_z_t"], color="C1")
        b.set_ylabel("grain-grain contacts per grain", color="C1")
    ax[3].set_title(f"{m['grains']} grains, d = {d * 1e3:.0f} mm ± 10 %", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--result", type=Path, default=None, help="an existing result to analyse")
    args = ap.parse_args()
    wall = None
    if args.result is None:
        scene = jd.load_scene(SCENE)
        OUT.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        run = jd.simulate(scene, OUT, progress=True)
        wall = time.perf_counter() - t0
        steps = run.n_steps
        path = OUT
    else:
        path, steps = args.result, None
    res = load(path)
    m = measures(res)
    FIG.mkdir(parents=True, exist_ok=True)
    figure(res, m, FIG / "poured_bed.png")
    summary = {k: v for k, v in m.items() if not k.startswith("_")}
    js = FIG / "poured_bed_summary.json"
    if wall is not None:
        summary.update(wall_time_s=wall, steps=steps)
    elif js.exists():   # analysing a result again keeps the run's own timing
        old = json.loads(js.read_text())
        summary.update({k: old[k] for k in ("wall_time_s", "steps") if k in old})
    js.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
