"""HDF5 results, written as they are produced.

Layout: root attributes ``jaxdem_version``, ``format_version``, ``scene`` (TOML),
``dt``, ``precision``, ``units`` = "SI", ``dt_limit``; datasets
``/particles/{radius,mass,material,body}``, ``/bonds/{pairs,r_e}``,
``/frames/{time,position,velocity,displacement,stress,broken_bonds,bond_intact}``
(stress: the per-particle virial stress of Eq. 9 [Pa], (frames, N, 3, 3)), ``/boundaries/<name>/{time,force}``
(the reaction the boundary takes, averaged over each reaction interval),
``/energy/{time,kinetic,kinetic_leapfrog,elastic,gravity,dissipated,boundary_work,
external_work,fracture}``; ``total_energy`` below gives their balance.
Frame datasets grow along their first axis and the file is flushed after every
chunk, so a run that stops keeps every frame it had written. An XDMF file beside it
(:mod:`jaxdem.xdmf`) opens the frames in ParaView.
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from .xdmf import add_frame_views, write_xdmf

FORMAT_VERSION = 1
FRAME_KEYS = ("time", "position", "velocity", "displacement", "stress", "broken_bonds", "bond_intact")
ENERGY_KEYS = ("kinetic", "kinetic_leapfrog", "elastic", "gravity", "dissipated", "boundary_work",
               "external_work", "fracture")


def total_energy(e: dict):
    """The balance that stays constant: leapfrog kinetic + elastic + gravity +
    dissipated + fracture - boundary work - external work [J]."""
    return (e["kinetic_leapfrog"] + e["elastic"] + e["gravity"] + e["dissipated"] + e["fracture"]
            - e["boundary_work"] - e["external_work"])


class ResultWriter:
    """Append-only writer of one run's HDF5 file."""

    def __init__(self, path, *, attrs: dict, particles: dict, bonds: dict, boundary_names):
        self.path = Path(path)
        self.f = h5py.File(self.path, "w")
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["format_version"] = FORMAT_VERSION
        g = self.f.create_group("particles")
        for k, v in particles.items():
            g.create_dataset(k, data=v)
        g = self.f.create_group("bonds")
        for k, v in bonds.items():
            g.create_dataset(k, data=v)
        self.boundary_names = list(boundary_names)
        self.f.create_group("frames")
        self.f.create_group("energy")
        self.f.create_group("boundaries")
        for name in self.boundary_names:
            self.f["boundaries"].create_group(name)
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
        """Append frames (dict of arrays with a leading frame axis) and boundary
        reaction samples ([k, B, 3]) and flush to disk."""
        start = self.f["frames/time"].shape[0] if "time" in self.f["frames"] else 0
        for k in FRAME_KEYS:
            self._append("frames", k, frames[k])
        stop = self.f["frames/time"].shape[0]
        self._append("energy", "time", frames["time"])
        for k in ENERGY_KEYS:
            self._append("energy", k, frames[k])
        for b, name in enumerate(self.boundary_names):
            self._append(f"boundaries/{name}", "time", reaction_time)
            self._append(f"boundaries/{name}", "force", reactions[:, b, :])
        if stop > start:
            add_frame_views(self.f, start, stop)
        self.f.flush()
        if stop > start:
            write_xdmf(self.f, self.path)

    def close(self, **attrs):
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.close()
