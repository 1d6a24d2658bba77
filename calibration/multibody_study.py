"""The non-central multibody term (jaxdem.multibody) and strength on random packings
(docs/calibration.md). Writes multibody_study.json, multibody_nu.png,
random_strength.png, concrete_multibody.toml (cubic lattice, the beam's arrangement) and
concrete_isotropic.toml (random packing) next to this file.

    .venv/bin/python calibration/multibody_study.py [--reuse]   (about 15 minutes on 2 CPU
    cores; --reuse keeps the parts already in multibody_study.json)
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import jax

import jaxdem as jd
from jaxdem.calibration import (calibrate, elastic_tensor, lattice_cell, make_cell, moduli,
                                periodic_bonds, specimen_model, tension_to_failure, write_toml)

HERE = Path(__file__).parent
G_OVER_A = [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0]


def nu_vs_g(name, cell, measure):
    """nu and the Zener ratio against g / a (a = E' = 1 scale: nu depends on g / a only)."""
    pb = periodic_bonds(cell, 4.0)
    rows = []
    for r in G_OVER_A:
        m = {k: float(v) for k, v in moduli(elastic_tensor(pb, 1.0, 0.0, 1.0, multibody_shear=r)).items()}
        rows.append({"g_over_a": r, "nu": m[f"nu_{measure}"], "nu_hill": m["nu_hill"], "zener": m["zener"],
                     "E": m[f"E_{measure}"]})
        print(name, rows[-1])
    return rows


def strength_rows(kind, sizes, eps_c=1e-4, seed=0):
    """Tensile strength of specimens (n x n x 2n) with bond eps_c = f_t / E, over sizes:
    f_t / (E_axis eps_c) is the stress concentration the arrangement brings."""
    rows = []
    for n in sizes:
        t = time.time()
        mat = jd.Material("m", density=2300.0, young=30e9, area_factor=0.1, tensile_strength=30e9 * eps_c,
                          r_infl=4.0)
        model, vc = specimen_model(kind, n, mat, n_z=2 * n, seed=seed)
        s, _, rec = tension_to_failure(model, model.params(), vc, margin=0.0)
        E = rec["events"][0]["stress"] / rec["events"][0]["strain"] if "strain" in rec["events"][0] else np.nan
        rows.append({"kind": kind, "n": n, "particles": model.n, "strength": float(s),
                     "events": len(rec["events"]), "peak_event": rec["peak_event"],
                     "specimen_E": float(E), "seconds": time.time() - t})
        print(rows[-1])
    return rows


def plots(maps, strength):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for name, rows in maps.items():
        g = [r["g_over_a"] for r in rows]
        ax[0].plot(g, [r["nu"] for r in rows], "o-", label=name)
        ax[1].plot(g, [r["zener"] for r in rows], "o-", label=name)
    ax[0].axhline(0.18, color="k", lw=0.8, ls="--")
    ax[0].set(xlabel="multibody_shear g / area_factor a", ylabel="Poisson ratio nu", title="r_infl = 4 R")
    ax[1].axhline(1.0, color="k", lw=0.8, ls="--")
    ax[1].set(xlabel="g / a", ylabel="Zener ratio 2 C44 / (C11 - C12)")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(HERE / "multibody_nu.png", dpi=120)
    fig, ax = plt.subplots(figsize=(4.5, 3.6))
    for kind in sorted({r["kind"] for r in strength}):
        rs = [r for r in strength if r["kind"] == kind]
        ax.plot([r["particles"] for r in rs], [r["strength"] / 1e6 for r in rs], "o-", label=kind)
    ax.set(xscale="log", xlabel="specimen particles", ylabel="tensile strength [MPa]",
           title="bond eps_c = 1e-4, a = 0.1, E' = 30 GPa")
    ax.legend()
    fig.tight_layout()
    fig.savefig(HERE / "random_strength.png", dpi=120)


def main():
    path = HERE / "multibody_study.json"
    out = json.loads(path.read_text()) if path.exists() and "--reuse" in sys.argv else {}
    from jaxdem.calibration.calibrate import _plain
    save = lambda: path.write_text(json.dumps(_plain(out), indent=1))
    with jax.enable_x64(True):
        cell = make_cell("random", n_random=128, seed=0)
        if "nu_vs_g" not in out:
            out["nu_vs_g"] = {"cubic (axis)": nu_vs_g("cubic", lattice_cell("cubic"), "axis"),
                              "fcc (axis)": nu_vs_g("fcc", lattice_cell("fcc"), "axis"),
                              "random 128 (Hill)": nu_vs_g("random", cell, "hill")}
            save()
        if "strength" not in out:
            out["strength"] = strength_rows("cubic", [4, 6]) + strength_rows("random", [5, 6])
            save()
        done = {r["name"]: r for r in out.get("materials", [])}
        for name, lattice, n in (("concrete_multibody", "cubic", 8), ("concrete_isotropic", "random", 6)):
            if name in done:
                continue
            t = time.time()
            rec = calibrate(lattice, 4.0, 30e9, 0.18, 2.7e6, name=name, density=2300.0, n=n, multibody=True)
            rec["calibration"]["seconds"] = time.time() - t
            done[name] = rec
            write_toml([rec], HERE / f"{name}.toml")
            print(name, json.dumps(rec["material"]), json.dumps(rec["calibration"]["specimen"]))
            out["materials"] = list(done.values())
            save()
    cub, iso = done["concrete_multibody"], done["concrete_isotropic"]
    out["materials"] = [cub, iso]
    save()
    plots(out["nu_vs_g"], out["strength"])


if __name__ == "__main__":
    main()
