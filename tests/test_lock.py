"""A result file is written by one run at a time: ``<out>.lock`` holds the writer's
process id and host (jaxdem.io.holding), a second run given the same ``out`` (with
--overwrite or --resume) is refused before it builds anything, with a message that
names the holder, and the first run's file is left as it was. (Without it, the second
run's h5py.File(out, "w") truncated the file before HDF5's own lock refused it: the
first run then failed on a destroyed file.) A stale lock (its process gone) is
replaced; the lock is removed when the run ends."""
import dataclasses
import os
import socket
import subprocess
import sys

import pytest

import jaxdem as jd
import jaxdem.io as io
from jaxdem.cli import main
from conftest import two_spheres


def _scene():
    sc = two_spheres()
    return dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=2e-4, dt=1e-6, frame_interval=1e-4))


def test_a_file_another_run_writes_is_refused_and_kept(tmp_path, capsys):
    out = tmp_path / "same.h5"
    out.write_bytes(b"the first run's frames")
    # a live process of this host holds it: this test's parent (pytest's)
    io.lock_path(out).write_text(f"{os.getppid()} {socket.gethostname()}\n")
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(_scene(), out, overwrite=True)
    msg = str(e.value)
    assert "out" in msg and f"process {os.getppid()}" in msg and "same.h5.lock" in msg
    with pytest.raises(jd.SceneError):
        jd.simulate(_scene(), out, resume=True)
    with pytest.raises(jd.SceneError) as e:   # a sweep writing the same file: the same lock
        jd.sweep(_scene(), {"a.velocity": [0.05, 0.1]}, out, overwrite=True)
    assert f"process {os.getppid()}" in str(e.value)
    scene = tmp_path / "s.toml"
    scene.write_text(jd.scene_to_toml(_scene()))
    assert main(["run", str(scene), "--out", str(out), "--overwrite", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"process {os.getppid()}" in err and "Traceback" not in err
    assert out.read_bytes() == b"the first run's frames"   # untouched
    assert io.lock_path(out).exists()                        # and still the holder's


def test_a_stale_lock_is_replaced_held_while_writing_and_removed(tmp_path, monkeypatch):
    out = tmp_path / "run.h5"
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    io.lock_path(out).write_text(f"{int(gone.stdout)} {socket.gethostname()}\n")   # its process ended
    seen = []
    append = io.ResultWriter.append

    def spy(self, *a, **kw):
        seen.append(io.lock_holder(out))
        return append(self, *a, **kw)

    monkeypatch.setattr(io.ResultWriter, "append", spy)
    res = jd.simulate(_scene(), out)
    assert res.complete and seen
    assert all(h == {"pid": os.getpid(), "host": socket.gethostname()} for h in seen)
    assert not io.lock_path(out).exists()


WRITER = r"""
import sys, time, h5py
f = h5py.File(sys.argv[1], "r+")   # holds HDF5's lock, as a run writing it does
print("ready", flush=True)
time.sleep(120)
"""


def test_info_and_plot_read_a_file_a_run_is_writing(tmp_path, capsys):
    """A file held by a writing run (HDF5's lock and jaxdem's) is read by `jaxdem info`
    and `jaxdem plot` as of its last checkpoint (before, h5py refused it: 'unable to
    lock file')."""
    out = tmp_path / "live.h5"
    jd.simulate(_scene(), out)
    w = subprocess.Popen([sys.executable, "-c", WRITER, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert w.stdout.readline().strip() == "ready"
        io.lock_path(out).write_text(f"{w.pid} {socket.gethostname()}\n")
        assert main(["info", str(out)]) == 0
        text = capsys.readouterr().out
        assert f"being written by process {w.pid}" in text and "frames" in text
        assert main(["plot", str(out), "--out-dir", str(tmp_path / "fig")]) == 0
        assert any((tmp_path / "fig").iterdir())
    finally:
        w.kill()
        w.communicate()


def test_load_sweep_reads_a_sweep_being_written_as_of_its_checkpoint(tmp_path):
    """A sweep file whose writer holds its lock is read as of its last checkpoint, as
    results.load reads a single run's: what the writer appended after it (here a
    frame and a reaction sample of a chunk half written) is left out, with ``live``."""
    import h5py
    import numpy as np
    out = tmp_path / "sweep.h5"
    sc = dataclasses.replace(_scene(), run=dataclasses.replace(_scene().run, chunk_steps=100))
    jd.sweep(sc, {"a.velocity": [0.05, 0.1]}, out, max_chunks=1)   # 1 of 2 frame intervals
    kept = jd.load_sweep(out)
    assert not kept.get("live", False)
    with h5py.File(out, "r+") as f:   # the next chunk's writes, before its checkpoint
        for grp in ("frames", "energy") + tuple(f"boundaries/{n}" for n in f["boundaries"]):
            for k, ds in f[grp].items():
                axis = 0 if k == "time" else 1
                ds.resize(ds.shape[axis] + 1, axis=axis)
    assert jd.load_sweep(out)["frames"]["position"].shape[1] == kept["frames"]["position"].shape[1] + 1
    io.lock_path(out).write_text(f"{os.getppid()} {socket.gethostname()}\n")   # a live writer
    live = jd.load_sweep(out)
    for grp in ("frames", "energy"):
        for k, v in kept[grp].items():
            np.testing.assert_array_equal(live[grp][k], v, err_msg=f"{grp}/{k}")
    for n, b in kept["boundaries"].items():
        for k, v in b.items():
            np.testing.assert_array_equal(live["boundaries"][n][k], v, err_msg=f"boundaries/{n}/{k}")
    assert live["live"]
    # `jaxdem info` reads it through results.load: cut along the frames, not the members
    from jaxdem.results import describe, load
    assert load(out)["frames"]["position"].shape == kept["frames"]["position"].shape
    assert "being written by process" in describe(out)
