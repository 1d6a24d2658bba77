"""A clamped bonded cantilever under a static tip load, against Euler-Bernoulli beam
theory with Timoshenko's shear correction (docs/examples.md, "Clamped cantilever").

The bar of examples/cantilever.toml (a [[groups]] clamp of its first two layers, a
[[groups]] load on its last) is damped to rest under its tip load F. Its effective
modulus is not the bars' E': a lattice's E follows from its bond stiffnesses, and a
section a few particles across differs from the bulk (the edges and corners the surface
completion of the bonds cannot restore, and a bending stiffness below E b h^3 / 12:
docs/calibration.md, "Members"). So the example measures the section's own stiffness
by a static axial stretch of the same bar (x held at the root by a roller group,
velocity = [0, nan, nan]; the same load along x at the tip), from the strains of the
middle half of the bar: E = (F / A) / eps_x, nu = -(eps_y + eps_z) / (2 eps_x), and the bending stiffness of the
section as it is, EI = sum_i E_i d^2 (z_i - z_c)^2 over one layer, E_i = sigma_xx,i /
eps_x each particle's own modulus (Eq. 9's virial stress); for a uniform section of
continuous material it is E b h^3 / 12. The virial puts each bond's force at its two end
rows, while bending strains a bond with a lateral offset as its midpoint, so this EI
reads a few per cent above the bar's bending stiffness (docs/examples.md gives the
measured excess). With them, the tip deflection of a cantilever of length L (from the
last clamped layer's centres, which hold the bar, to the loaded layer's),

    delta = F L^3 / (3 EI) + F L / (kappa G A),   G = E / (2 (1 + nu)), A = b h,
    kappa = 10 (1 + nu) / (12 + 11 nu) (Cowper, rectangle),

and the deflection along the bar, w(x) = F x^2 (3 L - x) / (6 EI) + F x / (kappa G A).
It also reports delta with EI = E b h^3 / 12 (the axial E times the continuum I).

Writes docs/figures/cantilever_deflection.png and docs/figures/cantilever_summary.json
(with --quick: cantilever_deflection_quick.png, cantilever_summary_quick.json).

    python examples/cantilever.py [--quick]   # --quick: a 20 x 4 x 4 bar
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import jaxdem as jd

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures"
SCENE = Path(__file__).resolve().parent / "cantilever.toml"


def scene(n_x=None):
    """The cantilever scene, shortened to ``n_x`` layers (the tip group follows)."""
    sc = jd.load_scene(SCENE)
    if n_x is None:
        return sc
    body = sc.bodies[0]
    d = 2 * body.radius
    L = n_x * d
    hi = list(body.hi)
    hi[0] = L
    clamp, tip = sc.groups
    tip = dataclasses.replace(tip, region={"lo": [L - d, 0.0, 0.0], "hi": [L, hi[1], hi[2]]})
    return dataclasses.replace(sc, bodies=[dataclasses.replace(body, hi=tuple(hi))], groups=[clamp, tip])


def settle(sc, t_end, gamma):
    """Run to rest (global damping gamma); (result, wall time)."""
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=t_end, frame_interval=t_end / 12,
                                                         global_damping=gamma))
    t = time.perf_counter()
    res = jd.simulate(sc)
    return res, time.perf_counter() - t


def section(sc):
    body = sc.bodies[0]
    d = 2 * body.radius
    b, h = body.hi[1] - body.lo[1], body.hi[2] - body.lo[2]
    return d, b, h


def axial(sc, F):
    """E and nu of the bar's section from a static stretch: the root layer held in x only
    (a roller; y and z free), the tip layer pulled by F along x."""
    clamp, tip = sc.groups
    roller = dataclasses.replace(clamp, name="roller", fix="free", velocity=[0.0, np.nan, np.nan])
    pull = dataclasses.replace(tip, force=[F, 0.0, 0.0])
    d, b, h = section(sc)
    E0, rho = sc.materials[0].young, sc.materials[0].density
    L = sc.bodies[0].hi[0]
    omega = 0.5 * np.pi * np.sqrt(E0 / rho) / L      # first axial mode, nominal E
    res, wall = settle(dataclasses.replace(sc, groups=[roller, pull]), 12.0 / omega, 2.0 * omega)
    x0 = res.model.a["position"]
    u = res.frames["displacement"]
    mid = (x0[:, 0] > 0.25 * L) & (x0[:, 0] < 0.75 * L)
    eps_x = np.polyfit(x0[mid, 0], u[-1, mid, 0], 1)[0]
    eps_y = np.polyfit(x0[mid, 1], u[-1, mid, 1], 1)[0]
    eps_z = np.polyfit(x0[mid, 2], u[-1, mid, 2], 1)[0]
    tip_idx = res.model.a["group_members"][1]
    drift = abs(u[-1, tip_idx, 0].mean() - u[-2, tip_idx, 0].mean()) / abs(u[-1, tip_idx, 0].mean())
    reaction = res.reactions["roller"]["force"][-1]
    # each particle's own modulus sigma_xx / eps_x (Eq. 9's virial stress): the section's
    # stiffness distribution, of which bending weighs the outer rows most
    s_xx = res.frames["stress"][-1, :, 0, 0]
    layer = np.round(x0[:, 0] / d - 0.5).astype(int)
    n_mid = len(np.unique(layer[mid]))
    zc = 0.5 * (sc.bodies[0].lo[2] + sc.bodies[0].hi[2])
    e_i = s_xx[mid] / eps_x
    EA = float(np.sum(e_i * d * d) / n_mid)
    EI = float(np.sum(e_i * d * d * (x0[mid, 2] - zc) ** 2) / n_mid)
    return {"E": F / (b * h) / eps_x, "EA_virial": EA, "EI_virial": EI, "nu": -0.5 * (eps_y + eps_z) / eps_x, "eps_x": eps_x,
            "last_frame_change": drift, "roller_reaction_x": float(reaction[0]), "wall_s": wall,
            "steps": res.n_steps}


def bending(sc, ax):
    """Tip deflection and deflection line of the clamped bar under its tip load, and
    beam theory with the section's measured stiffness ``ax`` (:func:`axial`)."""
    d, b, h = section(sc)
    E, nu = ax["E"], ax["nu"]
    F = -sc.groups[1].force[2]
    x_clamp = sc.groups[0].region["hi"][0] - 0.5 * d   # the clamped layer's centres hold the bar
    x_tip = sc.bodies[0].hi[0] - 0.5 * d              # the loaded layer's centres
    L = x_tip - x_clamp
    I, A = b * h ** 3 / 12.0, b * h
    EI = ax["EI_virial"]
    G = E / (2.0 * (1.0 + nu))
    kappa = 10.0 * (1.0 + nu) / (12.0 + 11.0 * nu)
    rho = sc.materials[0].density
    omega1 = 1.875 ** 2 * np.sqrt(EI / (rho * A * L ** 4))
    res, wall = settle(sc, 30.0 / omega1, omega1)
    x0 = res.model.a["position"]
    u = res.frames["displacement"]
    layer = np.round(x0[:, 0] / d - 0.5).astype(int)
    layers = np.unique(layer)
    xs = (layers + 0.5) * d - x_clamp
    w = np.array([-u[-1, layer == k, 2].mean() for k in layers])
    w_prev = -u[-2, layer == layers[-1], 2].mean()
    shear = F / (kappa * G * A)
    theory = lambda x: F * x ** 2 * (3 * L - x) / (6 * EI) + shear * x
    delta_b, delta_s = F * L ** 3 / (3 * EI), shear * L
    simple = F * L ** 3 / (3 * E * I) + delta_s
    reaction = res.reactions["clamp"]["force"][-1]
    return {"F": F, "L": L, "I": I, "A": A, "EI": EI, "E": E, "nu": nu, "G": G, "kappa": kappa,
            "omega1": omega1, "delta": float(w[-1]), "delta_theory": delta_b + delta_s,
            "delta_bending": delta_b, "delta_shear": delta_s, "error": float(w[-1] / (delta_b + delta_s) - 1.0),
            "delta_theory_E_times_I": simple, "error_E_times_I": float(w[-1] / simple - 1.0),
            "last_frame_change": float(abs(w[-1] - w_prev) / abs(w[-1])),
            "clamp_reaction": [float(c) for c in reaction], "x": xs, "w": w,
            "theory": theory, "wall_s": wall, "steps": res.n_steps, "n": res.model.n}


def figure(bd, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x, w = bd["x"], bd["w"]
    xx = np.linspace(0.0, bd["L"], 200)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(xx * 1e3, bd["theory"](xx) * 1e6, "k-", label="Euler-Bernoulli + shear (EI, E, nu of the axial stretch)")
    ax.plot(xx * 1e3, bd["F"] * xx ** 2 * (3 * bd["L"] - xx) / (6 * bd["EI"]) * 1e6, "k:",
            label="Euler-Bernoulli alone")
    ax.plot(x * 1e3, w * 1e6, "o", ms=4, color="C3", label="jaxdem, mean of each layer")
    ax.axvline(0.0, color="0.6", lw=3)
    ax.set_xlabel("x from the clamped layer [mm]")
    ax.set_ylabel("deflection [µm]")
    ax.set_title(f"clamped cantilever, tip load {bd['F']:.0f} N: tip {bd['delta'] * 1e6:.1f} µm, "
                 f"theory {bd['delta_theory'] * 1e6:.1f} µm ({100 * bd['error']:+.1f} %)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a 20 x 4 x 4 bar")
    ap.add_argument("--figure", action="store_true",
                    help="redraw the figure from docs/figures/cantilever_summary.json")
    args = ap.parse_args()
    if args.figure:
        bd = json.loads((FIG / "cantilever_summary.json").read_text())["bending"]
        bd["x"], bd["w"] = np.asarray(bd["x"]), np.asarray(bd["w"])
        bd["theory"] = lambda x: (bd["F"] * x ** 2 * (3 * bd["L"] - x) / (6 * bd["EI"])
                                  + bd["delta_shear"] / bd["L"] * x)
        figure(bd, FIG / "cantilever_deflection.png")
        return bd
    sc = scene(20 if args.quick else None)
    F = -sc.groups[1].force[2]
    ax = axial(sc, F)
    print(f"axial stretch: E = {ax['E']:.4g} Pa, nu = {ax['nu']:.4f} ({ax['steps']} steps, {ax['wall_s']:.0f} s; "
          f"last-frame change {ax['last_frame_change']:.1e}; roller reaction {ax['roller_reaction_x']:.4g} N)")
    bd = bending(sc, ax)
    print(f"bending: tip deflection {bd['delta']:.5g} m, theory {bd['delta_theory']:.5g} m "
          f"(bending {bd['delta_bending']:.4g} + shear {bd['delta_shear']:.4g}), error {100 * bd['error']:+.2f} %; "
          f"{bd['n']} particles, {bd['steps']} steps, {bd['wall_s']:.0f} s; last-frame change "
          f"{bd['last_frame_change']:.1e}; clamp reaction {bd['clamp_reaction']} N; with E b h^3 / 12 "
          f"for EI: {bd['delta_theory_E_times_I']:.5g} m ({100 * bd['error_E_times_I']:+.2f} %)")
    tag = "_quick" if args.quick else ""
    FIG.mkdir(parents=True, exist_ok=True)
    figure(bd, FIG / f"cantilever_deflection{tag}.png")
    summary = {"axial": ax, "bending": {k: v for k, v in bd.items() if k not in ("theory", "x", "w")},
               "E_bars": sc.materials[0].young}
    summary["bending"]["x"], summary["bending"]["w"] = bd["x"].tolist(), bd["w"].tolist()
    (FIG / f"cantilever_summary{tag}.json").write_text(json.dumps(summary, indent=1, default=float))
    return bd


if __name__ == "__main__":
    main()
