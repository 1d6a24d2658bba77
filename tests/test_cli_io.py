"""Scenes as TOML, --set overrides, the CLI and the HDF5 result layout."""
import contextlib
import io
import re
import tomllib

import h5py
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.cli import main
from jaxdem.config import apply_override, builtin_scenes, read_scene_dict, scene_from_dict


def test_builtin_demo_and_toml_round_trip():
    assert "demo" in builtin_scenes()
    sc = jd.load_scene("demo")
    again = scene_from_dict(tomllib.loads(jd.scene_to_toml(sc)))
    assert jd.scene_to_toml(again) == jd.scene_to_toml(sc)
    assert [b.name for b in again.boundaries] == ["floor", "left", "right", "front", "back"]


def test_overrides():
    d = read_scene_dict("demo")
    apply_override(d, "run.t_end=0.01")
    apply_override(d, "materials.grain.young=2e7")
    apply_override(d, "block.velocity=4")          # magnitude along the current direction
    apply_override(d, "floor.friction=0.5")
    sc = scene_from_dict(d)
    assert sc.run.t_end == 0.01 and sc.material_map()["grain"].young == 2e7
    assert np.allclose(sc.bodies[1].velocity, [0, 0, -4.0])
    assert sc.boundaries[0].friction == 0.5
    with pytest.raises(jd.SceneError) as e:
        apply_override(d, "hammer.velocity=4")
    assert "block" in str(e.value)


# the demo run below checks the command line and the files, not collisions: it keeps the
# stability rule (run.contact_steps = 0; the default takes 10x the steps of this run).
# One run serves the three tests that read its file (they share an xdist group, so one
# worker runs them and the run once).
DEMO_GROUP = pytest.mark.xdist_group("cli_demo_run")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """`jaxdem run demo` for 3 ms, frames every 1 ms: (the result file, what it printed)."""
    out = tmp_path_factory.mktemp("demo") / "demo.h5"
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        rc = main(["run", "demo", "--set", "run.t_end=0.003", "--set", "run.frame_interval=0.001",
                   "--set", "run.contact_steps=0", "--out", str(out), "--quiet"])
    assert rc == 0
    return out, text.getvalue()


@DEMO_GROUP
def test_cli_run_writes_the_result_layout(demo_run):
    out, text = demo_run
    assert "energy balance" in text
    # the time step's line: dt, the rule that set it, its limit and each contact kind's steps
    # (fitted to whole steps per reaction interval, the demo's 0.5 ms: the last frame at t_end)
    m = re.search(r"dt (\S+) s, set by dt_safety x the stability limit, fitted to (\d+) steps per "
                  r"reaction interval \(0.0005 s\) from (\S+) s so that every frame and t_end fall on a step; "
                  r"stability limit", text)
    assert m and float(m[1]) == pytest.approx(5e-4 / int(m[2]), rel=1e-3)
    assert float(m[1]) <= float(m[3]) < 5e-4 / (int(m[2]) - 1)
    assert "steps per contact: grain-grain grain/grain" in text and "grain-wall brittle/floor" in text
    with h5py.File(out) as f:
        for k in ("jaxdem_version", "scene", "dt", "precision", "units", "format_version"):
            assert k in f.attrs
        assert f.attrs["units"] == "SI" and f.attrs["precision"] == "float32"
        n = f["particles/radius"].shape[0]
        for k in ("radius", "mass", "material", "body"):
            assert f[f"particles/{k}"].shape == (n,)
        nf = f["frames/time"].shape[0]
        assert nf == 4
        assert f["frames/position"].shape == (nf, n, 3) == f["frames/velocity"].shape
        nb = f["bonds/pairs"].shape[0]
        assert nb > 0 and f["frames/bond_intact"].shape == (nf, nb)
        for k in ("time", "kinetic", "elastic", "dissipated", "boundary_work"):
            assert f[f"energy/{k}"].shape == (nf,)
        t, F = f["boundaries/floor/time"][:], f["boundaries/floor/force"][:]
        assert F.shape == (len(t), 3) and len(t) > nf
        scene = scene_from_dict(tomllib.loads(f.attrs["scene"]))
        assert scene.run.t_end == 0.003


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    assert main(["run", "demo", "--set", "run.dt=1.0", "--out", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert "run.dt" in err and "Traceback" not in err
    assert main(["run", "nosuchscene"]) == 2


@DEMO_GROUP
def test_xdmf_reads_back_with_meshio(demo_run):
    # meshio (tests only) reads the XDMF + HDF5 time series: geometry of frame 0 and,
    # for every frame, the per-particle fields with the right shapes and values, and the
    # particles' radius, material and body
    import meshio

    out, _ = demo_run
    with h5py.File(out) as f:
        n = f["particles/radius"].shape[0]
        frames = {k: f["frames"][k][:] for k in ("time", "stress", "displacement")}
        particles = {k: f["particles"][k][:] for k in ("radius", "material", "body")}
    nf = len(frames["time"])
    with meshio.xdmf.TimeSeriesReader(out.with_suffix(".xdmf")) as reader:
        points, cells = reader.read_points_cells()
        assert points.shape == (n, 3) and cells[0].type == "vertex" and len(cells[0].data) == n
        assert reader.num_steps == nf
        for k in range(nf):
            t, pd, _ = reader.read_data(k)
            assert t == pytest.approx(frames["time"][k], rel=1e-6)
            assert pd["velocity"].shape == (n, 3) and pd["displacement"].shape == (n, 3)
            assert pd["broken_bonds"].shape == (n,) and pd["stress"].shape == (n, 9)
            np.testing.assert_array_equal(pd["stress"].reshape(n, 3, 3), frames["stress"][k])
            np.testing.assert_array_equal(pd["displacement"], frames["displacement"][k])
            for c in ("radius", "material", "body"):   # constants: ParaView sizes glyphs by radius
                np.testing.assert_array_equal(pd[c], particles[c])


@DEMO_GROUP
def test_info_plot_and_animate(demo_run, tmp_path, capsys):
    out, _ = demo_run
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "energy balance" in text and "boundary floor: peak reaction" in text and "broken bonds" in text
    assert main(["plot", str(out), "--out-dir", str(tmp_path / "fig")]) == 0
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["demo_energy.png", "demo_fracture.png", "demo_reactions.png",
                     "demo_snapshots_displacement_x.png"]
    assert main(["plot", str(out), "--animate", "--field", "speed", "--out", str(tmp_path / "a.gif")]) == 0
    assert (tmp_path / "a.gif").stat().st_size > 1000
    assert main(["plot", str(out), "--field", "nonsense"]) == 2          # clear error, no traceback
    assert main(["info", str(tmp_path / "missing.h5")]) == 2
