"""A scene's ``include``: the [materials.<name>] tables of other files (what `jaxdem
calibrate` writes) merged into the scene (jaxdem.config.resolve_includes), relative to
the scene file's folder; the scene adds fields to an included material, and a field
given twice, a missing file and a file holding other tables are refused by name.
Reference: the included file's own numbers, which the loaded Material must carry
unchanged. Nothing is compiled."""
import tomllib
from pathlib import Path

import pytest

import jaxdem as jd
from jaxdem.config import load_scene, scene_from_dict

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
name = "with-include"
include = "mats/concrete.toml"
[materials.concrete]
damping_ratio = 0.2
[[bodies]]
name = "block"
material = "concrete"
lo = [0.0, 0.0, 0.0]
hi = [0.04, 0.04, 0.04]
radius = 0.01
"""


def _files(tmp_path, scene=SCENE):
    (tmp_path / "mats").mkdir(exist_ok=True)
    cal = (ROOT / "calibration" / "concrete.toml").read_text()   # [materials] and [calibration]
    (tmp_path / "mats" / "concrete.toml").write_text(cal)
    (tmp_path / "s.toml").write_text(scene)
    return tomllib.loads(cal)["materials"]["concrete"], tmp_path / "s.toml"


def test_an_included_calibration_is_the_scenes_material(tmp_path):
    table, path = _files(tmp_path)
    sc = load_scene(path)
    m = sc.material_map()["concrete"]
    for k, v in table.items():
        assert getattr(m, k) == v, k          # the calibrated numbers, unchanged
    assert m.damping_ratio == 0.2             # the scene's addition
    # --set reaches an included material; the stored scene holds the merged table
    sc2 = load_scene(path, ["materials.concrete.friction=0.3"])
    assert sc2.material_map()["concrete"].friction == 0.3
    again = scene_from_dict(tomllib.loads(jd.scene_to_toml(sc)))
    assert "include" not in tomllib.loads(jd.scene_to_toml(sc))
    assert jd.scene_to_toml(again) == jd.scene_to_toml(sc)


@pytest.mark.parametrize("edit, field, text", [
    (("damping_ratio = 0.2", "density = 2400.0"), "materials.concrete.density",
     "given by mats/concrete.toml and by the scene"),
    (('"mats/concrete.toml"', '"mats/none.toml"'), "include", "an existing .toml file"),
    (('"mats/concrete.toml"', '["mats/concrete.toml", "mats/concrete.toml"]'), "materials.concrete.r_infl",
     "given by mats/concrete.toml and by mats/concrete.toml"),
    (('"mats/concrete.toml"', '"s.toml"'), "include", "it has 'name', 'include', 'bodies'"),
    (('"mats/concrete.toml"', "3"), "include", "a file name, or a list of file names"),
    (('"mats/concrete.toml"', '"mats/a\\u0000.toml"'), "include", "an existing .toml file"),  # a NUL
])
def test_a_bad_include_is_refused_by_name(tmp_path, edit, field, text):
    _, path = _files(tmp_path, SCENE.replace(*edit))
    with pytest.raises(jd.SceneError) as e:
        load_scene(path)
    assert e.value.field == field and text in str(e.value), str(e.value)
