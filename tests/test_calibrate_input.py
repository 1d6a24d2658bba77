"""`jaxdem calibrate` refuses bad input before any fit: a specimen too small for the
virtual tests (every size it will need), an --out that exists without --overwrite,
and a Poisson ratio outside the reachable range with a hint that points the way the
range can be moved."""
import sys

import pytest

import jaxdem.calibration
from jaxdem.calibration.fit import _check_target
from jaxdem.cli import main
from jaxdem.errors import SceneError


@pytest.fixture
def no_fit(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("the elastic fit started before the input was refused")
    monkeypatch.setattr(sys.modules["jaxdem.calibration.calibrate"], "fit_elastic", trap)


def test_a_specimen_too_small_for_its_core_is_refused_before_the_fit(no_fit, tmp_path, capsys):
    out = tmp_path / "p.toml"
    rc = main(["calibrate", "--lattice", "cubic", "--r-infl", "3", "--size", "5", "--young", "30e9",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("jaxdem: error: size = 5: expected a specimen whose measured core")
    assert "the 5 x 5 x 5 cubic specimen has 3" in err and "--size 6 or more" in err
    assert not out.exists()


def test_an_existing_out_needs_overwrite(no_fit, tmp_path, capsys):
    out = tmp_path / "p.toml"
    out.write_text("kept = true\n")
    rc = main(["calibrate", "--young", "30e9", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and f"--out = '{out}'" in err and "--overwrite" in err
    assert out.read_text() == "kept = true\n"
    assert main(["calibrate", "--young", "30e9", "--out", str(tmp_path / "no" / "p.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_poisson_hint_points_the_way_the_range_moves():
    # the range [0.046, 0.222] of central bonds on cubic at r_infl = 4 (test_calibration_cli
    # runs the CLI on it); the multibody term only lowers nu
    check = lambda nu, **kw: _check_target("cubic", 4.0, "axis", 30e9, nu, 0.046, 0.222, **kw)
    with pytest.raises(SceneError) as e:
        check(0.3)
    assert "only lowers nu: a nu above it needs another lattice or r_infl" in str(e.value)
    assert "below it needs" not in str(e.value)
    with pytest.raises(SceneError, match=r"a nu below it needs the non-central term \(multibody=True"):
        check(0.02)
    with pytest.raises(SceneError) as e:    # above the multibody top: central bonds cannot either
        check(0.3, multibody=True, central=lambda: (0.046, 0.2218))
    assert "the term only lowers nu; central bonds reach at most 0.2218 here: another lattice" in str(e.value)
    with pytest.raises(SceneError) as e:    # above the multibody top, within the central range
        _check_target("cubic", 4.0, "axis", 30e9, 0.2, 0.1, 0.15, multibody=True, central=lambda: (0.05, 0.25))
    assert "central bonds reach it: fit area_exponent without the multibody term" in str(e.value)


def test_a_full_disk_when_the_result_is_written_keeps_the_old_file(monkeypatch, tmp_path, capsys):
    # the fit's record (a stand-in: no fit runs) written to a disk that is full: one
    # line naming --out and the reason, exit 2, the file it would replace unchanged
    # (the TOML is written beside it and moved over it whole), nothing left beside it
    import errno
    from pathlib import Path
    rec = {"name": "material",
           "material": {"r_infl": 4.0, "young": 3e10, "bar_modulus": 3e10, "area_factor": 0.3, "area_exponent": 0.0},
           "calibration": {"elastic_fit": {"iterations": 1}, "periodic": {"young": 3e10, "poisson": 0.2, "zener": 1.0},
                           "reachable_poisson": [0.05, 0.22], "specimen": {"particles": 216, "young": 3e10,
                                                                           "poisson": 0.2}}}
    monkeypatch.setattr(jaxdem.calibration, "calibrate", lambda *a, **k: rec)

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(Path, "write_text", full)
    out = tmp_path / "p.toml"
    out.write_bytes(b"kept = true\n")
    rc = main(["calibrate", "--young", "30e9", "--out", str(out), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"jaxdem: error: --out = '{out}': expected a path jaxdem can write "
                                      "(No space left on device [errno 28])"), err
    assert "Traceback" not in err and out.read_bytes() == b"kept = true\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]
