"""Run health: what a physicist checks while a run goes on (docs/reliability.md, "Run
health"). A run that blows up without going non-finite (a load the barrier cannot
hold, a forced time step above the stability limit) drives particles through walls
and creates energy; these checks catch it from the frames a chunk already returns:

* **energy balance**: the balance of :func:`jaxdem.io.total_energy` (leapfrog kinetic
  + elastic + gravity + dissipated + fracture - boundary work - external work), which
  the step books to stay constant, must not move from its first frame by more than
  ``run.energy_tolerance`` x the energy scale: the largest magnitude any term of the
  balance has reached so far (gravity: its change), plus the rounding of the terms in
  the working precision. An explosion creates energy that no term books, so its error
  is of the order of the scale itself; the shipped scenes stay below 1e-3.
* **containment**: the barrier of a boundary diverges where a centre is R (1 - alpha)
  from it (:mod:`jaxdem.boundaries`; the start of a run is refused on that
  criterion, :func:`jaxdem.checks.check_geometry`) and continues as a constant force
  F_m (its linear tail) from there to the wall itself; the impact and load checks of
  :mod:`jaxdem.extremes` admit whatever that tail stops before the centre reaches the
  wall, so a fast impact may pass R (1 - alpha) a little and come back. A centre
  closer than half of R (1 - alpha) has used more than half of that reach and has
  gone through the boundary (``PENETRATED``). A centre outside the scene's extent has
  left the scene: the extent is the bounding box of the initial particles and of the
  box boundaries along their paths, enlarged on every side by its largest edge plus
  twice the distance a free particle can travel in t_end under the scene's drives
  (its initial speed, gravity, the largest load acceleration, the fastest boundary).
* **overlaps**: the same for pairs: a contact or an intact bond closer than half the
  barrier's minimum distance r0 = r_ref - 2 alpha rbar (the minimum of r / r0 is
  reduced inside the compiled chunk at every frame,
  :meth:`jaxdem.model.Model.health_probe`).

``run.health`` says what a violation does: "stop" raises
:class:`jaxdem.runner.HealthError` (a :class:`jaxdem.runner.SimulationError`; the frames before the first bad one are
kept), "warn" issues a :class:`HealthWarning` once per kind of check, "off" checks
nothing. :class:`HealthMonitor` holds the references and the verdict; its interface
to a chunk loop is :meth:`HealthMonitor.check` on each chunk's host frames.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from .io import total_energy

#: the terms of the energy balance (jaxdem.io.total_energy)
BALANCE_TERMS = ("kinetic_leapfrog", "elastic", "gravity", "dissipated", "fracture",
                 "boundary_work", "external_work")
ROUNDING_FACTOR = 100.0   # the balance's rounding: this x eps x the sum of |terms|
PENETRATED = 0.5          # a centre distance below this x the barrier's minimum: through it


class HealthWarning(UserWarning):
    """A health check failed in a run with ``run.health = "warn"``."""


@dataclass
class Violation:
    """The first failed check of a chunk: its kind ("energy", "boundary", "extent",
    "overlap"), the frame index in the chunk, step, time [s], the particle (global
    index) and its body, or the boundary, the quantity, its value and its limit."""

    kind: str
    frame: int
    step: int
    time: float
    quantity: str
    value: float
    limit: float
    message: str
    particle: int | None = None
    body: str | None = None
    boundary: str | None = None


def _box_distance(x, center, half):
    """Signed distance of centres x (..., 3) from a box surface (negative inside)."""
    d = x - center
    q = np.abs(d) - half
    out = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return np.where(np.any(q > 0, axis=-1), out, np.max(q, axis=-1))


def _table_shift(table, t) -> np.ndarray:
    """The displacement [len(t), 3] of a motion table at times ``t`` (the step's law,
    :func:`jaxdem.motion.table_motion`, evaluated on the host)."""
    from .motion import displacements, pad_tables
    times, vel = pad_tables([table])
    return np.asarray(displacements(times[0], vel[0], np.asarray(t, np.float64)), np.float64)


def _vec(a) -> str:
    return "[" + ", ".join(f"{c:.4g}" for c in a) + "]"


@dataclass
class HealthMonitor:
    """The checks of one run. Build with :meth:`of_model` (the runner) or
    :meth:`of_result` (``jaxdem info``); feed it each chunk's frames with
    :meth:`check`. ``walls``: per boundary (name, kind, origin [3], shape [3],
    velocity [3], motion [2]). ``alpha``: each particle's penetration fraction."""

    mode: str
    tolerance: float
    eps: float
    dt: float
    radius: np.ndarray
    alpha: np.ndarray
    body: np.ndarray
    body_names: list
    walls: list
    lo: np.ndarray
    hi: np.ndarray
    source_index: np.ndarray | None = None
    e0: dict | None = None
    scale: float = 0.0
    worst: dict = field(default_factory=dict)     # kind -> the worst value seen / its limit (> 1 fails)
    first: Violation | None = None               # the first violation of the run
    warned: set = field(default_factory=set)
    checked_frames: int = 0
    energy_error: np.ndarray | None = None       # per frame of the last check: error / scale

    # ------------------------------------------------------------------ set-up
    @classmethod
    def of_model(cls, model, params) -> "HealthMonitor":
        p = {k: np.asarray(getattr(params, k), np.float64) for k in
             ("wall_origin", "wall_shape", "wall_velocity", "wall_motion", "gravity", "load_force",
              "penetration_fraction", "density")}
        mass = p["density"][model.a["material"]] * np.asarray(model.a["volume"], np.float64)
        return cls._make(model.scene, model.dt, model.precision, model.a, mass, p)

    @classmethod
    def of_result(cls, res: dict) -> "HealthMonitor":
        """The monitor of a loaded result (:func:`jaxdem.results.load`): the scene stored
        in it, its particles and the run's dt."""
        from .config import scene_from_dict
        scene = scene_from_dict(res["scene"])
        B = scene.boundaries
        mats = scene.materials
        p = {"wall_origin": np.array([b.point if b.kind == "plane" else b.center for b in B],
                                     np.float64).reshape(-1, 3),
             "wall_shape": np.array([b.normal if b.kind == "plane" else b.half_size for b in B],
                                    np.float64).reshape(-1, 3),
             "wall_velocity": np.array([b.velocity for b in B], np.float64).reshape(-1, 3),
             "wall_motion": np.array([[b.motion_start, math.inf if b.motion_end is None else b.motion_end]
                                      for b in B], np.float64).reshape(-1, 2),
             "gravity": np.asarray(scene.run.gravity, np.float64),
             "load_force": np.array([ld.force for ld in scene.loads], np.float64).reshape(-1, 3),
             "penetration_fraction": np.array([m.penetration_fraction for m in mats], np.float64)}
        part = res["particles"]
        a = {"material": part["material"], "radius": part["radius"], "body": part["body"],
             "position": part["initial_position"], "source_index": part.get("source_index"),
             "velocity": np.array([scene.bodies[int(b)].velocity for b in part["body"]], np.float64),
             "load_body": np.array([[b.name for b in scene.bodies].index(ld.body) for ld in scene.loads], int)}
        return cls._make(scene, float(res["attrs"]["dt"]), str(res["attrs"]["precision"]), a,
                         np.asarray(part["mass"], np.float64), p)

    @classmethod
    def _make(cls, scene, dt, precision, a, mass, p) -> "HealthMonitor":
        run = scene.run
        R = np.asarray(a["radius"], np.float64)
        x = np.asarray(a["position"], np.float64)
        walls = []
        lo, hi = x.min(0) - R.max(), x.max(0) + R.max()
        t_end = float(run.t_end)
        wall_speed = 0.0
        for k, b in enumerate(scene.boundaries):
            w = {"name": b.name, "kind": b.kind, "origin": p["wall_origin"][k], "shape": p["wall_shape"][k],
                 "velocity": p["wall_velocity"][k], "motion": p["wall_motion"][k]}
            if b.kind == "plane":
                w["shape"] = w["shape"] / np.linalg.norm(w["shape"])
            walls.append(w)
            if getattr(b, "motion", None) is not None:   # a motion table (jaxdem.motion)
                tab = np.asarray(b.motion, np.float64).reshape(-1, 4)
                w["table"] = tab
                knots = np.concatenate([[0.0, t_end], tab[:, 0]])
                travels = list(_table_shift(tab, np.clip(knots, 0.0, t_end)))
                wall_speed = max(wall_speed, float(np.linalg.norm(tab[:, 1:], axis=1).max()))
            else:
                t0, t1 = w["motion"]
                travels = [w["velocity"] * max(0.0, min(t_end, t1) - t0)]
                wall_speed = max(wall_speed, float(np.linalg.norm(w["velocity"])))
            if b.kind == "box":
                for c in [w["origin"]] + [w["origin"] + d for d in travels]:
                    lo, hi = np.minimum(lo, c - w["shape"]), np.maximum(hi, c + w["shape"])
        for g in getattr(scene, "groups", []):   # driven groups move as fast as their tables
            if g.constrained:
                v = np.nan_to_num(g.table()[:, 1:], nan=0.0)
                wall_speed = max(wall_speed, float(np.linalg.norm(v, axis=1).max()))
        body = np.asarray(a["body"])
        acc = float(np.linalg.norm(p["gravity"]))
        for k, bi in enumerate(np.asarray(a.get("load_body", np.zeros(0, int)), int)):
            M = float(mass[body == bi].sum())
            acc += float(np.linalg.norm(p["load_force"][k])) / M   # summed: conservative
        loaded = [g for g in getattr(scene, "groups", []) if g.force is not None]
        if loaded:   # a group's force on its particles (their smallest mass: conservative)
            from .build import groups as group_arrays
            members = group_arrays(scene, {"radius": R})["group_members"]
            for g, idx in zip(scene.groups, members):
                if g.force is not None:
                    acc += float(np.linalg.norm(g.force)) / (len(idx) * float(mass[idx].min()))
        v0 = float(np.linalg.norm(np.asarray(a["velocity"], np.float64), axis=1).max()) if len(R) else 0.0
        reach = (v0 + wall_speed) * t_end + 0.5 * acc * t_end ** 2
        margin = float(np.max(hi - lo)) + 2.0 * reach
        eps = float(np.finfo(np.float32 if precision == "float32" else np.float64).eps)
        return cls(mode=run.health, tolerance=float(run.energy_tolerance), eps=eps, dt=float(dt),
                   radius=R, alpha=p["penetration_fraction"][np.asarray(a["material"])], body=body,
                   body_names=[b.name for b in scene.bodies], walls=walls, lo=lo - margin,
                   hi=hi + margin,
                   source_index=None if a.get("source_index") is None else np.asarray(a["source_index"]))

    # ------------------------------------------------------------------ checks
    def _who(self, i: int) -> str:
        b = int(self.body[i])
        local = i if self.source_index is None else int(self.source_index[i])
        return f"particle {i} (particle {local} of body {self.body_names[b]!r})"

    def _note(self, kind: str, ratio: float) -> None:
        if np.isfinite(ratio):
            self.worst[kind] = max(self.worst.get(kind, -math.inf), float(ratio))

    def _energy(self, fr: dict, n: int) -> Violation | None:
        if not all(k in fr for k in BALANCE_TERMS):
            return None
        e = {k: np.asarray(fr[k], np.float64) for k in BALANCE_TERMS}
        if self.e0 is None:
            self.e0 = {k: float(v[0]) for k, v in e.items()}
            self.scale = 0.0
        tot = total_energy(e)
        tot0 = total_energy(self.e0)
        mag = {k: np.abs(v - self.e0[k]) if k == "gravity" else np.abs(v) for k, v in e.items()}
        scale = np.maximum.accumulate(np.maximum(np.max(np.stack(list(mag.values())), axis=0), self.scale))
        scale = np.maximum(scale, abs(self.e0["kinetic_leapfrog"]) + abs(self.e0["elastic"]))
        rounding = ROUNDING_FACTOR * self.eps * (sum(np.abs(v) for v in e.values()) + abs(tot0))
        err = np.abs(tot - tot0)
        ratio = np.where(scale > 0, np.maximum(err - rounding, 0.0) / np.where(scale > 0, scale, 1.0), 0.0)
        self.energy_error = ratio   # per frame of the last check (jaxdem.thermo prints it)
        self.scale = float(scale[-1])
        self._note("energy", float(ratio.max()) / self.tolerance)
        bad = np.flatnonzero(ratio > self.tolerance)
        if not len(bad):
            return None
        k = int(bad[0])
        t = float(np.asarray(fr["time"])[k])
        change = {name: float(e[name][k] - self.e0[name]) for name in BALANCE_TERMS}
        top = sorted(change, key=lambda q: -abs(change[q]))[:3]
        extra = ""
        if "velocity" in fr:
            sp = np.linalg.norm(np.asarray(fr["velocity"][k], np.float64), axis=-1)
            i = int(np.argmax(sp))
            extra = f"; fastest {self._who(i)} at {sp[i]:.4g} m/s"
        return Violation(
            "energy", k, int(round(t / self.dt)), t, "energy balance error", float(ratio[k]), self.tolerance,
            f"energy balance error {ratio[k]:.3g} of the energy scale {scale[k]:.4g} J (tolerance "
            f"run.energy_tolerance = {self.tolerance:g}): the balance moved by {tot[k] - tot0:.4g} J "
            f"(" + ", ".join(f"{q} {change[q]:+.4g} J" for q in top) + ")" + extra)

    def _boundaries(self, fr: dict, n: int) -> Violation | None:
        if not self.walls or "position" not in fr:
            return None
        x = np.asarray(fr["position"])   # the working precision: its rounding is far below R
        t = np.asarray(fr["time"], np.float64)
        h0 = self.radius * (1.0 - self.alpha)
        best = None   # (frame, wall, particle, h)
        worst = -math.inf
        for w in self.walls:
            if "table" in w:
                shift = _table_shift(w["table"], t)
            else:
                t0, t1 = w["motion"]
                shift = w["velocity"][None, :] * (np.clip(t, t0, t1) - t0)[:, None]
            rel = x - (w["origin"][None, :] + shift)[:, None, :]
            h = rel @ w["shape"] if w["kind"] == "plane" else _box_distance(rel, 0.0, w["shape"])
            depth = 1.0 - h / h0[None, :]   # 0 at the barrier's minimum distance, 1 at the wall
            worst = max(worst, float(depth.max()))
            rows = np.flatnonzero((depth > 1.0 - PENETRATED).any(axis=1))
            if len(rows) and (best is None or rows[0] < best[0]):
                f = int(rows[0])
                i = int(np.argmax(depth[f]))   # the deepest particle of the first bad frame
                best = (f, w, i, float(h[f, i]))
        self._note("boundary", worst / (1.0 - PENETRATED))
        if best is None:
            return None
        f, w, i, h = best
        side = "on the wrong side of" if w["kind"] == "plane" and h < 0 else \
            "inside" if w["kind"] == "box" and h < 0 else "through the barrier of"
        return Violation(
            "boundary", f, int(round(t[f] / self.dt)), float(t[f]), "distance from the boundary", h,
            float(PENETRATED * h0[i]),
            f"{self._who(i)} is {side} boundary {w['name']!r}: its centre at {_vec(x[f, i])} m is "
            f"{h:.4g} m from it, less than {PENETRATED:g} x the barrier's minimum distance "
            f"R (1 - alpha) = {h0[i]:.4g} m", particle=i, body=self.body_names[int(self.body[i])],
            boundary=w["name"])

    def _extent(self, fr: dict, n: int) -> Violation | None:
        if "position" not in fr:
            return None
        x = np.asarray(fr["position"])
        out = np.maximum(self.lo - x, x - self.hi).max(-1)   # > 0 outside
        size = float(np.max(self.hi - self.lo))
        self._note("extent", float(out.max()) / size + 1.0)
        bad = np.argwhere(out > 0)
        if not len(bad):
            return None
        f, i = (int(c) for c in bad[0])
        t = float(np.asarray(fr["time"])[f])
        return Violation(
            "extent", f, int(round(t / self.dt)), t, "position", float(out[f, i]), 0.0,
            f"{self._who(i)} left the scene's extent {_vec(self.lo)} .. {_vec(self.hi)} m: its centre is "
            f"at {_vec(x[f, i])} m, {out[f, i]:.4g} m outside", particle=i,
            body=self.body_names[int(self.body[i])])

    def _overlap(self, fr: dict, n: int) -> Violation | None:
        if "closest" not in fr:
            return None
        q = np.asarray(fr["closest"], np.float64).reshape(-1)
        fin = q[np.isfinite(q)]
        if len(fin):
            self._note("overlap", (1.0 - float(fin.min())) / (1.0 - PENETRATED))
        bad = np.flatnonzero(q < PENETRATED)
        if not len(bad):
            return None
        f = int(bad[0])
        i, j = (int(c) for c in np.asarray(fr["closest_pair"])[f])
        t = float(np.asarray(fr["time"])[f])
        dist = ""
        if "position" in fr:
            x = np.asarray(fr["position"][f], np.float64)
            dist = f" are {np.linalg.norm(x[i] - x[j]):.4g} m apart,"
        return Violation(
            "overlap", f, int(round(t / self.dt)), t, "r / r0", float(q[f]), PENETRATED,
            f"{self._who(i)} and {self._who(j)}{dist} closer than {PENETRATED:g} x the barrier's "
            f"minimum distance r0 (r / r0 = {q[f]:.3g})",
            particle=i, body=self.body_names[int(self.body[i])])

    def check(self, frames: dict, *, record_only: bool = False) -> Violation | None:
        """Check a chunk's frames (host arrays with a leading frame axis, as
        :meth:`jaxdem.model.Model.chunk` returns them, positions finite) and return the
        earliest violation (None: healthy, or ``run.health = "off"``). The first of the
        run is kept in :attr:`first`; with "warn" a :class:`HealthWarning` is issued once
        per kind. ``record_only``: update the references and the verdict only (the
        frames of a resumed run)."""
        if self.mode == "off":
            return None
        n = len(np.asarray(frames["time"]).reshape(-1))
        if n == 0:
            return None
        found = [v for v in (self._boundaries(frames, n), self._overlap(frames, n),
                             self._extent(frames, n), self._energy(frames, n)) if v is not None]
        self.checked_frames += n
        if not found:
            return None
        v = min(found, key=lambda v: v.frame)
        if self.first is None:
            self.first = v
        if self.mode == "warn" and not record_only:
            for w in found:
                if w.kind not in self.warned:
                    self.warned.add(w.kind)
                    warnings.warn(f"run health: {describe(w)}", HealthWarning, stacklevel=3)
        return v

    # ------------------------------------------------------------------ verdict
    def verdict(self, stopped: bool = False) -> str:
        if self.mode == "off":
            return "off"
        if self.first is None:
            return "ok"
        return "stopped" if stopped else "warned"

    def attrs(self, stopped: bool = False) -> dict:
        """The verdict as result-file attributes: ``health`` ("ok", "warned", "stopped",
        "off"), the first violation (``health_kind``, ``health_step``, ``health_time``,
        ``health_message``) and ``health_worst_<kind>``, the worst value of each check
        over the frames checked as a fraction of its limit (> 1 fails): the energy
        error / tolerance, a centre's approach to a boundary (1 - h / (R (1 - alpha)))
        / (1 - PENETRATED), the farthest position / extent size + 1, the closest pair
        (1 - r / r0) / (1 - PENETRATED)."""
        out = {"health": self.verdict(stopped), "health_mode": self.mode,
               "health_energy_tolerance": self.tolerance, "health_frames_checked": self.checked_frames}
        for k, v in self.worst.items():
            out[f"health_worst_{k}"] = v
        if self.first is not None:
            v = self.first
            out.update(health_kind=v.kind, health_step=v.step, health_time=v.time,
                       health_message=describe(v))
        return out


def describe(v: Violation) -> str:
    """One line: where and what."""
    return f"at step {v.step} (t = {v.time:.6g} s): {v.message}"


def verdict_line(a) -> str:
    """The verdict a run or sweep file stores (its root attributes ``a``), as one line;
    a sweep's names the first member that failed and how many did."""
    if "health" not in a:
        return "health: not recorded (a file written before run health checks)"
    line = f"health: {a['health']} (run.health = {a.get('health_mode', '?')!r})"
    if "health_message" in a:
        if "health_scenario" in a:
            line += (f"; scenario {int(a['health_scenario'])} failed first "
                     f"({int(a.get('health_scenarios_failed', 1))} of {int(a.get('n_scenarios', 0)) or '?'} failed)")
        line += f"; first violation {a['health_message']}"
    return line


def report(res: dict) -> list[str]:
    """``jaxdem info``'s health lines of a loaded result: the verdict stored when it was
    written, and the checks recomputed from its frames (energy balance, boundaries,
    extent; the overlaps need the contact list, which the file does not hold)."""
    lines = [verdict_line(res["attrs"])]
    fr = dict(res["frames"])
    fr.update(res["energy"])
    if not len(fr.get("time", [])):
        return lines
    try:
        mon = HealthMonitor.of_result(res)
    except Exception as e:  # noqa: BLE001 - a summary line, not a failure of info
        lines.append(f"health from the frames: not recomputed ({e})")
        return lines
    mon.mode = "stop"
    v = mon.check(fr, record_only=True)
    scale = f"{mon.scale:.4g} J"
    err = mon.worst.get("energy")
    head = (f"health from the frames ({len(fr['time'])} frames): "
            + ("all checks pass" if v is None else f"FAILS {describe(v)}"))
    lines.append(head)
    if err is not None:
        lines.append(f"  energy balance error {err * mon.tolerance:.3g} of the energy scale {scale} "
                     f"(tolerance {mon.tolerance:g})")
    return lines
