"""docs/scene.md's key tables ("Every key, its default and its units") list every
field of the scene's dataclasses, with the default the code gives it (checked for the
numbers and flags the tables state as literals), and nothing else: a key added
without documenting it fails here."""
import dataclasses
import re
from pathlib import Path

import jaxdem.scene as S

DOC = Path(__file__).resolve().parents[1] / "docs" / "scene.md"
SECTIONS = {"[run]": [S.Run], "[materials.<name>]": [S.Material], "[[bodies]]": [S.Body],
            "[[boundaries]]": [S.Plane, S.Box], "[[loads]]": [S.Load],
            "[[groups]]": [S.Group]}


def _tables():
    text = DOC.read_text().split("## Every key, its default and its units", 1)[1].split("\n## ", 1)[0]
    out, current = {}, None
    for line in text.splitlines():
        m = re.match(r"\*\*`(\[.*?\])`\*\*", line)
        if m:
            current = out.setdefault(m.group(1), {})
        elif current is not None and line.startswith("| `"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            for key in re.findall(r"`([a-z_]+)`", cells[0]):
                current[key] = cells[1]
    return out


def test_every_scene_key_is_documented_with_its_default():
    tables = _tables()
    assert set(tables) == set(SECTIONS)
    for section, classes in SECTIONS.items():
        fields = {f.name: f for cls in classes for f in dataclasses.fields(cls)}
        documented = set(tables[section]) - {"type"}
        missing = set(fields) - documented - ({"name"} if section == "[materials.<name>]" else set())
        assert not missing, f"{section}: undocumented {sorted(missing)}"
        assert not documented - set(fields), f"{section}: no such key {sorted(documented - set(fields))}"
        for name, shown in tables[section].items():
            f = fields.get(name)
            if f is None or f.default is dataclasses.MISSING:
                continue
            d = f.default
            if isinstance(d, bool):
                assert shown == str(d).lower(), (section, name, shown, d)
            elif isinstance(d, (int, float)) and re.fullmatch(r"[-+0-9.e]+", shown):
                assert float(shown) == d, (section, name, shown, d)
            elif isinstance(d, str):
                assert shown == f'`"{d}"`', (section, name, shown, d)
