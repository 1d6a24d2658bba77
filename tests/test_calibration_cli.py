"""`jaxdem calibrate` and the calibrated concrete of calibration/concrete.toml."""
import tomllib
from pathlib import Path


import jax

import jaxdem as jd
from jaxdem.calibration import (elastic_tensor, lattice_cell, moduli, periodic_bonds, read_material,
                                specimen_model, specimen_neighbors, tension_to_failure, uniaxial)
from jaxdem.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_cli_calibrate_writes_a_loadable_material(tmp_path, capsys):
    out = tmp_path / "p.toml"
    assert main(["calibrate", "--lattice", "cubic", "--r-infl", "4", "--young", "30e9", "--poisson", "0.2",
                 "--size", "6", "--out", str(out)]) == 0
    err = capsys.readouterr().err    # one progress line per stage on stderr
    assert "jaxdem: calibrate: elastic fit on the periodic cubic cell" in err
    assert "jaxdem: calibrate: uniaxial test of the 6 x 6 x 6 specimen" in err
    doc = tomllib.loads(out.read_text())
    mat = read_material(out, "material", density=2300.0)
    mat.validate("materials.material")
    # independent check of what the file claims: the periodic tensor of its parameters
    with jax.enable_x64(True):
        m = moduli(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 4.0), mat.area_factor,
                                  mat.area_exponent, mat.e_prime))
    assert abs(float(m["E_axis"]) / 30e9 - 1) < 0.005 and abs(float(m["nu_axis"]) - 0.2) < 0.005
    assert doc["calibration"]["material"]["specimen"]["young"] > 0
    # a scene includes the file as written, adding what the calibration does not fix
    scene = tmp_path / "s.toml"
    scene.write_text(f'include = "{out.name}"\n[materials.material]\ndensity = 2300.0\n[[bodies]]\n'
                     'name = "b"\nmaterial = "material"\nlo = [0, 0, 0]\nhi = [0.04, 0.04, 0.04]\n'
                     'radius = 0.01\n')
    sm = jd.load_scene(scene).material_map()["material"]
    assert (sm.area_factor, sm.area_exponent, sm.e_prime, sm.r_infl) == \
        (mat.area_factor, mat.area_exponent, mat.e_prime, mat.r_infl)


def test_cli_unreachable_target_is_a_clear_error(tmp_path, capsys):
    rc = main(["calibrate", "--lattice", "cubic", "--r-infl", "4", "--young", "30e9", "--poisson", "0.3",
               "--out", str(tmp_path / "p.toml")])
    err = capsys.readouterr().err
    assert rc == 2 and "poisson = 0.3" in err and "reachable" in err and "[0.04" in err
    assert "a nu above it needs another lattice or r_infl" in err   # not the term, which lowers nu
    assert not (tmp_path / "p.toml").exists()
    # with the multibody term nu below the central range is reachable, above it is not
    rc = main(["calibrate", "--lattice", "cubic", "--r-infl", "4", "--young", "30e9", "--poisson", "0.3",
               "--multibody", "--out", str(tmp_path / "p.toml")])
    err = capsys.readouterr().err
    assert rc == 2 and "with the multibody term" in err and "0.2217]" in err
    assert "central bonds reach at most 0.2218 here" in err


def test_calibrated_concrete_reproduces_targets(x64):
    # the tolerances: E 2 %, nu 0.01, f_t 5 %, in the virtual tests, recomputed
    # here from the file's parameters on a smaller specimen than the one that made it
    path = ROOT / "calibration" / "concrete.toml"
    mat = read_material(path, "concrete")
    pb = periodic_bonds(lattice_cell("cubic"), mat.r_infl)
    m = moduli(elastic_tensor(pb, mat.area_factor, mat.area_exponent, mat.e_prime))
    assert abs(float(m["E_axis"]) / 30e9 - 1) < 0.02 and abs(float(m["nu_axis"]) - 0.18) < 0.01
    model, vc = specimen_model("cubic", 6, mat, n_z=12)
    nb = specimen_neighbors(model)
    r = jax.jit(lambda p: uniaxial(model, p, vc, nbrs=nb))(model.params())   # compiled: eager cg is slow
    assert abs(float(r["E"]) / 30e9 - 1) < 0.02 and abs(float(r["nu"]) - 0.18) < 0.01
    s, _, _ = tension_to_failure(model, model.params(), vc)
    assert abs(float(s) / 2.7e6 - 1) < 0.05
