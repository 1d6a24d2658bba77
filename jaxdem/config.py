"""Scenes as TOML: read (with validation of every key), write, and ``--set`` overrides.

Layout of a scene file (all SI)::

    name = "demo"
    [run]                      # jaxdem.scene.Run fields
    [materials.<name>]         # jaxdem.scene.Material fields
    [[bodies]]                 # jaxdem.scene.Body fields
    [[boundaries]]             # type = "plane" | "box", then Plane / Box fields
    [[loads]]                  # jaxdem.scene.Load fields
    [[groups]]                 # jaxdem.scene.Group fields (constraints, loads on particles)
    include = "concrete.toml"  # (top level, before the tables) [materials.<name>] of other
                               # files, e.g. what `jaxdem calibrate` writes

``run.dt = "auto"`` (or no dt) asks for dt_safety x the estimated stability limit.
"""
from __future__ import annotations

import dataclasses
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import tomli_w

from .errors import SceneError
from .scene import Body, Box, Group, Load, Material, Plane, Run, Scene

_TOP = ("name", "include", "run", "materials", "bodies", "boundaries", "loads", "groups")
#: what an included file may hold: materials, and the record of their calibration (not read)
_INCLUDED = ("materials", "calibration")
_BOUNDARY = {"plane": Plane, "box": Box}


def builtin_scenes() -> list[str]:
    """Names of the scenes shipped inside the package."""
    return sorted(p.name[:-5] for p in resources.files("jaxdem.scenes").iterdir()
                  if p.name.endswith(".toml"))


def _fields(cls):
    return [f.name for f in dataclasses.fields(cls)]


def _make(cls, table, path, skip=()):
    if not isinstance(table, dict):
        raise SceneError(path, table, "a table")
    known = [f for f in _fields(cls) if f not in skip]
    for k in table:
        if k not in known:
            raise SceneError(f"{path}.{k}", table[k], "a known key: " + ", ".join(known))
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                and f.name not in skip]
    for k in required:
        if k not in table:
            raise SceneError(f"{path}.{k}", None, f"a value (the key {k!r} is required)")
    return table


def scene_from_dict(d: dict, base: str | Path | None = None) -> Scene:
    """Build a :class:`Scene` from a parsed TOML document, checking every key. A body's
    ``positions`` given as a file name is read relative to ``base`` (the scene file's
    folder; default: the working directory)."""
    if not isinstance(d, dict):
        raise SceneError("scene", d, "a TOML table")
    for k in d:
        if k not in _TOP:
            raise SceneError(k, d[k], "a known top-level key: " + ", ".join(_TOP))
    d = resolve_includes(d, base)
    run_t = dict(_make(Run, d.get("run", {}), "run"))
    if run_t.get("dt") == "auto":
        run_t["dt"] = None
    run = Run(**run_t)
    mats_t = d.get("materials", {})
    if not isinstance(mats_t, dict):
        raise SceneError("materials", mats_t, "a table of [materials.<name>] tables")
    materials = [Material(name=name, **_make(Material, t, f"materials.{name}", skip=("name",)))
                 for name, t in mats_t.items()]
    bodies = []
    for k, t in enumerate(_list(d, "bodies")):
        t = dict(_make(Body, t, f"bodies[{k}]"))
        if isinstance(t.get("positions"), str) and base is not None:
            t["positions"] = str(Path(base) / t["positions"])   # an absolute name stays
        bodies.append(Body(**t))
    boundaries = []
    for k, t in enumerate(_list(d, "boundaries")):
        path = f"boundaries[{k}]"
        if not isinstance(t, dict):
            raise SceneError(path, t, "a table")
        t = dict(t)
        kind = t.pop("type", None)
        if not isinstance(kind, str) or kind not in _BOUNDARY:
            raise SceneError(f"{path}.type", kind, "'plane' or 'box'")
        boundaries.append(_BOUNDARY[kind](**_make(_BOUNDARY[kind], t, path)))
    loads = [Load(**_make(Load, t, f"loads[{k}]")) for k, t in enumerate(_list(d, "loads"))]
    groups = [Group(**_make(Group, t, f"groups[{k}]")) for k, t in enumerate(_list(d, "groups"))]
    name = d.get("name", "scene")
    if not isinstance(name, str):
        raise SceneError("name", name, "a string")
    scene = Scene(materials=materials, bodies=bodies, boundaries=boundaries, loads=loads,
                  run=run, name=name, groups=groups)
    scene.validate()
    return scene


def resolve_includes(d: dict, base: str | Path | None = None) -> dict:
    """The scene dict ``d`` with its ``include`` (a file name or a list of them,
    relative to ``base``, the scene file's folder) merged in: each file's
    ``[materials.<name>]`` tables (a ``[calibration.<name>]`` beside them, the record
    ``jaxdem calibrate`` writes, is not read). A material the scene also has gets the
    scene's fields added; a field given twice (by two files, or by a file and the
    scene) is refused with both values, as is a file that cannot be read or holds
    other tables. ``d`` is not changed; without ``include`` it is returned as it is."""
    if "include" not in d:
        return d
    names = d["include"]
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise SceneError("include", d["include"], "a file name, or a list of file names, of .toml "
                         "files with [materials.<name>] tables")
    d = {k: v for k, v in d.items() if k != "include"}
    own = d.get("materials", {})
    if not isinstance(own, dict):
        raise SceneError("materials", own, "a table of [materials.<name>] tables")
    merged, source = _included_materials(names, base)
    for m, table in own.items():
        if m not in merged:
            merged[m] = table
        else:
            _merge_fields(merged, source, m, table, "the scene", "a table")
    d["materials"] = merged
    return d


def _merge_fields(merged: dict, source: dict, m: str, table, by: str, expected: str) -> None:
    """Add material ``m``'s fields ``table`` (given by ``by``) to ``merged`` and book
    where each came from in ``source``; a table that is not one (``expected`` says what
    was), or a field given before, is refused by name (the latter with both values)."""
    if not isinstance(table, dict):
        raise SceneError(f"materials.{m}", table, expected)
    into = merged.setdefault(m, {})
    for key, v in table.items():
        if key in into:
            raise SceneError(f"materials.{m}.{key}", [into[key], v], f"one value: it is given "
                             f"by {source[m, key]} and by {by}")
        into[key], source[m, key] = v, by


def _included_materials(names: list, base) -> tuple[dict, dict]:
    """({material: {field: value}} of the included files ``names``, {(material, field):
    the file that gave it}); a field two files give is refused."""
    merged, source = {}, {}
    for k, name in enumerate(names):
        field = f"include[{k}]" if len(names) > 1 else "include"
        path = Path(name) if base is None else Path(base) / name
        try:
            found = path.suffix == ".toml" and path.is_file()
        except (OSError, ValueError):   # a name the system cannot look up (a NUL, too long)
            found = False
        if not found:
            raise SceneError(field, name, f"an existing .toml file ({path} is not one)")
        try:
            doc = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as e:
            raise SceneError(field, name, f"a readable TOML file ({' '.join(str(e).split())})") from None
        other = [key for key in doc if key not in _INCLUDED]
        mats = doc.get("materials")
        if other or not isinstance(mats, dict) or not mats:
            raise SceneError(field, name, "a file of [materials.<name>] tables (and [calibration.<name>], "
                             "not read), as jaxdem calibrate writes: "
                             + (f"it has {', '.join(map(repr, other))}" if other else "it has no materials"))
        for m, table in mats.items():
            _merge_fields(merged, source, m, table, name, f"a table (in {name})")
    return merged, source


def _list(d, key):
    v = d.get(key, [])
    if not isinstance(v, list):
        raise SceneError(key, v, f"an array of tables ([[{key}]])")
    return v


def read_scene_dict(source: str | Path) -> dict:
    """Parse a scene file, or a built-in scene by name, to a dict."""
    text = None
    p = Path(source)
    if p.suffix == ".toml" and p.exists():
        text = p.read_text()
    elif str(source) in builtin_scenes():
        text = resources.files("jaxdem.scenes").joinpath(f"{source}.toml").read_text()
    else:
        raise SceneError("scene", str(source), "a .toml file that exists or a built-in scene: "
                         + ", ".join(builtin_scenes()))
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError("scene", str(source), f"valid TOML ({e})") from None


def load_scene(source: str | Path, overrides: list[str] | tuple = ()) -> Scene:
    """Read a scene (file or built-in name) and apply ``key=value`` overrides; a key
    given twice (also as ``hammer.velocity`` and ``bodies.hammer.velocity``) is refused
    with both values."""
    d = read_scene_dict(source)
    p = Path(source)
    base = p.parent if p.suffix == ".toml" and p.exists() else None
    d = resolve_includes(d, base)   # before the overrides: --set reaches included materials
    seen = {}
    for item in overrides:
        key = apply_override(d, item)
        if key in seen:
            raise SceneError(f"--set {key}", [seen[key], item],
                             f"one value per key: {key} is set twice, by {seen[key]!r} and {item!r}")
        seen[key] = item
    return scene_from_dict(d, base)


def apply_override(d: dict, item: str) -> str:
    """Apply one ``--set key=value`` to a scene dict in place; returns the key in full
    (``run.<f>``, ``materials.<m>.<f>``, ``bodies.<b>.<f>``, ``boundaries.<b>.<f>`` or
    ``groups.<g>.<f>``).

    Keys: ``run.t_end``, ``materials.<m>.<field>``, ``bodies.<name>.<field>``,
    ``boundaries.<name>.<field>``, ``groups.<name>.<field>``, or ``<body, boundary or
    group name>.<field>``. The value
    is read as TOML (``4``, ``[0, 0, -9.81]``, ``"fcc"``, ``true``). A number given for
    a vector field (e.g. ``hammer.velocity=4``) is a magnitude >= 0 along the vector's
    current direction; a negative number is refused (it would reverse the direction:
    give the vector, e.g. ``hammer.velocity=[0, 0, 3]``).
    """
    if "=" not in item:
        raise SceneError("--set", item, "key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    parts = key.split(".")
    if len(parts) < 2:
        raise SceneError("--set", item, "a dotted key such as run.t_end=0.1")
    table, field, full = _override_target(d, key, parts)
    old = table.get(field)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and isinstance(old, list) and len(old) == 3:
        value = _along(key, value, old)
    table[field] = value
    return full


def _override_target(d: dict, key: str, parts: list[str]) -> tuple[dict, str, str]:
    """(the table of scene dict ``d`` that the dotted ``key`` names (the run's, a
    material's, or the first body, boundary or group of that name), the field, the key
    in full)."""
    head = parts[0]
    if head == "run" and len(parts) == 2:
        return d.setdefault("run", {}), parts[-1], key
    if head == "materials" and len(parts) == 3:
        table = d.get("materials", {}).get(parts[1])
        if table is None:
            raise SceneError("--set", key, "a material of the scene: " + ", ".join(d.get("materials", {})))
        return table, parts[-1], key
    if head in ("bodies", "boundaries", "groups") and len(parts) == 3:
        groups, parts = [head], parts[1:]
    elif len(parts) == 2:
        groups = ["bodies", "boundaries", "groups"]
    else:
        raise SceneError("--set", key, "run.<field>, materials.<m>.<field>, or <name>.<field>")
    hits = [(g, t) for g in groups for t in d.get(g, []) if isinstance(t, dict) and t.get("name") == parts[0]]
    if not hits:
        names = [t.get("name") for g in groups for t in d.get(g, []) if isinstance(t, dict)]
        raise SceneError("--set", key, "a body, boundary or group name: " + ", ".join(map(str, names)))
    group, table = hits[0]
    return table, parts[-1], f"{group}.{parts[0]}.{parts[-1]}"


def _along(key: str, value, old: list) -> list:
    """A magnitude ``value`` >= 0 given for the vector field ``key``: the vector of that
    length along its current value ``old``."""
    v = np.asarray(old, float)
    nrm = np.linalg.norm(v)
    if not value >= 0:
        raise SceneError(key, value, f"a list of 3 numbers [x, y, z], or a magnitude >= 0 (a speed) "
                         f"along the current direction {old} (a negative number would reverse "
                         "it: give the vector)")
    if nrm == 0:
        raise SceneError(key, value, "a vector [x, y, z]: the current value has no direction")
    return (v / nrm * float(value)).tolist()


def scene_to_dict(scene: Scene) -> dict:
    """The scene as a TOML-ready dict (None fields are left out)."""
    def clean(obj, skip=()):
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if f.name in skip or v is None:
                continue
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, (np.floating, np.integer)):
                v = v.item()
            out[f.name] = v
        return out
    d = {"name": scene.name, "run": clean(scene.run),
         "materials": {m.name: clean(m, ("name",)) for m in scene.materials},
         "bodies": [clean(b) for b in scene.bodies]}
    if scene.boundaries:
        d["boundaries"] = [{"type": b.kind, **clean(b)} for b in scene.boundaries]
    if scene.loads:
        d["loads"] = [clean(ld) for ld in scene.loads]
    if scene.groups:   # a free component given as None in Python is nan in TOML
        d["groups"] = [{k: (np.asarray(v, dtype=np.float64).tolist() if k in ("velocity", "motion") else v)
                        for k, v in clean(g).items()} for g in scene.groups]
    return d


def scene_to_toml(scene: Scene) -> str:
    return tomli_w.dumps(scene_to_dict(scene))
