"""Reliability and data safety: checkpoint and bit-for-bit resume, a run
killed with SIGKILL, non-finite states, memory refusal, overwrite protection, a
full disk and result-format versions."""
import resource
import signal
import subprocess
import sys
import time

import h5py
import jax
import numpy as np
import pytest

import jaxdem as jd
import jaxdem.runner
from jaxdem.cli import main
from jaxdem.io import FORMAT_VERSION, read_checkpoint
from jaxdem.results import load, open_result
from jaxdem.runner import OutputError, resume


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("jax.jit was called before the input was refused")
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)


def column(t_end=0.2):
    """16 grains 1.5 diameters apart fall onto a floor and stack (float32), one frame
    (92 steps) per chunk. Run with room for ROOM pairs in the contact list (none is in
    it at the start), the list overflows when the columns stack (up to 12 pairs) and is
    reallocated, so a checkpoint after that holds a grown list."""
    g = np.stack(np.meshgrid(np.arange(2), np.arange(2), np.arange(4), indexing="ij"), -1).reshape(-1, 3)
    pos = (g + 0.5) * 0.015 + np.array([0, 0, 0.002])
    mat = jd.Material("g", density=2500.0, young=1e6, damping_ratio=0.3)
    body = jd.Body("column", "g", lattice="explicit", positions=pos, radius=0.005)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7)
    # the stability rule alone (contact_steps = 0): checkpoints and list regrowth, not
    # collisions; the default would take 25x the steps
    run = jd.Run(t_end=t_end, frame_interval=0.005, gravity=(0, 0, -9.81), chunk_steps=100,
                 neighbor_skin=0.002, contact_steps=0)
    return jd.Scene([mat], [body], [floor], run=run, name="column")


ROOM = 4


def dropped(t_end=0.02, **run):
    """One free grain under gravity: the smallest run (no contacts, fast to compile)."""
    mat = jd.Material("g", density=2500.0, young=1e6)
    body = jd.Body("grain", "g", lattice="explicit", positions=[[0, 0, 0.1]], radius=0.005)
    kw = dict(t_end=t_end, dt=1e-4, frame_interval=1e-3, gravity=(0, 0, -9.81), chunk_steps=20)
    kw.update(run)
    return jd.Scene([mat], [body], run=jd.Run(**kw), name="dropped")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    res = jd.simulate(column(), out, neighbor_capacity=ROOM)
    assert res.complete and res.reallocations >= 1
    return out


def datasets(path):
    """Every dataset of a result but the checkpoint and the XDMF views, as arrays."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith(("checkpoint", "xdmf")):
                out[name] = obj[()]
        f.visititems(visit)
    return out


def assert_same_result(a, b):
    da, db = datasets(a), datasets(b)
    assert sorted(da) == sorted(db)
    for k in da:
        assert da[k].dtype == db[k].dtype and np.array_equal(da[k], db[k]), k


# ---------------------------------------------------------------------------- 1. resume

def test_resume_after_max_chunks_is_bitwise_identical(reference, tmp_path):
    out = tmp_path / "part.h5"
    part = jd.simulate(column(), out, max_chunks=15, neighbor_capacity=ROOM)
    assert not part.complete and part.reallocations >= 1        # stopped after the list grew
    with h5py.File(out) as f:
        assert not f.attrs["complete"]
        ck = read_checkpoint(f, arrays=False)["meta"]
        assert ck["n_frames"] == 15 == f["frames/time"].shape[0] and ck["nbrs_max_occupancy"] > ROOM
    res = resume(out)
    assert res.complete and res.resumed_from == 15
    assert_same_result(reference, out)
    # the frames in memory are the whole run, too
    ref = load(reference)
    for k, v in ref["frames"].items():
        assert np.array_equal(res.frames[k], v), k


def test_resume_refuses_another_scene_and_a_complete_run(reference, tmp_path, no_compile):
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(column(), reference, resume=True)
    assert e.value.field == "--resume" and "complete" in str(e.value)
    out = tmp_path / "x.h5"
    with h5py.File(reference) as src, h5py.File(out, "w") as dst:   # an interrupted copy
        for k in src:
            src.copy(k, dst)
        dst.attrs.update(src.attrs)
        dst.attrs["complete"] = False
    sc = column()
    sc.run.t_end = 0.1
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(sc, out, resume=True)
    assert e.value.field == "--resume" and "run.t_end is 0.2 in the file, 0.1 here" in str(e.value)


# ---------------------------------------------------------------------------- 2. SIGKILL

def test_sigkill_keeps_every_written_frame_and_resumes_bitwise(tmp_path):
    # the killed run is a reference's scene made 500 times longer (it cannot end before
    # the kill): its frames are the reference's, frame for frame
    ref_path = tmp_path / "ref.h5"
    jd.simulate(dropped(t_end=0.1), ref_path)
    toml = tmp_path / "long.toml"
    toml.write_text(jd.scene_to_toml(dropped(t_end=50.0)))
    out = tmp_path / "killed.h5"
    p = subprocess.Popen([sys.executable, "-m", "jaxdem.cli", "run", str(toml), "--out", str(out),
                          "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen, t0 = 0, time.time()
    try:
        while p.poll() is None and time.time() - t0 < 120:
            try:   # the writer holds the file: read it without HDF5's lock, retry on a torn read
                with h5py.File(out, "r", locking=False) as f:
                    ck = read_checkpoint(f, arrays=False)
                    seen = ck["meta"]["n_frames"] if ck else 0
            except (OSError, KeyError, AttributeError, RuntimeError, ValueError):
                pass
            if seen >= 20:
                p.send_signal(signal.SIGKILL)
                break
            time.sleep(0.002)
    finally:
        if p.poll() is None and seen < 20:
            p.kill()
        p.wait()
    assert p.returncode == -signal.SIGKILL, p.stderr.read().decode()[-2000:]
    with open_result(out) as f:                                   # opens with the normal lock
        n = f["frames/time"].shape[0]
        assert not f.attrs["complete"] and n >= seen
    ref, got = load(ref_path), load(out)
    assert n + 10 <= len(ref["frames"]["time"])
    for k in ("time", "position", "velocity", "stress"):
        assert np.array_equal(got["frames"][k], ref["frames"][k][:n]), k
    # resumed for 5 chunks (10 frames) from the last checkpoint, it goes on bit for bit
    res = resume(out, max_chunks=5)
    m = res.resumed_from + 10
    assert not res.complete and seen <= res.resumed_from <= n and len(res.frames["time"]) == m
    got = load(out)
    for g in ("frames", "energy"):
        for k, v in got[g].items():
            assert np.array_equal(v, ref[g][k][:m]), (g, k)


# ---------------------------------------------------------------------------- 2b. NaN / Inf

def test_nonfinite_state_names_step_and_particle_and_keeps_good_frames(tmp_path):
    # a load of 3e38 N (close to the float32 limit) accelerates body 'rocket' until its
    # velocity and position overflow to inf; 'still' stays finite. The load is far past
    # what the barrier holds (forced) and the rocket leaves the scene at once: the
    # health checks are off so that the run reaches the non-finite state. One chunk holds
    # the whole run (100 steps of the 50 us dt fitted to the 0.1 ms frames): the frames go
    # non-finite (step 30) before the state does, which the search of the chunk then finds
    mat = jd.Material("g", density=2500.0, young=1e6)
    still = jd.Body("still", "g", lattice="explicit", positions=[[0, 0, 0]], radius=0.005)
    rocket = jd.Body("rocket", "g", lattice="explicit", positions=[[0.1, 0, 0], [0.2, 0, 0]], radius=0.005)
    sc = jd.Scene([mat], [still, rocket], loads=[jd.Load("rocket", (3e38, 0, 0))],
                  run=jd.Run(t_end=0.005, frame_interval=1e-4, chunk_steps=200, force_dt=True,
                             health="off"))
    out = tmp_path / "nan.h5"
    with pytest.raises(jd.SimulationError) as e:
        jd.simulate(sc, out)
    err = e.value
    assert err.particle == 1 and err.body == "rocket" and err.step > 0
    msg = str(err)
    assert f"step {err.step}" in msg and "particle 1 (particle 0 of body 'rocket')" in msg
    assert "inf" in msg and f"{err.frames_kept} good frames kept" in msg
    # stepped independently (one scan), the state is finite up to step - 1 and not at step
    model = jd.build(sc)
    p = model.params()
    d = model.derived(p)

    def one(s, _):
        s = model.step(p, d, s)[0]
        return s, jax.numpy.isfinite(s.x).all() & jax.numpy.isfinite(s.v).all()
    finite = np.asarray(jax.lax.scan(one, model.init_state(p), None, length=err.step)[1])
    assert finite[:-1].all() and not finite[-1]
    # in chunks of 50 steps the frames of the first chunk go non-finite (at simulation
    # step 30) while its state is still finite: the error names the frame's first bad
    # particle
    sc.run.chunk_steps = 50
    with pytest.raises(jd.SimulationError) as e:
        jd.simulate(sc, tmp_path / "nan50.h5")
    err = e.value
    assert err.particle == 1 and err.body == "rocket" and 0 < err.step <= 50
    assert f"non-finite frame at step {err.step}" in str(err) and "inf" in str(err)
    with open_result(out) as f:
        assert f["frames/time"].shape[0] == err.frames_kept > 0
        assert np.isfinite(f["frames/position"][()]).all() and np.isfinite(f["frames/velocity"][()]).all()
        assert not f.attrs["complete"]


# ---------------------------------------------------------------------------- 3. memory

def test_scene_too_large_is_refused_before_allocation(no_compile):
    # 3 m cube of 1 mm grains: 2.7e10 particles; refused from counts alone, fast
    sc = jd.Scene([jd.Material("g", density=2500.0, young=1e7)],
                  [jd.Body("huge", "g", lo=(0, 0, 0), hi=(3, 3, 3), radius=5e-4)])
    t = time.perf_counter()
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(sc)
    assert time.perf_counter() - t < 2.0
    assert e.value.field == "bodies" and "27000000000 particles" in str(e.value)
    assert "GB" in str(e.value) and "run.max_memory" in str(e.value)


def test_max_memory_and_too_many_frames_are_refused_before_compiling(no_compile):
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(dropped(max_memory=100.0))
    assert e.value.field == "bodies" and "1e-07 GB run.max_memory" in str(e.value)
    # a frame every step of 2e9 steps: refused on frames (after dt is known)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(dropped(t_end=2e5, frame_interval=1e-4, max_memory=1e9))
    assert e.value.field == "run.frame_interval" and "2000000001 frames" in str(e.value)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(dropped(t_end=1e6, frame_interval=1e3))
    assert e.value.field == "run.t_end" and "2147483647 steps" in str(e.value)


# ---------------------------------------------------------------------------- 3b. geometry

def test_overlapping_bodies_and_particles_outside_walls(no_compile):
    sand, clay = jd.Material("sand", density=1600.0, young=1e7), jd.Material("clay", density=1800.0, young=1e7)
    a = jd.Body("a", "sand", lo=(0, 0, 0), hi=(0.04, 0.04, 0.04), radius=0.005)
    b = jd.Body("b", "clay", lo=(0.03, 0, 0), hi=(0.07, 0.04, 0.04), radius=0.005)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(jd.Scene([sand, clay], [a, b]))
    assert e.value.field == "bodies[1]" and "does not overlap bodies[0] ('a')" in str(e.value)
    b.lo, b.hi = (0.04, 0, 0), (0.08, 0.04, 0.04)           # touching faces are fine
    jd.Scene([sand, clay], [a, b]).validate()
    floor = jd.Plane("floor", point=(0, 0, 0.02), normal=(0, 0, 1), young=1e8)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(jd.Scene([sand, clay], [a, b], [floor]))
    assert e.value.field == "bodies[0]" and "boundaries[0] ('floor')" in str(e.value)
    blade = jd.Box("blade", center=(0.02, 0.02, 0.02), half_size=(0.003, 0.1, 0.1), young=1e8)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(jd.Scene([sand, clay], [a, b], [blade]))
    assert e.value.field == "bodies[0]" and "outside it" in str(e.value)
    twin = jd.Body("t", "sand", lattice="explicit", positions=[[0.2, 0, 0], [0.2, 0, 0.001]], radius=0.005)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(jd.Scene([sand, clay], [a, b, twin]))
    assert e.value.field == "bodies[2].positions" and "co-penetration" in str(e.value)


# ---------------------------------------------------------------------------- 4. output

def test_existing_result_is_not_overwritten_without_overwrite(tmp_path, capsys):
    toml = tmp_path / "d.toml"
    toml.write_text(jd.scene_to_toml(dropped()))
    out = tmp_path / "d.h5"
    out.write_bytes(b"precious")
    assert main(["run", str(toml), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and str(out) in err and "Traceback" not in err
    assert out.read_bytes() == b"precious"
    assert main(["run", str(toml), "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert load(out)["frames"]["time"].shape == (21,)


def test_cli_max_chunks_then_resume(tmp_path, capsys):
    toml = tmp_path / "d.toml"
    toml.write_text(jd.scene_to_toml(dropped()))
    out = tmp_path / "d.h5"
    assert main(["run", str(toml), "--out", str(out), "--quiet", "--max-chunks", "3"]) == 0
    assert f"jaxdem run --resume {out}" in capsys.readouterr().err
    assert load(out)["frames"]["time"].shape == (6,) and not load(out)["attrs"]["complete"]
    assert main(["info", str(out)]) == 0
    assert f"incomplete run (stopped or killed): continue it with `jaxdem run --resume {out}`" \
        in capsys.readouterr().out
    assert main(["run", "--resume", str(out), "--set", "run.t_end=1"]) == 2      # scene is the file's
    assert "--set" in capsys.readouterr().err
    assert main(["run", str(toml), "--set", "run.t_end=0.03", "--resume", str(out)]) == 2
    assert "run.t_end is 0.02 in the file, 0.03 here" in capsys.readouterr().err
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    res = load(out)
    assert res["frames"]["time"].shape == (21,) and res["attrs"]["complete"]
    assert main(["run", "--resume", str(out)]) == 2                             # complete: refused
    assert "this one is complete" in capsys.readouterr().err


def test_unwritable_paths_are_reported(tmp_path, no_compile, capsys):
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(dropped(), tmp_path / "no" / "such" / "x.h5")
    assert e.value.field == "out" and "does not exist" in str(e.value)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(dropped(), tmp_path)
    assert e.value.field == "out" and "not a folder" in str(e.value)
    # /proc refuses new files even to root: the OSError of h5py becomes one clear line
    assert main(["run", "demo", "--out", "/proc/jaxdem-test.h5", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "jaxdem: error: out = '/proc/jaxdem-test.h5'" in err and "Traceback" not in err


def test_full_disk_stops_before_writing_keeps_frames_and_resumes(tmp_path, monkeypatch):
    # the disk fills after the 4th chunk: the run stops before a write that would fail
    # half way, the file keeps 4 chunks of frames and its checkpoint, and once there is
    # room again the resumed run is the uninterrupted one
    jd.simulate(dropped(), tmp_path / "whole.h5")
    real, calls = jaxdem.runner.shutil.disk_usage, []

    def usage(path):
        calls.append(path)
        u = real(path)
        return u._replace(free=1000) if len(calls) > 4 else u
    monkeypatch.setattr(jaxdem.runner.shutil, "disk_usage", usage)
    out = tmp_path / "full.h5"
    with pytest.raises(OutputError) as e:
        jd.simulate(dropped(), out)
    msg = str(e.value)
    assert str(out) in msg and "No space left on device (1000 bytes free" in msg
    assert "8 frames" in msg and "--resume" in msg
    with open_result(out) as f:
        assert f["frames/time"].shape[0] == 8 and read_checkpoint(f, arrays=False)["meta"]["n_frames"] == 8
    monkeypatch.setattr(jaxdem.runner.shutil, "disk_usage", real)
    resume(out)
    assert_same_result(tmp_path / "whole.h5", out)


def test_failed_write_is_one_clear_error(tmp_path):
    # RLIMIT_FSIZE makes writes past a size fail with EFBIG, as a quota or a disk that
    # fills under another program fails them (Python ignores SIGXFSZ). Past 60 kB
    # the first chunk's write fails (its datasets and views are made then): nothing
    # to resume, and the message says so; past 200 kB a checkpoint is on disk, and
    # the message's advice to resume holds (tests/test_faults.py tries every write)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    for limit, kept in ((60_000, "it cannot be resumed: a result with a checkpoint (the run stopped "
                                 "before its first chunk was written; start it again)"),
                        (200_000, "frames up to its last checkpoint are kept in it (free space, then "
                                  "`jaxdem run --resume ")):
        out = tmp_path / f"big{limit}.h5"
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
        try:
            with pytest.raises(OutputError) as e:
                jd.simulate(dropped(t_end=1.0), out)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        msg = str(e.value)
        assert msg.startswith(f"cannot write {out}: File too large [errno 27]; ") and kept in msg, msg


def test_format_version_is_checked(tmp_path, no_compile):
    out = tmp_path / "v.h5"
    with h5py.File(out, "w") as f:
        f.attrs.update(jaxdem_version="0.1.0", format_version=FORMAT_VERSION + 1, scene="")
    with pytest.raises(jd.SceneError) as e:
        open_result(out)
    assert e.value.field == "result.format_version" and "newer jaxdem" in str(e.value)
    for bad, text in (("two", "an integer"), (0, "one of 1, 2")):
        with h5py.File(out, "a") as f:
            f.attrs["format_version"] = bad
        with pytest.raises(jd.SceneError) as e:
            open_result(out)
        assert e.value.field == "result.format_version" and text in str(e.value)
    with h5py.File(out, "a") as f:
        del f.attrs["format_version"]
    with pytest.raises(jd.SceneError) as e:
        open_result(out)
    assert e.value.field == "result" and "format_version" in str(e.value)
    # format 1 (before checkpoints) still opens, but cannot be resumed
    with h5py.File(out, "a") as f:
        f.attrs["format_version"] = 1
        f.attrs["scene"] = jd.scene_to_toml(dropped())
    open_result(out).close()
    with pytest.raises(jd.SceneError) as e:
        resume(out)
    assert e.value.field == "--resume" and "format 1" in str(e.value)
