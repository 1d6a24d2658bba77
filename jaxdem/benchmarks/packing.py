"""Cost of the random insertion of ``lattice = "random"`` bodies
(:func:`jaxdem.packing.random_packing`): wall time and candidate centres per grain for
equal and polydisperse (radii +-20 %) grains filling a cube to a volume fraction, and
the largest fraction reached in a cube of 2,000 grains within the attempts.

    python -m jaxdem.benchmarks.packing [--out docs/bench-packing.json]

Times are of one host thread (NumPy and SciPy's cKDTree) on the machine it runs on;
docs/scene.md ("Random bodies") quotes them.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from .. import packing as P


def case(n: int, fraction: float, spread: float = 0.0, seed: int = 1) -> dict:
    r = 0.001
    r_lo, r_hi = r * (1 - spread), r * (1 + spread)
    L = (n * P.mean_sphere_volume(r_lo, r_hi) / fraction) ** (1 / 3)
    P._insert.cache_clear()
    t = time.perf_counter()
    try:
        _, rad, drawn = P._insert((0.0,) * 3, (L,) * 3, r_lo, r_hi, n, seed, P.ATTEMPTS_PER_GRAIN)
        ok, reached = True, float(np.sum(4 / 3 * np.pi * rad ** 3) / L ** 3)
    except P.PackingError as e:
        ok, reached, drawn = False, e.fraction, e.attempts
    return {"grains": n, "fraction": fraction, "radius_spread": spread, "placed": ok,
            "fraction_reached": round(reached, 4), "candidates_per_grain": round(drawn / n, 1),
            "seconds": round(time.perf_counter() - t, 3), "box_diameters": round(L / (2 * r), 1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="2,000 and 20,000 grains only")
    args = ap.parse_args(argv)
    rows = []
    ns = (2000, 20000) if args.quick else (2000, 20000, 100000)
    for n in ns:
        for spread in (0.0, 0.2):
            for phi in (0.1, 0.2, 0.25, 0.3):
                rows.append(case(n, phi, spread))
                print(json.dumps(rows[-1]), flush=True)
    for phi in (0.31, 0.32, 0.33):
        rows.append(case(2000, phi))
        print(json.dumps(rows[-1]), flush=True)
    res = {"machine": platform.processor() or platform.machine(), "rows": rows,
           "attempts_per_grain": P.ATTEMPTS_PER_GRAIN}
    if args.out:
        args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
