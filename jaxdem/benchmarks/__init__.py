"""Benchmark tooling, kept out of the core import path: ``import jaxdem`` loads none of
it. :mod:`jaxdem.benchmarks.suite` is the ``jaxdem bench`` suite (docs/performance.md);
:mod:`jaxdem.benchmarks.peer` writes and times the same granular and bonded systems in
LAMMPS (``jaxdem bench --peer lammps``)."""
