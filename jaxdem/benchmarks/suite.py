"""``jaxdem bench``: the standard performance suite (docs/performance.md).

Suites (N = the number of particles):

- ``granular``: N monodisperse frictional spheres (d = 20 mm) settling under gravity in
  a box (floor and four side walls), started on a loose jittered lattice.
- ``granular-extras``: the same spheres and box with the optional granular terms
  (``tangential = "history"``, ``rotations = true``, rolling friction 0.1), started as
  a bed: a cubic stack in contact (spacing 2.02 R) that compresses under gravity.
- ``bonded``: a cubic block (d = 20 mm, r_infl = 2d: 32 bonds per particle) on a
  floor, struck by a steel cube of 4 x 4 x 4 particles at 5 m/s.
- ``cutting`` / ``beam``: the paper's two scenes (``granular-cutting``,
  ``beam-impact``) with the particle radius scaled so that they hold about N
  particles.
- ``terms``: the beam scene's step with and without terms it does not need
  (friction, gravity, extra walls): an unused term must cost nothing.

Each case runs in its own Python process (so that peak memory is the case's own):
build, allocate, compile ``Model.run`` for a block of steps (compile time), run it
once (steps 0..S, warm-up), then time the next block (steps S..2S) ``repeats`` times
from the same state and keep the best: the same steps each time, the steps the LAMMPS
peer times (its second ``run``). The cost of a step depends on what happens in it
(the bonded block's step costs more while bonds break), so blocks at other steps
would not be comparable. Reported: particle-steps/s, bond-steps/s (intact
bonds x steps / s), contact pairs, compile time, peak resident memory (ru_maxrss of
the case's process), neighbour-list rebuilds in the timed block. The growth of the
cost with N is fitted as time/step ~ N^k.

``--cores 1,2`` measures the step's parallel efficiency instead (:func:`thread_scaling`):
each case held to 1, then 2 CPUs, in several fresh processes each.

``--peer lammps`` runs the peer cases (a settled granular bed, with Eq. 5 and with the
tangential history and rotations, and a bonded block squeezed at a constant rate) in
jaxdem, float64 and float32, and in LAMMPS (the PyPI wheel, ``pip install
"jaxdem[peer]"``) in the same command on the same core (:mod:`jaxdem.benchmarks.peer`)
and prints the ratios jaxdem / LAMMPS with what each code's timed block contained.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SUITES = ("granular", "bonded", "cutting", "beam", "granular-extras")
RADIUS = 0.01

# ---------------------------------------------------------------- scenes


def granular_params():
    """Material and walls of the granular benchmark (shared with the LAMMPS input)."""
    return dict(radius=RADIUS, density=2500.0, young=1.0e7, contact_area_factor=2 / math.pi,
                damping_ratio=0.2, friction=0.5, viscosity_ratio=0.1, wall_young=1.0e7,
                wall_friction=0.5, gravity=9.81, spacing=2.2, jitter=0.05, speed=0.1)


def granular_layout(n: int, seed: int = 0, spacing: float | None = None):
    """Centres (n, 3), velocities and the box (lo, hi) of the settling column: a
    square column nx x nx x nz on a jittered lattice of spacing 2.2 R (or ``spacing``
    R)."""
    g = granular_params()
    R, s = g["radius"], (spacing or g["spacing"]) * g["radius"]
    nx = max(2, int(round((n / 2.0) ** (1 / 3))))        # column twice as tall as wide
    nz = int(math.ceil(n / (nx * nx)))
    grid = np.stack(np.meshgrid(np.arange(nx), np.arange(nx), np.arange(nz), indexing="ij"), -1)
    grid = grid.reshape(-1, 3)
    grid = grid[np.lexsort((grid[:, 0], grid[:, 1], grid[:, 2]))][:n]
    rng = np.random.default_rng(seed)
    pos = (grid + 0.5) * s + rng.uniform(-1, 1, (n, 3)) * g["jitter"] * R
    vel = rng.normal(0.0, g["speed"] / math.sqrt(3), (n, 3))
    lo = np.zeros(3)
    hi = np.array([nx * s, nx * s, nz * s])
    return pos, vel, lo, hi


def granular_scene(n: int, precision: str = "float32", *, friction=True, gravity=True, layout=None,
                   tangential="eq5", rotations=False, global_damping=0.0, extras=False):
    """The granular benchmark's spheres, material and box of five planes. ``layout``:
    (positions, velocities, lo, hi) in place of :func:`granular_layout`'s (the settled
    bed of the LAMMPS peer run, :mod:`jaxdem.benchmarks.peer`); ``tangential``,
    ``rotations``, ``global_damping``: the :class:`jaxdem.Run` settings. ``extras``: the
    ``granular-extras`` case (history, rotations, rolling friction 0.1, started as a bed
    at rest in contact: spacing 2.02 R, no initial velocities)."""
    import jaxdem as jd
    g = granular_params()
    if extras:
        layout, tangential, rotations = granular_layout(n, spacing=2.02), "history", True
    pos, vel, lo, hi = granular_layout(n) if layout is None else layout
    if extras:
        vel = np.zeros_like(vel)
    mu = g["friction"] if friction else 0.0
    mat = jd.Material("grain", density=g["density"], young=g["young"],
                      contact_area_factor=g["contact_area_factor"], damping_ratio=g["damping_ratio"],
                      friction=mu, friction_viscosity_ratio=g["viscosity_ratio"],
                      rolling_friction=0.1 if extras else 0.0)
    body = jd.Body("grains", "grain", lattice="explicit", positions=pos, radius=g["radius"],
                   velocity=(0.0, 0.0, 0.0))
    walls = []
    for name, point, normal in (("floor", lo, (0, 0, 1)), ("x0", lo, (1, 0, 0)), ("x1", hi, (-1, 0, 0)),
                                ("y0", lo, (0, 1, 0)), ("y1", hi, (0, -1, 0))):
        walls.append(jd.Plane(name, point=list(map(float, point)), normal=list(map(float, normal)),
                              young=g["wall_young"], friction=g["wall_friction"] if friction else 0.0))
    # the stability rule alone (contact_steps = 0): the benchmark times a step, and its
    # timed block keeps the state (contacts formed) of the recorded runs and of the peers
    run = jd.Run(t_end=1.0, gravity=(0.0, 0.0, -g["gravity"] if gravity else 0.0), precision=precision,
                 contact_steps=0, tangential=tangential, rotations=rotations, global_damping=global_damping)
    scene = jd.Scene([mat], [body], walls, run=run, name=f"bench-granular{'-extras' if extras else ''}-{len(pos)}")
    return scene, vel


def bonded_params():
    return dict(radius=RADIUS, density=2300.0, young=30.0e9, area_factor=0.344314415282877,
                tensile_strength=2.7e6, r_infl=4.0, damping_ratio=0.2, friction=0.3,
                steel_density=8000.0, steel_young=200.0e9, steel_area_factor=0.14056292853770985,
                impactor=4, speed=5.0, gap=1.0e-4)


def bonded_layout(n: int):
    """Block edge counts (nx, ny, nz) with nx * ny * nz + 64 ~ n; block 4:2:1."""
    m = max(n - 64, 8)
    nz = max(2, int(round((m / 8.0) ** (1 / 3))))
    ny = 2 * nz
    nx = max(2, int(round(m / (ny * nz))))
    return nx, ny, nz


def bonded_scene(n: int, precision: str = "float32"):
    import jaxdem as jd
    b = bonded_params()
    R, d = b["radius"], 2 * b["radius"]
    nx, ny, nz = bonded_layout(n)
    k = b["impactor"]
    conc = jd.Material("concrete", density=b["density"], young=b["young"], area_factor=b["area_factor"],
                       tensile_strength=b["tensile_strength"], r_infl=b["r_infl"],
                       damping_ratio=b["damping_ratio"], friction=b["friction"])
    steel = jd.Material("steel", density=b["steel_density"], young=b["steel_young"],
                        area_factor=b["steel_area_factor"], tensile_strength=math.inf,
                        r_infl=b["r_infl"], damping_ratio=b["damping_ratio"], friction=b["friction"])
    cx, cy = 0.5 * nx * d, 0.5 * ny * d
    z0 = nz * d + b["gap"]
    bodies = [jd.Body("block", "concrete", lo=[0, 0, 0], hi=[nx * d, ny * d, nz * d], radius=R),
              jd.Body("impactor", "steel", lo=[cx - k * R, cy - k * R, z0],
                      hi=[cx + k * R, cy + k * R, z0 + k * d], radius=R,
                      velocity=(0.0, 0.0, -b["speed"]))]
    floor = jd.Plane("floor", point=[0, 0, 0], normal=[0, 0, 1], young=b["steel_young"])
    run = jd.Run(t_end=1.0, precision=precision, contact_steps=0)    # as the granular case
    return jd.Scene([conc, steel], bodies, [floor], run=run, name=f"bench-bonded-{n}"), None


def paper_scene(name: str, n: int | None, precision: str = "float32"):
    """A paper scene with its radius scaled so that it holds about ``n`` particles."""
    import jaxdem as jd
    scene = jd.load_scene(name)
    if n is not None:
        mats = scene.material_map()
        n0 = sum(len(b.particles(mats[b.material])["radius"]) for b in scene.bodies)
        f = (n0 / n) ** (1 / 3)
        bodies = [dataclasses.replace(b, radius=b.radius * f) for b in scene.bodies]
        scene = dataclasses.replace(scene, bodies=bodies)
    run = dataclasses.replace(scene.run, precision=precision, dt=None)
    return dataclasses.replace(scene, run=run), None


def beam_variant(variant: str, precision: str = "float32"):
    """The beam-impact scene with terms it does not use added: an unused term must cost
    nothing (docs/performance.md, "Unused terms cost nothing")."""
    import jaxdem as jd
    scene, _ = paper_scene("beam-impact", None, precision)
    run = scene.run
    if variant in ("no-friction", "bare"):
        mats = [dataclasses.replace(m, friction=0.0) for m in scene.materials]
        scene = dataclasses.replace(scene, materials=mats)
    if variant in ("gravity", "all-extra"):
        run = dataclasses.replace(run, gravity=(0.0, 0.0, -9.81))
    if variant in ("walls", "all-extra"):
        far = [jd.Plane(f"far{k}", point=[0, 0, -10.0 - k], normal=[0, 0, 1], young=200e9)
               for k in range(3)]
        scene = dataclasses.replace(scene, boundaries=list(scene.boundaries) + far)
    return dataclasses.replace(scene, run=run), None


def make_scene(suite: str, n: int, precision: str):
    if suite == "granular":
        return granular_scene(n, precision)
    if suite == "granular-extras":
        return granular_scene(n, precision, extras=True)
    if suite == "bonded":
        return bonded_scene(n, precision)
    if suite == "cutting":
        return paper_scene("granular-cutting", n, precision)
    if suite == "beam":
        return paper_scene("beam-impact", n, precision)
    if suite.startswith("beam:"):
        return beam_variant(suite.split(":", 1)[1], precision)
    raise ValueError(suite)


# ---------------------------------------------------------------- one case


def steps_for(n: int, quick: bool) -> int:
    """Steps of a timed block: about 2e6 particle-steps, at least 100 steps (20 with
    ``quick``). A call of ``Model.run`` first computes the per-bond constants
    (``Model.derived``: 36 ms for 1.5M bonds), once per call, as the runner does once
    per chunk of ``run.chunk_steps``; over 20 steps that alone is ~1.8 ms a step at 1e5,
    over 100 steps it is below the timing scatter (docs/performance.md, "How a case is
    timed")."""
    target, least = (5e5, 20) if quick else (2e6, 100)
    return int(min(500, max(least, target // max(n, 1))))


def run_case(suite: str, n: int, precision: str, steps: int, repeats: int) -> dict:
    """Time one case in this process (call through :func:`case_in_subprocess`)."""
    import resource

    import jax
    import jaxdem as jd

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with jax.enable_x64(precision == "float64"):
        t0 = time.perf_counter()
        scene, vel = make_scene(suite, n, precision)
        model = jd.build(scene)
        params = model.params()
        cap = None
        if model.features.contacts:
            cap = max(model.n, int(model.contact_list.count_pairs(model.a["position"])
                                   * model.contact_list.capacity_multiplier))
        state = model.init_state(params, velocity=vel, neighbor_capacity=cap)
        topo = model.topology()
        jax.block_until_ready(state)
        t_build = time.perf_counter() - t0
        from ..cache import COMPILER_OPTIONS
        fn = jax.jit(model.run, static_argnums=2, compiler_options=COMPILER_OPTIONS)   # as runs compile
        t0 = time.perf_counter()
        compiled = fn.lower(params, state, steps, topo).compile()
        t_compile = time.perf_counter() - t0
        best, best_cpu, rebuilds, grow = math.inf, math.inf, 0, 0

        def grown(st):
            nonlocal compiled, grow
            grow += 1
            if grow > 5:
                raise RuntimeError("neighbour list kept overflowing")
            st = model.with_neighbors(st, model.contact_list.grow(st.nbrs))   # slots follow
            compiled = fn.lower(params, st, steps, topo).compile()   # a new list shape
            return st

        # a warm-up block (steps 0..S), then the next block (S..2S), the steps LAMMPS's
        # second run times (jaxdem.benchmarks.peer), run `repeats` times from the same state
        s = state
        while True:
            warm = jax.block_until_ready(compiled(params, s, topo))
            if not (model.features.contacts and bool(warm.nbrs.did_buffer_overflow)):
                break
            s = grown(s)
        s1, done = warm, 0
        while done < repeats:
            t0, c0 = time.perf_counter(), time.process_time()
            new = jax.block_until_ready(compiled(params, s1, topo))
            el, cpu = time.perf_counter() - t0, time.process_time() - c0
            if model.features.contacts and bool(new.nbrs.did_buffer_overflow):
                s1 = grown(s1)
                continue
            if el < best:
                best, best_cpu = el, cpu
            done += 1
        s = new
        if model.features.contacts:
            rebuilds = int(np.any(np.asarray(new.nbrs.reference_position)
                                  != np.asarray(s1.nbrs.reference_position)))
        x = np.asarray(s.x)
        finite = bool(np.all(np.isfinite(x)))
        intact = int(np.asarray(s.intact).sum()) if model.n_bonds else 0
        pairs = int(np.sum(np.asarray(s.nbrs.idx[0]) < model.n)) if model.features.contacts else 0
        room = int(s.nbrs.idx.shape[1]) if model.features.contacts else 0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    per_step = best / steps
    return dict(suite=suite, n=model.n, requested_n=n, precision=precision, steps=steps,
                bonds=model.n_bonds, intact_bonds=intact, contact_pairs=pairs, contact_room=room,
                dt=model.dt, build_s=t_build, compile_s=t_compile, time_per_step_s=per_step,
                particle_steps_per_s=model.n / per_step,
                cpu_s_per_step=best_cpu / steps,   # all threads of the process
                particle_steps_per_cpu_s=model.n * steps / max(best_cpu, 1e-12),
                bond_steps_per_s=(model.n_bonds / per_step) if model.n_bonds else 0.0,
                peak_rss_mb=rss / 1024.0, rss_after_import_mb=rss0 / 1024.0,
                finite=finite, list_overflows=grow, rebuilt_last_block=bool(rebuilds),
                backend=jax.default_backend(), kernels="native" if model.native else "jax")


def case_in_subprocess(suite, n, precision, steps, repeats, timeout=1800, kernels="auto",
                       cores: int | None = None, threads: int | None = None) -> dict:
    """One case in a fresh process; ``kernels="jax"`` turns the fused CPU kernels off
    (``JAXDEM_NATIVE=0``, :mod:`jaxdem.native`) to measure the pure-JAX step. ``cores``:
    the process is held to that many CPUs (``os.sched_setaffinity``, set before JAX
    starts): XLA otherwise runs its own ops on every core, which a comparison with one
    LAMMPS rank must not allow (docs/performance.md, "How a case is timed"). ``threads``:
    the fused kernels' thread count (``JAXDEM_THREADS``; default: the CPUs it may use)."""
    pin = f"import os; os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:{int(cores)}]); " \
        if cores else ""
    code = (pin + "import json,sys; from jaxdem.benchmarks.suite import run_case; "
            f"print('@@'+json.dumps(run_case({suite!r},{n},{precision!r},{steps},{repeats})))")
    env = dict(os.environ)
    if kernels == "jax":
        env["JAXDEM_NATIVE"] = "0"
    if threads is not None:
        env["JAXDEM_THREADS"] = str(int(threads))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                       env=env)
    for line in p.stdout.splitlines():
        if line.startswith("@@"):
            return json.loads(line[2:])
    return dict(suite=suite, requested_n=n, precision=precision, error=(p.stderr or p.stdout)[-2000:])


# ---------------------------------------------------------------- the suite


def scaling(rows) -> dict:
    """Fit time/step = c N^k per (suite, precision) over the cases that ran."""
    out = {}
    keys = {(r["suite"], r["precision"]) for r in rows if "error" not in r}
    for key in sorted(keys):
        rs = sorted((r for r in rows if (r["suite"], r["precision"]) == key and "error" not in r),
                    key=lambda r: r["n"])
        if len(rs) < 2:
            continue
        lx = np.log([r["n"] for r in rs])
        ly = np.log([r["time_per_step_s"] for r in rs])
        k = float(np.polyfit(lx, ly, 1)[0])
        out[f"{key[0]}/{key[1]}"] = {"exponent": k, "n": [r["n"] for r in rs]}
        if all("cpu_s_per_step" in r for r in rs):
            lc = np.log([r["cpu_s_per_step"] for r in rs])
            out[f"{key[0]}/{key[1]}"]["exponent_cpu"] = float(np.polyfit(lx, lc, 1)[0])
    return out


def machine() -> dict:
    import jax
    return dict(platform=platform.platform(), processor=platform.processor(),
                cpus=os.cpu_count(), python=platform.python_version(), jax=jax.__version__,
                backend=jax.default_backend(),
                devices=[str(d) for d in jax.devices()])


def markdown(res: dict) -> str:
    lines = [f"Machine: {res['machine']['platform']}, {res['machine']['cpus']} CPUs, "
             f"jax {res['machine']['jax']} ({res['machine']['backend']}); {res['date']}.", "",
             "| suite | precision | kernels | N | bonds | contact pairs | steps | particle-steps/s | "
             "particle-steps per CPU-s | bond-steps/s | compile [s] | peak RSS [MB] |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["cases"]:
        if "error" in r:
            lines.append(f"| {r['suite']} | {r['precision']} | | {r['requested_n']} | failed: "
                         f"{r['error'].strip().splitlines()[-1][:80]} | | | | | | |")
            continue
        lines.append(f"| {r['suite']} | {r['precision']} | {r.get('kernels', 'jax')} | {r['n']} | "
                     f"{r['bonds']} | {r['contact_pairs']} | "
                     f"{r['steps']} | {r['particle_steps_per_s']:.3g} | "
                     f"{r.get('particle_steps_per_cpu_s', float('nan')):.3g} | "
                     f"{r['bond_steps_per_s']:.3g} | {r['compile_s']:.1f} | {r['peak_rss_mb']:.0f} |")
    if res.get("scaling"):
        lines += ["", "Growth of the cost with N (time per step ~ N^k, least squares over the N run; "
                  "k from wall-clock and from CPU time):", "",
                  "| suite/precision | k (wall) | k (CPU) | N |", "|---|---:|---:|---|"]
        for k, v in res["scaling"].items():
            kc = f"{v['exponent_cpu']:.2f}" if "exponent_cpu" in v else ""
            lines.append(f"| {k} | {v['exponent']:.2f} | {kc} | {', '.join(map(str, v['n']))} |")
    if res.get("terms"):
        lines += ["", "Beam-impact scene (float32): the step with and without terms it does not use "
                  "(bare: no friction; base: the scene as shipped; gravity; walls: three extra planes "
                  "no particle reaches; all-extra: gravity and the planes):", "",
                  "| variant | ms/step | CPU-ms/step | compile [s] |", "|---|---:|---:|---:|"]
        for r in res["terms"]:
            if "error" in r:
                lines.append(f"| {r['suite']} | failed | | |")
                continue
            lines.append(f"| {r['suite'].split(':', 1)[1]} | {r['time_per_step_s'] * 1e3:.3f} | "
                         f"{r['cpu_s_per_step'] * 1e3:.3f} | {r['compile_s']:.1f} |")
    if res.get("peer"):
        from .peer import markdown_rows
        p0, run = res["peer"][0], res.get("peer_run", {})
        when = f" {run['date']}, load {run['load_before'][0]:.1f} → {run['load_after'][0]:.1f};" if run else ""
        lines += ["", f"Peer run (jaxdem/benchmarks/peer.py: the same systems, steps and core in both codes;{when} "
                  f"{p0['placement']}; particle-steps/s, best of the repeats; counts per particle at the start "
                  "→ end of the timed block; ratio = jaxdem / LAMMPS):", ""] + markdown_rows(res["peer"])
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def write_markdown(res: dict, path: Path, table_of=None, begin=BEGIN, end=END) -> None:
    """Put the table (``table_of(res)``, default :func:`markdown`) between the markers
    ``begin`` and ``end`` of ``path`` (the rest is kept)."""
    table = begin + "\n" + (table_of or markdown)(res) + end
    text = path.read_text() if path.exists() else "# Performance\n\n" + begin + "\n" + end + "\n"
    if begin in text and end in text:
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + table + text[b:]
    else:
        text = text.rstrip() + "\n\n" + table + "\n"
    path.write_text(text)


def bench(suites=("granular", "bonded", "cutting", "beam", "runs"), ns=(1000, 10000, 100000),
          precisions=("float32", "float64"), quick=False, repeats=5, peer=None,
          out="bench.json", markdown_path=None, terms=True, log=print, kernels="auto", peer_cores=1) -> dict:
    """Run the suite; returns the results (also written as JSON to ``out``). ``kernels``:
    "auto" (the fused CPU kernels where they apply), "jax" (pure JAX) or "both";
    ``peer_cores``: the CPUs each code of the peer run is given (LAMMPS as MPI ranks,
    jaxdem as its kernels' threads)."""
    from datetime import datetime, timezone
    rows = []
    for suite in [s for s in suites if s != "runs"]:
        for prec in precisions:
            for n in ns:
                steps = steps_for(n, quick)
                for kern in (("auto", "jax") if kernels == "both" else (kernels,)):
                    r = case_in_subprocess(suite, n, prec, steps, repeats, kernels=kern)
                    rows.append(r)
                    log(_line(r))
    if terms:
        for v in ("bare", "base", "gravity", "walls", "all-extra"):
            r = case_in_subprocess(f"beam:{v}", 0, "float32", 400 if not quick else 200, repeats)
            rows.append(r)
            log(_line(r))
    res = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"), machine=machine(),
               quick=quick, cases=[r for r in rows if not r.get("suite", "").startswith("beam:")],
               terms=[r for r in rows if r.get("suite", "").startswith("beam:")])
    res["scaling"] = scaling([r for r in res["cases"] if r.get("kernels") != "jax" or kernels == "jax"])
    for k, v in res["scaling"].items():
        log(f"scaling {k}: time/step ~ N^{v['exponent']:.2f}")
    if "runs" in suites:   # the built-in scenes end to end, cold and warm
        from .end_to_end import end_to_end
        res["end_to_end"] = end_to_end(log=log)
    if peer == "lammps":
        from .peer import peer_compare
        load0 = os.getloadavg()
        res["peer"] = peer_compare(ns, quick=quick, procs=peer_cores, repeats=repeats, log=log)
        res["peer_run"] = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                               load_before=load0, load_after=os.getloadavg(), ns=list(ns), repeats=repeats,
                               cores=peer_cores)
    if out:
        Path(out).write_text(json.dumps(res, indent=1))
        log(f"wrote {out}")
    if markdown_path:
        write_markdown(res, Path(markdown_path))
        log(f"wrote the table into {markdown_path}")
    return res


THREADS_BEGIN, THREADS_END = "<!-- bench-threads:begin -->", "<!-- bench-threads:end -->"


def thread_scaling(suites=("granular", "bonded"), ns=(10000, 100000), cores=(1, 2), precision="float32",
                   repeats=5, rounds=3, quick=False, out="bench-threads.json", markdown_path=None,
                   log=print) -> dict:
    """The step's parallel efficiency: each case run in ``rounds`` fresh processes per
    CPU count of ``cores``, each process held to that many CPUs before JAX starts
    (``os.sched_setaffinity``), so that XLA's own threads and the fused kernels' parts
    (:func:`jaxdem.native.default_threads`: the CPUs the process may use) both follow
    it. The rounds alternate the CPU counts, so that a change of the machine's load
    falls on both. Per CPU count: every round's rate (the best of ``repeats`` blocks of
    the same steps, :func:`run_case`), the best of them and their spread (worst / best);
    the speed-up and the efficiency speed-up / (c / c_0) from the best rates, c_0 the
    first count. The load average (``os.getloadavg``) is recorded around each process:
    on a shared machine another process on the second core is time the step loses."""
    from datetime import datetime, timezone
    rows = []
    for suite in suites:
        for n in ns:
            steps = steps_for(n, quick)
            runs = {c: [] for c in cores}
            loads = []
            for _ in range(rounds):
                for c in cores:
                    l0 = os.getloadavg()[0]
                    r = case_in_subprocess(suite, n, precision, steps, repeats, cores=c, threads=c)
                    loads += [l0, os.getloadavg()[0]]
                    if "error" in r:
                        log(_line(r))
                        continue
                    runs[c].append(r)
                    log(f"{suite:>9} {precision} N={r['n']:>7} cores={c}: {r['particle_steps_per_s']:.3g} "
                        f"particle-steps/s ({r['time_per_step_s'] * 1e3:.3g} ms/step), load {l0:.1f}")
            row = dict(suite=suite, requested_n=n, precision=precision, steps=steps, repeats=repeats,
                       rounds=rounds, load_min=min(loads), load_max=max(loads), by_cores={})
            for c in cores:
                rates = [r["particle_steps_per_s"] for r in runs[c]]
                if not rates:
                    continue
                row["n"] = runs[c][0]["n"]
                row["by_cores"][str(c)] = dict(rates=rates, best=max(rates), spread=min(rates) / max(rates),
                                               ms_per_step=[r["time_per_step_s"] * 1e3 for r in runs[c]],
                                               cpu_ms_per_step=[r["cpu_s_per_step"] * 1e3 for r in runs[c]])
            base = row["by_cores"].get(str(cores[0]))
            for c in cores:
                got = row["by_cores"].get(str(c))
                if base and got:
                    got["speedup"] = got["best"] / base["best"]
                    got["efficiency"] = got["speedup"] / (c / cores[0])
            rows.append(row)
    res = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"), machine=machine(),
               cores=list(cores), cases=rows)
    if out:
        Path(out).write_text(json.dumps(res, indent=1))
        log(f"wrote {out}")
    if markdown_path:
        write_markdown(res, Path(markdown_path), threads_markdown, THREADS_BEGIN, THREADS_END)
        log(f"wrote the table into {markdown_path}")
    return res


def threads_markdown(res: dict) -> str:
    """The thread-scaling table of :func:`thread_scaling`'s results."""
    cores = res["cores"]
    c0 = cores[0]
    head = " | ".join(f"{c} {'core' if c == 1 else 'cores'}: particle-steps/s, best (spread)" for c in cores)
    eff = " | ".join(f"efficiency {c0} → {c}" for c in cores[1:])
    lines = [f"Machine: {res['machine']['platform']}, {res['machine']['cpus']} CPUs, jax "
             f"{res['machine']['jax']}; {res['date']}. Best of the rounds (fresh processes, each the "
             "best of its timed blocks); spread = worst / best round.", "",
             f"| suite | precision | N | {head} | {eff} | load during the case |",
             "|---|---|---:|" + "---:|" * len(cores) + "---:|" * (len(cores) - 1) + "---|"]
    for r in res["cases"]:
        cells = []
        for c in cores:
            b = r["by_cores"].get(str(c))
            cells.append(f"{b['best']:.3g} ({b['spread']:.2f})" if b else "failed")
        effs = [f"{r['by_cores'][str(c)]['efficiency'] * 100:.0f} %" if "efficiency" in r["by_cores"].get(str(c), {})
                else "" for c in cores[1:]]
        lines.append(f"| {r['suite']} | {r['precision']} | {r.get('n', r['requested_n'])} | " + " | ".join(cells)
                     + " | " + " | ".join(effs) + f" | {r['load_min']:.1f}–{r['load_max']:.1f} |")
    return "\n".join(lines) + "\n"


def _line(r: dict) -> str:
    if "error" in r:
        return f"{r['suite']:>16} {r['precision']} N={r['requested_n']}: FAILED {r['error'].strip().splitlines()[-1]}"
    s = (f"{r['suite']:>16} {r['precision']} {r.get('kernels', 'jax'):>6} N={r['n']:>7} steps={r['steps']:>4} "
         f"{r['particle_steps_per_s']:.3g} particle-steps/s")
    if r["bonds"]:
        s += f", {r['bond_steps_per_s']:.3g} bond-steps/s"
    return s + f", {r['time_per_step_s'] * 1e3:.3g} ms/step, compile {r['compile_s']:.1f} s, peak {r['peak_rss_mb']:.0f} MB"
