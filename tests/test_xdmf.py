"""The XDMF view of a result file written chunk by chunk (jaxdem.xdmf): a writer keeps
the XML of the frames it described (``grids``) and describes only the new ones at
each append. Reference: the XDMF written in one go from the finished file, which must
be the same text, byte for byte (it is built from the same datasets' names, shapes
and times), also after the file is cut back to fewer frames (a resumed run)."""
import h5py
import numpy as np

from jaxdem.xdmf import add_frame_views, write_xdmf

N = 5


def _append(f, k0, k1):
    """Frames k0..k1-1 appended to /frames, as the writer grows its datasets."""
    shapes = {"position": (N, 3), "velocity": (N, 3), "displacement": (N, 3), "broken_bonds": (N,),
              "stress": (N, 3, 3), "time": ()}
    for name, shape in shapes.items():
        data = np.full((k1 - k0,) + shape, k0, np.float32)
        if name == "time":
            data = 1e-3 * np.arange(k0, k1, dtype=np.float64)
        if name not in f["frames"]:
            f["frames"].create_dataset(name, data=data, maxshape=(None,) + shape)
        else:
            ds = f["frames"][name]
            ds.resize(k1, axis=0)
            ds[k0:] = data
    add_frame_views(f, k0, k1)


def test_xdmf_written_chunk_by_chunk_is_the_one_written_at_once(tmp_path):
    path = tmp_path / "run.h5"
    grids = []
    with h5py.File(path, "w") as f:
        f.create_group("frames")
        f.create_dataset("particles/radius", data=np.ones(N))
        for k0, k1 in ((0, 2), (2, 3), (3, 7)):
            _append(f, k0, k1)
            write_xdmf(f, path, grids)
        chunked = path.with_suffix(".xdmf").read_text()
        assert len(grids) == 7 and chunked.count("<Grid Name=\"frame_") == 7
        write_xdmf(f, path)   # from scratch
        assert path.with_suffix(".xdmf").read_text() == chunked

        # cut back to 4 frames (a resume): the kept list drops the rest
        for name in f["frames"]:
            f["frames"][name].resize(4, axis=0)
        write_xdmf(f, path, grids)
        cut = path.with_suffix(".xdmf").read_text()
        assert len(grids) == 4 and cut.count("<Grid Name=\"frame_") == 4
        write_xdmf(f, path)
        assert path.with_suffix(".xdmf").read_text() == cut
