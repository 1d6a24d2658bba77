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
