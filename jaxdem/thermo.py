"""The thermo line: run statistics every ``run.log_interval`` steps on the terminal, as
LAMMPS's thermo output gives them.

One line per frame at or after each multiple of the interval (at frame resolution:
the frames are what a run observes): step, time, kinetic energy, the energy-balance
error as a fraction of the run's energy scale (:mod:`jaxdem.health`; "-" with
``run.health = "off"``), unbonded contacts touching, broken bonds and the chunk's
step rate. The file holds the rows printed, as numbers, under ``/thermo`` (one
dataset per column of :data:`COLUMNS`; "-" is NaN), and the same quantities per frame
(``/frames/contacts``, ``/frames/bond_intact``, ``/energy``)."""
from __future__ import annotations

import sys

import numpy as np

HEADER = (f"{'step':>10} {'time [s]':>12} {'kinetic [J]':>12} {'energy err':>10} "
          f"{'contacts':>9} {'broken':>8} {'p-steps/s':>10}")


# the columns of a row (the file's /thermo datasets) and their dtypes
COLUMNS = (("step", np.int64), ("time", np.float64), ("kinetic", np.float64),
           ("energy_error", np.float64), ("contacts", np.int64), ("broken_bonds", np.int64),
           ("step_rate", np.float64))


def no_rows() -> dict:
    return {k: np.zeros(0, t) for k, t in COLUMNS}


class Thermo:
    """Prints the thermo lines of a run (``every`` steps; 0: none) and keeps their
    rows: ``pending`` (not yet in the file, :meth:`take`) and ``count`` (all so far)."""

    def __init__(self, every: int, dt: float, write=None):
        self.every, self.dt = int(every), dt
        self.next = 0
        self.header = False
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.pending, self.count = [], 0

    def resume(self, rows: dict) -> None:
        """Go on after the rows a resumed file keeps: the next line is the first due
        after the last of them, as in the uninterrupted run."""
        self.count = len(rows["step"])
        if self.count:
            self.next = (int(rows["step"][-1]) // self.every + 1) * self.every

    def take(self) -> dict | None:
        """The rows not yet written (column -> array), or None."""
        if not self.pending:
            return None
        rows = {k: np.asarray([r[j] for r in self.pending], t) for j, (k, t) in enumerate(COLUMNS)}
        self.pending = []
        return rows

    def log(self, frames: dict, energy_error=None, rate: float | None = None) -> int:
        """The lines of a chunk's frames that are due; returns how many were written."""
        if self.every <= 0:
            return 0
        t = np.asarray(frames["time"], np.float64).reshape(-1)
        steps = np.rint(t / self.dt).astype(np.int64)
        written = 0
        for k, s in enumerate(steps):
            if s < self.next:
                continue
            if not self.header:
                self.write(HEADER)
                self.header = True
            err = "-" if energy_error is None or k >= len(energy_error) else f"{float(energy_error[k]):.3g}"
            contacts = int(np.asarray(frames["contacts"])[k]) if "contacts" in frames else 0
            broken = int(np.sum(~np.asarray(frames["bond_intact"])[k])) if "bond_intact" in frames else 0
            r = "-" if not rate else f"{rate:.3g}"
            kinetic = float(np.asarray(frames['kinetic'])[k])
            self.write(f"{int(s):>10} {t[k]:>12.6g} {kinetic:>12.5g} "
                       f"{err:>10} {contacts:>9} {broken:>8} {r:>10}")
            self.pending.append((int(s), float(t[k]), kinetic, np.nan if err == "-" else float(energy_error[k]),
                                 contacts, broken, float(rate) if rate else np.nan))
            self.next = (int(s) // self.every + 1) * self.every
            written += 1
        self.count += written
        return written
