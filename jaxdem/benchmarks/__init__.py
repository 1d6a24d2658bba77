"""Benchmark tooling, kept out of the core import path: ``import jaxdem`` loads none of
it. :mod:`jaxdem.benchmarks.suite` is the ``jaxdem bench`` suite (docs/performance.md);
:mod:`jaxdem.benchmarks.peer` writes and times the same granular and bonded systems in
LAMMPS (``jaxdem bench --peer lammps``); :mod:`jaxdem.benchmarks.strain_drift` measures the
energy drift of a free bonded block at small strains in float32 and float64
(docs/speed-accuracy.md, "Small strains in float32")."""
