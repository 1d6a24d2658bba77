"""Bad input gets a clear SceneError naming the field and the value, raised before
anything is compiled (jax.jit is replaced by a trap while simulate runs)."""
import dataclasses

import numpy as np
import pytest

import jaxdem as jd
import jaxdem.runner
from jaxdem.config import scene_from_dict, read_scene_dict


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("jax.jit was called before the input was validated")
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)


def grains(**body):
    kw = dict(name="g", material="sand", lattice="explicit", positions=[[0, 0, 0], [0.03, 0, 0]], radius=0.01)
    kw.update(body)
    return jd.Scene([jd.Material("sand", density=1600.0, young=1e7)], [jd.Body(**kw)])


def expect(scene, field, value_text):
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(scene)
    assert e.value.field == field
    assert value_text in str(e.value)
    return str(e.value)


def test_negative_radius(no_compile):
    msg = expect(grains(radius=None, radii=[0.01, -0.02]), "bodies[0].radii[1]", "-0.02")
    assert "> 0" in msg


def test_nan_position(no_compile):
    expect(grains(positions=[[0, 0, 0], [0.03, np.nan, 0]]), "bodies[0].positions[1][1]", "nan")


def test_unknown_material(no_compile):
    msg = expect(grains(material="clay"), "bodies[0].material", "clay")
    assert "sand" in msg  # says what would have been accepted


def test_dt_above_the_limit(no_compile):
    sc = grains()
    sc = dataclasses.replace(sc, run=jd.Run(dt=1.0))
    msg = expect(sc, "run.dt", "1.0")
    assert "stability limit" in msg and "force_dt" in msg


def test_dt_above_the_limit_runs_when_forced():
    sc = dataclasses.replace(grains(), run=jd.Run(dt=1e-3, force_dt=True, t_end=2e-3))
    assert jd.simulate(sc).model.dt == 1e-3


def test_unknown_toml_key(no_compile):
    d = read_scene_dict("demo")
    d["materials"]["grain"]["youngs_modulus"] = 1e7
    with pytest.raises(jd.SceneError) as e:
        scene_from_dict(d)
    assert e.value.field == "materials.grain.youngs_modulus"
    assert "young" in str(e.value)


@pytest.mark.parametrize("path,value,field", [
    (("run", "t_end"), -1.0, "run.t_end"),
    (("run", "precision"), "float16", "run.precision"),
    (("materials", "grain", "density"), "heavy", "materials.grain.density"),
    (("materials", "grain", "damping_ratio"), 1.5, "materials.grain.damping_ratio"),
])
def test_bad_toml_values(no_compile, path, value, field):
    d = read_scene_dict("demo")
    t = d
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    with pytest.raises(jd.SceneError) as e:
        scene_from_dict(d)
    assert e.value.field == field and repr(value) in str(e.value)


def test_missing_required_key(no_compile):
    d = read_scene_dict("demo")
    del d["bodies"][0]["material"]
    with pytest.raises(jd.SceneError) as e:
        scene_from_dict(d)
    assert e.value.field == "bodies[0].material"


# positions files and random bodies: each refusal names the field, the value (the file,
# the count) and what was expected, before anything is compiled

@pytest.mark.parametrize("name,content,expected", [
    ("missing.csv", None, "does not exist"),
    ("grains.txt", "0,0,0\n", "a .csv or .npy file"),
    ("two.csv", "0,0\n0.03,0\n", "3 columns x, y, z or 4 x, y, z, radius (its shape is (2, 2))"),
    ("nan.csv", "0,0,0\n0.03,nan,0\n", "row 1 column y is nan"),
    ("word.csv", "0,0,0\n0.03,zero,0\n", "numbers in every column"),
    ("ragged.csv", "0,0,0\n0.03,0\n", "3 columns on every line (line 2 has 2)"),
    ("header.csv", "a,b,c\n0,0,0\n", "a header naming the columns x, y, z"),
    ("radius.csv", "0,0,0,0.01\n0.03,0,0,0.01\n", "has a radius column and the body sets radius"),
    ("bad.npy", b"not an npy file", "a .npy file of numbers NumPy can read"),
])
def test_bad_positions_file(no_compile, tmp_path, name, content, expected):
    f = tmp_path / name
    if isinstance(content, bytes):
        f.write_bytes(content)
    elif content is not None:
        f.write_text(content)
    expect(grains(positions=str(f)), "bodies[0].positions", name)
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(grains(positions=str(f)))
    assert expected in str(e.value)


def test_positions_file_of_a_scene_is_named_with_its_folder(no_compile, tmp_path):
    """A relative file name in a scene file is looked for in the scene's folder, and
    the refusal shows where."""
    toml = tmp_path / "s.toml"
    toml.write_text('[materials.sand]\ndensity = 1.0e3\nyoung = 1e7\n[[bodies]]\nname = "g"\n'
                    'material = "sand"\nlattice = "explicit"\npositions = "bed.csv"\nradius = 0.01\n')
    with pytest.raises(jd.SceneError) as e:
        jd.load_scene(toml)
    assert e.value.field == "bodies[0].positions" and e.value.value == str(tmp_path / "bed.csv")


RANDOM = dict(lattice="random", positions=None, lo=(0, 0, 0), hi=(0.1, 0.1, 0.1), radius=0.01, count=20)


@pytest.mark.parametrize("body,field,expected", [
    (dict(fraction=0.2), "bodies[0].count", "one of the two"),
    (dict(count=None), "bodies[0].count", "one of the two"),
    (dict(count=None, fraction=0.5), "bodies[0].fraction", "<= 0.36"),
    (dict(count=200), "bodies[0].count", "200 grains fill 0.838"),
    (dict(count=2.5), "bodies[0].count", "a whole number of grains"),
    (dict(radius=[0.01, 0.005]), "bodies[0].radius[1]", ">= 0.01"),
    (dict(radius=[0.01, 0.02, 0.03]), "bodies[0].radius", "[r_min, r_max]"),
    (dict(seed=-1), "bodies[0].seed", "a whole number >= 0"),
    (dict(hi=(0.1, 0.1, 0.015)), "bodies[0].hi[2]", "holds one grain"),
    (dict(radii=[0.01] * 20), "bodies[0].radii", "no value with lattice = \"random\""),
    (dict(mass_model="cell"), "bodies[0].mass_model", "random body"),
    (dict(lattice="cubic"), "bodies[0].count", "no value unless lattice = \"random\""),
])
def test_bad_random_body(no_compile, body, field, expected):
    kw = dict(RANDOM)
    kw.update(body)
    msg = expect(grains(**kw), field, "")
    assert expected in msg
