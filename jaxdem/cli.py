"""The ``jaxdem`` command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import SceneError


def _run(args) -> int:
    from .config import load_scene
    from .io import total_energy
    from .runner import SimulationError, simulate

    scene = load_scene(args.scene, args.set or [])
    out = Path(args.out) if args.out else Path(f"{scene.name}.h5")
    print(f"jaxdem: scene {scene.name!r} -> {out}", file=sys.stderr)
    try:
        res = simulate(scene, out, precision=args.precision, progress=not args.quiet)
    except SimulationError as e:
        print(f"jaxdem: run stopped: {e}", file=sys.stderr)
        return 3
    m = res.model
    e = res.energy
    broken = int(m.n_bonds - res.frames["bond_intact"][-1].sum()) if m.n_bonds else 0
    print(f"particles {m.n}, bonds {m.n_bonds} ({broken} broken), steps {res.n_steps}, "
          f"dt {m.dt:.3g} s (limit {m.dt_info['limit']:.3g} s), frames {len(e['time'])}, "
          f"wall time {res.wall_time:.1f} s")
    total = total_energy(e)
    print(f"energy balance: initial {total[0]:.6g} J, final {total[-1]:.6g} J "
          f"(dissipated {e['dissipated'][-1]:.4g} J, fracture {e['fracture'][-1]:.4g} J)")
    for name, r in res.reactions.items():
        if len(r["force"]):
            mag = (r["force"] ** 2).sum(-1) ** 0.5
            print(f"boundary {name}: peak reaction {mag.max():.4g} N")
    print(f"wrote {out}")
    return 0


def _calibrate(args) -> int:
    import jax

    from .calibration import calibrate, write_toml

    with jax.enable_x64(True):
        rec = calibrate(args.lattice, args.r_infl, args.young, args.poisson, args.tensile_strength,
                        name=args.name, density=args.density, n=args.size, fit=args.fit)
    m, c = rec["material"], rec["calibration"]
    print(f"{args.name}: {args.lattice}, r_infl = {args.r_infl:g} R: a = {m['area_factor']:.6g}, "
          f"area_exponent = {m['area_exponent']:.6g}, E' = {m['bar_modulus']:.6g} Pa "
          f"({c['elastic_fit']['iterations']} iterations)")
    print(f"periodic: E = {c['periodic']['young']:.6g} Pa, nu = {c['periodic']['poisson']:.5f}, "
          f"Zener = {c['periodic']['zener']:.4f}; reachable nu {c['reachable_poisson'][0]:.4f}"
          f"..{c['reachable_poisson'][1]:.4f}")
    sp = c["specimen"]
    line = f"specimen ({sp['particles']} particles): E = {sp['young']:.6g} Pa, nu = {sp['poisson']:.5f}"
    if "tensile_strength" in sp:
        line += f", f_t = {sp['tensile_strength']:.6g} Pa (bond tensile_strength {m['tensile_strength']:.6g} Pa)"
    print(line)
    write_toml([rec], args.out)
    print(f"wrote {args.out}")
    return 0


def _info(args) -> int:
    from .results import load, summary

    print(summary(load(args.result)))
    return 0


def _plot(args) -> int:
    from .plot import animate, standard_figures
    from .results import load

    res = load(args.result)
    out_dir = Path(args.out_dir) if args.out_dir else res["path"].parent
    if args.animate:
        print(f"wrote {animate(res, args.out, field=args.field)}")
    else:
        for p in standard_figures(res, out_dir, field=args.field):
            print(f"wrote {p}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="jaxdem", description="Differentiable particle simulator "
                                "(Brighenti, Carpinteri & Corbari 2015) in JAX.")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scene (a .toml file or a built-in scene name)")
    r.add_argument("scene")
    r.add_argument("--out", help="HDF5 result file (default: <scene name>.h5)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene value, e.g. run.t_end=0.1 (repeatable)")
    r.add_argument("--precision", choices=("float32", "float64"))
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    sub.add_parser("scenes", help="list the built-in scenes")
    i = sub.add_parser("info", help="summarise a result file")
    i.add_argument("result")
    pl = sub.add_parser("plot", help="standard figures of a result file, or an animation")
    pl.add_argument("result")
    pl.add_argument("--field", default="displacement_x",
                    help="colour of the particles: displacement_x|y|z, displacement, speed, "
                         "broken_bonds, stress_xx|yy|zz, pressure")
    pl.add_argument("--animate", action="store_true", help="write an MP4 (ffmpeg) or a GIF")
    pl.add_argument("--out", help="animation file (default: beside the result)")
    pl.add_argument("--out-dir", help="folder of the figures (default: beside the result)")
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
    c.add_argument("--out", default="params.toml")
    args = p.parse_args(argv)
    try:
        if args.cmd == "run":
            return _run(args)
        if args.cmd == "calibrate":
            return _calibrate(args)
        if args.cmd == "info":
            return _info(args)
        if args.cmd == "plot":
            return _plot(args)
        if args.cmd == "scenes":
            from .config import builtin_scenes
            print("\n".join(builtin_scenes()))
            return 0
    except SceneError as e:
        print(f"jaxdem: error: {e}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":
    sys.exit(main())
