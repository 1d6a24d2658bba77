"""JAX's persistent compilation cache (jaxdem.cache), on by default for runs: a second
process running the same scene compiles nothing (every program, the fused kernels'
custom calls included, is loaded from $JAXDEM_CACHE_DIR/xla) and traces neither the
chunk nor the start (their lowered modules are read from $JAXDEM_CACHE_DIR/programs),
and gives the same result, while with the cache switched off it compiles them all
again. Compilations
are counted in each process with jax.monitoring: a backend compile event that is not
a persistent-cache hit is a compilation. Also the run's timing line and attributes."""
import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np

SCENE = """
name = "tiny"
[run]
t_end = 0.0002
frame_interval = 0.0001
[materials.m]
density = 2500.0
young = 1.0e7
[[bodies]]
name = "grains"
material = "m"
lattice = "cubic"
lo = [0.0, 0.0, 0.01]
hi = [0.02, 0.02, 0.03]
radius = 0.005
[[boundaries]]
type = "plane"
name = "floor"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
young = 1.0e8
"""   # on the CPU its chunk calls three fused kernels (contacts, pairs, walls)

# the CLI in a fresh process, counting compilations and persistent-cache hits
COUNT = """
import json, sys
from jax import monitoring
n = {"compiles": 0, "hits": 0, "traced": []}
def on_duration(name, secs, **kw):
    n["compiles"] += name == "/jax/core/compile/backend_compile_duration"
    if name == "/jax/core/compile/jaxpr_trace_duration" and kw.get("fun_name") in (
            "run_chunk", "_start", "sweep_chunk", "sweep_start"):
        n["traced"].append(kw["fun_name"])
def on_event(name, **kw):
    n["hits"] += name == "/jax/compilation_cache/cache_hits"
monitoring.register_event_duration_secs_listener(on_duration)
monitoring.register_event_listener(on_event)
from jaxdem.cli import main
rc = main(sys.argv[1:])
print("COUNTS " + json.dumps({**n, "rc": rc}))
"""


def _env(cache):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAXDEM_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR",
                        "JAX_ENABLE_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    env["JAXDEM_CACHE_DIR"] = str(cache)
    return env


def _run(tmp_path, cache, out, *extra, command="run"):
    r = subprocess.run([sys.executable, "-c", COUNT, command, str(tmp_path / "tiny.toml"), "--out",
                        str(tmp_path / out), "--quiet", *extra],
                       capture_output=True, text=True, env=_env(cache), timeout=600)
    lines = r.stdout.splitlines()
    assert r.returncode == 0 and lines[-1].startswith("COUNTS "), r.stdout + r.stderr
    n = json.loads(lines[-1][7:])
    assert n["rc"] == 0 and n["compiles"] > 0, n
    return n, lines[-2]


def _frames(path):
    with h5py.File(path) as f:
        return {k: f["frames"][k][()] for k in f["frames"]}, dict(f.attrs)


def test_a_second_process_compiles_nothing_and_none_without_the_cache(tmp_path):
    cache = _tiny_cache(tmp_path)

    first, timing = _run(tmp_path, cache, "1.h5")
    listing = lambda: sorted(p.name for p in (cache / "xla").glob("*"))
    stored = lambda: sorted(p.name for p in (cache / "programs").glob("*"))
    entries, programs = listing(), stored()
    assert first["compiles"] > first["hits"] and entries, first   # compiled, and written
    assert sorted(first["traced"]) == ["_start", "run_chunk"], first
    assert [p.split("-")[0] for p in programs] == ["_start", "run_chunk"], programs

    # the same scene again: the chunk and the start are not even traced (stored programs)
    second, _ = _run(tmp_path, cache, "2.h5")
    assert second["hits"] == second["compiles"], second       # every program from the cache
    assert second["traced"] == [], second
    assert listing() == entries and stored() == programs

    # a run stopped after its first chunk and resumed from its file (whose scene is read
    # back from the TOML it stored) runs the stored chunk too, to the same frames
    _run(tmp_path, cache, "r.h5", "--set", "run.chunk_steps=1", "--max-chunks", "1")
    kept = stored()
    r = subprocess.run([sys.executable, "-c", COUNT, "run", "--resume", str(tmp_path / "r.h5"), "--quiet"],
                       capture_output=True, text=True, env=_env(cache), timeout=600)
    resumed = json.loads(r.stdout.splitlines()[-1][7:])
    assert resumed["traced"] == [] and stored() == kept, (resumed, r.stderr)

    off, _ = _run(tmp_path, cache, "3.h5", "--no-compilation-cache")
    assert off["hits"] == 0 and off["compiles"] == first["compiles"], (off, first)
    assert sorted(off["traced"]) == ["_start", "run_chunk"] and stored() == kept, off

    (f1, a1), (f2, _), (f3, _), (fr, _) = (_frames(tmp_path / p) for p in ("1.h5", "2.h5", "3.h5", "r.h5"))
    for k in f1:   # a program loaded from the cache runs as the one compiled
        assert np.array_equal(f1[k], f2[k]) and np.array_equal(f1[k], f3[k]) and np.array_equal(f1[k], fr[k]), k

    # another value of the scene is another program (its key holds the whole scene):
    # traced again, stored beside the first, and its own result
    stiffer, _ = _run(tmp_path, cache, "4.h5", "--set", "run.gravity=[0, 0, -9.81]")
    assert sorted(stiffer["traced"]) == ["_start", "run_chunk"] and len(stored()) == len(kept) + 2, stiffer
    assert not np.array_equal(_frames(tmp_path / "4.h5")[0]["position"], f1["position"])

    # a damaged stored program is not used (a warning), the run traces it and stores it again
    chunk = cache / "programs" / programs[1]   # the first run's chunk
    chunk.write_bytes(chunk.read_bytes()[:100])
    again, _ = _run(tmp_path, cache, "5.h5")
    assert again["traced"] == ["run_chunk"] and chunk.stat().st_size > 100, again
    assert np.array_equal(_frames(tmp_path / "5.h5")[0]["position"], f1["position"])

    # jaxdem run ends with its phases and step rate, which the file records too
    assert timing.startswith("time: build ") and "particle-steps/s" in timing, timing
    phases = [a1[f"time_{k}"] for k in ("build", "compile", "stepping", "output", "other")]
    assert all(t >= 0 for t in phases) and a1["time_compile"] > 0 and a1["step_rate"] > 0
    assert abs(sum(phases) - a1["time_total"]) < 1e-6 * a1["time_total"] + 1e-9


def _tiny_cache(tmp_path):
    from jaxdem import native
    cache = tmp_path / "cache"
    cache.mkdir()
    for so in native._cache_dir().glob("jaxdem_kernels_*.so"):   # no C++ build in the test
        shutil.copy(so, cache)
    (tmp_path / "tiny.toml").write_text(SCENE)
    return cache


def test_a_second_sweep_of_other_values_traces_and_compiles_nothing(tmp_path):
    """The members' values are arguments of the sweep's programs: a sweep of other
    values of the same key runs the stored programs (nothing traced, every compile a
    cache hit) and gives, bit for bit, what the same sweep gives with the cache off."""
    cache = _tiny_cache(tmp_path)
    sweep = lambda out, values, *extra: _run(tmp_path, cache, out, "--param", f"run.gravity={values}", *extra,
                                             command="sweep")[0]
    first = sweep("1.h5", "[0,0,-9.81],[0,0,-5]")
    assert sorted(first["traced"]) == ["sweep_chunk", "sweep_start"], first
    second = sweep("2.h5", "[0,0,-1],[0,0,-2]")
    assert second["traced"] == [] and second["hits"] == second["compiles"], second
    off = sweep("3.h5", "[0,0,-1],[0,0,-2]", "--no-compilation-cache")
    assert off["hits"] == 0 and sorted(off["traced"]) == ["sweep_chunk", "sweep_start"], off
    f2, f3 = _frames(tmp_path / "2.h5")[0], _frames(tmp_path / "3.h5")[0]
    assert not np.array_equal(f2["position"][0], f2["position"][1])   # the members differ
    for k in f2:
        assert np.array_equal(f2[k], f3[k]), k


def test_the_switch_and_a_folder_configured_in_jax(tmp_path):
    code = ("import jaxdem, jax\nbefore = jax.config.jax_compilation_cache_dir\n"
            "from jaxdem.cache import use_compilation_cache as u\n"
            "print(before, u(), u(True), jax.config.jax_persistent_cache_min_compile_time_secs)")
    run = lambda **env: subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                       check=True, env={**_env(tmp_path), **env}).stdout.split()
    # import jaxdem does not switch it on; the first call decides for the process
    assert run() == ["None", str(tmp_path / "xla"), str(tmp_path / "xla"), "0.0"]
    assert run(JAXDEM_COMPILATION_CACHE="0") == ["None", "None", "None", "1.0"]
    mine = str(tmp_path / "mine")   # the user's own folder and threshold are kept
    assert run(JAX_COMPILATION_CACHE_DIR=mine, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="2") == \
        [mine, mine, mine, "2.0"]


def test_a_program_key_takes_numbers_by_value():
    """The stored programs' key (jaxdem.cache._digest) of a scene read back from a
    result file must be the key of the scene written: a tuple, a list and an array of
    the same numbers, a NumPy scalar and a Python number, hash alike; another value,
    another order, another integer/float kind or another field name does not."""
    import hashlib

    from jaxdem.cache import _digest

    def key(obj):
        h = hashlib.sha256()
        _digest(obj, h)
        return h.hexdigest()
    base = {"g": (0.0, 0.0, -9.81), "e": 3.0e10, "n": [[1, 2], [3, 4]], "name": "beam", "none": None}
    same = {"g": np.array([0.0, 0.0, -9.81]), "e": np.float64(3.0e10), "n": np.array([[1, 2], [3, 4]]),
            "name": "beam", "none": None}
    assert key(base) == key(same) == key({**base, "g": [0.0, 0.0, -9.81]})
    for other in ({**base, "g": (0.0, 0.0, -9.8)}, {**base, "e": 3.0e10 + 1.0}, {**base, "n": [[1, 2], [4, 3]]},
                  {**base, "n": [[1.0, 2.0], [3.0, 4.0]]}, {**base, "name": "bean"}, {**base, "none": 0},
                  {"G": base["g"], **{k: v for k, v in base.items() if k != "g"}}):
        assert key(other) != key(base), other
