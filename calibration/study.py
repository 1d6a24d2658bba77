"""Maps of the central-bond model (docs/calibration.md): a(r_infl), nu(r_infl), the reachable nu
and the Zener ratio, for cubic, FCC and a random packing; and the finite-specimen
surface effect. Writes study.json and the PNG plots next to this file.

    .venv/bin/python calibration/study.py          (about 10 minutes on 2 CPU cores)
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import jax

import jaxdem as jd
from jaxdem.calibration import (elastic_tensor, lattice_cell, make_cell, moduli, periodic_bonds,
                                reachable_nu, specimen_model, specimen_neighbors, uniaxial)

HERE = Path(__file__).parent
R_INFL = [2.0, 2.5, 2.83, 3.0, 3.47, 3.5, 4.0, 4.5, 4.9, 5.0, 5.2, 5.5, 5.66, 6.0]


def lattice_rows(kind, cell, measure, r_infl=R_INFL, n_grid=81):
    rows = []
    for ri in r_infl:
        pb = periodic_bonds(cell, ri)
        C = elastic_tensor(pb, 1.0, 0.0, 1.0)
        Cn = np.asarray(C)
        stable = bool(np.all(np.isfinite(Cn))) and float(np.min(np.linalg.eigvalsh(Cn))) > 1e-9 * float(np.max(Cn))
        row = {"r_infl": ri, "neighbours": int(2 * len(pb.i) / pb.n_sites), "stable": stable}
        if stable:
            m = {k: float(v) for k, v in moduli(C).items()}
            lo, hi, _, _ = reachable_nu(pb, measure, n_grid=n_grid)
            row.update(a=1.0 / m[f"E_{measure}"], nu=m[f"nu_{measure}"], zener=m["zener"],
                       nu_hill=m["nu_hill"], a_hill=1.0 / m["E_hill"], nu_min=lo, nu_max=hi)
        rows.append(row)
        print(kind, row)
    return rows


def zener_vs_nu(kind, ri):
    """Zener ratio along nu(p), p in [-8, 8] (the anisotropy that comes with nu)."""
    pb = periodic_bonds(lattice_cell(kind), ri)
    out = []
    for p in np.linspace(-8, 8, 33):
        m = moduli(elastic_tensor(pb, 1.0, p, 1.0))
        out.append({"p": float(p), "nu": float(m["nu_axis"]), "zener": float(m["zener"])})
    return out


def surface_trend():
    mat = jd.Material("m", density=1000.0, young=1e9, area_factor=0.3, tensile_strength=1e6, r_infl=4.0)
    ref = moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 4.0), 0.3, 0.0, 1e9))
    rows = []
    for n in (4, 6, 8, 10, 12, 14):
        model, vc = specimen_model("cubic", n, mat)
        nb = specimen_neighbors(model)
        whole = uniaxial(model, model.params(), vc, nbrs=nb, margin=0.0)
        row = {"n": n, "particles": model.n, "E_whole_rel": float(whole["E"] / ref["E_axis"]),
               "nu_whole": float(whole["nu"])}
        if n >= 6:
            core = uniaxial(model, model.params(), vc, nbrs=nb)
            row.update(E_core_rel=float(core["E"] / ref["E_axis"]), nu_core=float(core["nu"]))
        rows.append(row)
        print(row)
    return {"periodic_nu": float(ref["nu_axis"]), "rows": rows}


def plots(res):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for kind, mk in (("cubic", "o-"), ("fcc", "s-"), ("random", "^-")):
        rows = [r for r in res[kind] if r["stable"]]
        x = [r["r_infl"] for r in rows]
        ax[0].plot(x, [r["a"] for r in rows], mk, label=kind)
        ax[1].plot(x, [r["nu"] for r in rows], mk, label=f"{kind}, p = 0")
        ax[1].fill_between(x, [r["nu_min"] for r in rows], [r["nu_max"] for r in rows], alpha=0.12)
    ax[0].axhline(0.4, color="k", ls=":", label="paper: a = 0.4 at r_infl = 4")
    ax[0].axvline(4.0, color="k", ls=":")
    ax[0].set(xlabel="r_infl / R", ylabel="a (E = E', p = 0)", yscale="log", title="a(r_infl)")
    ax[1].axhline(0.25, color="k", ls="--", label="1/4 (isotropic, central)")
    ax[1].axhline(1 / 3, color="k", ls=":", label="1/3 (paper's claim)")
    ax[1].set(xlabel="r_infl / R", ylabel="nu", title="nu(r_infl); band: reachable with |p| <= 8")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "a_and_nu_vs_r_infl.png", dpi=110)
    fig, ax = plt.subplots(figsize=(5, 4))
    for key, lab in (("zener_cubic_4", "cubic, r_infl = 4"), ("zener_fcc_4", "fcc, r_infl = 4")):
        ax.plot([r["nu"] for r in res[key]], [r["zener"] for r in res[key]], "o-", ms=3, label=lab)
    ax.axhline(1, color="k", ls=":")
    ax.set(xlabel="nu along a cube axis", ylabel="Zener ratio 2 C44 / (C11 - C12)",
           title="anisotropy that comes with nu (central bonds)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(HERE / "zener_vs_nu.png", dpi=110)
    fig, ax = plt.subplots(figsize=(5, 4))
    rows = res["surface_trend"]["rows"]
    ax.plot([r["n"] for r in rows], [abs(r["E_whole_rel"] - 1) for r in rows], "o-", label="whole section")
    ax.plot([r["n"] for r in rows if "E_core_rel" in r], [abs(r["E_core_rel"] - 1) for r in rows if "E_core_rel" in r],
            "s-", label="core (>= 2d from the faces)")
    ax.set(xlabel="specimen edge n (particles)", ylabel="|E_specimen / E_periodic - 1|", xscale="log",
           yscale="log", title="surface effect, cubic r_infl = 4")
    ax.legend()
    fig.tight_layout()
    fig.savefig(HERE / "surface_effect.png", dpi=110)


def main():
    with jax.enable_x64(True):
        res = {"cubic": lattice_rows("cubic", lattice_cell("cubic"), "axis"),
               "fcc": lattice_rows("fcc", lattice_cell("fcc"), "axis"),
               "random": lattice_rows("random", make_cell("random", n_random=128), "hill",
                                      r_infl=[3.0, 4.0, 5.0, 6.0], n_grid=9),
               "zener_cubic_4": zener_vs_nu("cubic", 4.0), "zener_fcc_4": zener_vs_nu("fcc", 4.0),
               "surface_trend": surface_trend()}
    (HERE / "study.json").write_text(json.dumps(res, indent=1))
    plots(res)


if __name__ == "__main__":
    main()
