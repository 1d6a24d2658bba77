"""HDF5 results, written as they are produced.

Layout: root attributes ``jaxdem_version``, ``format_version``, ``scene`` (TOML),
``dt``, ``precision``, ``units`` = "SI", ``dt_limit``; datasets
``/particles/{radius,mass,material,body}``, ``/bonds/{pairs,r_e}``,
``/frames/{time,position,velocity,displacement,stress,broken_bonds,bond_intact}``
(stress: the per-particle virial stress of Eq. 9 [Pa], (frames, N, 3, 3)), ``/boundaries/<name>/{time,force}``
(the reaction the boundary takes, averaged over each reaction interval),
``/groups/<name>/{time,force}`` (the support reaction of each constrained group, alike),
``/energy/{time,kinetic,kinetic_leapfrog,elastic,gravity,dissipated,boundary_work,
external_work,fracture}``; ``total_energy`` below gives their balance.
Frame datasets grow along their first axis and the file is flushed after every
chunk, so a run that stops keeps every frame it had written. An XDMF file beside it
(:mod:`jaxdem.xdmf`) opens the frames in ParaView.

Format 2 adds ``/checkpoint/{0,1}``: the full state after the latest chunk (two
alternating slots; a slot's ``valid`` attribute is cleared before it is rewritten and
set, with its sequence number, only after its data are flushed, so a kill at any
moment leaves the previous checkpoint usable) and the root attribute ``complete``.
``jaxdem run --resume`` continues from it (:mod:`jaxdem.runner`). Format 1 files
(no checkpoint) are read as they are and cannot be resumed.
"""
from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

import h5py
import numpy as np

from .xdmf import add_frame_views, write_xdmf

FORMAT_VERSION = 2
READABLE_FORMATS = (1, 2)   # 1: the same layout without /checkpoint and `complete`
# angular_velocity: only in runs with run.rotations (a key a frame lacks is not written)
FRAME_KEYS = ("time", "position", "velocity", "displacement", "stress", "broken_bonds", "bond_intact",
              "angular_velocity", "contacts")
ENERGY_KEYS = ("kinetic", "kinetic_leapfrog", "elastic", "gravity", "dissipated", "boundary_work",
               "external_work", "fracture")


def total_energy(e: dict):
    """The balance that stays constant: leapfrog kinetic + elastic + gravity +
    dissipated + fracture - boundary work - external work [J]."""
    return (e["kinetic_leapfrog"] + e["elastic"] + e["gravity"] + e["dissipated"] + e["fracture"]
            - e["boundary_work"] - e["external_work"])


def reaction_paths(boundary_names, group_names=()) -> list[str]:
    """Where each column of the recorded reactions goes: ``boundaries/<name>`` for each
    boundary, then ``groups/<name>`` for each constrained group (its support reaction)."""
    return [f"boundaries/{n}" for n in boundary_names] + [f"groups/{n}" for n in group_names]


def lock_path(out) -> Path:
    """The lock of a result file: ``<out>.lock``."""
    return Path(str(out) + ".lock")


def lock_holder(out) -> dict | None:
    """The run that holds ``out`` ({"pid", "host"} from its lock), or None: no lock, or
    a stale one (its process is gone on this host; another host's is taken as live)."""
    try:
        pid, host = lock_path(out).read_text().split()[:2]
        pid = int(pid)
    except (OSError, ValueError):
        return None
    if host == socket.gethostname():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:   # alive, another user's
            pass
    return {"pid": pid, "host": host}


@contextlib.contextmanager
def holding(out):
    """Hold ``out`` for this process while a run writes it: ``<out>.lock`` holds the
    process id and host, made atomically (O_EXCL; a stale lock is replaced), removed
    at the end. HDF5's own lock does not protect a file from a second writer: opening
    it with "w" truncates it before the lock is tried, so the first run's file was
    destroyed while the second was refused. :func:`jaxdem.runner.simulate` refuses,
    before it builds anything, an ``out`` whose lock another live run holds."""
    path = lock_path(out)
    me = f"{os.getpid()} {socket.gethostname()}\n"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if lock_holder(out) is not None:
                raise
            with contextlib.suppress(FileNotFoundError):
                path.unlink()   # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        break
    else:
        raise FileExistsError(path)
    try:
        yield path
    finally:
        with contextlib.suppress(OSError):
            if path.read_text() == me:
                path.unlink()


class ResultWriter:
    """Append-only writer of one run's HDF5 file."""

    def __init__(self, path, *, attrs: dict, particles: dict, bonds: dict, boundary_names, group_names=()):
        self.path = Path(path)
        self.f = h5py.File(self.path, "w")
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["format_version"] = FORMAT_VERSION
        self.f.attrs["complete"] = False
        g = self.f.create_group("particles")
        for k, v in particles.items():
            g.create_dataset(k, data=v)
        g = self.f.create_group("bonds")
        for k, v in bonds.items():
            g.create_dataset(k, data=v)
        self.boundary_names = list(boundary_names)
        self.reaction_paths = reaction_paths(boundary_names, group_names)
        self.f.create_group("frames")
        self.f.create_group("energy")
        self.f.create_group("boundaries")
        if group_names:
            self.f.create_group("groups")
        for path in self.reaction_paths:
            self.f.create_group(path)
        self.f.flush()

    def _append(self, group, name, data):
        data = np.asarray(data)
        g = self.f[group]
        if name not in g:
            chunks = (max(1, min(len(data), 64)),) + tuple(max(1, k) for k in data.shape[1:])
            maxshape = (None,) + tuple(k if k else None for k in data.shape[1:])  # h5py: no 0-size chunk
            g.create_dataset(name, data=data, maxshape=maxshape, chunks=chunks)
        else:
            ds = g[name]
            n = ds.shape[0]
            ds.resize(n + len(data), axis=0)
            ds[n:] = data

    def append(self, frames: dict, reaction_time, reactions):
        """Append frames (dict of arrays with a leading frame axis) and reaction
        samples ([k, B + Gc, 3]: the boundaries', then the constrained groups') and
        flush to disk."""
        start = self.f["frames/time"].shape[0] if "time" in self.f["frames"] else 0
        for k in FRAME_KEYS:
            if k in frames:
                self._append("frames", k, frames[k])
        stop = self.f["frames/time"].shape[0]
        self._append("energy", "time", frames["time"])
        for k in ENERGY_KEYS:
            self._append("energy", k, frames[k])
        for b, path in enumerate(self.reaction_paths):
            self._append(path, "time", reaction_time)
            self._append(path, "force", reactions[:, b, :])
        if stop > start:
            add_frame_views(self.f, start, stop)
        self.f.flush()
        if stop > start:
            write_xdmf(self.f, self.path)

    @classmethod
    def reopen(cls, path, n_frames: int, n_reactions: int, boundary_names, group_names=()) -> "ResultWriter":
        """Open an interrupted result to append to, cut back to ``n_frames`` frames and
        ``n_reactions`` reaction samples (what its checkpoint had written)."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.f = h5py.File(self.path, "r+")
        self.boundary_names = list(boundary_names)
        self.reaction_paths = reaction_paths(boundary_names, group_names)
        for group, count in (("frames", n_frames), ("energy", n_frames)):
            for name in list(self.f[group]):
                if self.f[group][name].shape[0] > count:
                    self.f[group][name].resize(count, axis=0)
        for path in self.reaction_paths:
            g = self.f[path]
            for k in list(g):
                if g[k].shape[0] > n_reactions:
                    g[k].resize(n_reactions, axis=0)
        if "xdmf" in self.f:
            for field in list(self.f["xdmf"]):
                g = self.f["xdmf"][field]
                if isinstance(g, h5py.Group):
                    for k in [k for k in g if int(k) >= n_frames]:
                        del g[k]
        self.f.attrs["complete"] = False
        self.f.flush()
        if "time" in self.f["frames"]:
            write_xdmf(self.f, self.path)
        return self

    def write_checkpoint(self, arrays: dict, meta: dict) -> None:
        """Store the state after a chunk in the slot not holding the latest checkpoint:
        clear its ``valid`` flag, write and flush the arrays, then set ``seq`` and
        ``valid``: a kill at any moment leaves one complete checkpoint."""
        ck = self.f.require_group("checkpoint")
        latest = read_checkpoint(self.f, arrays=False)
        seq = 0 if latest is None else latest["meta"]["seq"] + 1
        slot = "1" if latest is not None and latest["slot"] == "0" else "0"
        g = ck.require_group(slot)
        g.attrs["valid"] = False
        self.f.flush()
        for k, v in arrays.items():
            v = np.asarray(v)
            if k in g and (g[k].shape != v.shape or g[k].dtype != v.dtype):
                del g[k]
            if k in g:
                g[k][...] = v
            else:
                g.create_dataset(k, data=v)
        for k, v in meta.items():
            g.attrs[k] = v
        self.f.flush()
        g.attrs["seq"] = seq
        g.attrs["valid"] = True
        self.f.flush()

    def abandon(self) -> None:
        """Close after a failed write without writing anything more: HDF5 would
        flush its metadata cache half way again (tested: that makes the file
        unreadable), so its descriptor is first pointed at a read-only /dev/null."""
        try:
            fd = self.f.id.get_vfd_handle()
            nul = os.open(os.devnull, os.O_RDONLY)
            os.dup2(nul, fd)
            os.close(nul)
        except Exception:  # noqa: BLE001 - best effort: the write error is reported anyway
            pass
        try:
            self.f.close()
        except Exception:  # noqa: BLE001
            pass

    def close(self, **attrs):
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.close()


def read_checkpoint(f: h5py.File, arrays: bool = True):
    """The latest valid checkpoint of an open result, or None: {"slot", "meta",
    "arrays"} (arrays as NumPy, bit for bit what was written)."""
    best = None
    ck = f.get("checkpoint")
    for slot, g in (ck.items() if isinstance(ck, h5py.Group) else ()):
        if isinstance(g, h5py.Group) and bool(g.attrs.get("valid", False)) and "seq" in g.attrs:
            if best is None or int(g.attrs["seq"]) > int(best[1].attrs["seq"]):
                best = (slot, g)
    if best is None:
        return None
    slot, g = best
    meta = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
    out = {"slot": slot, "meta": meta}
    if arrays:
        out["arrays"] = {k: g[k][()] for k in g}
    return out
