"""Side-by-side peer run: the granular and bonded benchmarks of
:mod:`jaxdem.benchmarks.suite` in LAMMPS (the PyPI wheel: ``pip install "jaxdem[peer]"``,
which ships the GRANULAR and BPM packages), on the same machine, in the same command.

Both codes start from the same particles (positions, radii, masses, velocities and,
for the bonded block, the same bond list, all taken from the jaxdem model), run the
same number of steps with the same time step, neighbour skin and rebuild rule (half
the skin), and are timed on the stepping alone, on the same steps: LAMMPS the "Loop
time" of a second ``run`` after a warm-up ``run``; jaxdem a compiled block of the same
steps after a warm-up block, best of the repeats of that block
(:func:`jaxdem.benchmarks.suite.run_case`). On the same cores: LAMMPS on ``procs`` MPI
ranks (``OMP_NUM_THREADS=1``), the jaxdem process held to ``procs`` CPUs, since XLA
would otherwise run its own ops on every core.

The interactions are the closest LAMMPS equivalents, not the same law (the cost is
what is compared; docs/performance.md, "Comparison with LAMMPS", lists the differences
and what the ratio does not control):

- granular: ``pair_style granular`` ``hooke`` with jaxdem's touching stiffness
  k_c = a A0 E' / 2R and dashpot 2 lambda sqrt(m_eff k_c) (``damping velocity``),
  ``tangential linear_nohistory`` (Eq. 5 is the same min(eta |u_t|, mu |P|) law),
  five ``fix wall/gran`` planes with the wall stiffness A E' / R, ``fix gravity``,
  ``fix nve/sphere`` (LAMMPS also integrates rotations; jaxdem has none);
- bonded: ``bond_style bpm/spring`` on jaxdem's bonds (one stiffness per material:
  the mean of jaxdem's a A E' / r_e; critical strain f_t / E; the dashpot),
  ``pair_style bpm/spring`` for unbonded contacts (bonded pairs excluded by
  ``special_bonds lj 0 1 1``), a harmonic floor, ``fix nve``.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .suite import case_in_subprocess, granular_params, steps_for


def lammps_command(procs: int = 1):
    """The ``lmp`` executable of the installed wheel (with its MPI), or None."""
    lmp = Path(sys.executable).with_name("lmp")
    exe = str(lmp) if lmp.exists() else shutil.which("lmp")
    if exe is None:
        return None
    if procs > 1:
        mpi = Path(sys.executable).with_name("mpiexec")
        return [str(mpi) if mpi.exists() else "mpiexec", "-np", str(procs), exe]
    return [exe]


def _env():
    env = dict(os.environ)
    lib = str(Path(sys.prefix) / "lib")
    env["LD_LIBRARY_PATH"] = lib + (":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    return env


def _model(suite: str, n: int):
    import jax  # noqa: F401
    import jaxdem as jd
    from .suite import make_scene
    scene, vel = make_scene(suite, n, "float64")
    with jax.enable_x64(True):
        m = jd.build(scene)
        mass = np.asarray(m.derived(m.params()).mass)
    v = np.asarray(m.a["velocity"] if vel is None else vel, np.float64)
    return m, mass, v


def granular_input(n: int, steps: int, folder: Path) -> Path:
    """LAMMPS input of the granular benchmark (same particles as jaxdem's)."""
    g = granular_params()
    m, mass, vel = _model("granular", n)
    x, R = m.a["position"], float(m.a["radius"][0])
    lo = np.zeros(3)
    hi = np.array([p.point for p in m.scene.boundaries if p.name == "x1"][0], float)
    hi_y = float([p.point for p in m.scene.boundaries if p.name == "y1"][0][1])
    rho = g["density"]
    ac, E, lam, zt, mu = g["contact_area_factor"], g["young"], g["damping_ratio"], g["viscosity_ratio"], g["friction"]
    a0 = math.pi * (4 * R) ** 2 / 8
    kc = ac * a0 * E / (2 * R)
    m0 = float(mass[0])
    eta_c = 2 * lam * math.sqrt(0.5 * m0 * kc)
    Ew = 2 * E * g["wall_young"] / (E + g["wall_young"])
    kw = ac * a0 * Ew / R
    eta_w = 2 * lam * math.sqrt(m0 * kw)
    zmax = float(np.max(x[:, 2])) + 10 * R
    data = folder / "granular.data"
    with open(data, "w") as f:
        f.write(f"jaxdem granular benchmark\n\n{len(x)} atoms\n1 atom types\n\n"
                f"{lo[0]} {hi[0]} xlo xhi\n{lo[1]} {hi_y} ylo yhi\n{-R} {zmax} zlo zhi\n\nAtoms # sphere\n\n")
        ids = np.arange(1, len(x) + 1)
        np.savetxt(f, np.column_stack([ids, np.ones(len(x)), np.full(len(x), 2 * R), np.full(len(x), rho), x]),
                   fmt="%d %d %.10g %.10g %.12g %.12g %.12g")
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, vel, np.zeros((len(x), 3))]), fmt="%d %.10g %.10g %.10g %g %g %g")
    skin = m.contact_list.skin
    model = (f"hooke {kc:.10g} {eta_c:.10g} tangential linear_nohistory {zt / lam:.10g} {mu:.10g} "
             "damping velocity")
    wmodel = (f"hooke {kw:.10g} {eta_w:.10g} tangential linear_nohistory {zt / lam:.10g} "
              f"{g['wall_friction']:.10g} damping velocity")
    inp = folder / "in.granular"
    inp.write_text(f"""# jaxdem bench: granular settling, N = {len(x)}
units si
atom_style sphere
boundary f f f
comm_modify vel yes
read_data {data.name}
pair_style granular
pair_coeff * * {model}
neighbor {skin:.10g} bin
neigh_modify delay 0 every 1 check yes
fix walls_x all wall/gran granular {wmodel} xplane {lo[0]} {hi[0]}
fix walls_y all wall/gran granular {wmodel} yplane {lo[1]} {hi_y}
fix floor all wall/gran granular {wmodel} zplane {lo[2]} NULL
fix grav all gravity {g['gravity']} vector 0 0 -1
fix nve all nve/sphere
timestep {m.dt:.10g}
thermo_modify lost ignore
thermo {steps}
run {steps}
run {steps}
""")
    return inp


def bonded_input(n: int, steps: int, folder: Path) -> Path:
    """LAMMPS input of the bonded benchmark (jaxdem's particles and bond list)."""
    import jax
    m, mass, vel = _model("bonded", n)
    x, R = m.a["position"], m.a["radius"]
    mat = m.a["material"]
    with jax.enable_x64(True):
        p = m.params()
        d = m.derived(p)
        b = {k: np.asarray(v) for k, v in vars(d.bond).items() if v is not None}
        mix_e = np.asarray(d.pair.e_prime)
    pairs = m.a["pairs"]
    btype = mat[pairs[:, 0]]                # 0 concrete, 1 steel (one body, one material)
    mats = m.scene.materials
    k_b, g_b, e_b = [], [], []
    for t in range(len(mats)):
        sel = btype == t
        k = float(np.mean(b["ae"][sel] / b["r_e"][sel])) if sel.any() else 1.0
        c = float(np.mean(b["c"][sel])) if sel.any() else 0.0
        k_b.append(k)
        g_b.append(c * math.sqrt(k))
        ec = mats[t].tensile_strength / mats[t].young
        e_b.append(ec if math.isfinite(ec) else 1.0e6)
    r0 = float(R[0])
    a0 = math.pi * (4 * r0) ** 2 / 8
    kc = mats[0].contact_area_factor * a0 * float(mix_e.max()) / (2 * r0)
    m_eff = 0.5 * float(mass.min())
    g_c = 2 * mats[0].damping_ratio * math.sqrt(m_eff * kc)
    k_floor = mats[0].contact_area_factor * a0 * float(mix_e.max()) / r0
    lo, hi = x.min(0) - 4 * r0, x.max(0) + 4 * r0
    lo[2] = -r0
    data = folder / "bonded.data"
    with open(data, "w") as f:
        f.write(f"jaxdem bonded benchmark\n\n{len(x)} atoms\n{len(pairs)} bonds\n{len(mats)} atom types\n"
                f"{len(mats)} bond types\n\n{lo[0]} {hi[0]} xlo xhi\n{lo[1]} {hi[1]} ylo yhi\n"
                f"{lo[2]} {hi[2] + 0.5} zlo zhi\n\nMasses\n\n")
        for t in range(len(mats)):
            f.write(f"{t + 1} {float(mass[mat == t][0]) if np.any(mat == t) else 1.0:.10g}\n")
        f.write("\nAtoms # bond\n\n")
        ids = np.arange(1, len(x) + 1)
        np.savetxt(f, np.column_stack([ids, np.asarray(m.a["body"]) + 1, mat + 1, x]),
                   fmt="%d %d %d %.12g %.12g %.12g")
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, vel]), fmt="%d %.10g %.10g %.10g")
        f.write("\nBonds\n\n")
        np.savetxt(f, np.column_stack([np.arange(1, len(pairs) + 1), btype + 1, pairs + 1]), fmt="%d %d %d %d")
    per_atom = int(np.bincount(pairs.ravel(), minlength=len(x)).max())
    skin = m.contact_list.skin
    coeffs = "\n".join(f"bond_coeff {t + 1} {k_b[t]:.10g} {e_b[t]:.10g} {g_b[t]:.10g}" for t in range(len(mats)))
    inp = folder / "in.bonded"
    inp.write_text(f"""# jaxdem bench: bonded block struck by an impactor, N = {len(x)}, {len(pairs)} bonds
units si
atom_style bond
newton on off
boundary f f f
special_bonds lj 0.0 1.0 1.0 coul 1.0 1.0 1.0
comm_modify vel yes cutoff {2.5 * float(np.max(m.a['r_e'])):.10g}
read_data {data.name} extra/special/per/atom {per_atom + 8}
bond_style bpm/spring
{coeffs}
pair_style bpm/spring
pair_coeff * * {kc:.10g} {2 * r0:.10g} {g_c:.10g}
neighbor {skin:.10g} bin
neigh_modify delay 0 every 1 check yes
fix floor all wall/harmonic zlo 0.0 {0.5 * k_floor:.10g} 0.0 {r0:.10g}
fix nve all nve
timestep {m.dt:.10g}
thermo_modify lost ignore
thermo {steps}
run {steps}
run {steps}
""")
    return inp


def run_lammps(inp: Path, procs: int = 1, timeout: float = 900) -> dict:
    """Run a LAMMPS input; returns the loop time of its last ``run`` and the atoms."""
    cmd = lammps_command(procs)
    if cmd is None:
        raise RuntimeError('LAMMPS is not installed: pip install "jaxdem[peer]"')
    p = subprocess.run(cmd + ["-in", inp.name, "-log", "none", "-nocite"], cwd=inp.parent,
                       capture_output=True, text=True, env=_env(), timeout=timeout)
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", p.stdout)
    if p.returncode != 0 or len(loops) < 2:
        raise RuntimeError(f"LAMMPS failed ({p.returncode}):\n{(p.stdout + p.stderr)[-3000:]}")
    t, procs_, steps, atoms = loops[-1]
    neigh = re.findall(r"Dangerous builds = (\d+)", p.stdout)
    builds = re.findall(r"Neighbor list builds = (\d+)", p.stdout)
    return dict(loop_s=float(t), procs=int(procs_), steps=int(steps), atoms=int(atoms),
                particle_steps_per_s=int(atoms) * int(steps) / float(t),
                neighbor_builds=int(builds[-1]) if builds else None,
                dangerous_builds=int(neigh[-1]) if neigh else None)


def peer_compare(ns=(1000, 10000, 100000), quick=False, procs=1, repeats=3, log=print) -> list:
    """Both codes, both benchmarks, every N: the rows of docs/performance.md's peer table.
    Each code gets ``repeats`` tries and keeps its best: LAMMPS whole runs (each timed on
    its second ``run``), jaxdem runs of the same compiled block."""
    import jaxdem as jd  # noqa: F401
    rows = []
    for suite, make in (("granular", granular_input), ("bonded", bonded_input)):
        for n in ns:
            steps = steps_for(n, quick)
            with tempfile.TemporaryDirectory(prefix="jaxdem-peer-") as tmp:
                best = None
                for _ in range(repeats):
                    r = run_lammps(make(n, steps, Path(tmp)), procs=procs)
                    best = r if best is None or r["loop_s"] < best["loop_s"] else best
            jx = case_in_subprocess(suite, n, "float32", steps, repeats, cores=procs)
            if "error" in jx:
                raise RuntimeError(jx["error"])
            row = dict(suite=suite, n=jx["n"], steps=steps, jaxdem=jx["particle_steps_per_s"],
                       lammps=best["particle_steps_per_s"], lammps_procs=best["procs"],
                       lammps_neighbor_builds=best["neighbor_builds"],
                       ratio=jx["particle_steps_per_s"] / best["particle_steps_per_s"],
                       bonds=jx["bonds"])
            rows.append(row)
            log(f"peer {suite:>8} N={row['n']:>7}: jaxdem {row['jaxdem']:.3g}, LAMMPS ({best['procs']} proc) "
                f"{row['lammps']:.3g} particle-steps/s -> jaxdem/LAMMPS = {row['ratio']:.2f}")
    return rows
