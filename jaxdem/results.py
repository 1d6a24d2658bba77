"""Reading result files back: :func:`load` and the summary behind ``jaxdem info``."""
from __future__ import annotations

import time
import tomllib
from pathlib import Path

import h5py
import numpy as np

from .errors import SceneError
from .io import (ENERGY_KEYS, FORMAT_VERSION, H5_ERRORS, READABLE_FORMATS, lock_holder, oneline,
                 read_series, total_energy)

#: what every result (run or sweep) holds, besides jaxdem_version and format_version
REQUIRED = ("@scene", "@dt", "@dt_limit", "@precision", "@units", "particles/radius", "frames", "energy",
            "boundaries")


def open_result(path) -> h5py.File:
    """Open a jaxdem HDF5 result read-only, refusing files it does not understand."""
    path = Path(path)
    if not path.exists():
        raise SceneError("result", str(path), "an existing jaxdem .h5 result file")
    if path.is_dir():
        raise SceneError("result", str(path), "a jaxdem .h5 result file, not a folder")
    try:
        f = _open(path)
    except OSError as e:
        raise SceneError("result", str(path), f"an HDF5 file ({oneline(e)})") from None
    version = f.attrs.get("format_version")
    if "jaxdem_version" not in f.attrs or version is None:
        f.close()
        raise SceneError("result", str(path), "a file written by jaxdem (no jaxdem_version "
                         "or format_version attribute)")
    if isinstance(version, bytes):
        version = version.decode(errors="replace")
    if isinstance(version, (bool, np.bool_)) or not isinstance(version, (int, np.integer)):
        f.close()
        raise SceneError("result.format_version", version, "an integer format version")
    version = int(version)
    if version > FORMAT_VERSION:
        f.close()
        raise SceneError("result.format_version", version,
                         f"<= {FORMAT_VERSION}; the file was written by a newer jaxdem")
    if version not in READABLE_FORMATS:
        f.close()
        raise SceneError("result.format_version", version,
                         "one of " + ", ".join(map(str, READABLE_FORMATS)) + " (formats this jaxdem reads)")
    return f


def _open(path, tries: int = 10) -> h5py.File:
    """h5py.File(path, "r"); a file a run is writing (HDF5's lock refuses a reader) is
    opened without the lock, retried while a chunk's write leaves it unreadable."""
    try:
        return h5py.File(path, "r")
    except BlockingIOError:
        pass
    for k in range(tries):
        try:
            return h5py.File(path, "r", locking=False)
        except OSError:
            if k == tries - 1:
                raise
            time.sleep(0.2)


def load(path) -> dict:
    """The whole result as NumPy arrays: attrs, particles, bonds, frames, energy,
    boundaries (name -> {time, force}), groups (the constrained groups' support
    reactions, alike), thermo (the rows of the thermo lines, :mod:`jaxdem.thermo`). A file a run is writing (it holds the file's
    lock, :func:`jaxdem.io.lock_holder`) is read as of its last checkpoint, a
    consistent snapshot: the frames and reactions written before it (``live`` True)."""
    live = lock_holder(path) is not None
    with open_result(path) as f:
        try:
            missing = [k for k in REQUIRED if (k[1:] not in f.attrs if k[0] == "@" else k not in f)]
        except H5_ERRORS as e:
            raise SceneError("result", str(path), f"a result HDF5 can read ({oneline(e)})") from None
        if missing:
            raise SceneError("result", str(path), "a complete jaxdem result: it has no "
                             + ", ".join(f"attribute {k[1:]!r}" if k[0] == "@" else f"/{k}" for k in missing))
        try:
            out = {"attrs": dict(f.attrs), "path": Path(path), "live": live}
            for g in ("particles", "bonds"):
                out[g] = {k: f[g][k][()] for k in f[g]} if g in f else {}
            out.update(read_series(f, live))
            if "parameters" in f:   # a sweep file (jaxdem.sweep): the swept values [S] or [S, 3]
                g = f["parameters"]
                out["parameters"] = {str(n): g[str(n)][()] for n in g.attrs["names"]}
        except H5_ERRORS as e:
            raise SceneError("result", str(path), f"a result HDF5 can read ({oneline(e)})") from None
    try:
        out["scene"] = tomllib.loads(out["attrs"]["scene"])
    except (tomllib.TOMLDecodeError, TypeError) as e:
        raise SceneError("result.scene", str(path), f"the scene's TOML text ({oneline(e)})") from None
    return out


def describe(path) -> str:
    """What ``jaxdem info`` prints: the summary of a run or sweep file (.h5), or of
    a calibration file (the .toml that ``jaxdem calibrate`` writes)."""
    if Path(path).suffix == ".toml":
        return calibration_summary(path)
    return summary(load(path))


def _head(res: dict, what: str) -> list[str]:
    a = res["attrs"]
    n = len(res["particles"]["radius"])
    nb = len(res["bonds"].get("pairs", []))
    return [f"{res['path']}: {what}, jaxdem {a['jaxdem_version']}, "
            f"format {a['format_version']}, {a['precision']}, units {a['units']}",
            f"particles {n}, bonds {nb}, boundaries {len(res['boundaries'])}",
            f"dt {a['dt']:.4g} s (stability limit {a['dt_limit']:.4g} s, {a.get('dt_limited_by', '?')})"]


def _frames_line(res: dict) -> list[str]:
    a, t = res["attrs"], res["frames"].get("time", np.zeros(0))
    if not len(t):
        return []
    steps = int(round(t[-1] / a["dt"]))
    lines = [f"frames {len(t)}, t = {t[0]:.4g} .. {t[-1]:.4g} s ({steps} steps), "
             f"wall time {a.get('wall_time', float('nan')):.1f} s, reallocations {a.get('reallocations', 0)}"]
    if "time_total" in a:   # the phases of the run (of its last session when resumed)
        from .timing import line
        lines.append(line(a))
    return lines


def _state_line(res: dict, command: str) -> list[str]:
    """Whether the file is being written (read as of its last checkpoint) or was left
    incomplete (and how to continue it)."""
    holder = lock_holder(res["path"]) if res.get("live") else None
    if holder is not None:
        return [f"being written by process {holder['pid']} on {holder['host']}: "
                "the frames up to its last checkpoint"]
    if "complete" in res["attrs"] and not bool(res["attrs"]["complete"]):
        return [f"incomplete run (stopped or killed): continue it with `{command} --resume {res['path']}`"]
    return []


def summary(res: dict) -> str:
    """Text summary of a loaded result (``jaxdem info``); a sweep file gets one line
    per scenario."""
    if res["attrs"].get("kind") == "sweep":
        return _sweep_summary(res)
    fr, e = res["frames"], res["energy"]
    nb = len(res["bonds"].get("pairs", []))
    lines = _head(res, f"scene {res['scene'].get('name', '?')!r}") + _state_line(res, "jaxdem run")
    lines += _frames_line(res)
    if len(e.get("time", [])) and all(k in e for k in ENERGY_KEYS):
        tot = total_energy(e)
        scale = max(np.abs(tot).max(), 1e-300)
        lines.append(f"energy [J]: kinetic {e['kinetic'][-1]:.4g}, elastic {e['elastic'][-1]:.4g}, "
                     f"dissipated {e['dissipated'][-1]:.4g}, fracture {e['fracture'][-1]:.4g}, "
                     f"boundary work {e['boundary_work'][-1]:.4g}, external work {e['external_work'][-1]:.4g}")
        lines.append(f"energy balance: {tot[0]:.6g} -> {tot[-1]:.6g} J "
                     f"(drift {(tot[-1] - tot[0]) / scale:+.2e} of the largest total)")
    from .health import report
    lines += report(res)
    if nb and "bond_intact" in fr and len(fr["bond_intact"]):
        broken = int(nb - fr["bond_intact"][-1].sum())
        lines.append(f"broken bonds: {broken} of {nb} ({100 * broken / nb:.1f} %)")
    for kind, name, b in [("boundary", n, b) for n, b in res["boundaries"].items()] \
            + [("group", n, b) for n, b in res.get("groups", {}).items()]:
        if len(b.get("force", [])):
            mag = np.linalg.norm(b["force"], axis=1)
            k = int(np.argmax(mag))
            lines.append(f"{kind} {name}: peak reaction {mag[k]:.4g} N at t = {b['time'][k]:.4g} s "
                         f"(F = [{', '.join(f'{c:.4g}' for c in b['force'][k])}] N)")
    return "\n".join(lines)


def _value(v) -> str:
    return f"{v:g}" if np.ndim(v) == 0 else "[" + ", ".join(f"{x:g}" for x in v) + "]"


def _sweep_summary(res: dict) -> str:
    """A sweep file (jaxdem.sweep): the shared settings, the run-health verdict stored
    for the sweep, then per scenario its values, energy balance, broken bonds and peak
    reaction of every boundary."""
    a, fr, e = res["attrs"], res["frames"], res["energy"]
    params = res.get("parameters", {})
    S = int(a["n_scenarios"])
    nb = len(res["bonds"].get("pairs", []))
    lines = _head(res, f"sweep of scene {res['scene'].get('name', '?')!r} over "
                       f"{', '.join(params) or '?'} ({S} scenarios, {a.get('devices', '?')} device(s))")
    lines += _state_line(res, "jaxdem sweep") + _frames_line(res)
    from .health import verdict_line
    lines.append(verdict_line(a) + (" (stored; the checks are not recomputed for a sweep)"
                                    if "health" in a else ""))
    energy = len(e.get("time", [])) and all(k in e for k in ENERGY_KEYS)
    for k in range(S):
        parts = []
        if energy:
            tot = total_energy({key: e[key][k] for key in ENERGY_KEYS})
            scale = max(np.abs(tot).max(), 1e-300)
            parts.append(f"energy balance {tot[0]:.6g} -> {tot[-1]:.6g} J "
                         f"(drift {(tot[-1] - tot[0]) / scale:+.2e})")
        if nb and "bond_intact" in fr and fr["bond_intact"].shape[1]:
            parts.append(f"broken bonds {int(nb - fr['bond_intact'][k, -1].sum())} of {nb}")
        for name, b in res["boundaries"].items():
            F = b.get("force", np.zeros((S, 0, 3)))
            if F.shape[1]:
                mag = np.linalg.norm(F[k], axis=1)
                j = int(np.argmax(mag))
                parts.append(f"{name} peak reaction {mag[j]:.4g} N at t = {b['time'][j]:.4g} s")
        values = ", ".join(f"{n} = {_value(v[k])}" for n, v in params.items())
        lines.append(f"  [{k}] {values}: " + "; ".join(parts))
    return "\n".join(lines)


def calibration_summary(path) -> str:
    """Text summary of a calibration file written by ``jaxdem calibrate``
    (jaxdem.calibration.write_toml): per material its fitted parameters, the targets
    and what the periodic cell and the specimen achieve."""
    path = Path(path)
    if not path.is_file():
        raise SceneError("result", str(path), "an existing jaxdem .h5 result file or calibration .toml")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SceneError("result", str(path), f"valid TOML ({e})") from None
    cals = doc.get("calibration")
    if not isinstance(cals, dict) or not cals:
        raise SceneError("result", str(path), "a .h5 result or sweep file, or a calibration .toml "
                         "written by jaxdem calibrate (this TOML has no [calibration.<name>] table; "
                         "a scene is run with jaxdem run)")
    g = lambda d, *keys: next((d[k] for k in keys if isinstance(d, dict) and k in d), None)
    num = lambda v, f=".6g": format(v, f) if isinstance(v, (int, float)) else "?"
    lines = [f"{path}: calibration of {len(cals)} material(s): {', '.join(cals)}"]
    for name, c in cals.items():
        m = doc.get("materials", {}).get(name, {})
        fit = c.get("elastic_fit", {})
        lines.append(f"[{name}] {c.get('lattice', '?')}, r_infl = {num(c.get('r_infl'), 'g')} R, "
                     f"fit {c.get('fit', '?')} ({num(fit.get('iterations'), 'g')} iterations)")
        mat = ", ".join(f"{k} = {num(m[k])}" for k in ("area_factor", "area_exponent", "bar_modulus",
                                                         "multibody_shear", "tensile_strength")
                        if k in m)
        lines.append(f"  material: {mat}")
        tg, per, sp = c.get("target", {}), c.get("periodic", {}), c.get("specimen", {})
        lines.append("  target: " + ", ".join(f"{k} = {num(tg[k])}" for k in ("young", "poisson",
                                                                                "tensile_strength") if k in tg))
        reach = c.get("reachable_poisson")
        lines.append(f"  periodic: E = {num(g(per, 'young'))} Pa, nu = {num(g(per, 'poisson'), '.5f')}, "
                     f"Zener = {num(g(per, 'zener'), '.4f')}"
                     + (f"; reachable nu {num(reach[0], '.4f')}..{num(reach[1], '.4f')}"
                        if isinstance(reach, list) and len(reach) == 2 else ""))
        line = (f"  specimen ({num(sp.get('particles'), 'g')} particles): E = {num(sp.get('young'))} Pa, "
                f"nu = {num(sp.get('poisson'), '.5f')}")
        if "tensile_strength" in sp:
            line += f", f_t = {num(sp['tensile_strength'])} Pa"
        lines.append(line)
    return "\n".join(lines)
