"""Reading result files back: :func:`load` and the summary behind ``jaxdem info``."""
from __future__ import annotations

import tomllib
from pathlib import Path

import h5py
import numpy as np

from .errors import SceneError
from .io import ENERGY_KEYS, FORMAT_VERSION, READABLE_FORMATS, total_energy


def open_result(path) -> h5py.File:
    """Open a jaxdem HDF5 result read-only, refusing files it does not understand."""
    path = Path(path)
    if not path.exists():
        raise SceneError("result", str(path), "an existing jaxdem .h5 result file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SceneError("result", str(path), f"an HDF5 file ({e})") from None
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


def load(path) -> dict:
    """The whole result as NumPy arrays: attrs, particles, bonds, frames, energy,
    boundaries (name -> {time, force})."""
    with open_result(path) as f:
        out = {"attrs": dict(f.attrs), "path": Path(path)}
        for g in ("particles", "bonds", "frames", "energy"):
            out[g] = {k: f[g][k][()] for k in f[g]} if g in f else {}
        out["boundaries"] = {name: {k: f["boundaries"][name][k][()] for k in f["boundaries"][name]}
                             for name in f["boundaries"]}
    out["scene"] = tomllib.loads(out["attrs"]["scene"])
    return out


def summary(res: dict) -> str:
    """Text summary of a loaded result (``jaxdem info``)."""
    a, fr, e = res["attrs"], res["frames"], res["energy"]
    n = len(res["particles"]["radius"])
    nb = len(res["bonds"].get("pairs", []))
    lines = [f"{res['path']}: scene {res['scene'].get('name', '?')!r}, jaxdem {a['jaxdem_version']}, "
             f"format {a['format_version']}, {a['precision']}, units {a['units']}",
             f"particles {n}, bonds {nb}, boundaries {len(res['boundaries'])}",
             f"dt {a['dt']:.4g} s (stability limit {a['dt_limit']:.4g} s, {a.get('dt_limited_by', '?')})"]
    if "complete" in a and not bool(a["complete"]):
        lines.append(f"incomplete run (stopped or killed): continue it with "
                     f"`jaxdem run --resume {res['path']}`")
    t = fr.get("time", np.zeros(0))
    if len(t):
        steps = int(round(t[-1] / a["dt"]))
        lines.append(f"frames {len(t)}, t = {t[0]:.4g} .. {t[-1]:.4g} s ({steps} steps), "
                     f"wall time {a.get('wall_time', float('nan')):.1f} s, reallocations {a.get('reallocations', 0)}")
    if len(e.get("time", [])) and all(k in e for k in ENERGY_KEYS):
        tot = total_energy(e)
        scale = max(np.abs(tot).max(), 1e-300)
        lines.append(f"energy [J]: kinetic {e['kinetic'][-1]:.4g}, elastic {e['elastic'][-1]:.4g}, "
                     f"dissipated {e['dissipated'][-1]:.4g}, fracture {e['fracture'][-1]:.4g}, "
                     f"boundary work {e['boundary_work'][-1]:.4g}, external work {e['external_work'][-1]:.4g}")
        lines.append(f"energy balance: {tot[0]:.6g} -> {tot[-1]:.6g} J "
                     f"(drift {(tot[-1] - tot[0]) / scale:+.2e} of the largest total)")
    if nb and "bond_intact" in fr and len(fr["bond_intact"]):
        broken = int(nb - fr["bond_intact"][-1].sum())
        lines.append(f"broken bonds: {broken} of {nb} ({100 * broken / nb:.1f} %)")
    for name, b in res["boundaries"].items():
        if len(b.get("force", [])):
            mag = np.linalg.norm(b["force"], axis=1)
            k = int(np.argmax(mag))
            lines.append(f"boundary {name}: peak reaction {mag[k]:.4g} N at t = {b['time'][k]:.4g} s "
                         f"(F = [{', '.join(f'{c:.4g}' for c in b['force'][k])}] N)")
    return "\n".join(lines)
