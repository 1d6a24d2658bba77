"""Restitution error of one collision against the steps per contact.

A sphere hitting a plane and two spheres head-on, run through jaxdem's own step (the
contact term, its dashpot on v_{n-1/2} and the no-attraction clip), for damping ratios
zeta in {0, 0.05, 0.1, 0.2, 0.3}, in float32 and float64, at steps per contact
N = t_c / dt from 2 to 200 (t_c: :func:`jaxdem.coefficients.collision_duration` of the
pair's k and m_eff). The contact starts between two steps, so the error depends on the
phase of the onset: each (zeta, N) is run at 16 initial gaps a step of travel apart /16
and the worst |e / e_model - 1| is kept (e_model: :func:`jaxdem.coefficients.restitution`,
the clipped linear spring-dashpot). Every case of one geometry and precision is one
vmapped program (zeta and dt are Params, the gap the initial position).

    python calibration/contact_steps.py            # writes calibration/contact_steps.json
    python calibration/contact_steps.py --render   # the table of docs/speed-accuracy.md

The measured duration (steps with a non-zero contact force) is checked against t_c at the
finest N.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem.timestep import contact_steps_needed

R, V, E, RHO = 0.01, 0.01, 1.0e7, 2500.0
ZETAS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
STEPS = (2, 3, 4, 5, 6, 8, 10, 12, 15, 20, 25, 30, 40, 50, 70, 100, 150, 200)
PHASES = 16


def scene(geometry: str, precision: str) -> jd.Scene:
    mat = jd.Material("grain", density=RHO, young=E, damping_ratio=0.1)   # dashpot compiled
    if geometry == "plane":
        bodies = [jd.Body("ball", "grain", lattice="explicit", positions=[[0.0, 0.0, R]], radius=R,
                          velocity=(0.0, 0.0, -V))]
        walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=E)]
    else:
        bodies = [jd.Body("a", "grain", lattice="explicit", positions=[[-R, 0.0, 0.0]], radius=R, velocity=(V, 0, 0)),
                  jd.Body("b", "grain", lattice="explicit", positions=[[R, 0.0, 0.0]], radius=R, velocity=(-V, 0, 0))]
        walls = []
    return jd.Scene(materials=[mat], bodies=bodies, boundaries=walls,
                    run=jd.Run(precision=precision, dt=1e-6), name=f"contact-{geometry}")


def pair(geometry: str):
    """(k, m_eff, closing speed) of the contact, from jaxdem.coefficients."""
    m = RHO * np.pi * (2 * R) ** 3 / 6
    if geometry == "plane":
        ae, _, _ = K.wall_coefficients(E, 1.0, 0.0, 0.0, R, E, -1.0, -1.0)
        return K.stiffness(ae, R), m, V
    return K.stiffness(K.contact_ae(1.0, E, R, R), 2 * R), K.reduced_mass(m, m), 2 * V


def measure(geometry: str, precision: str, cases) -> list[dict]:
    """One row per (zeta, steps per contact) of ``cases``: the worst of PHASES onsets."""
    sc = scene(geometry, precision)
    model = jd.build(sc, native=False)
    k, m_eff, vc = pair(geometry)
    z = np.repeat([c[0] for c in cases], PHASES)
    n = np.repeat([float(c[1]) for c in cases], PHASES)
    ph = np.tile(np.arange(PHASES) / PHASES, len(cases))
    tc = K.collision_duration(k, m_eff, z)
    dt = tc / n
    gap = (1.0 + ph) * vc * dt                   # the contact starts 1-2 steps in, at phase ph
    steps = int(np.ceil(np.max(tc * 1.3 / dt + 3))) + 2
    p0 = model.params()
    x0 = np.asarray(model.a["position"])
    axis = 2 if geometry == "plane" else 0
    sign = np.array([1.0]) if geometry == "plane" else np.array([-0.5, 0.5])

    def one(zeta, dt, gap):
        p = dataclasses.replace(p0, damping_ratio=jnp.full_like(p0.damping_ratio, zeta), dt=dt)
        x = jnp.asarray(x0, model.dtype).at[:, axis].add(jnp.asarray(sign, model.dtype) * gap)
        st = model.init_state(p, nbrs, position=x)
        d = model.run_constants(model.derived(p), st)

        def body(s, _):
            s2, out = model.step(p, d, s)
            return s2, out.v_half[:, axis]
        st, vs = jax.lax.scan(body, st, None, length=steps)
        return vs
    nbrs = model.contact_list.allocate(jnp.asarray(x0, model.dtype)) if model.features.contacts else None
    f = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    cast = lambda a: jnp.asarray(a, model.dtype)
    vs = np.asarray(f(cast(z), cast(dt), cast(gap)), np.float64)        # [case, step, particle]
    wall = time.perf_counter() - t0
    rel = vs[:, :, -1] - vs[:, :, 0] if geometry == "sphere" else vs[:, :, 0]
    e = rel[:, -1] / vc                          # closing at -vc, parting at e vc
    # contact duration: the steps whose velocity changed (a non-zero contact force)
    dv = np.abs(np.diff(rel, axis=1)) > 1e-9 * vc
    dur = dv.sum(axis=1) * dt
    e_model = K.restitution(z)
    err = e / e_model - 1
    out = []
    for zi, ni in cases:
        sel = (z == zi) & (n == ni)
        w = np.argmax(np.abs(err[sel]))
        out.append(dict(geometry=geometry, precision=precision, zeta=zi, steps_per_contact=ni,
                        e_model=float(e_model[sel][0]), e_worst=float(e[sel][w]),
                        err_worst=float(err[sel][w]), err_min=float(err[sel].min()),
                        err_max=float(err[sel].max()), err_mean=float(err[sel].mean()),
                        duration_ratio_mean=float(np.mean(dur[sel] / tc[sel]))))
    print(f"{geometry} {precision}: {len(z)} collisions x {steps} steps in {wall:.1f} s", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).with_suffix(".json")))
    ap.add_argument("--render", action="store_true", help="print the markdown table of the JSON")
    args = ap.parse_args(argv)
    if args.render:
        print(render(json.loads(Path(args.out).read_text())))
        return
    rows, rule = [], []
    grid = [(zi, ni) for zi in ZETAS for ni in STEPS]
    at_rule = [(zi, int(np.ceil(contact_steps_needed(zi)))) for zi in ZETAS]
    with jax.enable_x64(True):
        for geometry in ("plane", "sphere"):
            for precision in ("float32", "float64"):
                rows += measure(geometry, precision, grid)
                rule += measure(geometry, precision, at_rule)
    # the fewest steps per contact that hold this and every finer N within 1 %
    need = {}
    for key in sorted({(r["geometry"], r["precision"], r["zeta"]) for r in rows}):
        rs = sorted((r for r in rows if (r["geometry"], r["precision"], r["zeta"]) == key),
                    key=lambda r: r["steps_per_contact"])
        ok = None
        for r in reversed(rs):
            if abs(r["err_worst"]) > 0.01:
                break
            ok = r["steps_per_contact"]
        need[f"{key[0]} {key[1]} zeta={key[2]}"] = ok
    Path(args.out).write_text(json.dumps({"rows": rows, "steps_for_1_percent": need, "at_default": rule,
                                          "setup": dict(R=R, V=V, E=E, rho=RHO, phases=PHASES)}, indent=1))
    print("steps per contact for |error| <= 1 % (all phases, every finer N too):")
    for key, v in need.items():
        print(f"  {key}: {v}")
    print("at the default rule (jaxdem.timestep.contact_steps_needed):")
    for zi, ni in at_rule:
        w = max(abs(r["err_worst"]) for r in rule if r["zeta"] == zi)
        print(f"  zeta {zi}: {ni} steps, worst |error| {100 * w:.3f} %")
    print("worst |error| [%] by steps per contact (over geometries, precisions, zeta):")
    for ni in STEPS:
        print(f"  {ni:4d}: {100 * max(abs(r['err_worst']) for r in rows if r['steps_per_contact'] == ni):.3f}")


def render(d: dict) -> str:
    """Worst |e / e_model - 1| [%] over the geometries, precisions and onset phases, by
    steps per contact and zeta, and at the default rule."""
    zs = (0.0, 0.05, 0.1, 0.2, 0.3)
    worst = lambda rows, z, n=None: 100 * max(abs(r["err_worst"]) for r in rows if r["zeta"] == z
                                              and (n is None or r["steps_per_contact"] == n))
    lines = ["| steps per contact | " + " | ".join(f"zeta = {z:g}" for z in zs) + " |",
             "|---:|" + "---:|" * len(zs)]
    for n in (3, 4, 6, 8, 10, 15, 20, 30, 50, 70, 100, 150, 200):
        lines.append(f"| {n} | " + " | ".join(f"{worst(d['rows'], z, n):.2f} %" for z in zs) + " |")
    lines.append("| **default** (8 + 400 zeta) | " + " | ".join(
        f"{worst(d['at_default'], z):.2f} % ({int(np.ceil(contact_steps_needed(z)))})" for z in zs) + " |")
    gap = max(abs(a["err_worst"] - b["err_worst"]) for a in d["rows"] for b in d["rows"]
              if a["precision"] == "float32" and b["precision"] == "float64" and a["geometry"] == b["geometry"]
              and a["zeta"] == b["zeta"] and a["steps_per_contact"] == b["steps_per_contact"])
    lines.append("")
    lines.append(f"float32 and float64 differ by at most {100 * gap:.2f} points in these worst cases.")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
