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
from jaxdem.build import dt_report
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


def test_automatic_dt_is_fitted_so_the_last_frame_is_at_t_end():
    """dt = "auto" is shrunk to the largest step <= the stability/contact estimate that
    divides the reaction interval (so the frame interval, 10 of them) into whole
    steps: every frame, and the last at t_end, falls on a step. Reference: the frame
    times k x frame_interval; 1e-12 relative is float64 rounding of n x dt."""
    mat = jd.Material("g", density=2500.0, young=1e6, damping_ratio=0.1)
    body = jd.Body("grain", "g", lattice="explicit", positions=[[0, 0, 0.0051]], radius=0.005)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e6)
    sc = jd.Scene([mat], [body], [floor], name="rest",
                  run=jd.Run(t_end=0.003, frame_interval=1e-3, precision="float64", gravity=(0, 0, -9.81)))
    res = jd.simulate(sc)
    np.testing.assert_allclose(res.frames["time"], [0.0, 1e-3, 2e-3, 3e-3], rtol=1e-12, atol=1e-18)
    info, dt = res.model.dt_info, res.model.dt
    fit = info["dt_fit"]
    assert fit["interval"] == pytest.approx(1e-4) and fit["steps"] * dt == pytest.approx(1e-4, rel=1e-12)
    assert fit["estimate"] * (1 - 1 / fit["steps"]) <= dt <= fit["estimate"]
    assert fit["estimate"] != pytest.approx(dt, rel=1e-6)      # the estimate alone ends elsewhere
    assert res.n_steps == 30 * fit["steps"]
    assert f"fitted to {fit['steps']} steps per reaction interval" in dt_report(info, dt)


@pytest.mark.parametrize("name", ["demo", "granular-cutting", "beam-impact"])
def test_builtin_scenes_end_at_t_end(name):
    """Every built-in scene's last frame is at its t_end: n_blocks x steps per frame x
    dt (an automatic dt fitted to the reaction interval; beam-impact's given 5 us
    divides its 20 us). Before the fit demo ended at 0.249918 s, granular-cutting at
    2.29931 s."""
    model = jd.build(jd.load_scene(name))
    plan = jaxdem.runner._plan(model)
    assert plan["n_blocks"] * plan["spf"] * model.dt == pytest.approx(model.scene.run.t_end, rel=1e-12)
    assert plan["spf"] % plan["spr"] == 0
    assert plan["spr"] * model.dt == pytest.approx(model.scene.run.reaction_interval, rel=1e-12)


def test_given_dt_that_does_not_divide_the_frame_interval_is_refused(no_compile):
    """A given run.dt whose frame interval is not whole steps would end the run off
    t_end (0.3 ms of 0.35 ms steps: 3 frames of 3 steps end at 3.15 ms): refused by
    name, with a dt that divides it."""
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(drop(0.003, dt=3.5e-4))
    assert e.value.field == "run.dt" and "run.frame_interval (0.001 s)" in str(e.value)
    assert "0.000333333 s (3 steps)" in str(e.value)
