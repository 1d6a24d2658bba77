"""How long a run is: t_end is a whole number of frame intervals, the last frame is at
t_end, a frame interval longer than t_end is t_end, and a t_end between two frames is
refused by name before anything is compiled (runner.frame_count)."""
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

import jaxdem as jd
import jaxdem.runner
from jaxdem.cli import main
from jaxdem.runner import frame_count

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("jax.jit was called before the input was refused")
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)


def drop(t_end, **run):
    """One free grain (no contacts, fast to compile), dt = 1e-4 s, frames every 1 ms."""
    mat = jd.Material("g", density=2500.0, young=1e6)
    body = jd.Body("grain", "g", lattice="explicit", positions=[[0, 0, 0.1]], radius=0.005,
                   velocity=[0.0, 0.0, -1.0])
    kw = dict(t_end=t_end, dt=1e-4, frame_interval=1e-3, chunk_steps=20)
    kw.update(run)
    return jd.Scene([mat], [body], run=jd.Run(**kw), name="drop")


def test_frame_interval_longer_than_t_end_ends_the_run_at_t_end():
    res = jd.simulate(drop(0.002, frame_interval=1.0))
    assert res.n_steps == 20
    np.testing.assert_allclose(res.frames["time"], [0.0, 0.002], rtol=1e-6)
    res = jd.simulate(drop(0.003))                     # whole frames: 3 intervals of 10 steps
    assert res.n_steps == 30
    np.testing.assert_allclose(res.frames["time"], [0.0, 0.001, 0.002, 0.003], rtol=1e-6)


def test_t_end_between_two_frames_is_refused_by_name(no_compile, tmp_path, capsys):
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(drop(0.0025))
    assert e.value.field == "run.t_end" and "0.002 or 0.003" in str(e.value)
    assert "run.frame_interval (0.001 s)" in str(e.value)
    toml = tmp_path / "drop.toml"
    toml.write_text(jd.scene_to_toml(drop(0.0025)))
    assert main(["run", str(toml), "--out", str(tmp_path / "r.h5")]) == 2
    assert "run.t_end = 0.0025: expected a whole number of run.frame_interval" in capsys.readouterr().err
    assert main(["sweep", str(toml), "--param", "grain.velocity=1,2", "--out", str(tmp_path / "s.h5")]) == 2
    assert "run.t_end = 0.0025" in capsys.readouterr().err
    assert not (tmp_path / "r.h5").exists() and not (tmp_path / "s.h5").exists()


def _documented_scenes():
    """(scene, --set overrides) of every `jaxdem run|sweep <built-in>` command and
    `load_scene("<built-in>", [...])` call of the README and docs/sweep.md."""
    out = []
    for doc in (ROOT / "README.md", ROOT / "docs" / "sweep.md"):
        text = doc.read_text()
        for line in re.findall(r"^jaxdem (?:run|sweep) .*$", text, re.M):
            words = shlex.split(line.split("#")[0].rstrip("\\"))
            if words[2] in jd.config.builtin_scenes():
                sets = [words[k + 1] for k, w in enumerate(words) if w == "--set"]
                out.append((words[2], sets))
        for name, sets in re.findall(r'load_scene\("([\w-]+)", \[([^\]]*)\]\)', text):
            out.append((name, re.findall(r'"([^"]+)"', sets)))
    return out


def test_documented_commands_are_whole_frames():
    found = _documented_scenes()
    assert ("beam-impact", ["run.t_end=0.005"]) in found      # docs/sweep.md's sweep
    for name, sets in found:
        n, fi = frame_count(jd.load_scene(name, sets).run)
        assert n >= 1, (name, sets)
