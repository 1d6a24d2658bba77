"""`jaxdem info` on the files jaxdem writes: a sweep file (its health verdict, one line per scenario) and
the calibration TOML of `jaxdem calibrate`; a TOML that is neither is refused by name."""
from pathlib import Path

import pytest

from jaxdem.cli import main

ROOT = Path(__file__).resolve().parents[1]

DROP = """
name = "drop"
[run]
t_end = 0.002
dt = 1.0e-4
frame_interval = 0.001
chunk_steps = 20
[materials.g]
density = 2500.0
young = 1.0e6
[[bodies]]
name = "grain"
material = "g"
lattice = "explicit"
positions = [[0.0, 0.0, 0.1]]
radius = 0.005
velocity = [0.0, 0.0, -1.0]
"""


def test_info_summarises_a_sweep_file(tmp_path, capsys):
    toml = tmp_path / "drop.toml"
    toml.write_text(DROP)
    out = tmp_path / "drop-sweep.h5"
    # (a thermo interval is not dropped in silence: a sweep prints no thermo lines)
    with pytest.warns(UserWarning, match="run.log_interval = 5: a sweep prints no thermo lines"):
        assert main(["sweep", str(toml), "--param", "grain.velocity=1,2", "--set", "run.log_interval=5",
                     "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sweep of scene 'drop' over bodies.grain.velocity (2 scenarios" in text
    assert "frames 3, t = 0 .. 0.002 s (20 steps)" in text
    # the run-health verdict the sweep stored (every member passed)
    assert "health: ok (run.health = 'stop') (stored; the checks are not recomputed for a sweep)" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("  [")]
    assert len(lines) == 2 and lines[0].startswith("  [0] bodies.grain.velocity = 1: energy balance")
    assert lines[1].startswith("  [1] bodies.grain.velocity = 2: energy balance")
    # jaxdem plot draws a sweep's curves: a --field (the snapshots' colour) is refused
    assert main(["plot", str(out), "--field", "speed"]) == 2
    assert "--field = 'speed': expected no --field for a sweep file" in capsys.readouterr().err


def test_info_summarises_a_calibration_file(capsys):
    assert main(["info", str(ROOT / "calibration" / "concrete.toml")]) == 0
    text = capsys.readouterr().out
    assert "calibration of 1 material(s): concrete" in text
    assert "[concrete] cubic, r_infl = 4 R, fit area_factor" in text
    assert "area_exponent = -2.76009" in text and "target: young = 3e+10, poisson = 0.18" in text
    # jaxdem plot of it: refused by name, pointing to info (it has no frames to draw)
    assert main(["plot", str(ROOT / "calibration" / "concrete.toml")]) == 2
    assert "a calibration or scene .toml has no figures (`jaxdem info " in capsys.readouterr().err
    # a TOML that is not a calibration (a scene) is refused by name
    assert main(["info", str(ROOT / "examples" / "beam-impact.toml")]) == 2
    assert "no [calibration.<name>] table" in capsys.readouterr().err
