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
    sc = dataclasses.replace(grains(), run=jd.Run(dt=1e-3, force_dt=True, t_end=2e-3,
                                                  frame_interval=1e-3))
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


def bar_scene(groups=(), boundaries=()):
    """A bonded 4 x 2 x 2 bar (particle centres at x = 0.005 ... 0.035 m)."""
    mat = jd.Material("steel", density=7800.0, young=2e8, tensile_strength=1e12, r_infl=4.0)
    body = jd.Body("bar", "steel", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=0.005)
    return jd.Scene([mat], [body], list(boundaries), groups=list(groups))


CLAMP = dict(name="clamp", region={"lo": [0, 0, 0], "hi": [0.01, 0.02, 0.02]}, fix="clamped")


@pytest.mark.parametrize("groups,field,text", [
    # a box around no particle centre
    ([dict(name="g", region={"lo": [1, 1, 1], "hi": [2, 2, 2]}, fix="clamped")], "groups[0].region",
     "at least one particle"),
    ([dict(name="g", region={"lo": [0, 0, 0], "hi": [-1, 1, 1]}, fix="clamped")], "groups[0].region.hi[0]", "-1"),
    ([dict(name="g", region={"lo": [0, 0, 0]}, fix="clamped")], "groups[0].region", "hi"),
    ([dict(name="g", indices=[0, 16], fix="clamped")], "groups[0].indices[1]", "0 to 15"),
    ([dict(name="g", indices=[3, 3], fix="clamped")], "groups[0].indices[1]", "once"),
    ([dict(name="g", indices=[-1], fix="clamped")], "groups[0].indices[0]", "integer >= 0"),
    ([dict(name="g", body="bar", indices=[20], fix="clamped")], "groups[0].indices[0]", "body 'bar'"),
    ([dict(name="g", fix="clamped")], "groups[0].region", "one of the two"),
    ([dict(name="g", indices=[0], region=CLAMP["region"], fix="clamped")], "groups[0].region", "one of the two"),
    ([dict(name="g", body="beam", indices=[0], fix="clamped")], "groups[0].body", "bar"),
    ([dict(name="g", indices=[0], fix="pinned")], "groups[0].fix", "'clamped'"),
    ([dict(name="g", indices=[0])], "groups[0].fix", "does something"),
    ([dict(name="g", indices=[0], fix="clamped", velocity=[0, 0, 1])], "groups[0].velocity", "clamped"),
    ([dict(name="g", indices=[0], velocity=[0, 0, 1], motion=[[0, 0, 0, 1]])], "groups[0].motion", "one of the two"),
    ([dict(name="g", indices=[0], fix="clamped", force=[0, 0, 1])], "groups[0].force[2]", "clamped"),
    # a load on a held component; one on a free component is fine (below)
    ([dict(name="g", indices=[0], velocity=[0, np.nan, np.nan], force=[1, 0, 0])], "groups[0].force[0]",
     "holds"),
    ([dict(name="g", indices=[0], velocity=[np.nan] * 3)], "groups[0].velocity", "not nan"),
    ([dict(name="g", indices=[0], velocity=[0, np.inf, 0])], "groups[0].velocity[1]", "inf"),
    ([dict(name="g", indices=[0], motion=[[0, 0, 0, 0], [0, 0, 0, 1]])], "groups[0].motion[1][0]",
     "strictly increasing"),
    ([dict(name="g", indices=[0], motion=[[0, 0, np.nan, 0], [1, 0, 0, 1]])], "groups[0].motion[1][2]",
     "every row or in none"),
    ([dict(name="g", indices=[0], motion=[[0, 0, 0]])], "groups[0].motion", "rows of 4"),
    ([dict(name="g", indices=[0], force=[0, 0])], "groups[0].force", "3 numbers"),
    ([dict(name="bar", indices=[0], fix="clamped")], "groups[0].name", "used once"),
    # one constraint per particle (particle 0 is in both)
    ([CLAMP, dict(name="g", indices=[0], velocity=[0, 0, 0])], "groups[1].indices", "'clamp' too"),
])
def test_bad_groups(no_compile, groups, field, text):
    expect(bar_scene([jd.Group(**g) for g in groups]), field, text)


def test_group_load_on_a_free_component_and_overlapping_loads_are_valid(no_compile):
    """A roller (x held) loaded in z, and a load overlapping a clamp: both accepted."""
    sc = bar_scene([jd.Group(**CLAMP), jd.Group("roll", indices=[15], velocity=[0, None, None], force=[0, 0, -1]),
                    jd.Group("all", region={"lo": [0, 0, 0], "hi": [1, 1, 1]}, force=[0, 0, -1])])
    sc.validate()
    assert list(sc.groups[1].held()) == [True, False, False]


@pytest.mark.parametrize("kw,field,text", [
    (dict(motion=[[0, 0, 0, 0], [0.1, 0, 0, 1], [0.05, 0, 0, 0]]), "boundaries[0].motion[2][0]", "strictly"),
    (dict(motion=[[0, 0, 0, np.nan]]), "boundaries[0].motion[0][3]", "finite"),
    (dict(motion=[]), "boundaries[0].motion", "rows of 4"),
    (dict(motion="fast"), "boundaries[0].motion", "table"),
    (dict(motion=[[0, 0, 0, 1]], velocity=(0, 0, 1)), "boundaries[0].velocity", "motion table"),
    (dict(motion=[[0, 0, 0, 1]], motion_end=2.0), "boundaries[0].motion_end", "motion table"),
])
def test_bad_boundary_motion_tables(no_compile, kw, field, text):
    floor = jd.Plane("floor", young=1e8, point=(0, 0, -0.01), normal=(0, 0, 1), **kw)
    expect(bar_scene(boundaries=[floor]), field, text)


def test_groups_and_motion_tables_from_toml(no_compile):
    """The TOML reader takes [[groups]] (nan: a free component) and a boundary's
    motion table, and refuses an unknown group key naming the keys it knows."""
    import tomllib
    d = tomllib.loads('''
        [materials.steel]
        density = 7800.0
        young = 2e8
        tensile_strength = 1e12
        r_infl = 4.0
        [[bodies]]
        name = "bar"
        material = "steel"
        lo = [0, 0, 0]
        hi = [0.04, 0.02, 0.02]
        radius = 0.005
        [[boundaries]]
        type = "plane"
        name = "floor"
        young = 1e8
        point = [0, 0, -0.01]
        normal = [0, 0, 1]
        motion = [[0, 0, 0, 0], [0.1, 0, 0, 0.2]]
        [[groups]]
        name = "clamp"
        region = { lo = [0, 0, 0], hi = [0.01, 0.02, 0.02] }
        fix = "clamped"
        [[groups]]
        name = "roller"
        body = "bar"
        indices = [15]
        velocity = [0.0, nan, nan]
        force = [0.0, 0.0, -1.0]
    ''')
    sc = scene_from_dict(d)
    assert [g.name for g in sc.groups] == ["clamp", "roller"]
    assert np.isnan(sc.groups[1].velocity[1])
    assert sc.boundaries[0].motion[1] == [0.1, 0, 0, 0.2]
    again = scene_from_dict(tomllib.loads(jd.scene_to_toml(sc)))   # written and read back
    assert np.isnan(again.groups[1].velocity[2]) and again.groups[0].region == sc.groups[0].region
    d["groups"][0]["select"] = "all"
    with pytest.raises(jd.SceneError) as e:
        scene_from_dict(d)
    assert e.value.field == "groups[0].select" and "region" in str(e.value)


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
