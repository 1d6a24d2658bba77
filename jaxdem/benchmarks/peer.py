"""Side-by-side peer run, ``jaxdem bench --peer lammps``: the same systems in jaxdem and
in LAMMPS (the PyPI wheel, ``pip install "jaxdem[peer]"``, with the GRANULAR and BPM
packages), on the same core, the same steps, in one command (docs/performance.md,
"Comparison with LAMMPS").

The cases, each the same system and the same regime in both codes:

- ``bed-eq5``: a packed granular bed at rest under gravity in a box of five planes
  (4-6 touching contacts a particle), made once: the benchmark's spheres settled by
  jaxdem in float64 with the same law plus a global damping (:func:`settled_bed`),
  stored, and read by both codes. jaxdem's Eq. 5 contacts (linear spring, normal
  dashpot, tangential viscous force capped at mu |P|, no history, no rotations)
  against LAMMPS ``pair_style gran/hooke`` and ``fix wall/gran hooke`` with
  ``limit_damping`` (a contact never pulls, as jaxdem's P >= 0) and ``fix nve``
  (spins never integrated, so the slip velocity is v_i - v_j as in Eq. 5);
- ``bed-history``: the same bed with ``run.tangential = "history"`` and
  ``run.rotations = true`` against ``gran/hooke/history``, ``wall/gran
  hooke/history`` and ``fix nve/sphere``;
- ``squeeze``: a bonded block (the bonded benchmark's concrete lattice, r_infl = 2d,
  no impactor, no floor, no gravity) squeezed along x at a constant rate by two planes
  moving inwards at :data:`SQUEEZE_SPEED`, breaking off in both codes (jaxdem
  tensile strength infinite, LAMMPS ``bond_style bpm/spring break no``): elastic
  loading throughout, the same regime at every N. Bond for bond the same stiffness and
  dashpot (``bpm/spring`` one bond type per distinct (k, gamma) of jaxdem's bonds);
  the planes undamped in jaxdem, ``fix wall/harmonic`` at the moving positions in
  LAMMPS (the same spring, A E' / R).

The coefficients are taken from :mod:`jaxdem.coefficients` and jaxdem's own derived
constants (:func:`granular_coefficients`, :func:`bond_types`). What remains different
is listed in docs/performance.md: jaxdem's bar law is Eq. 3's eps = u + u^2 / 2, so its
contact spring is softer than Hooke's by the relative amount |overlap| / 4R; the
history model's slide rule; the leapfrog start.

Timing: each code runs a warm-up block of S steps (steps 0..S) and then the timed block
(S..2S), held to the same CPU with one thread (:func:`placement`): LAMMPS the "Loop
time" of its second ``run``, each of ``repeats`` processes; jaxdem the compiled block
run ``repeats`` times from the same state. The best and the spread of the repeats are
recorded, and for each code the touching contacts and intact bonds per particle at
the start and end of the timed block (counted by :func:`touching` from each code's
own positions, the same definition for both; bonds from jaxdem's status and LAMMPS's
``compute nbond/atom``), the neighbour-list builds in it, and in float64 the largest
distance between the two codes' positions at its end.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .suite import bonded_layout, bonded_params, granular_layout, granular_params, granular_scene, steps_for

CASES = ("bed-eq5", "bed-history", "squeeze")
#: inward speed of each plane of the squeezed block [m/s]: a strain rate of 2 V / L
SQUEEZE_SPEED = 0.01
#: global damping [1/s] while the bed settles (not in the timed runs)
SETTLE_DAMPING = 10.0
#: the bed has settled when no sphere moves faster than this [m/s] (or at SETTLE_T_MAX)
SETTLE_SPEED = 0.02
SETTLE_T_MIN, SETTLE_T_MAX = 1.0, 3.0


# ---------------------------------------------------------------- placement


def placement(procs: int = 1) -> dict:
    """Where both codes run: the first ``procs`` CPUs this process may use, LAMMPS as
    ``procs`` MPI ranks of one thread each (``OMP_NUM_THREADS``), jaxdem's kernels with
    ``procs`` threads (``JAXDEM_THREADS``). The one place that sets what a peer process
    may use."""
    cpus = sorted(os.sched_getaffinity(0))[:procs]
    if len(cpus) < procs:
        raise ValueError(f"peer run on {procs} CPUs: this process may use {len(cpus)}")
    env = dict(os.environ)
    lib = str(Path(sys.prefix) / "lib")
    env["LD_LIBRARY_PATH"] = lib + (":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    env["JAXDEM_THREADS"] = str(procs)   # jaxdem's kernels: one thread per CPU given
    return dict(cpus=cpus, env=env, threads=1,
                how=f"sched_setaffinity to CPU {','.join(map(str, cpus))}, OMP_NUM_THREADS=1, "
                    f"LAMMPS {procs} MPI rank{'s' if procs > 1 else ''}, jaxdem JAXDEM_THREADS={procs}")


def _pinned(cmd, cpus) -> list:
    """``cmd`` started held to ``cpus``: a Python trampoline sets the affinity and
    executes it (no ``preexec_fn``, which forks a process whose JAX threads may hold
    locks)."""
    hold = f"import os, sys; os.sched_setaffinity(0, {list(cpus)!r}); os.execvp(sys.argv[1], sys.argv[1:])"
    return [sys.executable, "-c", hold] + list(cmd)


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


# ---------------------------------------------------------------- counts


def touching(x, radius, exclude=None) -> int:
    """Touching pairs |x_i - x_j| < R_i + R_j of positions ``x`` (N, 3), less the pairs
    in ``exclude`` ((P, 2) intact bonds): the contact count of both codes' rows."""
    from scipy.spatial import cKDTree
    x = np.asarray(x, np.float64)
    radius = np.broadcast_to(np.asarray(radius, np.float64), (len(x),))
    p = cKDTree(x).query_pairs(2.0 * float(radius.max()), output_type="ndarray")
    if len(p) == 0:
        return 0
    d = np.linalg.norm(x[p[:, 0]] - x[p[:, 1]], axis=1)
    p = p[d < radius[p[:, 0]] + radius[p[:, 1]]]
    if exclude is not None and len(exclude) and len(p):
        n = len(x)
        e = np.sort(np.asarray(exclude, np.int64), axis=1)
        q = np.sort(p.astype(np.int64), axis=1)
        p = p[~np.isin(q[:, 0] * n + q[:, 1], e[:, 0] * n + e[:, 1])]
    return int(len(p))


# ---------------------------------------------------------------- the systems


def _cache_dir() -> Path:
    root = os.environ.get("JAXDEM_CACHE_DIR") or str(Path.home() / ".cache" / "jaxdem")
    p = Path(root) / "peer"
    p.mkdir(parents=True, exist_ok=True)
    return p


def bed_key(n: int) -> str:
    """What the settled bed depends on: the benchmark's spheres and the settling rule."""
    g = granular_params()
    spec = json.dumps(dict(n=n, g=g, damping=SETTLE_DAMPING, speed=SETTLE_SPEED,
                           t=(SETTLE_T_MIN, SETTLE_T_MAX), layout=1), sort_keys=True)
    return hashlib.sha256(spec.encode()).hexdigest()[:12]


def settled_bed(n: int, log=print) -> Path:
    """The packed bed of ``n`` spheres (an .npz of positions, the box, how it settled):
    the granular benchmark's loose lattice settled under gravity by jaxdem in float64
    with the Eq. 5 law of the timed runs plus a global damping of
    :data:`SETTLE_DAMPING`, until no sphere moves faster than :data:`SETTLE_SPEED`.
    Made once per N and kept in ``$JAXDEM_CACHE_DIR/peer`` (both codes read it)."""
    path = _cache_dir() / f"bed-{n}-{bed_key(n)}.npz"
    if path.exists():
        return path
    import jax
    import jaxdem as jd
    t0 = time.perf_counter()
    pos, vel, lo, hi = granular_layout(n)
    with jax.enable_x64(True):
        scene, _ = granular_scene(n, "float64", layout=(pos, vel, lo, hi), global_damping=SETTLE_DAMPING)
        model = jd.build(scene)
        params = model.params()
        cap = max(model.n, int(model.contact_list.count_pairs(pos) * model.contact_list.capacity_multiplier))
        st = model.init_state(params, velocity=vel, neighbor_capacity=cap)
        run, topo = jax.jit(model.run, static_argnums=2), model.topology()
        chunk = max(1, int(round(0.05 / model.dt)))
        t, vmax = 0.0, math.inf
        while True:
            new = run(params, st, chunk, topo)
            if bool(new.nbrs.did_buffer_overflow):
                st = model.with_neighbors(st, model.contact_list.grow(st.nbrs))
                continue
            st, t = new, t + chunk * model.dt
            vmax = float(np.abs(np.asarray(st.v)).max())
            if (t >= SETTLE_T_MIN and vmax < SETTLE_SPEED) or t >= SETTLE_T_MAX:
                break
        x = np.asarray(st.x, np.float64)
    R = granular_params()["radius"]
    c = 2.0 * touching(x, R) / len(x)
    np.savez(path, position=x, lo=lo, hi=hi, settle_time=t, max_speed=vmax, contacts_per_particle=c)
    log(f"peer: settled bed of {len(x)} spheres in {t:.2f} s simulated ({time.perf_counter() - t0:.0f} s), "
        f"max speed {vmax:.2g} m/s, {c:.2f} contacts a sphere -> {path}")
    return path


def bed_scene(bed: Path, precision: str, mode: str = "eq5"):
    """The settled bed at rest: the granular benchmark's material and planes, with
    Eq. 5 (``mode`` "eq5") or the tangential history and rotations ("history")."""
    z = np.load(bed)
    x = z["position"]
    layout = (x, np.zeros_like(x), z["lo"], z["hi"])
    hist = mode == "history"
    return granular_scene(len(x), precision, layout=layout, tangential="history" if hist else "eq5",
                          rotations=hist)


def squeeze_scene(n: int, precision: str = "float64", speed: float = SQUEEZE_SPEED):
    """A bonded block of about ``n`` particles (the bonded benchmark's concrete, r_infl
    = 2d, no impactor) between two undamped frictionless planes at its x faces moving
    inwards at ``speed``; breaking off (infinite tensile strength), no gravity."""
    import jaxdem as jd
    b = bonded_params()
    R, d = b["radius"], 2 * b["radius"]
    nx, ny, nz = bonded_layout(n + 64)
    conc = jd.Material("concrete", density=b["density"], young=b["young"], area_factor=b["area_factor"],
                       tensile_strength=math.inf, r_infl=b["r_infl"],
                       damping_ratio=b["damping_ratio"], friction=b["friction"])
    L = nx * d
    body = jd.Body("block", "concrete", lo=[0, 0, 0], hi=[L, ny * d, nz * d], radius=R)
    walls = [jd.Plane("x0", point=[0.0, 0.0, 0.0], normal=[1.0, 0.0, 0.0], young=b["steel_young"],
                      damping_ratio=0.0, velocity=(speed, 0.0, 0.0)),
             jd.Plane("x1", point=[L, 0.0, 0.0], normal=[-1.0, 0.0, 0.0], young=b["steel_young"],
                      damping_ratio=0.0, velocity=(-speed, 0.0, 0.0))]
    run = jd.Run(t_end=1.0, precision=precision, contact_steps=0)
    return jd.Scene([conc], [body], walls, run=run, name=f"peer-squeeze-{n}"), None


def case_scene(case: str, n: int, precision: str, bed: Path | None = None):
    if case == "squeeze":
        return squeeze_scene(n, precision)
    return bed_scene(bed, precision, "history" if case == "bed-history" else "eq5")


# ---------------------------------------------------------------- coefficients


def granular_coefficients(model) -> dict:
    """LAMMPS ``gran/hooke`` parameters of a jaxdem model of one sphere size and one
    material, from :mod:`jaxdem.coefficients` (the functions the step's terms use):

    - pair: Kn = k_c = a_c A0 E' / 2R; gamma_n = c / m_eff = 2 lambda_d sqrt(k_c / m_eff)
      (LAMMPS's dashpot is m_eff gamma_n v_n); Eq. 5's eta = 2 zeta_t sqrt(m_eff k_c) as
      gamma_t = 2 zeta_t sqrt(k_c / m_eff); xmu = mu_d; for the history model Kt = (k_t /
      k_n) k_c and its dashpot 2 lambda_d sqrt(m_eff K_t) as gamma_t;
    - wall: the same with k_w = a_c pi (2d)^2 / 8 E'_w / R (series modulus with the
      wall's E) and m_eff = m."""
    import jax
    from .. import coefficients as K
    mat, wall = model.scene.materials[0], model.scene.boundaries[0]
    R = float(np.asarray(model.a["radius"])[0])
    with jax.enable_x64(True):
        mass = float(np.asarray(model.derived(model.params()).mass)[0])
    e_p = mat.bar_modulus or mat.young
    m_eff = K.reduced_mass(mass, mass)
    kc = K.stiffness(K.contact_ae(mat.contact_area_factor, e_p, R, R), 2 * R)
    ae_w, lam_w, zt_w = K.wall_coefficients(
        e_p, mat.contact_area_factor, mat.damping_ratio, mat.friction_viscosity_ratio, R, wall.young,
        -1.0 if wall.damping_ratio is None else wall.damping_ratio,
        -1.0 if wall.friction_viscosity_ratio is None else wall.friction_viscosity_ratio)
    kw = K.stiffness(ae_w, R)
    kt_ratio = mat.tangential_stiffness
    return dict(
        radius=R, mass=mass, density=mass / (4.0 / 3.0 * math.pi * R ** 3),
        kn=kc, gamma_n=K.dashpot(mat.damping_ratio, m_eff, kc) / m_eff,
        gamma_t=K.dashpot(mat.friction_viscosity_ratio, m_eff, kc) / m_eff, mu=mat.friction,
        kt=kt_ratio * kc, gamma_t_history=K.dashpot(mat.damping_ratio, m_eff, kt_ratio * kc) / m_eff,
        kn_wall=kw, gamma_n_wall=K.dashpot(float(lam_w), mass, kw) / mass,
        gamma_t_wall=K.dashpot(float(zt_w), mass, kw) / mass, mu_wall=wall.friction,
        kt_wall=kt_ratio * kw, gamma_t_history_wall=K.dashpot(mat.damping_ratio, mass, kt_ratio * kw) / mass)


def bond_types(model):
    """jaxdem's bonds grouped by their (k, gamma): k = A E' / r_e and the dashpot gamma
    = 2 lambda_d sqrt(m_eff k) of each bond (its derived constants, float64), so that
    ``bpm/spring`` (F = k (r0 - r) - gamma (n . dv)) carries bond for bond the same
    spring and dashpot. Returns (type of each bond 0.., k of each type, gamma of each
    type, largest relative spread of k or gamma within a type)."""
    import jax
    from .. import coefficients as K
    with jax.enable_x64(True):
        b = model.derived(model.params()).bond
        ae, r_e, c = (np.asarray(v, np.float64) for v in (b.ae, b.r_e, b.c))
    k = K.stiffness(ae, r_e)
    g = K.damper(c, k)
    keys = np.array([f"{a:.9e}/{q:.9e}" for a, q in zip(k, g)])
    uniq, kind = np.unique(keys, return_inverse=True)
    kt = np.array([k[kind == t][0] for t in range(len(uniq))])
    gt = np.array([g[kind == t][0] for t in range(len(uniq))])
    spread = max(float(np.max(np.abs(k - kt[kind]) / kt[kind])),
                 float(np.max(np.abs(g - gt[kind]) / np.maximum(gt[kind], 1e-300))))
    return kind, kt, gt, spread


# ---------------------------------------------------------------- LAMMPS inputs

_F = "%.17g"


def _dumps(steps):
    fmt = f"modify sort id format float {_F}"
    return (f"run {steps}\nwrite_dump all custom start.dump id x y z {fmt}\n"
            f"run {steps}\nwrite_dump all custom end.dump id x y z {fmt}\n")


def bed_input(case: str, bed: Path, steps: int, folder: Path) -> Path:
    """LAMMPS input of a bed case: the settled bed (positions to 17 digits, jaxdem's
    masses), ``gran/hooke`` (Eq. 5) or ``gran/hooke/history`` with rotations."""
    import jaxdem as jd
    scene, _ = bed_scene(bed, "float64", "history" if case == "bed-history" else "eq5")
    model = jd.build(scene)
    c = granular_coefficients(model)
    x = np.asarray(model.a["position"], np.float64)
    n, R = len(x), c["radius"]
    z = np.load(bed)
    lo, hi = z["lo"], z["hi"]
    data = folder / "bed.data"
    with open(data, "w") as f:
        f.write(f"jaxdem peer: settled bed\n\n{n} atoms\n1 atom types\n\n"
                f"{lo[0]:.17g} {hi[0]:.17g} xlo xhi\n{lo[1]:.17g} {hi[1]:.17g} ylo yhi\n"
                f"{lo[2] - R:.17g} {hi[2] + 10 * R:.17g} zlo zhi\n\nAtoms # sphere\n\n")
        ids = np.arange(1, n + 1)
        np.savetxt(f, np.column_stack([ids, np.ones(n), np.full(n, 2 * R), np.full(n, c["density"]), x]),
                   fmt=f"%d %d {_F} {_F} {_F} {_F} {_F}")
    hist = case == "bed-history"
    if hist:
        pair = f"gran/hooke/history {c['kn']:.17g} {c['kt']:.17g} {c['gamma_n']:.17g} " \
               f"{c['gamma_t_history']:.17g} {c['mu']:.17g} 1 limit_damping"
        wall = f"hooke/history {c['kn_wall']:.17g} {c['kt_wall']:.17g} {c['gamma_n_wall']:.17g} " \
               f"{c['gamma_t_history_wall']:.17g} {c['mu_wall']:.17g} 1 limit_damping"
    else:
        pair = f"gran/hooke {c['kn']:.17g} 0.0 {c['gamma_n']:.17g} {c['gamma_t']:.17g} {c['mu']:.17g} " \
               "1 limit_damping"
        wall = f"hooke {c['kn_wall']:.17g} 0.0 {c['gamma_n_wall']:.17g} {c['gamma_t_wall']:.17g} " \
               f"{c['mu_wall']:.17g} 1 limit_damping"
    g = granular_params()
    inp = folder / "in.peer"
    inp.write_text(f"""# jaxdem peer: {case}, settled bed of {n} spheres
units si
atom_style sphere
atom_modify map array
boundary f f f
comm_modify vel yes
read_data {data.name}
pair_style {pair}
pair_coeff * *
neighbor {model.contact_list.skin:.17g} bin
neigh_modify delay 0 every 1 check yes
fix wx all wall/gran {wall} xplane {lo[0]:.17g} {hi[0]:.17g}
fix wy all wall/gran {wall} yplane {lo[1]:.17g} {hi[1]:.17g}
fix wz all wall/gran {wall} zplane {lo[2]:.17g} NULL
fix grav all gravity {g['gravity']:.17g} vector 0 0 -1
fix int all {'nve/sphere' if hist else 'nve'}
timestep {model.dt:.17g}
thermo_style custom step atoms
thermo {steps}
{_dumps(steps)}""")
    return inp


def squeeze_input(n: int, steps: int, folder: Path) -> Path:
    """LAMMPS input of the squeezed block: jaxdem's particles, masses and bonds,
    ``bpm/spring`` with ``break no`` and ``smooth no`` (the plain spring and dashpot) in
    the types of :func:`bond_types`, ``pair_style bpm/spring`` for unbonded contacts
    (bonded pairs excluded, ``special_bonds lj 0 1 1``), the two planes as ``fix
    wall/harmonic`` at the positions x0 + V t, x1 - V t with the plane spring A E' / R."""
    import jax
    import jaxdem as jd
    from .. import coefficients as K
    scene, _ = squeeze_scene(n, "float64")
    model = jd.build(scene)
    x = np.asarray(model.a["position"], np.float64)
    R = float(np.asarray(model.a["radius"])[0])
    with jax.enable_x64(True):
        mass = np.asarray(model.derived(model.params()).mass, np.float64)
    if np.ptp(mass) != 0:
        raise ValueError("the squeezed block has particles of one mass")
    kind, kb, gb, _ = bond_types(model)
    pairs = np.asarray(model.a["pairs"])
    mat = scene.materials[0]
    e_p = mat.bar_modulus or mat.young
    kc = K.stiffness(K.contact_ae(mat.contact_area_factor, e_p, R, R), 2 * R)
    gc = K.dashpot(mat.damping_ratio, K.reduced_mass(mass[0], mass[0]), kc)
    wall = scene.boundaries[0]
    kw = K.stiffness(K.contact_ae(mat.contact_area_factor, K.series_modulus(e_p, wall.young), R, R), R)
    L, V = float(scene.boundaries[1].point[0]), float(scene.boundaries[0].velocity[0])
    lo, hi = x.min(0) - 4 * R, x.max(0) + 4 * R
    nb = len(pairs)
    data = folder / "squeeze.data"
    with open(data, "w") as f:
        f.write(f"jaxdem peer: squeezed block\n\n{len(x)} atoms\n{nb} bonds\n1 atom types\n{len(kb)} bond types\n\n"
                f"{lo[0]:.17g} {hi[0]:.17g} xlo xhi\n{lo[1]:.17g} {hi[1]:.17g} ylo yhi\n"
                f"{lo[2]:.17g} {hi[2]:.17g} zlo zhi\n\nMasses\n\n1 {mass[0]:.17g}\n\nAtoms # bond\n\n")
        ids = np.arange(1, len(x) + 1)
        np.savetxt(f, np.column_stack([ids, np.ones(len(x)), np.ones(len(x)), x]),
                   fmt=f"%d %d %d {_F} {_F} {_F}")
        f.write("\nBonds\n\n")
        np.savetxt(f, np.column_stack([np.arange(1, nb + 1), kind + 1, pairs + 1]), fmt="%d %d %d %d")
    per_atom = int(np.bincount(pairs.ravel(), minlength=len(x)).max())
    coeffs = "\n".join(f"bond_coeff {t + 1} {kb[t]:.17g} 1.0 {gb[t]:.17g}" for t in range(len(kb)))
    r_max = float(np.max(np.asarray(model.a["r_e"])))
    inp = folder / "in.peer"
    inp.write_text(f"""# jaxdem peer: block of {len(x)} particles, {nb} bonds, squeezed at {V} m/s by each wall
units si
atom_style bond
atom_modify map array
newton on off
boundary f f f
special_bonds lj 0.0 1.0 1.0 coul 1.0 1.0 1.0
comm_modify vel yes cutoff {1.05 * r_max + model.contact_list.skin:.17g}
read_data {data.name} extra/special/per/atom {per_atom + 8}
bond_style bpm/spring break no smooth no
{coeffs}
pair_style bpm/spring
pair_coeff * * {kc:.17g} {2 * R:.17g} {gc:.17g}
neighbor {model.contact_list.skin:.17g} bin
neigh_modify delay 0 every 1 check yes
variable xlo equal {V:.17g}*time
variable xhi equal {L:.17g}-{V:.17g}*time
fix walls all wall/harmonic xlo v_xlo {0.5 * kw:.17g} 0.0 {R:.17g} xhi v_xhi {0.5 * kw:.17g} 0.0 {R:.17g}
fix int all nve
compute nb all nbond/atom
compute nbs all reduce sum c_nb
thermo_style custom step atoms c_nbs
thermo {steps}
timestep {model.dt:.17g}
{_dumps(steps)}""")
    return inp


def _read_dump(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    k = lines.index("ITEM: ATOMS id x y z")
    a = np.loadtxt(lines[k + 1:], ndmin=2)
    return a[np.argsort(a[:, 0]), 1:4]


def run_lammps(inp: Path, place: dict, timeout: float = 3600) -> dict:
    """Run a peer input held to ``place``'s CPUs; returns the loop time of its last
    ``run``, its neighbour-list builds, the bond counts its thermo printed at the
    start and end of that run, and the positions it dumped there."""
    cmd = lammps_command(len(place["cpus"]))
    if cmd is None:
        raise RuntimeError('LAMMPS is not installed: pip install "jaxdem[peer]"')
    p = subprocess.run(_pinned(cmd + ["-in", inp.name, "-log", "none", "-nocite"], place["cpus"]),
                       cwd=inp.parent, capture_output=True, text=True, env=place["env"], timeout=timeout)
    out = p.stdout
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", out)
    if p.returncode != 0 or len(loops) < 2:
        raise RuntimeError(f"LAMMPS failed ({p.returncode}):\n{(out + p.stderr)[-3000:]}")
    t, procs, steps, atoms = loops[-1]
    builds = re.findall(r"Neighbor list builds\s*=\s*(\d+)", out)
    share = re.findall(r"([0-9.]+)% CPU use", out)
    dangerous = re.findall(r"Dangerous builds\s*=\s*(\d+)", out)
    last = out[:out.rindex("Loop time of")]
    last = last[last.rindex("Step"):].splitlines()
    head = last[0].split()
    rows = [r.split() for r in last[1:] if r.split() and r.split()[0].isdigit()]
    res = dict(loop_s=float(t), procs=int(procs), steps=int(steps), atoms=int(atoms),
               # "% CPU use with P MPI tasks" is the mean over the tasks: P of them ran
               cpu_s=float(t) * float(share[-1]) / 100.0 * int(procs) if share else float(t) * int(procs),
               neighbor_builds=int(builds[-1]) if builds else None,
               dangerous_builds=int(dangerous[-1]) if dangerous else None,
               start=_read_dump(inp.parent / "start.dump"), end=_read_dump(inp.parent / "end.dump"))
    if "c_nbs" in head:
        k = head.index("c_nbs")
        res["bonds_start"], res["bonds_end"] = float(rows[0][k]) / 2, float(rows[-1][k]) / 2
    return res


# ---------------------------------------------------------------- jaxdem


def jaxdem_case(case: str, n: int, precision: str, steps: int, repeats: int, bed: str | None = None,
                out: str | None = None) -> dict:
    """Time one peer case in this process (call through :func:`jaxdem_in_subprocess`):
    the warm-up block, then the timed block ``repeats`` times from the same state, less
    the set-up of the call (from the best of ``repeats`` calls of one step: the block
    of S steps takes T_S, the call of one T_1, a step (T_S - T_1) / (S - 1)), as LAMMPS's
    loop time is without its set-up (``block_particle_steps_per_s`` keeps it in); the
    neighbour-list rebuilds in it counted by a second program that steps the same block
    and compares the list's reference positions step by step (not timed). ``out``: the
    positions at the start and end of the timed block are written there (.npz)."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    import jaxdem as jd
    with jax.enable_x64(precision == "float64"):
        scene, vel = case_scene(case, n, precision, Path(bed) if bed else None)
        model = jd.build(scene)
        params = model.params()
        x0 = np.asarray(model.a["position"], np.float64)
        cap = max(model.n, int(model.contact_list.count_pairs(x0) * model.contact_list.capacity_multiplier))
        state = model.init_state(params, velocity=vel, neighbor_capacity=cap)
        from jaxdem.cache import COMPILER_OPTIONS
        fn, topo = jax.jit(model.run, static_argnums=2, compiler_options=COMPILER_OPTIONS), model.topology()
        compiled = fn.lower(params, state, steps, topo).compile()
        grow = 0

        def grown(st):
            nonlocal compiled, grow
            grow += 1
            if grow > 5:
                raise RuntimeError("neighbour list kept overflowing")
            st = model.with_neighbors(st, model.contact_list.grow(st.nbrs))
            compiled = fn.lower(params, st, steps, topo).compile()
            return st

        s = state
        while True:
            warm = jax.block_until_ready(compiled(params, s, topo))
            if not bool(warm.nbrs.did_buffer_overflow):
                break
            s = grown(s)
        times, cpu, done = [], [], 0
        while done < repeats:
            t0, c0 = time.perf_counter(), time.process_time()
            new = jax.block_until_ready(compiled(params, warm, topo))
            el, c = time.perf_counter() - t0, time.process_time() - c0
            if bool(new.nbrs.did_buffer_overflow):
                warm = grown(warm)
                continue
            times.append(el)
            cpu.append(c)
            done += 1

        def counted(p, st, topo):
            d = model.run_constants(model.derived(p, topo), st)

            def body(carry, _):
                s0, k = carry
                s1 = model.step(p, d, s0)[0]
                moved = jnp.any(s1.nbrs.reference_position != s0.nbrs.reference_position)
                return (s1, k + moved.astype(jnp.int32)), None
            return lax.scan(body, (st, jnp.zeros((), jnp.int32)), None, length=steps)[0][1]
        # the call's set-up (the run's constants: bond vectors, masses, the tables), timed
        # as a call of one step less that step and taken off: LAMMPS's loop time leaves
        # its set-up out (a call of no steps would not compute the constants at all)
        one = fn.lower(params, warm, 1, topo).compile()
        setup, setup_cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(one(params, warm, topo))
            setup.append(time.perf_counter() - t0)
            setup_cpu.append(time.process_time() - c0)
        rebuilds = int(jax.jit(counted)(params, warm, topo))
        pairs = np.asarray(model.a["pairs"]) if model.n_bonds else None
        R = np.asarray(model.a["radius"], np.float64)

        def counts(st):
            x = np.asarray(st.x, np.float64)
            on = np.asarray(st.intact) if model.n_bonds else np.zeros(0, bool)
            return x, touching(x, R, pairs[on] if model.n_bonds else None), int(on.sum())
        xs, c_start, b_start = counts(warm)
        xe, c_end, b_end = counts(new)
        if out:
            np.savez(out, start=xs, end=xe)
        best, per = min(times), (min(times) - min(setup)) / (steps - 1)   # s per step
        stepping, stepping_cpu = per * steps, (min(cpu) - min(setup_cpu)) / (steps - 1) * steps
    return dict(case=case, n=model.n, precision=precision, steps=steps, repeats=repeats,
                times_s=times, best_s=best, cpu_times_s=cpu, cpu_s=min(cpu),
                setup_s=max(0.0, best - stepping), stepping_s=stepping, block_particle_steps_per_s=model.n * steps / best,
                particle_steps_per_s=model.n * steps / stepping,
                particle_steps_per_cpu_s=model.n * steps / max(stepping_cpu, 1e-12),
                spread=max(times) / best - 1.0, bonds=model.n_bonds,
                contacts_start=2 * c_start / model.n, contacts_end=2 * c_end / model.n,
                bonds_start=2 * b_start / model.n, bonds_end=2 * b_end / model.n,
                rebuilds=rebuilds, list_overflows=grow, dt=model.dt, finite=bool(np.all(np.isfinite(xe))),
                kernels="native" if model.native else "jax", terms=[t.__name__ for t in model.terms])


def jaxdem_in_subprocess(place: dict, timeout=3600, **kw) -> dict:
    """:func:`jaxdem_case` in a fresh process held to ``place``'s CPUs (set before JAX
    starts: XLA would otherwise run its own ops on every core)."""
    code = ("import json; from jaxdem.benchmarks.peer import jaxdem_case; "
            f"print('@@' + json.dumps(jaxdem_case(**{kw!r})))")
    p = subprocess.run(_pinned([sys.executable, "-c", code], place["cpus"]), capture_output=True, text=True,
                       timeout=timeout, env=place["env"])
    for line in p.stdout.splitlines():
        if line.startswith("@@"):
            return json.loads(line[2:])
    raise RuntimeError(f"jaxdem peer case {kw} failed:\n{(p.stderr or p.stdout)[-3000:]}")


# ---------------------------------------------------------------- the comparison


def _load():
    try:
        return os.getloadavg()
    except OSError:
        return None


def peer_compare(ns=(1000, 10000, 100000), quick=False, procs=1, repeats=3, cases=CASES,
                 precisions=("float64", "float32"), log=print) -> list:
    """Every case at every N in both codes; one row per (case, N): LAMMPS (double) and
    jaxdem in each of ``precisions``, the ratio jaxdem / LAMMPS of each, the counts of
    both codes and, for float64, the positions' agreement at the end of the timed
    block (docs/performance.md's peer table)."""
    place = placement(procs)
    rows = []
    for case in cases:
        for n in ns:
            steps = steps_for(n, quick)
            bed = settled_bed(n, log) if case != "squeeze" else None
            with tempfile.TemporaryDirectory(prefix="jaxdem-peer-") as tmp:
                tmp = Path(tmp)
                inp = squeeze_input(n, steps, tmp) if case == "squeeze" else bed_input(case, bed, steps, tmp)
                lr = [run_lammps(inp, place) for _ in range(repeats)]
                times = [r["loop_s"] for r in lr]
                lb = lr[int(np.argmin(times))]
                R = bonded_params()["radius"] if case == "squeeze" else granular_params()["radius"]
                d = 2 * R
                exclude = None
                if case == "squeeze":
                    import jaxdem as jd
                    exclude = np.asarray(jd.build(squeeze_scene(n, "float64")[0]).a["pairs"])
                natoms = lb["atoms"]
                cpu = min(r["cpu_s"] for r in lr)
                lam = dict(particle_steps_per_s=natoms * steps / lb["loop_s"], best_s=lb["loop_s"],
                           times_s=times, spread=max(times) / min(times) - 1.0,
                           cpu_s=cpu, particle_steps_per_cpu_s=natoms * steps / cpu,
                           contacts_start=2 * touching(lb["start"], R, exclude) / natoms,
                           contacts_end=2 * touching(lb["end"], R, exclude) / natoms,
                           bonds_start=2 * lb.get("bonds_start", 0) / natoms,
                           bonds_end=2 * lb.get("bonds_end", 0) / natoms,
                           rebuilds=lb["neighbor_builds"], dangerous_builds=lb["dangerous_builds"],
                           procs=lb["procs"], precision="double")
                row = dict(case=case, n=natoms, steps=steps, lammps=lam, jaxdem={},
                           placement=place["how"], load_before=_load())
                for prec in precisions:
                    npz = str(tmp / f"jaxdem-{prec}.npz")
                    jx = jaxdem_in_subprocess(place, case=case, n=n, precision=prec, steps=steps,
                                              repeats=repeats, bed=str(bed) if bed else None, out=npz)
                    if jx["n"] != natoms:
                        raise RuntimeError(f"{case}: jaxdem has {jx['n']} particles, LAMMPS {natoms}")
                    z = np.load(npz)
                    jx["ratio"] = jx["particle_steps_per_s"] / lam["particle_steps_per_s"]
                    jx["ratio_cpu"] = jx["particle_steps_per_cpu_s"] / lam["particle_steps_per_cpu_s"]
                    jx["max_diff_end_d"] = float(np.abs(z["end"] - lb["end"]).max() / d)
                    jx["max_diff_start_d"] = float(np.abs(z["start"] - lb["start"]).max() / d)
                    jx["moved_d"] = float(np.abs(z["end"] - z["start"]).max() / d)
                    row["jaxdem"][prec] = jx
                row["lammps"]["moved_d"] = float(np.abs(lb["end"] - lb["start"]).max() / d)
                row["load_after"] = _load()
            rows.append(row)
            log(_line(row))
    return rows


def _line(row) -> str:
    lam = row["lammps"]
    s = (f"peer {row['case']:>11} N={row['n']:>7} steps={row['steps']}: LAMMPS {lam['particle_steps_per_s']:.3g} "
         f"(contacts {lam['contacts_start']:.2f}->{lam['contacts_end']:.2f}, bonds {lam['bonds_start']:.2f}->"
         f"{lam['bonds_end']:.2f}, builds {lam['rebuilds']}, spread {100 * lam['spread']:.0f}%)")
    for prec, jx in row["jaxdem"].items():
        s += (f"; jaxdem {prec} {jx['particle_steps_per_s']:.3g} = {jx['ratio']:.2f}x, per CPU-s "
              f"{jx['ratio_cpu']:.2f}x (contacts "
              f"{jx['contacts_start']:.2f}->{jx['contacts_end']:.2f}, bonds {jx['bonds_start']:.2f}->"
              f"{jx['bonds_end']:.2f}, rebuilds {jx['rebuilds']}, spread {100 * jx['spread']:.0f}%, "
              f"|dx| end {jx['max_diff_end_d']:.1e} d)")
    return s


def markdown_rows(rows) -> list[str]:
    """The peer table of docs/performance.md (particle-steps/s; counts per particle at
    the start -> end of the timed block)."""
    lines = ["| case | N | steps | LAMMPS (double) | jaxdem float64 | ratio f64 | jaxdem float32 | ratio f32 | "
             "ratio per CPU-s f64 / f32 | contacts/particle L / f64 | bonds/particle L / f64 | list builds L / f64 | "
             "max \\|x_jaxdem − x_LAMMPS\\| (f64) | moved in the block |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|---|---|---|---:|---:|"]
    for r in rows:
        lam, j64, j32 = r["lammps"], r["jaxdem"].get("float64"), r["jaxdem"].get("float32")
        f = lambda j, k: f"{j[k]:.3g}" if j else "–"
        ratio = lambda j: f"{j['ratio']:.2f}" if j else "–"
        agree = lambda j: f"{j['max_diff_end_d']:.1e} d" if j else "–"
        cpu = lambda j: f"{j['ratio_cpu']:.2f}" if j else "–"
        cnt = lambda k: f"{lam[k + '_start']:.2f}→{lam[k + '_end']:.2f} / " + \
            (f"{j64[k + '_start']:.2f}→{j64[k + '_end']:.2f}" if j64 else "–")
        lines.append(f"| {r['case']} | {r['n']} | {r['steps']} | {lam['particle_steps_per_s']:.3g} | "
                     f"{f(j64, 'particle_steps_per_s')} | {ratio(j64)} | {f(j32, 'particle_steps_per_s')} | "
                     f"{ratio(j32)} | {cpu(j64)} / {cpu(j32)} | {cnt('contacts')} | {cnt('bonds')} | {lam['rebuilds']} / "
                     f"{j64['rebuilds'] if j64 else '–'} | "
                     f"{agree(j64)} | {lam['moved_d']:.1e} d |")
    return lines
