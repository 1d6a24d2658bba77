"""Command-line fuzzing: hypothesis builds ``jaxdem`` argument lists (run, sweep, info,
plot, calibrate, scenes) from valid and malformed pieces (unknown flags, missing
values, wrong numbers, NaN, paths that are folders, missing or not results,
damaged result files, bad --set and --param expressions) and calls the CLI's
``main`` in process. Every call must end in one of: the model's build, the first compilation or
the calibration fit (the input was valid: trapped), exit 2 with one line naming what was wrong
(``jaxdem: error: <field> = <value>: expected ...``, or argparse's usage error), and
never a traceback or another exception. Nothing is compiled; derandomized."""
import sys
import time

import h5py
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxdem as jd
import jaxdem.model
import jaxdem.runner
import jaxdem.sweep  # noqa: F401 - its build is patched below
import jaxdem.calibration  # noqa: F401 - its module calibrate is patched below
from jaxdem.cli import main

CASE_SECONDS = 5.0
CASES = 1200   # (about 15 s) besides test_fuzz.py's 1500-odd scenes


class ReachedCompile(Exception):
    """The first compilation (or calibration fit) was reached: the input was valid."""


@pytest.fixture
def files(tmp_path_factory, monkeypatch):
    """Paths the arguments draw from, in a folder that is also the working folder."""
    d = tmp_path_factory.mktemp("cli")
    monkeypatch.chdir(d)
    (d / "garbage.toml").write_text("[[bodies]\nname = ")
    (d / "text.h5").write_text("not hdf5")
    (d / "empty.h5").write_bytes(b"")
    scene = jd.load_scene("demo")
    (d / "demo.toml").write_text(jd.scene_to_toml(scene))
    with h5py.File(d / "other.h5", "w") as f:        # HDF5, not jaxdem's
        f["x"] = [1, 2, 3]
    with h5py.File(d / "bare.h5", "w") as f:         # jaxdem's attributes, no groups
        f.attrs.update(jaxdem_version="0.1", format_version=2, scene="name = 'x'")
    with h5py.File(d / "badscene.h5", "w") as f:     # a scene attribute that is not TOML
        f.attrs.update(jaxdem_version="0.1", format_version=2, scene="[[[", complete=False)
        f.create_group("checkpoint/0").attrs.update(valid=True, seq=0)
    with h5py.File(d / "future.h5", "w") as f:
        f.attrs.update(jaxdem_version="9", format_version=99, scene="")
    (d / "folder.h5").mkdir()
    (d / "taken.h5").write_bytes(b"precious")
    return d


@pytest.fixture
def no_compile(monkeypatch):
    """Stops at the model's build (what follows it, the memory estimate and the step
    count, is fuzzed by test_fuzz.py), the first compilation and the calibration fit."""
    def trap(*a, **k):
        raise ReachedCompile
    monkeypatch.setattr(jaxdem.runner, "built", trap)
    monkeypatch.setattr(sys.modules["jaxdem.sweep"], "build", trap)
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)
    monkeypatch.setattr(jaxdem.model.Model, "init_state", trap)
    monkeypatch.setattr(sys.modules["jaxdem.calibration.calibrate"], "fit_elastic", trap)


PATHS = ["demo.toml", "garbage.toml", "text.h5", "empty.h5", "other.h5", "bare.h5", "badscene.h5",
         "future.h5", "folder.h5", "taken.h5", "missing.h5", "no/such/dir/x.h5", "/proc/x.h5", "", "-"]
SCENES = ["demo", "demo.toml", "garbage.toml", "missing.toml", "folder.h5", "beam-impact", "nosuch", ""]
KEYS = ["run.t_end", "run.dt", "run.frame_interval", "run.chunk_steps", "run.precision", "run.health",
        "run.max_memory", "run.log_interval", "materials[0].young", "materials[0].density",
        "bodies[0].radius", "bodies[1].lo", "bodies[9].radius", "boundaries[0].normal", "nosuch.key",
        "run", "", "materials[x].young", "bed.radius", "block.velocity", "grain.young"]
NUMBERS = ["0", "-1", "1", "1e-3", "0.05", "1e300", "-1e-300", "nan", "inf", "-inf", "abc", "", "1,2",
           "[0, 0, 1]", "[1, 2]", "true", "'x'", "2147483648", "0x10", "1_000"]

number = st.sampled_from(NUMBERS)
text = st.text(alphabet="abc=[],.-_ 01e+", max_size=10)
value = st.one_of(number, number, number, text)   # mostly numbers: past argparse, into jaxdem
set_expr = st.one_of(*[st.builds(lambda k, v: f"{k}={v}", st.sampled_from(KEYS), value)] * 3, text)
param_expr = st.one_of(st.builds(lambda k, vs: f"{k}={','.join(vs)}", st.sampled_from(KEYS),
                                 st.lists(number, max_size=3)), text)
path = st.sampled_from(PATHS)
unknown = st.sampled_from(["--nosuch", "-x", "--out", "--set", "--param", "--young", "--", "--max-chunks"])


def options(table):
    """Zero or more of ``table``'s (flag, value strategy or None) pairs, some with
    their value left out, in any order, and sometimes a stray token."""
    pick = st.sampled_from(table)

    @st.composite
    def draw(d):
        argv = []
        for flag, val in d(st.lists(pick, max_size=4)):
            argv.append(flag)
            if val is not None and d(st.integers(0, 19)):   # 1 in 20: value missing
                argv.append(d(val))
        if d(st.integers(0, 9)) == 0:
            argv.insert(d(st.integers(0, len(argv))), d(st.one_of(unknown, value)))
        return argv
    return draw()


RUN = [("--out", path), ("--overwrite", None), ("--resume", path), ("--max-chunks", number),
       ("--set", set_expr), ("--precision", st.sampled_from(["float32", "float64", "float64", "float16"])),
       ("--quiet", None), ("--no-compilation-cache", None)]
SWEEP = [("--param", param_expr), ("--out", path), ("--set", set_expr), ("--overwrite", None),
         ("--precision", st.sampled_from(["float32", "x"])), ("--quiet", None)]
CALIBRATE = [("--lattice", st.sampled_from(["cubic", "fcc", "random", "cubic", "hex"])), ("--r-infl", number),
             ("--young", number), ("--poisson", number), ("--tensile-strength", number),
             ("--density", number), ("--size", number), ("--fit", st.sampled_from(["area_factor", "x"])),
             ("--out", path), ("--overwrite", None), ("--multibody", None), ("--quiet", None)]
PLOT = [("--field", st.sampled_from(["displacement_x", "speed", "pressure", "nosuch", ""])),
        ("--animate", None), ("--out", path), ("--out-dir", path)]

argv = st.one_of(
    st.builds(lambda s, o: ["run", s] + o, st.sampled_from(SCENES), options(RUN)),
    st.builds(lambda o: ["run"] + o, options(RUN)),
    st.builds(lambda s, o: ["sweep", s] + o, st.sampled_from(SCENES), options(SWEEP)),
    st.builds(lambda o: ["calibrate"] + o, options(CALIBRATE)),
    st.builds(lambda p, o: ["info", p] + o, path, st.lists(unknown, max_size=1)),
    st.builds(lambda p, o: ["plot", p] + o, path, options(PLOT)),
    st.builds(lambda o: ["scenes"] + o, st.lists(unknown, max_size=1)),
    st.lists(st.one_of(unknown, value, st.sampled_from(["run", "sweep", "plot", "info"])), max_size=3),
)


def test_fuzz_cli_arguments(files, no_compile, capsys):
    tally = {"cases": 0, "valid": 0, "refused": 0, "usage": 0, "ok": 0}
    slowest = [0.0, None]

    @settings(max_examples=CASES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(argv)
    def case(args):
        tally["cases"] += 1
        capsys.readouterr()
        t = time.perf_counter()
        try:
            code = main(args)
        except ReachedCompile:
            tally["valid"] += 1
            code = None
        except SystemExit as e:          # argparse: usage error (2)
            code = e.code
            assert code == 2, (args, code)
            tally["usage"] += 1
        dt = time.perf_counter() - t
        if dt > slowest[0]:
            slowest[:] = [dt, args]
        assert dt < CASE_SECONDS, (args, dt)
        err = capsys.readouterr().err
        assert "Traceback" not in err and "Exception ignored" not in err, (args, err[-3000:])
        if code == 2 and not err.startswith("usage:"):
            last = err.strip().splitlines()[-1]
            assert last.startswith("jaxdem: error: ") and " = " in last and "expected" in last, (args, err)
            tally["refused"] += 1
        elif code == 0:                 # `scenes`, or info/plot of nothing: said so
            tally["ok"] += 1
        else:
            assert code in (None, 2), (args, code, err)

    case()
    print(f"\nCLI fuzz: {tally}, slowest case {slowest[0]:.2f} s: {slowest[1]}")
    assert tally["cases"] >= 1000 and tally["refused"] > 300 and tally["usage"] > 100 and tally["valid"] > 10
