"""Faults while a run writes its file: a disk that fills at any write, Ctrl-C and SIGTERM.

Disk full: every writing call a small run makes to its HDF5 file and XDMF sidecar
(h5py's file opening for writing, attribute writes, group and dataset creation, link
deletion, dataset resizes and writes, flushes; the XDMF text and its move) is counted
with a pass-through wrapper; then, for every k, the k-th call and every one after it
fail with ENOSPC (the disk stays full). Each time the run must end in a named error
(OutputError, or a SceneError naming ``out`` when the file could not even be made)
whose advice holds: once there is room, ``resume`` either finishes the run bit for
bit as the uninterrupted one (float64, every dataset ``np.array_equal``) or, where
the message said so, refuses with a SceneError naming the file, never another
exception. A second sweep makes the failures real ones inside HDF5 (RLIMIT_FSIZE:
writes past a size fail with EFBIG half way through a flush). One compilation serves
every case: the scene's model and chunk program are built once (``cached``).

Ctrl-C: the first SIGINT stops the run after its chunk (jaxdem.interrupt): in a
subprocess ``jaxdem run``, interrupted at several moments, exits 130 with the resume
advice and resumes bit for bit; in process, a SIGINT that lands in a finalizer (where
Python's KeyboardInterrupt is dropped) still stops the run. SIGTERM (a batch
scheduler's) stops a subprocess ``jaxdem run`` as Ctrl-C does: exit 143, its lock
removed, and the resumed run completes bit for bit as the uninterrupted one."""
import errno
import gc
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import jaxdem as jd
import jaxdem.io
import jaxdem.runner as runner
from jaxdem.cli import main
from jaxdem.interrupt import Interrupted
from jaxdem.io import read_checkpoint
from jaxdem.results import load

from test_reliability import assert_same_result


def tiny(t_end=3e-3):
    """Two grains falling towards a floor (a boundary: reaction datasets too), three
    frame intervals of one chunk each (the third checkpoint rewrites the first's slot)
    and the last frame, float64."""
    mat = jd.Material("g", density=2500.0, young=1e6)
    body = jd.Body("grains", "g", lattice="explicit", positions=[[0, 0, 0.1], [0.05, 0, 0.1]], radius=0.005)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7)
    run = jd.Run(t_end=t_end, dt=1e-4, frame_interval=1e-3, gravity=(0, 0, -9.81), chunk_steps=10,
                 precision="float64")
    return jd.Scene([mat], [body], [floor], run=run, name="tiny")


@pytest.fixture(scope="module")
def cached():
    """One model per scene and one chunk program per model, across simulate calls
    (of this module's tests)."""
    models, programs = {}, {}
    build, jit = runner.built, runner.jax.jit

    def build_once(scene):
        key = jd.scene_to_toml(scene)
        if key not in models:
            models[key] = build(scene)
        return models[key]

    def jit_once(fn, *a, **k):
        if fn.__name__ != "run_chunk":
            return jit(fn, *a, **k)
        cells = dict(zip(fn.__code__.co_freevars, (c.cell_contents for c in fn.__closure__)))
        key = (id(cells["model"]), cells["k"], cells["plan"]["spf"], cells["plan"]["spr"])
        if key not in programs:
            programs[key] = jit(fn, *a, **k)
        return programs[key]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "built", build_once)
        mp.setattr(runner.jax, "jit", jit_once)
        yield programs


WRITES = [(h5py.Group, "create_group"), (h5py.Group, "create_dataset"),
          (h5py.Group, "create_virtual_dataset"), (h5py.Group, "__delitem__"),
          (h5py.Dataset, "resize"), (h5py.Dataset, "__setitem__"),
          (h5py.AttributeManager, "__setitem__"), (h5py.AttributeManager, "modify"),
          (h5py.File, "flush"), (Path, "write_text"), (Path, "replace")]


PACKAGE = str(Path(jaxdem.io.__file__).parent)


class Disk:
    """Wraps every writing call: counts them (``calls``: their names, ``sites``: the
    line of jaxdem that made each), and from the ``full_at``-th on raises ENOSPC
    instead of writing (None: never), or from the first after ``full_after_flushes``
    flushes."""

    def __init__(self, monkeypatch):
        self.calls, self.sites, self.full_at, self.full_after_flushes = [], [], None, None
        for cls, name in WRITES:
            monkeypatch.setattr(cls, name, self._wrap(getattr(cls, name), f"{cls.__name__}.{name}"))
        init = h5py.File.__init__

        def opened(f, name, mode="r", *a, **k):
            if mode != "r":
                self._write("File(mode=%r)" % mode)
            return init(f, name, mode, *a, **k)
        monkeypatch.setattr(h5py.File, "__init__", opened)

    def reset(self):
        self.calls.clear()
        self.sites.clear()

    def _write(self, name):
        self.calls.append(name)
        f = sys._getframe(2)
        while f is not None and not f.f_code.co_filename.startswith(PACKAGE):
            f = f.f_back
        self.sites.append(f"{Path(f.f_code.co_filename).name}:{f.f_lineno}" if f else "?")
        if self.full_at is not None and len(self.calls) >= self.full_at:
            raise OSError(errno.ENOSPC, "No space left on device")
        if name == "File.flush" and self.full_after_flushes == self.calls.count("File.flush"):
            self.full_at = len(self.calls) + 1

    def _wrap(self, fn, name):
        def call(*a, **k):
            self._write(name)
            return fn(*a, **k)
        return call


def checkpoint_spans(disk, monkeypatch) -> list:
    """Notes (first, last) write of every checkpoint in ``disk.calls``."""
    spans = []
    write_checkpoint = jaxdem.io.ResultWriter.write_checkpoint

    def noted(self, *a):
        first = len(disk.calls) + 1
        write_checkpoint(self, *a)
        spans.append((first, len(disk.calls)))
    monkeypatch.setattr(jaxdem.io.ResultWriter, "write_checkpoint", noted)
    return spans


def outcome_after_resume(out, err, ref):
    """Resume ``out`` (the disk has room again): "resumed" (bit for bit ``ref``) or
    "refused" (a SceneError naming the file); the error's advice must hold."""
    gc.collect()   # the abandoned file's last h5py objects
    try:
        res = runner.resume(out)
    except jd.SceneError as e:
        assert str(out) in str(e) and e.field in ("--resume", "result"), str(e)
        assert "--resume" not in str(err) or isinstance(err, jd.SceneError), \
            f"the error said to resume ({err}), the resume refused: {e}"
        return "refused"
    assert res.complete
    assert_same_result(ref, out)
    return "resumed"


def every_site(disk) -> list:
    """The writes to fail: the first call made by each line of jaxdem that writes
    (each of the creation, the first and the later appends, the checkpoint's three
    steps, a slot made and a slot rewritten, the XDMF, the close). The calls left out
    repeat one of these lines later in the run (the next dataset of an append, the
    next chunk); every call in turn (300-odd, 6 minutes) gave the same outcomes."""
    first = {}
    for k, site in enumerate(disk.sites, 1):
        first.setdefault(site, k)
    return sorted(first.values())


def test_a_full_disk_at_every_write_site_leaves_a_file_that_resumes_or_is_refused_clearly(
        tmp_path, monkeypatch, cached):
    ref = tmp_path / "ref.h5"
    jd.simulate(tiny(), ref)
    disk = Disk(monkeypatch)
    spans = checkpoint_spans(disk, monkeypatch)
    jd.simulate(tiny(), tmp_path / "counted.h5")
    n_writes, ck_done = len(disk.calls), spans[0][1]
    assert len(spans) == 3
    kinds = set(disk.calls)
    assert {"File(mode='w')", "File.flush", "Dataset.resize", "Dataset.__setitem__",
            "Group.create_virtual_dataset", "AttributeManager.modify", "Path.write_text",
            "Path.replace"} <= kinds, kinds
    chosen = every_site(disk)
    assert set(disk.sites) == {disk.sites[k - 1] for k in chosen} and len(chosen) < n_writes / 4
    seen = {}
    for k in chosen:
        out = tmp_path / f"full{k}.h5"
        disk.reset()
        disk.full_at = k
        with pytest.raises((runner.OutputError, jd.SceneError)) as e:
            jd.simulate(tiny(), out)
        disk.full_at = None
        err = e.value
        if isinstance(err, jd.SceneError):      # the file could not be made
            assert err.field == "out" and "No space left on device [errno 28]" in str(err), str(err)
        else:
            assert str(err).startswith(f"cannot write {out}: No space left on device [errno 28]; "), str(err)
        result = outcome_after_resume(out, err, ref)
        seen[k] = result
        if k > ck_done:     # a checkpoint was on disk before the disk filled
            assert result == "resumed", (k, disk.calls[k - 1], str(err))
    assert "refused" in seen.values() and sum(r == "resumed" for r in seen.values()) == sum(k > ck_done for k in seen)


@pytest.mark.parametrize("first_stop", ["max_chunks", "failed write"])
def test_a_full_disk_while_resuming_leaves_a_file_that_resumes_again(first_stop, tmp_path, monkeypatch,
                                                                      cached):
    # the resume's own writes: a file closed cleanly (--max-chunks) is reopened and cut
    # back in place, one whose write failed is rebuilt beside it (ResultWriter.rebuild)
    # and moved over it. The disk fills at every line of jaxdem that writes during that
    # resume (the reopening, the rebuild, the appends, checkpoints and close after it):
    # the resume ends in a named error, and once there is room the next resume finishes
    # the run bit for bit as the uninterrupted one: a checkpoint was on disk before the
    # resume began, and a failed resume must not lose it
    import shutil
    ref = tmp_path / "ref.h5"
    jd.simulate(tiny(), ref)
    disk = Disk(monkeypatch)
    spans = checkpoint_spans(disk, monkeypatch)
    jd.simulate(tiny(), tmp_path / "counted.h5")
    after_first_checkpoint = spans[0][1] + 1
    stopped = tmp_path / "stopped.h5"
    disk.reset()
    if first_stop == "max_chunks":
        res = jd.simulate(tiny(), stopped, max_chunks=1)
        assert not res.complete
    else:
        disk.full_at = after_first_checkpoint
        with pytest.raises(runner.OutputError, match="frames up to its last checkpoint are kept"):
            jd.simulate(tiny(), stopped)
        disk.full_at = None
    gc.collect()
    with h5py.File(stopped) as f:
        assert bool(f.attrs["writing"]) == (first_stop == "failed write")
    counted = tmp_path / "counted-resume.h5"
    shutil.copy(stopped, counted)
    opened = []
    writer_resume = jaxdem.io.ResultWriter.resume.__func__

    def noted(cls, *a):
        w = writer_resume(cls, *a)
        opened.append(len(disk.calls))
        return w
    monkeypatch.setattr(jaxdem.io.ResultWriter, "resume", classmethod(noted))
    disk.reset()
    assert runner.resume(counted).complete
    kinds = set(disk.calls[:opened[0]])
    assert ("File(mode='w')" in kinds) == (first_stop == "failed write"), kinds   # rebuilt, or reopened
    # every line that writes while the file is reopened or rebuilt, and the first write
    # after it (the appends, checkpoints and close that follow are those of the test above)
    sites = every_site(disk)
    chosen = [k for k in sites if k <= opened[0]] + [min(k for k in sites if k > opened[0])]
    assert len(chosen) >= (20 if first_stop == "failed write" else 8), chosen
    for k in chosen:
        out = tmp_path / f"resume{k}.h5"
        shutil.copy(stopped, out)
        disk.reset()
        disk.full_at = k
        with pytest.raises((runner.OutputError, jd.SceneError)) as e:
            runner.resume(out)
        disk.full_at = None
        assert "No space left on device [errno 28]" in str(e.value), str(e.value)
        assert outcome_after_resume(out, e.value, ref) == "resumed", (k, disk.sites[k - 1], str(e.value))
        assert not out.with_name(out.name + ".rebuild").exists()


def test_a_full_disk_inside_hdf5_writes(tmp_path, cached):
    # RLIMIT_FSIZE fails every write past a size with EFBIG, in the middle of HDF5's
    # flushes (metadata half written): the file is either resumed (from a checkpoint
    # that reads back whole) or refused by name, and never raises anything else
    ref = tmp_path / "ref.h5"
    jd.simulate(tiny(), ref)
    size = os.path.getsize(ref)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    seen = []
    for limit in np.linspace(0.3 * size, 0.95 * size, 8).astype(int):
        out = tmp_path / f"limit{limit}.h5"
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(limit), hard))
        try:
            with pytest.raises((runner.OutputError, jd.SceneError)) as e:
                jd.simulate(tiny(), out)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        assert "File too large [errno 27]" in str(e.value), str(e.value)
        seen.append(outcome_after_resume(out, e.value, ref))
    assert seen[-1] == "resumed" and "refused" in seen, seen   # the limit past the first checkpoint


@pytest.mark.parametrize("where", ["creation", "first append", "checkpoint", "close"])
def test_cli_full_disk_is_one_line_and_resume_advice_holds(where, tmp_path, monkeypatch, cached, capsys):
    toml = tmp_path / "tiny.toml"
    toml.write_text(jd.scene_to_toml(tiny()))
    ref = tmp_path / "ref.h5"
    jd.simulate(tiny(), ref)
    disk = Disk(monkeypatch)
    spans = checkpoint_spans(disk, monkeypatch)
    jd.simulate(tiny(), tmp_path / "counted.h5")
    calls = list(disk.calls)
    k = {"creation": 1, "first append": calls.index("Group.create_virtual_dataset") + 1,
         "checkpoint": spans[-1][0] + 3,   # inside the last one, its slot marked invalid
         "close": len(calls)}[where]
    out = tmp_path / "cli.h5"
    disk.reset()
    disk.full_at = k
    capsys.readouterr()
    code = main(["run", str(toml), "--out", str(out), "--quiet"])
    disk.full_at = None
    err = capsys.readouterr().err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    if where == "creation":
        assert code == 2 and f"jaxdem: error: out = '{out}': expected a path jaxdem can write (No space" in err
        assert not out.exists()
        return
    assert code == 4 and f"jaxdem: output error: cannot write {out}: No space left on device" in err, err
    gc.collect()
    code = main(["run", "--resume", str(out), "--quiet"])
    err2 = capsys.readouterr().err
    assert "Traceback" not in err2, err2
    if f"jaxdem run --resume {out}" in err:
        assert code == 0, err2
        assert_same_result(ref, out)
    else:
        assert code == 2 and str(out) in err2 and where == "first append", (err, err2)


def test_cli_sweep_on_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    # a failed write ends a sweep with one line (exit 4, or 2
    # when the file cannot be made, before anything is compiled); the half-made
    # file is removed; after the first checkpoint, the sweep resumes as advised
    toml = tmp_path / "tiny.toml"
    toml.write_text(jd.scene_to_toml(tiny()))
    out = tmp_path / "sweep.h5"
    disk = Disk(monkeypatch)
    argv = ["sweep", str(toml), "--param", "g.young=1e6,2e6", "--out", str(out), "--quiet"]
    for k, flushes, code, line in (
            (3, None, 2, f"jaxdem: error: out = '{out}': expected a path jaxdem can write (No space"),
            (None, 1, 4, f"jaxdem: output error: cannot write {out}: No space left on device [errno 28]; "
                         "it cannot be resumed")):   # (the first append: before any checkpoint)
        disk.reset()
        disk.full_at, disk.full_after_flushes = k, flushes
        capsys.readouterr()
        assert main(argv) == code
        disk.full_at = disk.full_after_flushes = None
        err = capsys.readouterr().err
        assert line in err and "Traceback" not in err and "Exception ignored" not in err, err
        assert not out.exists() or k is None
    # a write that fails once the first checkpoint is on disk (the second chunk's
    # append: after the creation's flush, the first append's and the checkpoint's
    # three): the advice is to resume, and the resumed sweep completes every frame
    late = tmp_path / "late.h5"
    argv[argv.index(str(out))] = str(late)
    disk.reset()
    disk.full_after_flushes = 5
    assert main(argv) == 4
    disk.full_at = disk.full_after_flushes = None
    err = capsys.readouterr().err
    assert "frames up to its last checkpoint are kept" in err and f"jaxdem sweep --resume {late}" in err, err
    gc.collect()
    code = main(["sweep", "--resume", str(late), "--quiet"])
    assert code == 0, (err, capsys.readouterr().err)
    with h5py.File(late) as f:
        assert f.attrs["complete"] and f["frames/time"].shape == (4,)


# -------------------------------------------------------------------- Ctrl-C, SIGTERM

def test_an_interrupt_that_lands_in_a_finalizer_still_stops_the_run(tmp_path, monkeypatch, cached):
    # Python raises KeyboardInterrupt at the next bytecode the main thread runs: here
    # inside a __del__, where it is printed and dropped (as it is in JAX's and h5py's
    # finalizers). The request must not be lost: the run stops after that chunk.
    ref = tmp_path / "ref.h5"
    jd.simulate(tiny(), ref)

    class Finalized:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            sum(range(10))   # bytecode: the handler runs here

    append = jaxdem.io.ResultWriter.append
    count = []

    def append_then_finalize(self, *a):
        append(self, *a)
        count.append(1)
        if len(count) == 2:
            Finalized()   # made and dropped at once
    monkeypatch.setattr(jaxdem.io.ResultWriter, "append", append_then_finalize)
    out = tmp_path / "int.h5"
    # Python's own SIGINT handler, whatever this process inherited (a background job
    # starts with SIGINT ignored, which jaxdem leaves as it is)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(Interrupted) as e:
            jd.simulate(tiny(), out)
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert e.value.frames_kept == 2 and f"continue with `jaxdem run --resume {out}`" in str(e.value)
    with h5py.File(out) as f:
        assert read_checkpoint(f, arrays=False)["meta"]["n_frames"] == 2 and not f.attrs["writing"]
    monkeypatch.setattr(jaxdem.io.ResultWriter, "append", append)
    res = runner.resume(out)
    assert res.complete and res.resumed_from == 2
    assert_same_result(ref, out)


def dropped(t_end):
    mat = jd.Material("g", density=2500.0, young=1e6)
    body = jd.Body("grain", "g", lattice="explicit", positions=[[0, 0, 0.1]], radius=0.005)
    return jd.Scene([mat], [body], run=jd.Run(t_end=t_end, dt=1e-4, frame_interval=1e-3,
                                              gravity=(0, 0, -9.81), chunk_steps=20), name="dropped")


@pytest.fixture(scope="module")
def dropped_ref(tmp_path_factory, cached):
    """The uninterrupted run of dropped(0.1): 50 chunks of two frames (its file)."""
    path = tmp_path_factory.mktemp("dropped") / "ref.h5"
    jd.simulate(dropped(0.1), path)
    return path


# `jaxdem run` with Python's SIGINT handler whatever the test runner's (a shell's
# background job inherits SIGINT ignored, which Python and jaxdem leave as it is)
CLI = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
       "from jaxdem.cli import main; sys.exit(main())")


def first_checkpoint(p, out, timeout=120):
    """Wait until the running ``p`` has written its first checkpoint to ``out``."""
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < timeout:
        try:
            with h5py.File(out, "r", locking=False) as f:
                if read_checkpoint(f, arrays=False) is not None:
                    return
        except (OSError, KeyError, AttributeError, RuntimeError, ValueError):
            pass
        time.sleep(0.005)


def test_ctrl_c_stops_a_cli_run_within_a_chunk_and_resumes_bitwise(tmp_path, dropped_ref):
    # the interrupted run is a reference's scene made 500 times longer (it cannot end
    # first); SIGINT once its first checkpoint is on disk, then, in a second run, two
    # SIGINTs (the second stops it at once, wherever it is)
    ref = load(dropped_ref)
    toml = tmp_path / "long.toml"
    toml.write_text(jd.scene_to_toml(dropped(50.0)))
    for trial, signals in enumerate([1, 2]):
        out = tmp_path / f"int{trial}.h5"
        p = subprocess.Popen([sys.executable, "-c", CLI, "run", str(toml), "--out", str(out), "--quiet"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            first_checkpoint(p, out)
            sent = time.time()
            for _ in range(signals):
                p.send_signal(signal.SIGINT)
                time.sleep(0.002)
            err = p.communicate(timeout=60)[1].decode()
            took = time.time() - sent
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        assert p.returncode == 130 and took < 20, (p.returncode, took, err[-2000:])
        assert "Traceback" not in err, err[-2000:]
        assert f"continue with `jaxdem run --resume {out}`" in err, err[-2000:]
        res = runner.resume(out, max_chunks=5)
        m = res.resumed_from + 10
        assert res.resumed_from >= 1 and len(res.frames["time"]) == m
        got = load(out)
        for g in ("frames", "energy"):
            for key, v in got[g].items():
                assert np.array_equal(v, ref[g][key][:m]), (trial, g, key)


# `jaxdem run` whose every append of frames takes 50 ms more (a slow disk), so that the
# 50 chunks of dropped(0.1) last seconds; SIGTERM left to the system, as a batch job has it
SLOW_CLI = ("import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_DFL); "
            "import jaxdem.io as io; append = io.ResultWriter.append; "
            "io.ResultWriter.append = lambda self, *a: (append(self, *a), time.sleep(0.05))[0]; "
            "from jaxdem.cli import main; sys.exit(main())")


def test_sigterm_stops_a_cli_run_after_its_chunk_and_resumes_bitwise(tmp_path, dropped_ref):
    # a batch scheduler's SIGTERM, once the first checkpoint is on disk, is a stop request
    # as Ctrl-C is: the chunk in progress is kept, the file closed and its lock removed,
    # exit 143 (128 + SIGTERM) with the resume advice; resuming completes the run to
    # every dataset equal to the uninterrupted one's (float32, np.array_equal: the same
    # steps on the same device)
    toml, out = tmp_path / "dropped.toml", tmp_path / "term.h5"
    toml.write_text(jd.scene_to_toml(dropped(0.1)))
    p = subprocess.Popen([sys.executable, "-c", SLOW_CLI, "run", str(toml), "--out", str(out), "--quiet"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        first_checkpoint(p, out)
        p.send_signal(signal.SIGTERM)
        err = p.communicate(timeout=60)[1].decode()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 143, (p.returncode, err[-2000:])
    assert "jaxdem: SIGTERM: stopping after this chunk" in err and "Traceback" not in err, err[-2000:]
    assert "jaxdem: interrupted (SIGTERM) at step " in err, err[-2000:]
    assert f"frames kept in {out}: continue with `jaxdem run --resume {out}`" in err, err[-2000:]
    assert not jaxdem.io.lock_path(out).exists()
    res = runner.resume(out)
    assert res.complete and 1 <= res.resumed_from < 100
    assert_same_result(dropped_ref, out)
