"""Energy drift of a free, undamped bonded block at small strains, float32 against float64.

A 4 x 4 x 4 cubic block (d = 70 mm, r_infl = 2d: 564 bonds, E = 30 GPa, no fracture,
no gravity, no boundaries, no damping) starts with small random velocities of zero
mean (no drift of the block: the displacements u stay of the size of the vibration),
scaled so that the bond strains are about ``strain`` (the velocity of a plane wave of
that strain, eps c with c = sqrt(E / rho)). It runs ``steps`` leapfrog steps at the
default dt (dt_safety 0.5), its energy kinetic_leapfrog + elastic observed every
``steps / frames`` steps; the drift is max |E_n - E_0| / KE_0. For linear forces the
leapfrog keeps that energy exactly; at strains of 1e-5 the anharmonic u^2/2 of Eq. 3
leaves ~1e-10, so what is measured is rounding: how much of the small strain the
working precision keeps (``jaxdem.potential.bond_stretch``).

    python -m jaxdem.benchmarks.strain_drift                  # 1e5 steps, both precisions
    python -m jaxdem.benchmarks.strain_drift --steps 20000 --out drift.json

Writes a JSON with one row per (precision, kernels): the drift, the largest bond strain
seen and the wall time (docs/speed-accuracy.md, "Small strains in float32").
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DENSITY, YOUNG = 2300.0, 3e10


def block_scene(precision: str, n_side: int = 4, radius: float = 0.035):
    """The free bonded block (a ``n_side``^3 cubic lattice, no boundaries, no fracture)."""
    import jaxdem as jd
    mat = jd.Material("solid", density=DENSITY, young=YOUNG, tensile_strength=np.inf,
                      r_infl=4.0, area_factor=0.4)
    hi = 2 * radius * n_side
    body = jd.Body("block", "solid", lattice="cubic", lo=(0, 0, 0), hi=(hi, hi, hi), radius=radius)
    return jd.Scene([mat], [body], run=jd.Run(precision=precision), name="free-block")


def initial_velocity(x, strain: float, seed: int = 0, rigid: bool = False):
    """Random velocities (equal masses at ``x``) whose rms is the velocity eps c of a
    plane wave of strain ``strain`` (c = sqrt(E / rho)), without the rigid modes: zero
    momentum and (unless ``rigid``) zero angular momentum about the centre, so that the
    block vibrates in place and the displacements u stay of the size of the vibration
    (a spinning block's u grows as its rotation, and u_i - u_j then carries the rounding
    of |u|, not of the vibration)."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float64)
    v = rng.normal(size=x.shape)
    v -= v.mean(axis=0)
    if not rigid:
        r = x - x.mean(axis=0)
        inertia = np.sum(r * r) * np.eye(3) - r.T @ r
        w = np.linalg.solve(inertia, np.sum(np.cross(r, v), axis=0))
        v -= np.cross(w, r)
    return v / np.sqrt(np.mean(np.sum(v * v, 1))) * strain * np.sqrt(YOUNG / DENSITY)


def drift(precision: str, steps: int, frames: int, strain: float, native: bool | None = None,
          n_side: int = 4, rigid: bool = False) -> dict:
    """Run the block and return its drift max |E_n - E_0| / KE_0 and what it was measured on."""
    import jax
    import jaxdem as jd
    if precision == "float64":
        jax.config.update("jax_enable_x64", True)
    model = jd.build(block_scene(precision, n_side), native=native)
    p = model.params()
    st = model.init_state(p, velocity=initial_velocity(model.a["position"], strain, rigid=rigid))
    spf = steps // frames
    fn = jax.jit(model.chunk, static_argnums=(2, 3, 4))
    t0 = time.perf_counter()
    end, fr, _ = fn(p, st, frames + 1, spf, spf, model.topology())
    fr = jax.tree_util.tree_map(np.asarray, fr)
    wall = time.perf_counter() - t0
    kin = fr["kinetic_leapfrog"].astype(np.float64)
    total = kin + fr["elastic"].astype(np.float64)
    from jaxdem.inverse import bond_strain
    eps = np.abs(np.asarray(bond_strain(model, model.derived(p), end), np.float64))
    return {"precision": precision, "native": bool(model.native), "particles": model.n,
            "bonds": model.n_bonds, "steps": spf * frames, "frames": frames, "dt": float(p.dt),
            "strain_rms_target": strain, "kinetic_0": float(kin[0]),
            "elastic_max": float(np.max(fr["elastic"])),
            "end_strain_rms": float(np.sqrt(np.mean(eps ** 2))), "end_strain_max": float(np.max(eps)),
            "drift": float(np.max(np.abs(total - total[0])) / kin[0]),
            "drift_end": float((total[-1] - total[0]) / kin[0]), "wall_s": wall,
            "bonds_intact": bool(fr["bond_intact"].all())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--strain", type=float, default=1e-5)
    ap.add_argument("--precision", default="both", choices=("float32", "float64", "both"))
    ap.add_argument("--kernels", default="both", choices=("native", "jax", "both"))
    ap.add_argument("--rigid", action="store_true",
                    help="keep the random angular momentum (the block spins)")
    ap.add_argument("--out", default="strain-drift.json")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)   # a single case, JSON on stdout
    a = ap.parse_args(argv)
    precisions = ("float32", "float64") if a.precision == "both" else (a.precision,)
    kernels = ("native", "jax") if a.kernels == "both" else (a.kernels,)
    if a.one:
        print(json.dumps(drift(precisions[0], a.steps, a.frames, a.strain, native=kernels[0] == "native",
                               rigid=a.rigid)))
        return 0
    rows = []
    for prec in precisions:
        for k in kernels:   # each case in its own process: x64 is switched on for float64
            cmd = [sys.executable, "-m", "jaxdem.benchmarks.strain_drift", "--one", "--steps", str(a.steps),
                   "--frames", str(a.frames), "--strain", str(a.strain), "--precision", prec, "--kernels", k] + ["--rigid"] * a.rigid
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            row["kernels"], row["spinning"] = k, a.rigid
            rows.append(row)
            print(f"{prec} {k:6s} drift {row['drift']:.3e} (end {row['drift_end']:+.3e}) "
                  f"over {row['steps']} steps, {row['wall_s']:.1f} s", file=sys.stderr)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    Path(a.out).write_text(json.dumps({"commit": commit, "machine": platform.platform(),
                                       "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
