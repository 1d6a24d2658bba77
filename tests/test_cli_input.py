"""The CLI's handling of its input: --version, a key given twice to --set or --param,
a negative number for a vector field, plot options that would do nothing, and the
kernels' thread count. Bad input exits 2 with a message naming
the key and the values, before anything is compiled."""
import subprocess
import sys

import numpy as np
import pytest

import jaxdem as jd
import jaxdem.runner
from jaxdem.cli import main
from jaxdem.config import apply_override, read_scene_dict


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("jax.jit was called before the input was refused")
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)


def test_version_prints_the_version_without_importing_jax(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out == f"jaxdem {jd.__version__}\n"
    code = ("import sys\nfrom jaxdem.cli import main\ntry:\n    main(['--version'])\n"
            "except SystemExit as e:\n    print(e.code, 'jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-1] == "0 False"


def test_a_key_set_twice_is_refused_with_both_values(no_compile, tmp_path, capsys):
    out = str(tmp_path / "x.h5")
    assert main(["run", "demo", "--set", "run.t_end=0.01", "--set", "run.t_end=0.02", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--set run.t_end" in err and "'run.t_end=0.01'" in err and "'run.t_end=0.02'" in err
    # the same field by its short and its full name
    assert main(["run", "demo", "--set", "block.velocity=2", "--set", "bodies.block.velocity=3",
                 "--out", out]) == 2
    assert "bodies.block.velocity is set twice" in capsys.readouterr().err
    assert main(["sweep", "demo", "--param", "block.velocity=1,2", "--set", "run.t_end=0.01",
                 "--set", "run.t_end=0.02", "--out", out]) == 2
    assert "run.t_end is set twice" in capsys.readouterr().err
    assert main(["sweep", "demo", "--param", "block.velocity=1,2", "--param", "block.velocity=3,4",
                 "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--param block.velocity" in err and "'block.velocity=1,2'" in err and "'block.velocity=3,4'" in err
    assert "Traceback" not in err and not (tmp_path / "x.h5").exists()


def test_a_negative_number_for_a_vector_is_refused(no_compile, tmp_path, capsys):
    d = read_scene_dict("demo")
    with pytest.raises(jd.SceneError) as e:
        apply_override(d, "block.velocity=-3")
    assert str(e.value).startswith("block.velocity = -3: expected a list of 3 numbers")
    apply_override(d, "block.velocity=3")                     # a speed along [0, 0, -1]
    apply_override(d, "run.gravity=[0, 0, 9.81]")             # a reversal, given as the vector
    sc = jd.scene_from_dict(d)
    assert np.allclose(sc.bodies[1].velocity, [0, 0, -3.0]) and np.allclose(sc.run.gravity, [0, 0, 9.81])
    assert main(["run", "demo", "--set", "block.velocity=-3", "--out", str(tmp_path / "x.h5")]) == 2
    assert "block.velocity = -3" in capsys.readouterr().err


def test_threads_sets_the_kernels_count_and_refuses_a_bad_one(no_compile, tmp_path, capsys):
    """--threads N reaches jaxdem.native.set_threads before the scene is read (here a
    scene that does not exist, so nothing runs); 0 is refused naming the field and the
    value; bench --cores likewise."""
    from jaxdem import native as NV
    out = str(tmp_path / "x.h5")
    try:
        assert main(["run", "no-such-scene", "--threads", "3", "--out", out]) == 2
        assert NV.threads() == 3
    finally:
        NV.set_threads(None)
    assert main(["run", "demo", "--threads", "0", "--out", out]) == 2
    assert "threads = 0: expected an integer >= 1" in capsys.readouterr().err
    assert main(["sweep", "demo", "--param", "block.velocity=1,2", "--threads", "-1", "--out", out]) == 2
    assert "threads = -1" in capsys.readouterr().err
    assert main(["bench", "--cores", "0,2"]) == 2
    assert "--cores = '0,2': expected comma-separated CPU counts" in capsys.readouterr().err
    # options the bench's mode would ignore, refused before anything runs
    assert main(["bench", "--rounds", "2"]) == 2
    assert "--rounds = 2: expected --cores with it" in capsys.readouterr().err
    assert main(["bench", "--cores", "1,2", "--peer", "lammps"]) == 2
    assert "--peer = 'lammps': expected no --cores with it" in capsys.readouterr().err
    assert main(["bench", "--peer-cores", "2"]) == 2
    assert "--peer-cores = 2: expected a CPU count >= 1, with --peer" in capsys.readouterr().err
    assert main(["bench", "--peer", "lammps", "--peer-cores", "0"]) == 2
    assert "--peer-cores = 0" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_plot_options_that_would_do_nothing_are_refused(tmp_path, capsys):
    # --out names the animation and --out-dir the figures' folder: each without the
    # other mode was ignored in silence; refused before the file is read
    missing = str(tmp_path / "none.h5")
    assert main(["plot", missing, "--out", str(tmp_path / "a.gif")]) == 2
    assert "--out = " in capsys.readouterr().err
    assert main(["plot", missing, "--animate", "--out-dir", str(tmp_path)]) == 2
    assert "--out-dir = " in capsys.readouterr().err
