"""Batched sweeps (jaxdem.sweep): each member equals its own single run, overflow of
the members' contact lists is handled for all with no dropped pair, the sweep sharded
over 4 (forced) CPU devices and over two jax.distributed processes equals the
unsharded one, the CLI writes a sweep file that `jaxdem plot` draws, and keys that
would change the structure are refused with a SceneError naming them.

The scene is a small bonded beam (32 particles) on two box supports struck by a
bonded hammer (8 particles) that starts 12 mm above it, beyond the reach of the
contact list; run.dt is given so that a member and its single run share the step.

The comparisons run in float64 (run.precision; jaxdem enters jax.enable_x64 itself).
Tolerance of member vs single run: the batch is a different XLA program (vmapped,
jitted initial step where the runner's is eager, the union of the members' force
terms: friction compiled for the frictionless member adds exact zeros), so sums may
be rounded differently, and a fracturing beam amplifies rounding (in float32 the
velocities of a damped variant of this scene differed by up to 6e-5 of their peak
after 3000 steps with bonds breaking). Allowed in float64: 1e-9 of the peak of each compared array, or
1e-15 absolute; observed: bit-for-bit equal. Broken-bond sets are compared exactly.
"""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.cli import main
from jaxdem.sweep import load_sweep, resolve_key
from jaxdem.config import read_scene_dict

# the module's fixtures (the reference sweep, the single runs, the launched
# subprocesses) are built once, on one worker: split over two, each built its own
pytestmark = pytest.mark.xdist_group("test_sweep")

TINY = """
name = "tiny-beam"
[run]
t_end = 0.006
dt = 2.0e-6
frame_interval = 0.0005
reaction_interval = 0.0001
chunk_steps = 1000
precision = "float64"
[materials.rock]
density = 2500.0
young = 1.0e8
tensile_strength = 2.0e5
r_infl = 3.0
friction = 0.3
[materials.metal]
density = 7800.0
young = 1.0e9
tensile_strength = inf
r_infl = 3.0
[[bodies]]
name = "beam"
material = "rock"
lattice = "cubic"
lo = [0.0, 0.0, 0.0]
hi = [0.16, 0.04, 0.04]
radius = 0.01
[[bodies]]
name = "hammer"
material = "metal"
lattice = "cubic"
lo = [0.06, 0.0, 0.0525]
hi = [0.10, 0.04, 0.0925]
radius = 0.01
velocity = [0.0, 0.0, -2.0]
[[boundaries]]
type = "box"
name = "support_left"
center = [0.01, 0.02, -0.005]
half_size = [0.01, 0.04, 0.005]
young = 1.0e9
[[boundaries]]
type = "box"
name = "support_right"
center = [0.15, 0.02, -0.005]
half_size = [0.01, 0.04, 0.005]
young = 1.0e9
"""
# member 0: slow hammer, no particle friction (the single run compiles no friction);
# member 1: fast hammer with friction (the batch compiles friction for both)
MEMBERS = [{"hammer.velocity": 3.0, "rock.friction": 0.0},
           {"hammer.velocity": 8.0, "rock.friction": 0.3}]
SINGLE_SETS = [["hammer.velocity=3", "materials.rock.friction=0"],
               ["hammer.velocity=8", "materials.rock.friction=0.3"]]
ROOT = Path(__file__).resolve().parents[1]


GRAINS = """
name = "two-grains"
[run]
t_end = 0.002
dt = 1.0e-6
frame_interval = 0.0002
chunk_steps = 1000
precision = "float64"
[materials.grain]
density = 2500.0
young = 1.0e7
damping_ratio = 0.1
[[bodies]]
name = "a"
material = "grain"
lattice = "explicit"
positions = [[-0.0101, 0.0, 0.0]]
radius = 0.01
velocity = [1.0, 0.2, 0.0]
[[bodies]]
name = "b"
material = "grain"
lattice = "explicit"
positions = [[0.0101, 0.0, 0.0]]
radius = 0.01
velocity = [-1.0, 0.0, 0.0]
"""
GRAIN_MEMBERS = [{"a.velocity": 0.5, "grain.friction": 0.0}, {"a.velocity": 2.0, "grain.friction": 0.5}]
DIST = r"""
import sys, json
import jax
jax.distributed.initialize(coordinator_address=f"localhost:{sys.argv[1]}", num_processes=2,
                           process_id=int(sys.argv[2]))
import jaxdem as jd
res = jd.sweep(jd.load_scene(sys.argv[3]), json.loads(sys.argv[4]),
               sys.argv[5] if jax.process_index() == 0 else None)
print("devices", res.devices, "processes", res.processes, flush=True)
"""


def _close(a, b, abs_floor=1e-15):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    tol = max(1e-9 * np.abs(b).max(), abs_floor)
    return a.shape == b.shape and np.abs(a - b).max() <= tol, float(np.abs(a - b).max()), tol


def assert_member_equal(frames, reactions, ref_frames, ref_reactions, what):
    for key in ("position", "velocity", "displacement", "stress"):
        ok, err, tol = _close(frames[key], ref_frames[key])
        assert ok, f"{what}: {key} differs by {err:.3g} > {tol:.3g}"
    assert np.array_equal(frames["bond_intact"], ref_frames["bond_intact"]), f"{what}: broken bonds differ"
    for name in ("support_left", "support_right"):
        ok, err, tol = _close(reactions[name]["force"], ref_reactions[name]["force"])
        assert ok, f"{what}: reaction of {name} differs by {err:.3g} > {tol:.3g}"


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """The scene files, and the subprocess runs started first so that they compile
    on the other core while this process computes its references: `jaxdem sweep`
    with 4 forced host devices (XLA_FLAGS must be set before JAX starts), and two
    processes joined by jax.distributed."""
    d = tmp_path_factory.mktemp("sweep")
    (d / "tiny-beam.toml").write_text(TINY)
    (d / "grains.toml").write_text(GRAINS)
    (d / "dist.py").write_text(DIST)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    cli = subprocess.Popen([sys.executable, "-m", "jaxdem.cli", "sweep", str(d / "tiny-beam.toml"),
                            "--param", "hammer.velocity=3,8", "--param", "rock.friction=0,0.3",
                            "--set", "run.neighbor_capacity_multiplier=1.0",   # tight room: overflows
                            "--out", str(d / "cli.h5"), "--quiet"], env=env, cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    dist = [subprocess.Popen([sys.executable, str(d / "dist.py"), str(port), str(k), str(d / "grains.toml"),
                              json.dumps(GRAIN_MEMBERS), str(d / "dist.h5")], env=env, cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(2)]
    yield {"dir": d, "cli": cli, "dist": dist}
    for p in [cli, *dist]:
        if p.poll() is None:
            p.kill()
            p.communicate()


@pytest.fixture(scope="module")
def case(launched):
    """The unsharded reference sweep. Its contact lists start with exactly the pairs
    found at t = 0 (and the default cell room), so they overflow."""
    d = launched["dir"]
    path = d / "tiny-beam.toml"
    scene = jd.load_scene(path)
    m = jd.build(scene)
    cap = m.contact_list.count_pairs(m.a["position"])
    res = jd.sweep(scene, MEMBERS, d / "ref.h5", neighbor_capacity=cap)
    return {"dir": d, "path": path, "scene": scene, "res": res, "cap": cap}


@pytest.fixture(scope="module")
def singles(case):
    """The reference single runs: jaxdem.simulate of each member's scene (the same
    run.dt), with ample room in the contact list and its cell list (no reallocation;
    the capacity multiplier sets only the room, not the physics)."""
    runs = [jd.simulate(jd.load_scene(case["path"], sets + ["run.neighbor_capacity_multiplier=4"]),
                        neighbor_capacity=4 * case["cap"]) for sets in SINGLE_SETS]
    assert [r.reallocations for r in runs] == [0, 0]
    return runs


def test_each_member_equals_its_single_run(case, singles):
    res = case["res"]
    assert res.model.features.pair_friction          # the union of the members' terms
    for k, one in enumerate(singles):
        assert one.model.features.pair_friction == (k == 1)   # member 0 compiles no friction alone
        mem = res.member(k)
        assert np.array_equal(mem["frames"]["time"], one.frames["time"])
        assert_member_equal(mem["frames"], mem["reactions"], one.frames, one.reactions, f"member {k}")
        assert (~one.frames["bond_intact"][-1]).sum() > 0    # the hammer hit and broke bonds
    # and the fast hammer's pulse reached the supports (the slow one's barely does)
    assert np.abs(singles[1].reactions["support_left"]["force"]).max() > 100.0


def test_overflow_is_redone_for_all_members_without_dropped_pairs(case, singles):
    """The reference sweep started with room for exactly the initial pairs (and the
    default cell room): its lists overflowed, all members' lists were regrown to one
    shared room and the chunk redone; the members still equal the single runs that
    had ample room from the start, so no pair was dropped."""
    res = case["res"]
    assert res.reallocations >= 1 and res.overflows[0][1]
    assert res.state.nbrs.idx.shape[-1] > case["cap"]
    for k, one in enumerate(singles):
        mem = res.member(k)
        assert_member_equal(mem["frames"], mem["reactions"], one.frames, one.reactions, f"member {k}")


def test_sweep_file_layout(case):
    with h5py.File(case["dir"] / "ref.h5") as f:
        assert f.attrs["kind"] == "sweep" and int(f.attrs["format_version"]) >= 1
        assert list(f["parameters"].attrs["names"]) == ["bodies.hammer.velocity", "materials.rock.friction"]
        assert np.allclose(f["parameters/table"][:], [[3.0, 0.0], [8.0, 0.3]])
        nf = f["frames/time"].shape[0]
        n = f["particles/radius"].shape[0]
        assert f["frames/position"].shape == (2, nf, n, 3)
        assert f["energy/kinetic"].shape == (2, nf)
        k = f["boundaries/support_left/time"].shape[0]
        assert f["boundaries/support_left/force"].shape == (2, k, 3)
        assert f["particles/mass"].shape == (2, n)
    res = load_sweep(case["dir"] / "ref.h5")
    assert np.array_equal(res["frames"]["position"], case["res"].frames["position"])
    assert res["values"] == [(3.0, 0.0), (8.0, 0.3)]


def test_cli_sweep_sharded_over_4_devices_equals_unsharded_and_plots(launched, case):
    """`jaxdem sweep` in a subprocess with 4 forced host devices (started by the
    `launched` fixture): the product hammer.velocity = 4, 8 x rock.friction = 0, 0.3 (4
    members, one per device), whose (3, 0) and (8, 0.3) members must equal the
    unsharded reference sweep. With a room of exactly the pairs and cell fillings
    found at t = 0 (capacity multiplier 1) the sharded lists overflow too (checked)
    and are regrown across the devices. Then `jaxdem plot` draws the
    reactions (Fig. 5c style)."""
    out = case["dir"] / "cli.h5"
    p = launched["cli"]
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr[-3000:]
    assert "on 4 device(s)" in stdout
    cli = load_sweep(out)
    assert cli["attrs"]["devices"] == 4 and cli["attrs"]["reallocations"] >= 1
    assert cli["values"] == [(3.0, 0.0), (3.0, 0.3), (8.0, 0.0), (8.0, 0.3)]
    ref = case["res"]
    for k_cli, k_ref in ((0, 0), (3, 1)):
        fr = {k: (v if k == "time" else v[k_cli]) for k, v in cli["frames"].items()}
        re = {n: {"force": b["force"][k_cli]} for n, b in cli["boundaries"].items()}
        mem = ref.member(k_ref)
        assert_member_equal(fr, re, mem["frames"], mem["reactions"], f"sharded member {k_cli}")
    assert main(["plot", str(out), "--out-dir", str(case["dir"] / "fig")]) == 0
    png = case["dir"] / "fig" / "cli_reactions.png"
    assert png.exists() and png.stat().st_size > 10_000


def test_keys_that_change_the_structure_are_refused(tmp_path):
    path = tmp_path / "tiny-beam.toml"
    path.write_text(TINY)
    d = read_scene_dict(path)
    assert resolve_key(d, "hammer.velocity") == "bodies.hammer.velocity"
    assert resolve_key(d, "rock.young") == "materials.rock.young"
    assert resolve_key(d, "support_left.friction") == "boundaries.support_left.friction"
    sc = jd.load_scene(path)
    for key, values in (("rock.r_infl", [2.0, 3.0]), ("hammer.radius", [0.01, 0.02]),
                        ("run.dt", [1e-6, 2e-6]), ("support_left.center", [[0, 0, 0]]),
                        ("nosuch.young", [1e8]), ("rock.young", []), ("hammer.velocity", [[1, 2]])):
        with pytest.raises(jd.SceneError) as e:
            jd.sweep(sc, {key: values})
        assert key in str(e.value)
    # f_t = 0 makes no bonds: a structural change found when the members are built
    with pytest.raises(jd.SceneError) as e:
        jd.sweep(sc, {"rock.tensile_strength": [2e5, 0.0]})
    assert "rock.tensile_strength" in str(e.value) and "bond" in str(e.value)


def test_two_processes_joined_by_jax_distributed_equal_unsharded(launched):
    """Two local processes (one CPU device each) joined by jax.distributed (JAX's gloo
    CPU collectives): the scenario axis spans both processes' devices, process 0
    writes the file. Reference: the same sweep unsharded in this process. (Two
    grains colliding obliquely, friction in one member only: a small program, so the
    compilations stay short.)"""
    d = launched["dir"]
    ref = jd.sweep(jd.load_scene(d / "grains.toml"), GRAIN_MEMBERS)
    for p in launched["dist"]:
        o, e = p.communicate(timeout=600)
        assert p.returncode == 0, e[-3000:]
        assert "devices 2 processes 2" in o
    dist = load_sweep(d / "dist.h5")
    assert dist["attrs"]["processes"] == 2
    # the grains collide (their velocity changes): the compared runs have contact in them
    v = ref.frames["velocity"]
    assert np.all(np.abs(v[:, -1, 0, 0] - v[:, 0, 0, 0]) > 0.1)
    for k in range(2):
        for key in ("position", "velocity"):
            ok, err, tol = _close(dist["frames"][key][k], ref.frames[key][k])
            assert ok, f"distributed member {k}: {key} differs by {err:.3g} > {tol:.3g}"


def test_an_interrupted_sweep_resumes_bit_for_bit(case):
    """A sweep stopped after its first chunk (max_chunks, as a batch job's time limit
    would) keeps a checkpoint of every member; `jaxdem sweep --resume` continues it
    through the chunk driver of single runs. Reference: the uninterrupted sweep of the
    same members and contact-list room (`case`); equal bit for bit (float64, the same
    program on the same device: the checkpoint holds the state exactly)."""
    d = case["dir"]
    part = d / "part.h5"
    first = jd.sweep(case["scene"], MEMBERS, part, neighbor_capacity=case["cap"], max_chunks=1)
    assert not first.complete and 0 < len(first.frames["time"]) < len(case["res"].frames["time"])
    with h5py.File(part) as f:
        assert not f.attrs["complete"] and "checkpoint" in f
    assert main(["sweep", "--resume", str(part), "--quiet"]) == 0
    got, ref = load_sweep(part), load_sweep(d / "ref.h5")
    assert got["attrs"]["complete"]
    for grp in ("frames", "energy"):
        for key, arr in ref[grp].items():
            assert np.array_equal(got[grp][key], arr), f"{grp}/{key}"
    for name, b in ref["boundaries"].items():
        assert np.array_equal(got["boundaries"][name]["force"], b["force"]), name
    # a finished sweep is refused by name
    with pytest.raises(jd.SceneError, match="complete"):
        jd.resume_sweep(part)


FALL = """
name = "fall"
[run]
t_end = 0.01
dt = 2.0e-6
frame_interval = 0.001
chunk_steps = 1000
precision = "float64"
contact_steps = 0
force_dt = true
[materials.grain]
density = 2500.0
young = 1.0e7
damping_ratio = 0.1
[[bodies]]
name = "a"
material = "grain"
lattice = "explicit"
positions = [[0.0, 0.0, 0.0105]]
radius = 0.01
velocity = [0.0, 0.0, -2.0]
[[boundaries]]
type = "plane"
name = "floor"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
young = 1.0e7
"""


def test_a_member_failing_a_health_check_stops_the_sweep_and_is_named(tmp_path, capsys):
    """Run health (jaxdem.health) checks every member of a sweep as it checks a run: a
    grain dropped at 2 m/s onto a floor of E = 1 Pa (member 1; force_dt lets the
    impact past the check before compiling) goes through the floor's barrier, and the
    sweep stops with a HealthError naming scenario 1, the boundary and the step, with
    the good frames of every member kept in the file; member 0 (E = 10 MPa) bounces
    and passes. Reference: the barrier's minimum distance R (1 - alpha)."""
    path = tmp_path / "fall.toml"
    path.write_text(FALL)
    scene = jd.load_scene(path)
    with pytest.raises(jd.HealthError) as e:
        jd.sweep(scene, {"floor.young": [1e7, 1.0]}, tmp_path / "fall.h5")
    err = e.value
    assert err.kind == "boundary" and err.boundary == "floor" and "scenario 1" in str(err)
    with h5py.File(tmp_path / "fall.h5") as f:
        assert f["frames/position"].shape[:2] == (2, err.frames_kept)
        assert f.attrs["health"] == "stopped" and int(f.attrs["health_scenario"]) == 1
        assert int(f.attrs["health_scenarios_failed"]) == 1   # member 0 passed its checks
    # jaxdem info names the verdict, the failing member and its violation
    assert main(["info", str(tmp_path / "fall.h5")]) == 0
    text = capsys.readouterr().out
    assert "health: stopped (run.health = 'stop'); scenario 1 failed first (1 of 2 failed); " \
           "first violation at step " in text and "boundary 'floor'" in text
