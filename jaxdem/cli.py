"""The ``jaxdem`` command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import SceneError


def _cache_switch(args) -> None:
    """JAX's persistent compilation cache (jaxdem.cache), switched on before the first
    import that compiles (jaxdem.jaxmd leaves out the part of jax_md that compiles as it is imported)."""
    from .cache import use_compilation_cache
    use_compilation_cache(False if args.no_compilation_cache else None)


def _threads_switch(args) -> None:
    """``--threads``: the fused CPU kernels' thread count (jaxdem.native.set_threads),
    which otherwise follows $JAXDEM_THREADS or the CPUs the process may use."""
    if args.threads is not None:
        from .native import set_threads
        set_threads(args.threads)


def _run(args) -> int:
    _cache_switch(args)
    _threads_switch(args)
    from .runner import simulate

    scene, out = _run_scene(args)
    if args.max_chunks is not None and args.max_chunks < 1:
        raise SceneError("--max-chunks", args.max_chunks, "an integer >= 1")
    verb = "resuming" if args.resume else "scene"
    print(f"jaxdem: {verb} {scene.name!r} -> {out}", file=sys.stderr)
    res, code = _outcome(lambda: simulate(scene, out, precision=args.precision, progress=not args.quiet,
                                          resume=bool(args.resume), overwrite=args.overwrite,
                                          max_chunks=args.max_chunks),
                         "run", lambda: _resumable(out))
    if res is not None:
        _report_run(args, res, out)
    return code


def _outcome(call, what: str, again) -> tuple:
    """(result, 0) of ``call`` (a run or a sweep), or (None, exit status) after one
    line on stderr: 4 an output error, 3 a run stopped by its checks, 130 Ctrl-C, 143
    SIGTERM (both stop the run after its chunk; a second one ends the process at once:
    :func:`jaxdem.interrupt.command_line`). ``again()``: what the file offers, for a
    KeyboardInterrupt that came outside a run's chunk loop."""
    from .interrupt import Interrupted, command_line
    from .runner import OutputError, SimulationError
    try:
        with command_line():
            return call(), 0
    except OutputError as e:
        print(f"jaxdem: output error: {e}", file=sys.stderr)
        return None, 4
    except SimulationError as e:
        print(f"jaxdem: {what} stopped: {e}", file=sys.stderr)
        return None, 3
    except Interrupted as e:
        print(f"jaxdem: {e}", file=sys.stderr)
        return None, e.status
    except KeyboardInterrupt:   # Ctrl-C outside the chunk loop: the file as of its last checkpoint
        print(f"jaxdem: interrupted at once (Ctrl-C); {again()}", file=sys.stderr)
        return None, 130


def _run_scene(args):
    """(the scene, the result file) of ``jaxdem run``: the scene given (with its
    ``--set`` overrides) or, with ``--resume`` alone, the one stored in the file;
    refuses the options that do not go with ``--resume``."""
    from .config import load_scene
    from .runner import stored_scene

    if args.resume:
        from .sweep import is_sweep_file
        if is_sweep_file(args.resume):
            raise SceneError("--resume", args.resume, "a single run's file; this is a sweep: "
                             f"`jaxdem sweep --resume {args.resume}`")
        if args.out and Path(args.out) != Path(args.resume):
            raise SceneError("--out", args.out, f"no --out with --resume, or the same file {args.resume!r}")
        if args.overwrite:
            raise SceneError("--overwrite", True, "not with --resume (it appends to the file)")
        if args.scene is None:
            if args.set:
                raise SceneError("--set", args.set, "no --set with --resume alone: the scene is the "
                                 "one stored in the file (give the scene too to check it matches)")
            scene = stored_scene(args.resume)
        else:
            scene = load_scene(args.scene, args.set or [])
        out = Path(args.resume)
    else:
        if args.scene is None:
            raise SceneError("scene", None, "a .toml file or a built-in scene (or --resume FILE.h5)")
        scene = load_scene(args.scene, args.set or [])
        out = Path(args.out) if args.out else Path(f"{scene.name}.h5")
    return scene, out


def _report_run(args, res, out) -> None:
    """The summary lines of a finished (or, after ``--max-chunks``, stopped) run."""
    from .build import dt_report
    from .io import total_energy
    from .timing import line

    if not res.complete:
        print(f"jaxdem: stopped after {args.max_chunks} chunks ({len(res.frames['time'])} frames); "
              f"continue with `jaxdem run --resume {out}`", file=sys.stderr)
        print(f"wrote {out} (incomplete)")
        print(line(res.timings))
        return
    m = res.model
    e = res.energy
    broken = int(m.n_bonds - res.frames["bond_intact"][-1].sum()) if m.n_bonds else 0
    print(f"particles {m.n}, bonds {m.n_bonds} ({broken} broken), steps {res.n_steps}, "
          f"dt {m.dt:.3g} s (limit {m.dt_info['limit']:.3g} s), frames {len(e['time'])}, "
          f"wall time {res.wall_time:.1f} s")
    print(dt_report(m.dt_info, m.dt))
    total = total_energy(e)
    print(f"energy balance: initial {total[0]:.6g} J, final {total[-1]:.6g} J "
          f"(dissipated {e['dissipated'][-1]:.4g} J, fracture {e['fracture'][-1]:.4g} J)")
    for name, r in res.reactions.items():
        if len(r["force"]):
            mag = (r["force"] ** 2).sum(-1) ** 0.5
            kind = "group" if name in m.group_names else "boundary"
            last = ", ".join(f"{c:.4g}" for c in r["force"][-1])
            print(f"{kind} {name}: peak reaction {mag.max():.4g} N, last [{last}] N")
    h = res.health or {}
    print(f"health: {h.get('health', '?')}" + (f"; first violation {h['health_message']}"
                                                 if "health_message" in h else ""))
    print(f"wrote {out}")
    print(line(res.timings))


def _resumable(out) -> str:
    """What an interrupted run's file offers: resuming, or starting again (its
    checkpoint and frames read back as a resumed run reads them; reactions aside)."""
    from .io import read_resumable
    try:
        read_resumable(out, ())
    except SceneError as e:
        return f"{out} cannot be resumed: {e.expected}"
    return f"continue with `jaxdem run --resume {out}`"


def _calibrate(args) -> int:
    out = Path(args.out)
    if out.is_dir():
        raise SceneError("--out", args.out, "a file path, not a folder")
    if out.exists() and not args.overwrite:
        raise SceneError("--out", args.out, "a path with no file yet: pass --overwrite to replace it")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise SceneError("--out", args.out, f"a path in an existing folder ({parent} does not exist)")

    import jax

    from .calibration import calibrate, write_toml

    log = None if args.quiet else (lambda line: print(f"jaxdem: calibrate: {line}", file=sys.stderr, flush=True))
    with jax.enable_x64(True):
        rec = calibrate(args.lattice, args.r_infl, args.young, args.poisson, args.tensile_strength,
                        name=args.name, density=args.density, n=args.size, fit=args.fit,
                        multibody=args.multibody, log=log)
    m, c = rec["material"], rec["calibration"]
    print(f"{args.name}: {args.lattice}, r_infl = {args.r_infl:g} R: a = {m['area_factor']:.6g}, "
          f"area_exponent = {m['area_exponent']:.6g}, E' = {m['bar_modulus']:.6g} Pa"
          + (f", multibody_shear = {m['multibody_shear']:.6g}" if "multibody_shear" in m else "")
          + f" ({c['elastic_fit']['iterations']} iterations)")
    print(f"periodic: E = {c['periodic']['young']:.6g} Pa, nu = {c['periodic']['poisson']:.5f}, "
          f"Zener = {c['periodic']['zener']:.4f}; reachable nu {c['reachable_poisson'][0]:.4f}"
          f"..{c['reachable_poisson'][1]:.4f}")
    sp = c["specimen"]
    line = f"specimen ({sp['particles']} particles): E = {sp['young']:.6g} Pa, nu = {sp['poisson']:.5f}"
    if "tensile_strength" in sp:
        line += f", f_t = {sp['tensile_strength']:.6g} Pa (bond tensile_strength {m['tensile_strength']:.6g} Pa)"
    print(line)
    try:
        write_toml([rec], args.out)
    except OSError as e:
        raise SceneError("--out", args.out, f"a path jaxdem can write ({e.strerror or e} [errno {e.errno}]); "
                         "the fit above is not saved: free space or choose another --out, and run it "
                         "again") from None
    print(f"wrote {args.out}")
    return 0


def _info(args) -> int:
    from .results import describe

    print(describe(args.result))
    return 0


def _plot(args) -> int:
    from .plot import animate, standard_figures
    from .results import load
    from .sweep import is_sweep_file, load_sweep, sweep_figures

    if args.out is not None and not args.animate:
        raise SceneError("--out", args.out, "no --out without --animate (--out is the animation's file); "
                         "the figures go to --out-dir")
    if args.out_dir is not None and args.animate:
        raise SceneError("--out-dir", args.out_dir, "no --out-dir with --animate (the animation goes "
                         "to --out, default beside the result)")
    field = args.field or "displacement_x"
    if Path(args.result).suffix == ".toml":
        raise SceneError("result", args.result, "a run or sweep result (.h5): a calibration or scene "
                         f".toml has no figures (`jaxdem info {args.result}` summarises a calibration)")
    if is_sweep_file(args.result):   # a sweep: one curve per scenario (Fig. 5c for the beam)
        res = load_sweep(args.result)
        if args.animate:
            raise SceneError("--animate", True, "a single-run result (this is a sweep file)")
        if args.field is not None:
            raise SceneError("--field", args.field, "no --field for a sweep file (its figures are "
                             "curves per scenario, no snapshots)")
        for p in sweep_figures(res, Path(args.out_dir) if args.out_dir else res["path"].parent):
            print(f"wrote {p}")
        return 0
    res = load(args.result)
    out_dir = Path(args.out_dir) if args.out_dir else res["path"].parent
    if args.animate:
        print(f"wrote {animate(res, args.out, field=field)}")
    else:
        for p in standard_figures(res, out_dir, field=field):
            print(f"wrote {p}")
    return 0


def _bench_options(args) -> None:
    """Refuse the bench options its mode would ignore: --rounds belongs to --cores (the
    thread scaling), which runs no peer, no unused-terms cases and the default kernels."""
    if args.peer_cores is not None and (args.peer is None or args.peer_cores < 1):
        raise SceneError("--peer-cores", args.peer_cores, "a CPU count >= 1, with --peer")
    if not args.cores:
        if args.rounds is not None:
            raise SceneError("--rounds", args.rounds, "--cores with it (the rounds of the thread scaling; "
                             "a suite case's timed blocks are --repeats)")
        return
    for flag, value, given in (("--peer", args.peer, args.peer is not None),
                               ("--kernels", args.kernels, args.kernels != "auto"),
                               ("--no-terms", True, args.no_terms)):
        if given:
            raise SceneError(flag, value, "no --cores with it (the thread scaling runs the suites' default "
                             "kernels, no peer and no unused-terms cases)")


def _bench(args) -> int:
    from .benchmarks.suite import bench, thread_scaling

    _bench_options(args)
    ns = [int(float(v)) for v in args.n.split(",")] if args.n else \
        ([1000, 10000] if args.quick else [1000, 10000, 100000])
    precisions = ("float32", "float64") if args.precision == "both" else (args.precision,)
    if args.cores:
        try:
            cores = tuple(int(c) for c in args.cores.split(","))
        except ValueError:
            cores = ()
        if not cores or min(cores) < 1:
            raise SceneError("--cores", args.cores, "comma-separated CPU counts >= 1, e.g. 1,2")
        suites = tuple(args.suite.split(",")) if args.suite else ("granular", "bonded")
        ns = [int(float(v)) for v in args.n.split(",")] if args.n else [10000, 100000]
        for prec in precisions:
            thread_scaling(suites=suites, ns=ns, cores=cores, precision=prec, repeats=args.repeats,
                           rounds=3 if args.rounds is None else args.rounds, quick=args.quick, out=args.out, markdown_path=args.markdown,
                           log=lambda s: print(s, flush=True))
        return 0
    suites = () if args.suite == "none" else tuple(args.suite.split(",")) if args.suite else \
        (("granular", "bonded") if args.quick else ("granular", "bonded", "cutting", "beam", "runs"))
    bench(suites=suites, ns=ns, precisions=precisions, quick=args.quick, repeats=args.repeats,
          peer=args.peer, out=args.out, markdown_path=args.markdown, terms=not args.no_terms and bool(suites),
          log=lambda s: print(s, flush=True), kernels=args.kernels,
          peer_cores=1 if args.peer_cores is None else args.peer_cores)
    return 0


def _sweep(args) -> int:
    _cache_switch(args)
    _threads_switch(args)
    from .sweep import sweep

    if args.max_chunks is not None and args.max_chunks < 1:
        raise SceneError("--max-chunks", args.max_chunks, "an integer >= 1")
    scene, grid, names, out = _sweep_members(args)
    verb = "resuming the sweep" if args.resume else "sweep"
    print(f"jaxdem: {verb} of scene {scene.name!r} over {', '.join(names)} -> {out}", file=sys.stderr)
    again = f"continue with `jaxdem sweep --resume {out}`"
    res, code = _outcome(lambda: sweep(scene, grid, out, precision=args.precision, progress=not args.quiet,
                                       overwrite=args.overwrite, resume=bool(args.resume),
                                       max_chunks=args.max_chunks),
                         "sweep", lambda: again)
    if res is None:
        return code
    if not res.complete:
        print(f"jaxdem: stopped after {args.max_chunks} chunks ({len(res.frames['time'])} frames); {again}",
              file=sys.stderr)
        print(f"wrote {out} (incomplete)")
        return 0
    _report_sweep(res, out)
    return 0


def _sweep_members(args):
    """(the scene, the grid {key: values}, its keys, the sweep file) of ``jaxdem
    sweep``: the scene and ``--param`` lists given or, with ``--resume``, the ones
    stored in the file; refuses a key given twice and the options that do not go with
    ``--resume``."""
    from .config import load_scene
    from .sweep import parse_param, stored_members

    if args.resume:
        for flag, given in (("--param", args.param), ("--set", args.set), ("--overwrite", args.overwrite),
                            ("scene", args.scene)):
            if given:
                raise SceneError(flag, given, "nothing of it with --resume: the scene and the members "
                                 "are the ones stored in the file")
        if args.out and Path(args.out) != Path(args.resume):
            raise SceneError("--out", args.out, f"no --out with --resume, or the same file {args.resume!r}")
        out = Path(args.resume)
        scene, grid = stored_members(out)
        names = list(grid[0])
    else:
        if args.scene is None or not args.param:
            raise SceneError("scene" if args.scene is None else "--param", None,
                             "a scene and at least one --param KEY=V1,V2,... (or --resume FILE.h5)")
        scene = load_scene(args.scene, args.set or [])
        grid, given = {}, {}
        for item in args.param:
            key, values = parse_param(item)
            if key in grid:
                raise SceneError(f"--param {key}", [given[key], item],
                                 f"one --param per key (the sweep is the product of the keys' lists): "
                                 f"{key} is given twice, by {given[key]!r} and {item!r}")
            grid[key], given[key] = values, item
        names = list(grid)
        out = Path(args.out) if args.out else Path(f"{scene.name}-sweep.h5")
    return scene, grid, names, out


def _report_sweep(res, out) -> None:
    """The summary lines of a finished sweep: each member's values and peak reactions."""
    import numpy as np

    m = res.model
    print(f"scenarios {len(res.values)} on {res.devices} device(s), particles {m.n}, bonds {m.n_bonds}, "
          f"steps {res.n_steps}, dt {m.dt:.3g} s, frames {len(res.frames['time'])}, "
          f"reallocations {res.reallocations}, wall time {res.wall_time:.1f} s "
          f"(first chunk, with compilation, {res.first_chunk_time:.1f} s)")
    for k, v in enumerate(res.values):
        peaks = ", ".join(f"{n} {np.linalg.norm(r['force'][k], axis=-1).max():.4g} N"
                          for n, r in res.reactions.items() if r["force"].shape[1])
        print(f"  [{k}] " + ", ".join(f"{n} = {x}" for n, x in zip(res.names, v)) + (f": peak reaction {peaks}" if peaks else ""))
    print(f"wrote {out}")


THREADS_HELP = ("threads of the fused CPU kernels (default: $JAXDEM_THREADS, else the CPUs the "
                "process may use)")


def _add_run(sub) -> None:
    """The ``run`` subcommand and its options."""
    r = sub.add_parser("run", help="run a scene (a .toml file or a built-in scene name)")
    r.add_argument("scene", nargs="?", help="omit with --resume to use the scene stored in the file")
    r.add_argument("--out", help="HDF5 result file (default: <scene name>.h5)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing result file")
    r.add_argument("--resume", metavar="FILE.h5",
                   help="continue an interrupted run from its last checkpoint (appends to FILE.h5)")
    r.add_argument("--max-chunks", type=int, metavar="N",
                   help="stop after N chunks, leaving a file to --resume (batch jobs with a time limit)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene value, e.g. run.t_end=0.1 (repeatable)")
    r.add_argument("--precision", choices=("float32", "float64"))
    r.add_argument("--threads", type=int, metavar="N", help=THREADS_HELP)
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--no-compilation-cache", action="store_true",
                   help="compile every program anew: no persistent compilation cache "
                        "(default: on, in $JAXDEM_CACHE_DIR/xla or ~/.cache/jaxdem/xla)")


def _add_sweep(sub) -> None:
    """The ``sweep`` subcommand and its options."""
    sw = sub.add_parser("sweep", help="run many variants of a scene as one batched, sharded program")
    sw.add_argument("scene", nargs="?", help="omit with --resume to use the scene stored in the file")
    sw.add_argument("--param", action="append", metavar="KEY=V1,V2,...",
                    help="a swept parameter and its values, e.g. hammer.velocity=2,4,6,8 "
                         "(repeatable: the sweep is the Cartesian product)")
    sw.add_argument("--out", help="HDF5 sweep file (default: <scene name>-sweep.h5)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a scene value for every member, e.g. run.t_end=0.01 (repeatable)")
    sw.add_argument("--precision", choices=("float32", "float64"))
    sw.add_argument("--threads", type=int, metavar="N", help=THREADS_HELP)
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    sw.add_argument("--resume", metavar="FILE.h5",
                    help="continue an interrupted sweep from its last checkpoint (appends to FILE.h5)")
    sw.add_argument("--max-chunks", type=int, metavar="N",
                    help="stop after N chunks, leaving a file to --resume")
    sw.add_argument("--no-compilation-cache", action="store_true",
                    help="no persistent compilation cache (as for run)")


def _add_bench(sub) -> None:
    """The ``bench`` subcommand and its options."""
    bn = sub.add_parser("bench", help="the performance suite (docs/performance.md)")
    bn.add_argument("--n", help="comma-separated particle counts (default 1e3,1e4,1e5; quick: 1e3,1e4)")
    bn.add_argument("--precision", choices=("float32", "float64", "both"), default="both")
    bn.add_argument("--suite", help="comma-separated: granular,bonded,cutting,beam,runs,granular-extras "
                    "(runs: each built-in scene end to end, cold and warm caches; granular-extras: the "
                    "granular bed with history, rotations and rolling; default: all but granular-extras; "
                    "quick: granular,bonded); none: only the peer run of --peer")
    bn.add_argument("--quick", action="store_true", help="fewer steps and cases (about a minute)")
    bn.add_argument("--repeats", type=int, default=5,
                    help="timed runs of the same block per case (the best is kept)")
    bn.add_argument("--peer", choices=("lammps",),
                    help="also run the peer cases (settled bed, squeezed bonded block) in jaxdem and LAMMPS "
                         "on one core each, at every --n")
    bn.add_argument("--peer-cores", type=int, default=None, metavar="C",
                    help="with --peer: give each code C CPUs (LAMMPS C MPI ranks, jaxdem C kernel threads; "
                         "default 1)")
    bn.add_argument("--no-terms", action="store_true", help="skip the unused-terms cases of the beam scene")
    bn.add_argument("--kernels", choices=("auto", "jax", "both"), default="auto",
                    help="the fused CPU pair kernels where they apply (auto), pure JAX, or both "
                         "side by side")
    bn.add_argument("--cores", metavar="C1,C2,...",
                    help="thread scaling instead of the suite: each case held to each of these CPU "
                         "counts (default suites granular,bonded, N 1e4,1e5; docs/performance.md, Threads)")
    bn.add_argument("--rounds", type=int, default=None,
                    help="with --cores: fresh processes per case and CPU count (the best is kept; default 3)")
    bn.add_argument("--out", default="bench.json", help="JSON results (default bench.json)")
    bn.add_argument("--markdown", help="write the table into this markdown file (e.g. docs/performance.md)")


def _add_results(sub) -> None:
    """The ``scenes``, ``info`` and ``plot`` subcommands and their options."""
    sub.add_parser("scenes", help="list the built-in scenes")
    i = sub.add_parser("info", help="summarise a result file (a run or a sweep, .h5) or a "
                       "calibration file (.toml of jaxdem calibrate)")
    i.add_argument("result")
    pl = sub.add_parser("plot", help="standard figures of a result file, or an animation")
    pl.add_argument("result")
    pl.add_argument("--field",
                    help="colour of the particles: displacement_x|y|z (default displacement_x), "
                         "displacement, speed, broken_bonds, stress_xx|yy|zz, pressure")
    pl.add_argument("--animate", action="store_true", help="write an MP4 (ffmpeg) or a GIF")
    pl.add_argument("--out", help="with --animate: the animation file (default: beside the result)")
    pl.add_argument("--out-dir", help="folder of the figures, not with --animate (default: beside the result)")


def _add_calibrate(sub) -> None:
    """The ``calibrate`` subcommand and its options."""
    c = sub.add_parser("calibrate", help="fit a, the bond-area exponent and f_t to E, nu, f_t")
    c.add_argument("--lattice", choices=("cubic", "fcc", "random"), default="cubic")
    c.add_argument("--r-infl", type=float, default=4.0, help="influence radius in units of R")
    c.add_argument("--young", type=float, required=True, help="target E [Pa]")
    c.add_argument("--poisson", type=float, help="target nu (default: keep area_exponent = 0)")
    c.add_argument("--tensile-strength", type=float, help="target f_t [Pa]")
    c.add_argument("--density", type=float, help="density to write to the material [kg/m3]")
    c.add_argument("--name", default="material", help="material name in the output")
    c.add_argument("--size", type=int, default=8, help="specimen edge in particles (virtual tests)")
    c.add_argument("--fit", choices=("area_factor", "bar_modulus"), default="area_factor")
    c.add_argument("--multibody", action="store_true",
                   help="fit the non-central multibody term (reaches nu below the central-bond value)")
    c.add_argument("--out", default="params.toml")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    c.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="jaxdem", description="Differentiable particle simulator "
                                "(Brighenti, Carpinteri & Corbari 2015) in JAX.")
    from . import __version__
    p.add_argument("--version", action="version", version=f"jaxdem {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    for add in (_add_run, _add_sweep, _add_bench, _add_results, _add_calibrate):
        add(sub)
    args = p.parse_args(argv)
    try:
        if args.cmd == "run":
            return _run(args)
        if args.cmd == "calibrate":
            return _calibrate(args)
        if args.cmd == "info":
            return _info(args)
        if args.cmd == "bench":
            return _bench(args)
        if args.cmd == "sweep":
            return _sweep(args)
        if args.cmd == "plot":
            return _plot(args)
        if args.cmd == "scenes":
            from .config import builtin_scenes
            print("\n".join(builtin_scenes()))
            return 0
    except SceneError as e:
        print(f"jaxdem: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:   # before or after a run (importing, building, plotting)
        print("jaxdem: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
