"""Angle of repose of a poured heap: the paper's Eq. 5 friction against the
Cundall-Strack history spring (with grain rotations and rolling resistance).

Scene (SI): 400 glass-like spheres (rho = 2500 kg/m^3, d = 6 mm, radii +-10 %
uniform, E = 1e5 Pa, lambda_d = 0.3) fill a square tube of 6 d x 6 d standing on a
rough floor (a Plane with mu = 0.8). After 0.15 s of settling the four tube walls
(frictionless Boxes) are lifted at 0.3 m/s ("lifted-cylinder" test): the column
collapses into a conical heap. Four frictionless planes 0.15 m from the axis catch
grains that roll away on the floor.

E is low on purpose (explicit DEM steps scale as sqrt(E)): the stiffness ratio
k_n d / (m g) = pi R E d / (m g) is ~2000, so a grain's weight compresses a contact
by 0.05 % of d; the study reports the largest overlap of the settled heaps.

Angle of repose (the method, :func:`repose_angle`): the free surface h(r) is the top
(z + R) of the highest grain in each cell of a polar grid around the heap axis
(annuli of width d, min(8, 2k + 1) sectors in annulus k), the median over the
sectors; the base radius R_b is the first annulus (from the axis) whose surface is
below 1.5 d (a monolayer or nothing). The angle is atan of minus the least-squares
slope of h(r) for r in [0.2, 0.8] R_b; a heap with fewer than 3 fit points has
collapsed (angle 0). A cross-check, atan((h0 - d) / R_b) with h0 the surface height
at the axis, is reported too, and so is the mean grain height / d (0.5: a monolayer),
a model-free measure of how much of the heap stands.

Creep (:func:`creep`): after the pour (t >= t_settle), the angle, the mean grain
height and the grain speeds (median, 99th percentile) are followed; the creep rates
are the least-squares slopes of the angle (deg/s) and of the mean height (m/s) over
the last 0.6 s of the run.

Cases (CASES): history + rotations, no rolling resistance, mu in {0.1, 0.3, 0.5,
0.8}; history + rotations at mu = 0.5 with mu_r in {0.05, 0.1, 0.2} (mu_r = 0 is the
mu = 0.5 case); and Eq. 5 (the paper's model, no rotations) at mu = 0.5. The seven
history cases run as one :func:`jaxdem.sweep` (one compiled program, one shared dt;
the rolling term is compiled for all and adds exact zeros where mu_r = 0); Eq. 5 is a
separate run with the same dt. CASES2 (``--only history2``, a second sweep): mu in
{0.1, 0.3, 0.8} at mu_r = 0.2, and mu_r = 0.4 at mu = 0.5 (without rolling resistance
no heap forms, so the friction dependence is measured at mu_r = 0.2).

    python examples/heap_study.py                    # run the missing runs, then analyse
    python examples/heap_study.py --only history2    # the second sweep (CASES2)
    python examples/heap_study.py --analyse  # figures and docs/granular.json from the cache

Runs are cached in examples/output/heap/<case>.npz (frames every 0.02 s). Writes
docs/figures/heap_angle.png, heap_creep.png, heap_profiles.png and the "heap" entry of
docs/granular.json.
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
CACHE = ROOT / "examples" / "output" / "heap"
JSON = ROOT / "docs" / "granular.json"

R = 0.003              # mean radius [m]
D = 2 * R
YOUNG = 1e5            # [Pa]
DENSITY = 2500.0
DAMPING = 0.3
FLOOR_MU = 0.8
HALF_TUBE = 3 * D      # inner half width of the square tube
LIFT_SPEED = 0.3       # [m/s]
LIFT_START = 0.15      # [s]
BIN = 0.15             # catching planes at +-BIN [m]
T_END = 1.5
FRAME = 0.02
CREEP_WINDOW = 0.6     # the last CREEP_WINDOW seconds give the creep rates

CASES = {
    "mu0.1": dict(mu=0.1, mu_r=0.0, tangential="history", rotations=True),
    "mu0.3": dict(mu=0.3, mu_r=0.0, tangential="history", rotations=True),
    "mu0.5": dict(mu=0.5, mu_r=0.0, tangential="history", rotations=True),
    "mu0.8": dict(mu=0.8, mu_r=0.0, tangential="history", rotations=True),
    "mur0.05": dict(mu=0.5, mu_r=0.05, tangential="history", rotations=True),
    "mur0.1": dict(mu=0.5, mu_r=0.1, tangential="history", rotations=True),
    "mur0.2": dict(mu=0.5, mu_r=0.2, tangential="history", rotations=True),
    "eq5": dict(mu=0.5, mu_r=0.0, tangential="eq5", rotations=False),
}
# second sweep: the friction dependence with rolling resistance (mu_r = 0.2), and a
# stronger mu_r (without rolling resistance the heaps collapse, see docs/granular.md)
CASES2 = {
    "mu0.1_mur0.2": dict(mu=0.1, mu_r=0.2, tangential="history", rotations=True),
    "mu0.3_mur0.2": dict(mu=0.3, mu_r=0.2, tangential="history", rotations=True),
    "mu0.8_mur0.2": dict(mu=0.8, mu_r=0.2, tangential="history", rotations=True),
    "mur0.4": dict(mu=0.5, mu_r=0.4, tangential="history", rotations=True),
}


def column(n: int, seed: int = 0, half: float = HALF_TUBE, radius: float = R, spacing: float = 1.15):
    """n grains on a jittered square lattice filling a square column of inner half
    width ``half`` from the floor up; radii uniform in [0.9, 1.1] x radius."""
    rng = np.random.default_rng(seed)
    sp = spacing * 2 * radius
    nx = int((2 * half - 2.2 * radius) // sp) + 1
    nl = int(np.ceil(n / nx**2))
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(nx), np.arange(nl), indexing="ij"), -1).reshape(-1, 3)
    g = g[np.argsort(g[:, 2], kind="stable")][:n]
    pos = np.empty((n, 3))
    off = -(nx - 1) * sp / 2
    pos[:, :2] = off + g[:, :2] * sp
    pos[:, 2] = 1.1 * radius + g[:, 2] * sp
    pos += rng.uniform(-0.05, 0.05, pos.shape) * radius
    rad = radius * rng.uniform(0.9, 1.1, n)
    return pos, rad


N_GRAINS = 400


def heap_scene(mu, mu_r=0.0, tangential="history", rotations=True, n=N_GRAINS, t_end=T_END, seed=0,
               young=YOUNG, precision="float32") -> jd.Scene:
    pos, rad = column(n, seed)
    top = pos[:, 2].max() + 1.1 * R
    mat = jd.Material("glass", density=DENSITY, young=young, friction=mu, damping_ratio=DAMPING,
                      rolling_friction=mu_r)
    body = jd.Body("heap", "glass", lattice="explicit", positions=pos, radii=rad)
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=young, friction=FLOOR_MU)]
    for nm, nrm in (("xm", (1, 0, 0)), ("xp", (-1, 0, 0)), ("ym", (0, 1, 0)), ("yp", (0, -1, 0))):
        walls.append(jd.Plane(f"bin_{nm}", point=tuple(-BIN * np.asarray(nrm, float)), normal=nrm,
                              young=young, friction=0.0))
    t, h = 0.005, top / 2
    lift = dict(young=young, friction=0.0, velocity=(0.0, 0.0, LIFT_SPEED), motion_start=LIFT_START,
                motion_end=LIFT_START + (top + 2 * D) / LIFT_SPEED)
    a = HALF_TUBE
    walls += [jd.Box("tube_xm", center=(-a - t, 0, h), half_size=(t, a + 2 * t, h), **lift),
              jd.Box("tube_xp", center=(a + t, 0, h), half_size=(t, a + 2 * t, h), **lift),
              jd.Box("tube_ym", center=(0, -a - t, h), half_size=(a, t, h), **lift),
              jd.Box("tube_yp", center=(0, a + t, h), half_size=(a, t, h), **lift)]
    # a quasi-static heap at the stability rule alone (contact_steps = 0): its contacts span
    # about 6 steps, so single collisions are not resolved (docs/speed-accuracy.md, "Steps
    # per contact"); the default would take about 21x the steps at lambda_d = 0.3
    run = jd.Run(t_end=t_end, gravity=(0.0, 0.0, -9.81), frame_interval=FRAME, reaction_interval=FRAME,
                 tangential=tangential, rotations=rotations, dt_safety=0.9, precision=precision,
                 contact_steps=0)
    return jd.Scene([mat], [body], walls, run=run, name="heap")


def t_settle(t_end=T_END):
    """The pour is over: the tube has cleared the column (motion_end) + 0.3 s."""
    pos, _ = column(N_GRAINS)
    top = pos[:, 2].max() + 1.1 * R
    return LIFT_START + (top + 2 * D) / LIFT_SPEED + 0.3


# ------------------------------------------------------------------------------
# measures

def surface(pos, rad, dr=D, sectors=8, rmax=BIN):
    """h(r): the median over angular sectors of the highest z + R in each annulus
    [k dr, (k + 1) dr) around the axis through the grains' mean x, y (annulus k has
    min(sectors, 2k + 1) sectors, so that the small inner ones are not mostly empty).
    Returns (annulus centres, h)."""
    c = pos[:, :2].mean(axis=0)
    q = pos[:, :2] - c
    r = np.hypot(q[:, 0], q[:, 1])
    phi = np.arctan2(q[:, 1], q[:, 0])
    nb = int(rmax / dr)
    h = np.zeros(nb)
    ir = (r / dr).astype(int)
    for k in range(nb):
        sel = ir == k
        ns = min(sectors, 2 * k + 1)
        top = np.zeros(ns)
        ip = np.minimum(((phi[sel] + np.pi) / (2 * np.pi) * ns).astype(int), ns - 1)
        np.maximum.at(top, ip, pos[sel, 2] + rad[sel])
        h[k] = np.median(top)
    return (np.arange(nb) + 0.5) * dr, h


def repose_angle(pos, rad) -> dict:
    """Angle of repose [deg] of a heap: the fit of h(r) over [0.2, 0.8] R_b (the module
    docstring), with R_b, h0 and the cross-check atan((h0 - d) / R_b) (the heap above
    its one-grain base layer). A heap whose surface is below 1.5 d already at the axis
    (or that gives fewer than 3 fit points) has collapsed: angle 0, ``collapsed``.
    ``com_height_over_d``: the mean grain height / d (0.5 for a monolayer)."""
    rc, h = surface(pos, rad)
    low = np.nonzero(h < 1.5 * D)[0]
    k = int(low[0]) if len(low) else len(h)
    rb = rc[k] - 0.5 * D if k > 0 else 0.0
    sel = (rc >= 0.2 * rb) & (rc <= 0.8 * rb)
    out = {"base_radius_m": float(rb), "height_m": float(h[0]), "fit_points": int(sel.sum()),
           "com_height_over_d": float(pos[:, 2].mean() / D)}
    if sel.sum() < 3:
        return {**out, "angle_deg": 0.0, "angle_height_base_deg": 0.0, "collapsed": True}
    slope = np.polyfit(rc[sel], h[sel], 1)[0]
    return {**out, "angle_deg": float(np.degrees(np.arctan(-slope))),
            "angle_height_base_deg": float(np.degrees(np.arctan((h[0] - D) / rb))), "collapsed": False}


def max_overlap(pos, rad) -> float:
    """Largest pair overlap (R_i + R_j - |x_i - x_j|) / d of a frame."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(pos).query_pairs(2.3 * R, output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    gap = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) - rad[pairs[:, 0]] - rad[pairs[:, 1]]
    return float(max(0.0, -gap.min()) / D)


def creep(c: dict, ts: float) -> dict:
    """Angle, centre-of-mass height (all grains) and grain speeds after the pour
    (t >= ts); rates are least-squares slopes over the last CREEP_WINDOW seconds."""
    t, x, v = c["time"], c["position"], c["velocity"]
    keep = t >= ts - 1e-9
    ang, zc, vmed, v99 = [], [], [], []
    for k in np.nonzero(keep)[0]:
        ang.append(repose_angle(x[k], c["radius"])["angle_deg"])
        zc.append(float(x[k][:, 2].mean()))
        s = np.linalg.norm(v[k], axis=1)
        vmed.append(float(np.median(s)))
        v99.append(float(np.percentile(s, 99)))
    tt = t[keep]
    w = tt >= tt[-1] - CREEP_WINDOW - 1e-9
    rate = lambda y: float(np.polyfit(tt[w], np.asarray(y)[w], 1)[0])
    return {"time": tt.tolist(), "angle_deg": ang, "com_height_m": zc, "median_speed_m_s": vmed,
            "p99_speed_m_s": v99,
            "angle_rate_deg_per_s": rate(ang), "com_rate_m_per_s": rate(zc),
            "median_speed_last_window_m_s": float(np.max(np.asarray(vmed)[w])),
            "p99_speed_last_window_m_s": float(np.max(np.asarray(v99)[w])),
            "window_s": [float(tt[w][0]), float(tt[-1])]}


# ------------------------------------------------------------------------------

def _save(name, time_, pos, vel, ke, radius, dt, n_steps, wall, note):
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(CACHE / f"{name}.npz", time=time_, position=pos, velocity=vel, kinetic=ke,
                        radius=radius, dt=dt, n_steps=n_steps, wall_time=wall, note=note)


def run_history(cases=CASES):
    """The history cases of ``cases`` as one sweep."""
    names = [k for k, v in cases.items() if v["tangential"] == "history"]
    members = [{"glass.friction": cases[k]["mu"], "glass.rolling_friction": cases[k]["mu_r"]} for k in names]
    sc = heap_scene(0.5, 0.1)
    t0 = time.time()
    res = jd.sweep(sc, members)
    wall = time.time() - t0
    f = res.frames
    rad = column(N_GRAINS)[1]
    for s, k in enumerate(names):
        _save(k, np.asarray(f["time"]), np.asarray(f["position"][s]), np.asarray(f["velocity"][s]),
              np.asarray(f["kinetic"][s]), rad, res.model.dt if hasattr(res, "model") else np.nan,
              res.n_steps, wall, f"one sweep of {len(names)} members")
    print(f"history sweep ({len(names)} members): {res.n_steps} steps in {wall:.0f} s", flush=True)
    return float(res.model.dt)


def run_eq5(dt=None):
    spec = CASES["eq5"]
    sc = heap_scene(spec["mu"], spec["mu_r"], spec["tangential"], spec["rotations"])
    if dt is not None:   # the sweep's dt, for a like-for-like comparison
        sc = sc.replace(run=dataclasses.replace(sc.run, dt=dt))
    t0 = time.time()
    res = jd.simulate(sc)
    wall = time.time() - t0
    f = res.frames
    _save("eq5", f["time"], f["position"], f["velocity"], f["kinetic"], np.asarray(res.model.a["radius"]),
          res.model.dt, res.n_steps, wall, "single run")
    print(f"eq5: {res.n_steps} steps of dt = {res.model.dt:.3g} s in {wall:.0f} s", flush=True)


def load_case(name):
    z = np.load(CACHE / f"{name}.npz")
    return {k: z[k] for k in z.files}


def analyse():
    ts = t_settle()
    summary = {"method": {
        "scene": f"n={N_GRAINS} spheres, d={D} m (radii +-10%), rho={DENSITY}, E={YOUNG} Pa, lambda_d={DAMPING}, "
                 f"square tube {2 * HALF_TUBE} m wide lifted at {LIFT_SPEED} m/s from t={LIFT_START} s, "
                 f"floor Plane mu={FLOOR_MU}, float32, dt_safety 0.9",
        "angle": "atan(-slope) of the least-squares line through h(r) for r in [0.2, 0.8] R_b; "
                 "h(r) = median over 8 sectors of the highest z+R in annuli of width d; "
                 "R_b = first annulus with h < 1.5 d",
        "creep": f"least-squares slope over the last {CREEP_WINDOW} s of the run of the angle and of "
                 "the centre-of-mass height of the grains inside 0.8 R_b; speeds of those grains",
        "t_settle_s": ts, "t_end_s": T_END}, "cases": {}}
    for name, spec in {**CASES, **CASES2}.items():
        if not (CACHE / f"{name}.npz").exists():
            continue
        c = load_case(name)
        k = len(c["time"]) - 1
        a = repose_angle(c["position"][k], c["radius"])
        cr = creep(c, ts)
        summary["cases"][name] = {**spec, **a, "max_overlap_over_d": max_overlap(c["position"][k], c["radius"]),
                                  "creep": cr, "dt_s": float(c["dt"]), "n_steps": int(c["n_steps"]),
                                  "wall_time_s": float(c["wall_time"])}
    figures(summary)
    data = json.loads(JSON.read_text()) if JSON.exists() else {}
    data["heap"] = summary
    JSON.write_text(json.dumps(data, indent=1))
    for name, s in summary["cases"].items():
        cr = s["creep"]
        print(f"{name:12s} angle {s['angle_deg']:5.1f} deg (h0/Rb {s['angle_height_base_deg']:5.1f}) "
              f"Rb/d {s['base_radius_m'] / D:.1f} h0/d {s['height_m'] / D:.2f} zc/d {s['com_height_over_d']:.2f} "
              f"creep {cr['angle_rate_deg_per_s']:+.2f} deg/s com {cr['com_rate_m_per_s']:+.2e} m/s "
              f"vmed {cr['median_speed_last_window_m_s']:.1e} v99 {cr['p99_speed_last_window_m_s']:.1e} "
              f"overlap {s['max_overlap_over_d']:.4f} wall {s['wall_time_s']:.0f} s")
    return summary


def figures(summary):
    from jaxdem.plot import _mpl
    plt = _mpl()
    FIG.mkdir(parents=True, exist_ok=True)
    cs = summary["cases"]
    fig, axes = plt.subplots(2, 2, figsize=(8, 5.5), layout="constrained", sharex="col")
    series_mu = {"mu_r = 0": ["mu0.1", "mu0.3", "mu0.5", "mu0.8"],
                 "mu_r = 0.2": ["mu0.1_mur0.2", "mu0.3_mur0.2", "mur0.2", "mu0.8_mur0.2"]}
    for lab, ks in series_mu.items():
        ks = [k for k in ks if k in cs]
        axes[0, 0].plot([cs[k]["mu"] for k in ks], [cs[k]["angle_deg"] for k in ks], "o-", label=lab)
        axes[1, 0].plot([cs[k]["mu"] for k in ks], [cs[k]["com_height_over_d"] for k in ks], "o-", label=lab)
    ks = [k for k in ("mu0.5", "mur0.05", "mur0.1", "mur0.2", "mur0.4") if k in cs]
    axes[0, 1].plot([cs[k]["mu_r"] for k in ks], [cs[k]["angle_deg"] for k in ks], "o-", label="fit of h(r)")
    axes[0, 1].plot([cs[k]["mu_r"] for k in ks], [cs[k]["angle_height_base_deg"] for k in ks], "s--", mfc="none",
                    label="atan((h0 - d) / R_b)")
    axes[1, 1].plot([cs[k]["mu_r"] for k in ks], [cs[k]["com_height_over_d"] for k in ks], "o-")
    if "eq5" in cs:
        for ax, key in ((axes[0, 0], "angle_deg"), (axes[1, 0], "com_height_over_d")):
            ax.plot([cs["eq5"]["mu"]], [cs["eq5"][key]], "rx", ms=9, label=f"Eq. 5, t = {T_END} s (creeping)")
    axes[0, 0].set_ylabel("angle of repose [deg]")
    axes[1, 0].set_ylabel("mean grain height / d")
    axes[1, 0].set_xlabel("friction coefficient mu (history + rotations)")
    axes[1, 1].set_xlabel("rolling friction mu_r (history + rotations, mu = 0.5)")
    axes[0, 0].legend(fontsize=7)
    axes[0, 1].legend(fontsize=7)
    for ax in axes[1]:
        ax.axhline(0.5, color="0.6", lw=0.8, ls=":")
    axes[1, 0].text(0.1, 0.52, "monolayer", fontsize=7, color="0.4")
    fig.savefig(FIG / "heap_angle.png", dpi=120)
    plt.close(fig)

    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(10, 3.2), layout="constrained")
    for k, lab, st in (("eq5", "Eq. 5 (paper), mu = 0.5", "r-"), ("mu0.5", "history, mu = 0.5, mu_r = 0", "b-"),
                       ("mur0.2", "history, mu = 0.5, mu_r = 0.2", "g-")):
        if k in cs:
            c = load_case(k)
            zc = c["position"][:, :, 2].mean(axis=1) / D
            a1.plot(c["time"], zc, st, label=lab)
            cr = cs[k]["creep"]
            a2.plot(cr["time"], cr["angle_deg"], st, label=lab)
            a3.semilogy(cr["time"], np.maximum(cr["median_speed_m_s"], 1e-9), st, label=lab)
    a1.axvline(summary["method"]["t_settle_s"], color="0.6", lw=0.8, ls=":")
    a1.set_xlabel("time [s]")
    a1.set_ylabel("mean grain height / d")
    a1.legend(fontsize=7)
    a2.set_xlabel("time [s]")
    a2.set_ylabel("angle of repose [deg]")
    a3.set_xlabel("time [s]")
    a3.set_ylabel("median grain speed [m/s]")
    fig.savefig(FIG / "heap_creep.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
    for k in ("mu0.5", "mur0.1", "mur0.2", "mur0.4", "mu0.8_mur0.2", "eq5"):
        if k in cs:
            c = load_case(k)
            rc, h = surface(c["position"][-1], c["radius"])
            ax.plot(rc / D, h / D, ".-", lw=0.8, label=k)
    ax.set_xlabel("r / d")
    ax.set_ylabel("surface height h / d")
    ax.set_xlim(0, 16)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"free surface at t = {T_END} s")
    fig.savefig(FIG / "heap_profiles.png", dpi=120)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", nargs="*", default=None, choices=["history", "history2", "eq5"], help="runs to (re)do")
    p.add_argument("--analyse", action="store_true", help="only analyse the cached runs")
    args = p.parse_args()
    if not args.analyse:
        marker = {"history": "mu0.5", "history2": "mur0.4", "eq5": "eq5"}
        todo = args.only if args.only else [k for k in marker if not (CACHE / f"{marker[k]}.npz").exists()]
        dt = None
        if "history2" in todo:
            run_history(CASES2)
        if "history" in todo:
            dt = run_history()
        if "eq5" in todo:
            run_eq5(dt)
    analyse()


if __name__ == "__main__":
    main()
