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

The root attribute ``writing`` is True from the file's creation (or its reopening by a
resumed run) until a clean close, which sets it, and ``complete``, last, in a flush of
its own. HDF5 updates its metadata in place, so a write that fails half way (a full
disk) or a kill can leave metadata that points past the end of the file: a file still
``writing`` is therefore never appended to again. A resumed run reads what the latest
readable checkpoint covers (:func:`read_resumable`) and writes it to a new file that
replaces the old one (:meth:`ResultWriter.rebuild`).
"""
from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

import h5py
import numpy as np

from .errors import SceneError
from .thermo import no_rows
from .xdmf import add_frame_views, write_xdmf

FORMAT_VERSION = 2
READABLE_FORMATS = (1, 2)   # 1: the same layout without /checkpoint and `complete`
# angular_velocity: only in runs with run.rotations (a key a frame lacks is not written)
FRAME_KEYS = ("time", "position", "velocity", "displacement", "stress", "broken_bonds", "bond_intact",
              "angular_velocity", "contacts")
#: what h5py raises for a file it cannot read or write (a failed flush is a RuntimeError,
#: a damaged link a KeyError, a damaged dataspace a ValueError)
H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


def oneline(e: Exception) -> str:
    """An exception as one line: "Type: text" (HDF5's messages hold line breaks)."""
    return f"{type(e).__name__}: {' '.join(str(e).split())}"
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


class Writer:
    """What the writers of runs and sweeps share: a failed write (any exception
    inside :meth:`_writing`) abandons the file (:meth:`abandon`, ``failed``); it is
    not written again. A KeyboardInterrupt (a second Ctrl-C) comes between two h5py
    calls, which leaves HDF5's state whole: the file is left open for the run to
    close as usual (its appends past the checkpoint are cut back on resume)."""

    failed = False

    @contextlib.contextmanager
    def _writing(self):
        """Abandon the file when the write inside fails (and re-raise)."""
        if self.failed:
            raise OSError(f"{self.path} was abandoned after a failed write")
        try:
            yield
        except Exception:
            self.abandon()
            raise

    def _create(self, make) -> None:
        """Open ``self.path`` anew and write its first objects (``make``); when that
        fails the file, which holds no frame yet, is removed."""
        self.f = h5py.File(self.path, "w")
        try:
            make()
            self.f.flush()
        except BaseException as e:
            if isinstance(e, Exception):
                self.abandon()
            else:
                self.f.close()
            with contextlib.suppress(OSError):
                self.path.unlink()
            raise

    def abandon(self) -> None:
        """Close after a failed write without writing anything more: HDF5 would
        flush its metadata cache half way again (tested: that makes the file
        unreadable), so its descriptor is first pointed at a read-only /dev/null. Once
        only, and not for a file already closed: h5py's get_vfd_handle of a closed
        file ended the process in a segmentation fault (a rebuild that failed after its
        writer had abandoned the file, or after its close)."""
        if self.failed:
            return
        self.failed = True
        try:
            if not self.f.id.valid:
                return
        except Exception:  # noqa: BLE001
            return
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


class ResultWriter(Writer):
    """Append-only writer of one run's HDF5 file. A write that fails abandons the
    file (:class:`Writer`) and raises its error."""

    xdmf = True   # rewrite the XDMF beside the file after each append
    resume_command = "jaxdem run --resume"   # what continues the file, for messages

    def __init__(self, path, *, attrs: dict, particles: dict, bonds: dict, boundary_names, group_names=()):
        self._name(path, boundary_names, group_names)

        def make():
            self._head(attrs)
            self._body(particles, bonds)
        self._create(make)

    def _name(self, path, boundary_names, group_names) -> None:
        """The file and where each column of the reactions goes (:func:`reaction_paths`)."""
        self.path = Path(path)
        self.boundary_names, self.group_names = list(boundary_names), list(group_names)
        self.reaction_paths = reaction_paths(boundary_names, group_names)
        # the XDMF of the frames written so far (jaxdem.xdmf.write_xdmf's grids): each
        # append describes its new frames only
        self.xdmf_grids = []

    def _head(self, attrs: dict) -> None:
        """The root attributes of a new file: ``attrs``, the format, not complete, being written."""
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["format_version"] = FORMAT_VERSION
        self.f.attrs["complete"] = False
        self.f.attrs["writing"] = True

    def _body(self, particles: dict, bonds: dict) -> None:
        """/particles, /bonds and the empty groups the frames and reactions grow in."""
        for grp, data in (("particles", particles), ("bonds", bonds)):
            g = self.f.create_group(grp)
            for k, v in data.items():
                g.create_dataset(k, data=v)
        for grp in ("frames", "energy", "boundaries") + (("groups",) if self.group_names else ()):
            self.f.create_group(grp)
        for path in self.reaction_paths:
            self.f.create_group(path)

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
        """Append frames (dict of arrays with a leading frame axis) and boundary
        reaction samples ([k, B, 3]) and flush to disk."""
        with self._writing():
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
            if stop > start and self.xdmf:
                write_xdmf(self.f, self.path, self.xdmf_grids)

    def append_thermo(self, rows: dict) -> None:
        """Append thermo rows (:mod:`jaxdem.thermo`: column -> array) under /thermo and flush."""
        with self._writing():
            self.f.require_group("thermo")
            for k, v in rows.items():
                self._append("thermo", k, v)
            self.f.flush()

    @classmethod
    def reopen(cls, path, n_frames: int, n_reactions: int, boundary_names, group_names=(),
               n_thermo: int = 0) -> "ResultWriter":
        """Open an interrupted result that its writer closed cleanly (``writing`` is
        False) to append to, cut back to ``n_frames`` frames and ``n_reactions``
        reaction samples and ``n_thermo`` thermo rows (what its checkpoint had
        written). ``writing`` is set, and
        flushed, before anything else is changed."""
        self = cls.__new__(cls)
        self._name(path, boundary_names, group_names)
        self.f = h5py.File(self.path, "r+")
        with self._writing():
            self.f.attrs.modify("writing", True)
            self.f.flush()
            for group, count in (("frames", n_frames), ("energy", n_frames), ("thermo", n_thermo)):
                for name in list(self.f.get(group, ())):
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
            self.f.attrs.modify("complete", False)
            self.f.flush()
            if "time" in self.f["frames"]:
                write_xdmf(self.f, self.path, self.xdmf_grids)
        return self

    @classmethod
    def rebuild(cls, path, saved: dict) -> None:
        """Replace ``path`` by a new file holding what ``saved`` (:func:`read_resumable`)
        read from it: its attributes, particles and bonds, the frames, energies and
        reactions its checkpoint covers, and that checkpoint. Written beside it and
        moved over it (``os.replace``) once closed: the old file stays as it was until
        the new one is complete."""
        path = Path(path)
        tmp = path.with_name(path.name + ".rebuild")
        w = cls(tmp, attrs=saved["attrs"], particles=saved["particles"], bonds=saved["bonds"],
                boundary_names=saved["boundary_names"], group_names=saved["group_names"])
        w.xdmf = False   # the XDMF names the final file: written by reopen
        try:
            w.append(saved["frames"], saved["reaction_time"], saved["reactions"])
            if len(saved["thermo"]["step"]):
                w.append_thermo(saved["thermo"])
            w.write_checkpoint(saved["checkpoint"]["arrays"], saved["checkpoint"]["meta"])
            w.close()
            os.replace(tmp, path)
        except BaseException as e:
            if isinstance(e, Exception):
                w.abandon()
            elif not w.failed:
                w.f.close()
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    @classmethod
    def resume(cls, path, saved: dict) -> "ResultWriter":
        """The writer of a resumed run (``saved``: :func:`read_resumable`): the file
        reopened in place when its last writer closed it, else (or when reopening it
        fails) rebuilt from ``saved`` first."""
        meta = saved["checkpoint"]["meta"]
        args = (path, int(meta["n_frames"]), int(meta["n_reactions"]), saved["boundary_names"],
                saved["group_names"], len(saved["thermo"]["step"]))
        if saved["clean"]:
            try:
                return cls.reopen(*args)
            except H5_ERRORS:
                pass   # damaged after all: rebuilt from what was read
        cls.rebuild(path, saved)
        return cls.reopen(*args)

    def write_checkpoint(self, arrays: dict, meta: dict) -> None:
        """Store the state after a chunk in the slot not holding the latest checkpoint:
        clear its ``valid`` flag, write and flush the arrays, then set ``seq`` and
        ``valid``: a kill at any moment leaves one complete checkpoint."""
        with self._writing():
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
                if k not in ("seq", "valid"):
                    g.attrs[k] = v
            self.f.flush()
            g.attrs["seq"] = seq
            g.attrs["valid"] = True
            self.f.flush()

    def close(self, complete: bool = False, **attrs):
        """Write the closing attributes and flush; then set ``complete`` and clear
        ``writing``, in place (same type and size), and close: only a file whose
        every write reached the disk is marked closed."""
        with self._writing():
            for k, v in attrs.items():
                self.f.attrs[k] = v
            self.f.flush()
            self.f.attrs.modify("complete", bool(complete))
            self.f.attrs.modify("writing", False)
            self.f.close()


def read_frames(f: h5py.File, n_frames: int, n_reac: int, boundary_names, group_names=()) -> tuple:
    """The first ``n_frames`` frames (with the energies) and ``n_reac`` reaction
    samples of an open result: (frames, reactions [n, B + Gc, 3], reaction times [n])."""
    frames = {k: f["frames"][k][:n_frames] for k in FRAME_KEYS if k in f["frames"]}
    frames.update({k: f["energy"][k][:n_frames] for k in ENERGY_KEYS if k in f["energy"]})
    for k, v in frames.items():
        if len(v) != n_frames:
            raise ValueError(f"/{'frames' if k in FRAME_KEYS else 'energy'}/{k} holds {len(v)} "
                             f"frames, the checkpoint {n_frames}")
    paths = reaction_paths(boundary_names, group_names)
    reac = np.zeros((n_reac, len(paths), 3), np.float64)
    reac_t = np.zeros(n_reac)
    for b, name in enumerate(paths):
        g = f[name]
        if "force" in g:
            reac = reac.astype(g["force"].dtype)
            force = g["force"][:n_reac]
            if len(force) != n_reac:
                raise ValueError(f"/{name}/force holds {len(force)} samples, "
                                 f"the checkpoint {n_reac}")
            reac[:, b] = force
            reac_t = g["time"][:n_reac]
    return frames, reac, reac_t


def read_series(f: h5py.File, live: bool) -> dict:
    """The time series of an open result: frames, energy, the boundaries' and the
    groups' reactions and the thermo rows; whole, or for a file a run or a sweep is
    writing (``live``) as of its last checkpoint, a consistent snapshot. A sweep's
    arrays are [member, frame, ...] (``time`` [frame]): they are cut along the frames."""
    ck = read_checkpoint(f, arrays=False) if live else None
    nf = int(ck["meta"]["n_frames"]) if ck else None
    nr = int(ck["meta"]["n_reactions"]) if ck else None
    sweep = f.attrs.get("kind") == "sweep"
    cut = lambda k, ds, n: ds[:, :n] if sweep and k != "time" else ds[:n]
    out = {g: {k: cut(k, f[g][k], nf) for k in f[g]} for g in ("frames", "energy")}
    for g in ("boundaries", "groups"):
        out[g] = {name: {k: cut(k, f[g][name][k], nr) for k in f[g][name]} for name in f.get(g, {})}
    out["thermo"] = read_thermo(f, int(ck["meta"].get("n_thermo", 0)) if ck else None)
    return out


def read_thermo(f: h5py.File, n: int | None = None) -> dict:
    """The first ``n`` (default all) thermo rows of an open result (:mod:`jaxdem.thermo`;
    none in a file of a run without ``run.log_interval``)."""
    out = no_rows()
    g = f.get("thermo")
    for k in out if isinstance(g, h5py.Group) else ():
        if k in g:
            out[k] = g[k][:n]
            if n is not None and len(out[k]) != n:
                raise ValueError(f"/thermo/{k} holds {len(out[k])} rows, the checkpoint {n}")
    return out


def damaged(path, what: str, e: Exception) -> SceneError:
    return SceneError("--resume", str(path), f"a result HDF5 can read up to a checkpoint; {what} "
                      f"cannot be read ({oneline(e)}): the file was damaged (a failed "
                      "write or a kill while HDF5 wrote it); run the scene again")


def read_resumable(path, boundary_names, group_names=()) -> dict:
    """What a resumed run needs from the interrupted result ``path``: the latest
    checkpoint that reads back whole, and the frames, energies and reactions written
    before it ("checkpoint", "frames", "reactions", "reaction_time"), the root
    attributes, particles and bonds (what :meth:`ResultWriter.rebuild` copies), and
    ``clean``: whether its last writer closed it (``writing`` False). An older slot
    is used when the latest does not read back; a file with none is refused with a
    :class:`SceneError` naming it and what could not be read."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except H5_ERRORS as e:
        raise damaged(path, "the file", e) from None
    with f:
        try:
            attrs = dict(f.attrs)
            particles = {k: f["particles"][k][()] for k in f["particles"]}
            bonds = {k: f["bonds"][k][()] for k in f["bonds"]}
        except H5_ERRORS as e:
            raise damaged(path, "its attributes, /particles or /bonds", e) from None
        clean = not bool(attrs.get("writing", False))
        error = None
        try:
            slots = _valid_slots(f)
        except H5_ERRORS as e:
            raise damaged(path, "/checkpoint", e) from None
        for slot in slots:
            try:
                ck = _read_slot(f, slot)
                meta = ck["meta"]
                frames, reac, reac_t = read_frames(f, int(meta["n_frames"]), int(meta["n_reactions"]),
                                                   boundary_names, group_names)
                thermo = read_thermo(f, int(meta.get("n_thermo", 0)))
            except H5_ERRORS as e:
                error = (f"checkpoint {slot} or the frames before it", e)
                clean = False   # a slot that does not read back: never append to this file
                continue
            return {"checkpoint": ck, "frames": frames, "reactions": reac, "reaction_time": reac_t,
                    "thermo": thermo, "attrs": attrs, "particles": particles, "bonds": bonds, "clean": clean,
                    "boundary_names": list(boundary_names), "group_names": list(group_names)}
    if error is None:
        raise SceneError("--resume", str(path), "a result with a checkpoint (the run stopped "
                         "before its first chunk was written; start it again)")
    raise damaged(path, *error)


def _valid_slots(f: h5py.File) -> list:
    """The checkpoint slots marked valid, latest first (a slot whose flags cannot be
    read is left out; a /checkpoint that cannot be listed raises)."""
    found = []
    ck = f.get("checkpoint")
    for slot in (list(ck) if isinstance(ck, h5py.Group) else ()):
        try:
            g = ck[slot]
            if isinstance(g, h5py.Group) and bool(g.attrs.get("valid", False)) and "seq" in g.attrs:
                found.append((int(g.attrs["seq"]), slot))
        except H5_ERRORS:
            continue
    return [slot for _, slot in sorted(found, reverse=True)]


def _read_slot(f: h5py.File, slot: str, arrays: bool = True) -> dict:
    g = f["checkpoint"][slot]
    meta = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
    out = {"slot": slot, "meta": meta}
    if arrays:
        out["arrays"] = {k: g[k][()] for k in g}
    return out


def read_checkpoint(f: h5py.File, arrays: bool = True):
    """The latest valid checkpoint of an open result, or None: {"slot", "meta",
    "arrays"} (arrays as NumPy, bit for bit what was written)."""
    slots = _valid_slots(f)
    return _read_slot(f, slots[0], arrays) if slots else None
