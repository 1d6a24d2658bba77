"""XDMF beside every HDF5 result, so that ParaView (and meshio) open the particles
over time.

Each frame k gets HDF5 *virtual* datasets ``/xdmf/<field>/<k>`` that map onto row k
of ``/frames/<field>`` (no data is copied), and ``<result>.xdmf`` describes a temporal
collection of Polyvertex grids: the frame's positions as geometry and, per particle,
velocity, displacement (vectors), broken_bonds (scalar) and stress (tensor, 9
components, row-major: the virial stress of Eq. 9), and the constant radius [m],
material and body index of every particle (``/particles``, the same in every frame:
ParaView's glyph filter sizes the spheres by the radius). The XDMF is rewritten after
every chunk, so a run that stops leaves a readable one.
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

FIELDS = {"velocity": "Vector", "displacement": "Vector", "broken_bonds": "Scalar", "stress": "Tensor"}
#: per-particle constants of /particles, given in every frame
CONSTANTS = ("radius", "material", "body")


def add_frame_views(f: h5py.File, start: int, stop: int) -> None:
    """Virtual datasets for frames start..stop-1 of /frames/{position, FIELDS}."""
    for name in ("position",) + tuple(FIELDS):
        src = f[f"frames/{name}"]
        shape = src.shape[1:]
        if name == "stress":
            shape = (shape[0], 9)
        vs = h5py.VirtualSource(".", f"/frames/{name}", shape=src.shape)
        for k in range(start, stop):
            layout = h5py.VirtualLayout(shape=shape, dtype=src.dtype)
            # row k; for the stress, (N, 3, 3) viewed as (N, 9): a mapping needs as many
            # elements on both sides, not the same shape, and both are taken row-major
            layout[...] = vs[k]
            f.create_virtual_dataset(f"xdmf/{name}/{k:06d}", layout)
    if "xdmf/connectivity" not in f:
        n = f["frames/position"].shape[1]
        f.create_dataset("xdmf/connectivity", data=np.arange(n, dtype=np.int64)[:, None])


def _item(h5name, path, dims, dtype):
    kind, prec = ("Int", 8) if np.issubdtype(dtype, np.integer) else ("Float", dtype.itemsize)
    d = " ".join(str(k) for k in dims)
    return (f'<DataItem Dimensions="{d}" NumberType="{kind}" Precision="{prec}" '
            f'Format="HDF">{h5name}:{path}</DataItem>')


def write_xdmf(f: h5py.File, h5_path: Path, grids: list | None = None) -> Path:
    """(Re)write ``<h5 stem>.xdmf`` for the frames the file holds now. ``grids``: the
    XML of frames 0, 1, ... as an earlier call made it (a writer's own list, which this
    call extends), so that a run appending chunk after chunk describes each frame once
    rather than every frame at every chunk (which grew as frames squared: 1.1 s of the
    demo's 51 frames)."""
    h5_path = Path(h5_path)
    grids = [] if grids is None else grids
    name = h5_path.name
    times = f["frames/time"][:]
    n = f["frames/position"].shape[1]
    pos_t = f["frames/position"].dtype
    constant = "".join(
        f'<Attribute Name="{c}" AttributeType="Scalar" Center="Node">'
        f'{_item(name, f"/particles/{c}", (n,), f["particles"][c].dtype)}</Attribute>'
        for c in CONSTANTS if "particles" in f and c in f["particles"])
    del grids[len(times):]   # (a file cut back to fewer frames)
    for k in range(len(grids), len(times)):
        t = times[k]
        attrs = [constant]
        for field, kind in FIELDS.items():
            ds = f[f"xdmf/{field}/{k:06d}"]
            attrs.append(f'<Attribute Name="{field}" AttributeType="{kind}" Center="Node">'
                         f'{_item(name, ds.name, ds.shape, ds.dtype)}</Attribute>')
        grids.append(
            f'<Grid Name="frame_{k}" GridType="Uniform"><Time Value="{float(t):.9g}"/>'
            f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">'
            f'{_item(name, "/xdmf/connectivity", (n, 1), np.dtype(np.int64))}</Topology>'
            f'<Geometry GeometryType="XYZ">{_item(name, f"/xdmf/position/{k:06d}", (n, 3), pos_t)}</Geometry>'
            + "".join(attrs) + "</Grid>")
    xml = ('<?xml version="1.0"?>\n<Xdmf Version="3.0"><Domain>'
           '<Grid Name="particles" GridType="Collection" CollectionType="Temporal">\n'
           + "\n".join(grids) + "\n</Grid></Domain></Xdmf>\n")
    out = h5_path.with_suffix(".xdmf")
    tmp = out.with_suffix(".xdmf.tmp")
    try:
        tmp.write_text(xml)
        tmp.replace(out)   # atomic: a reader never sees half a file
    except BaseException:
        tmp.unlink(missing_ok=True)   # (a full disk): the XDMF of the last good write stays
        raise
    return out
