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
    args = p.parse_args(argv)
    try:
        if args.cmd == "run":
            return _run(args)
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
