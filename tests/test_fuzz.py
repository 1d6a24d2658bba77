"""Input fuzzing: hypothesis mutates the built-in demo scene (as a
TOML document, as a Python dict and as Python dataclasses) with wrong types, missing
keys, unknown keys, negative, zero, NaN and infinite values, empty bodies, overlapping
bodies, particles outside the walls, random bodies of any count, fraction, seed and
radius range, and scenes too large for memory. Every input
must give either a valid scene or a SceneError whose message names the field and
the value, raised before anything is compiled, quickly (no hang).

The counts (cases tried, distinct messages, distinct fields) are printed and
written to ``fuzz_counts.json`` in the test's tmp folder."""
import copy
import dataclasses
import json
import math
import time

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxdem as jd
import jaxdem.model
import jaxdem.runner
from jaxdem.config import load_scene, read_scene_dict, scene_from_dict

BASE = read_scene_dict("demo")
CASE_SECONDS = 5.0    # a case that takes longer counts as a hang


class ReachedCompile(Exception):
    """The first JAX computation was reached: every check before it passed."""


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise ReachedCompile
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)
    # the initial state is the first JAX computation of simulate (eager, and slow to
    # dispatch for every new shape): stop there too
    monkeypatch.setattr(jaxdem.model.Model, "init_state", trap)


def up_to_compile(scene):
    """jaxdem.simulate up to its first JAX computation (build, the step count, the
    memory estimate with frames, the output checks): a valid scene must get there."""
    try:
        jd.simulate(scene)
    except ReachedCompile:
        return
    raise AssertionError("simulate returned without compiling")


def leaf_paths(d, prefix=()):
    out = []
    items = d.items() if isinstance(d, dict) else enumerate(d)
    for k, v in items:
        p = prefix + (k,)
        out.append(p)
        if isinstance(v, (dict, list)) and v and not all(isinstance(x, (int, float)) for x in v):
            out.extend(leaf_paths(v, p))
    return out


def get(d, path):
    for k in path:
        d = d[k]
    return d


PATHS = leaf_paths(BASE)
TABLES = [()] + [p for p in PATHS if isinstance(get(BASE, p), dict)]


SPECIAL = [0, 0.0, -1, -1.0, -1e-9, 1e-300, 1e300, -math.inf, math.inf, math.nan, "", "x", [], {},
           [0.0, 0.0], [1.0, "a", 2.0], [[0.0, 0.0, 0.0]], [math.nan, 0.0, 0.0], True, False,
           [0.0, 0.0, 0.0], [1e30, 1e30, 1e30], "auto", "cubic", "explicit", "plane", "float16"]
values = st.one_of(
    st.sampled_from(SPECIAL),
    st.none(),
    st.booleans(),
    st.integers(-10, 10),
    st.integers(-2 ** 70, 2 ** 70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
    st.lists(st.floats(-1.0, 1.0), max_size=4),
    st.lists(st.lists(st.floats(-0.2, 0.2), min_size=0, max_size=4), max_size=3),
    st.lists(st.one_of(st.floats(-0.2, 0.2), st.text(max_size=2), st.lists(st.integers(), max_size=3)),
             max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@st.composite
def mutation(draw):
    kind = draw(st.sampled_from(["set", "set", "set", "drop", "unknown", "empty", "overlap",
                                 "outside", "huge", "explicit", "random"]))
    if kind == "set":
        return ("set", draw(st.sampled_from(PATHS)), draw(values))
    if kind == "drop":
        return ("drop", draw(st.sampled_from(PATHS)))
    if kind == "unknown":
        return ("unknown", draw(st.sampled_from(TABLES)), draw(st.text(min_size=1, max_size=8)), draw(values))
    if kind == "empty":
        return ("empty", draw(st.sampled_from(["bodies", "materials", "boundaries", "loads"])))
    if kind == "outside":
        return ("outside", draw(st.integers(0, 1)), draw(st.integers(0, 2)),
                draw(st.floats(-0.5, 0.5, allow_nan=False)))
    if kind == "huge":
        return ("huge", draw(st.integers(0, 1)), draw(st.sampled_from([1e-4, 1e-5, 1e-7, 1e-300])))
    if kind == "explicit":
        return ("explicit", draw(st.integers(0, 1)), draw(st.one_of(st.lists(
            st.lists(st.floats(-0.05, 0.2, allow_nan=False), min_size=3, max_size=3), max_size=4), values)),
            draw(st.one_of(st.floats(-0.01, 0.02), st.lists(st.floats(0.0, 0.01), max_size=4), values)))
    if kind == "random":
        return ("random", draw(st.integers(0, 1)), draw(st.one_of(st.integers(0, 400), values)),
                draw(st.one_of(st.none(), st.floats(0.0, 0.5), values)),
                draw(st.one_of(st.none(), st.integers(0, 3), values)),
                draw(st.one_of(st.none(), st.lists(st.floats(0.001, 0.01), min_size=2, max_size=2), values)))
    return (kind,)


def apply(d, m):
    kind = m[0]
    if kind == "set":
        parent = get(d, m[1][:-1])
        parent[m[1][-1]] = m[2]
    elif kind == "drop":
        parent = get(d, m[1][:-1])
        if isinstance(parent, dict):
            del parent[m[1][-1]]
        else:
            parent.pop(m[1][-1])
    elif kind == "unknown":
        t = get(d, m[1])
        t[m[2]] = m[3]
    elif kind == "empty":
        d[m[1]] = {} if m[1] == "materials" else []
    elif kind == "overlap":     # the block (brittle) moved into the bed (grain)
        b = d["bodies"][1]
        b["lo"], b["hi"] = [0.02, 0.01, 0.0], [0.08, 0.05, 0.03]
    elif kind == "outside":     # a body shifted through a wall
        b = d["bodies"][m[1]]
        for k in ("lo", "hi"):
            b[k] = list(b[k])
            b[k][m[2]] += m[3]
    elif kind == "huge":        # far too many particles for memory
        d["bodies"][m[1]]["radius"] = m[2]
    elif kind == "explicit":
        b = d["bodies"][m[1]]
        for k in ("lo", "hi"):
            b.pop(k, None)
        b["lattice"], b["positions"] = "explicit", m[2]
        b.pop("radius", None)
        b["radii" if isinstance(m[3], list) else "radius"] = m[3]
    elif kind == "random":      # a random body: its count, fraction, seed and radius range
        b = d["bodies"][m[1]]
        b["lattice"] = "random"
        for k, v in zip(("count", "fraction", "seed", "radius"), m[2:]):
            if v is not None:
                b[k] = v
    return d


ALL = {"cases": 0, "messages": set(), "fields": set()}   # over the tests of this module


class Tally:
    def __init__(self):
        self.cases = self.valid = 0
        self.messages, self.fields = set(), set()
        self.slowest = 0.0

    def check(self, fn):
        self.cases += 1
        t = time.perf_counter()
        try:
            out = fn()
            dt = time.perf_counter() - t
            if isinstance(out, jd.Scene):      # (the first one warms JAX's eager ops up)
                up_to_compile(out)
            self.valid += 1
        except ReachedCompile:
            raise AssertionError("jax.jit was called while validating") from None
        except jd.SceneError as e:
            msg = str(e)
            assert isinstance(e.field, str) and e.field and e.expected, msg
            assert msg.startswith(f"{e.field} = "), msg
            shown = repr(e.value)
            assert (shown if len(shown) <= 120 else shown[:117]) in msg, msg
            self.messages.add(msg)
            self.fields.add(e.field)
            dt = time.perf_counter() - t
        self.slowest = max(self.slowest, dt)
        assert dt < CASE_SECONDS, f"a case took {dt:.1f} s"

    def report(self, path, name):
        rec = {"cases": self.cases, "valid": self.valid, "errors": self.cases - self.valid,
               "distinct_messages": len(self.messages), "distinct_fields": len(self.fields),
               "slowest_case_s": round(self.slowest, 3)}
        ALL["cases"] += self.cases
        ALL["messages"] |= self.messages
        ALL["fields"] |= self.fields
        (path / f"fuzz_counts_{name}.json").write_text(json.dumps(rec, indent=1))
        print(f"\nfuzz {name}: {json.dumps(rec)}; so far in this module: {ALL['cases']} cases, "
              f"{len(ALL['messages'])} distinct messages, {len(ALL['fields'])} distinct fields")
        return rec


FUZZ = settings(max_examples=400, deadline=None, database=None, derandomize=True,
                suppress_health_check=list(HealthCheck))


def test_fuzz_scene_dicts_and_toml(no_compile, tmp_path):
    tally = Tally()
    toml_file = tmp_path / "fuzz.toml"

    @FUZZ
    @given(st.lists(mutation(), min_size=1, max_size=3))
    def case(muts):
        d = copy.deepcopy(BASE)
        for m in muts:
            try:
                apply(d, m)
            except (KeyError, IndexError, TypeError, AttributeError):
                pass        # the path vanished under an earlier mutation
        tally.check(lambda: scene_from_dict(d))
        try:                # the same document through a TOML file, where TOML can hold it
            text = tomli_w.dumps(d)
        except (TypeError, ValueError):
            return
        toml_file.write_text(text)
        tally.check(lambda: load_scene(toml_file))

    case()
    rec = tally.report(tmp_path, "dicts")
    assert rec["errors"] > 0.5 * rec["cases"] and rec["distinct_fields"] >= 30


def test_fuzz_raw_toml_text(no_compile, tmp_path):
    tally = Tally()
    f = tmp_path / "raw.toml"
    base = tomli_w.dumps(BASE)

    @FUZZ
    @given(st.integers(0, len(base)), st.integers(0, 20), st.text(max_size=8))
    def case(at, cut, insert):
        f.write_text(base[:at] + insert + base[at + cut:])
        tally.check(lambda: load_scene(f))

    case()
    rec = tally.report(tmp_path, "toml_text")
    assert rec["errors"] > 0


def test_fuzz_python_constructors(no_compile, tmp_path):
    tally = Tally()
    demo = load_scene("demo")

    @FUZZ
    @given(st.sampled_from(["materials", "bodies", "boundaries", "run", "loads", "scene"]),
           st.integers(0, 10), st.data())
    def case(where, idx, data):
        sc = copy.deepcopy(demo)
        if where == "scene":
            field = data.draw(st.sampled_from(["materials", "bodies", "boundaries", "loads", "run"]))
            setattr(sc, field, data.draw(st.one_of(values, st.just([object()]), st.just(object()))))
        else:
            objs = [sc.run] if where == "run" else getattr(sc, where)
            if where == "loads":
                objs.append(jd.Load("block", (0.0, 0.0, -1.0)))
            if not objs:
                return
            obj = objs[idx % len(objs)]
            if isinstance(obj, jd.Body) and data.draw(st.booleans()):
                obj.lattice = "explicit"     # so that positions and radii are read
            for _ in range(data.draw(st.integers(1, 3))):
                f = data.draw(st.sampled_from([x.name for x in dataclasses.fields(obj)]))
                setattr(obj, f, data.draw(values))
        tally.check(lambda: (sc.validate(), sc)[1])

    case()
    rec = tally.report(tmp_path, "python")
    assert rec["errors"] > 0.5 * rec["cases"]


# the demo with groups (a clamp, a driven and loaded set) and a boundary motion table:
# their keys mutated as above
GROUPS_BASE = copy.deepcopy(BASE)
GROUPS_BASE["groups"] = [
    {"name": "hold", "body": "bed", "region": {"lo": [0.0, 0.0, 0.0], "hi": [0.16, 0.06, 0.01]},
     "fix": "clamped"},
    {"name": "push", "body": "block", "indices": [0, 1, 2], "velocity": [0.0, math.nan, math.nan],
     "force": [0.0, 1.0, 0.0]}]
GROUPS_BASE["boundaries"][0]["motion"] = [[0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, -0.01]]
GROUP_PATHS = [p for p in leaf_paths(GROUPS_BASE) if p[0] == "groups" or (p[0] == "boundaries" and "motion" in p)]
GROUP_TABLES = [p for p in GROUP_PATHS if isinstance(get(GROUPS_BASE, p), dict)] + [("groups", 0), ("groups", 1)]


@st.composite
def group_mutation(draw):
    kind = draw(st.sampled_from(["set", "set", "set", "drop", "unknown"]))
    if kind == "set":
        return ("set", draw(st.sampled_from(GROUP_PATHS)), draw(values))
    if kind == "drop":
        return ("drop", draw(st.sampled_from(GROUP_PATHS)))
    return ("unknown", draw(st.sampled_from(GROUP_TABLES)), draw(st.text(min_size=1, max_size=8)), draw(values))


def test_fuzz_groups_and_motion_tables(no_compile, tmp_path):
    """Groups and motion tables: every mutation gives a valid scene or a SceneError
    naming the field and the value, before compiling."""
    tally = Tally()
    up_to_compile(scene_from_dict(copy.deepcopy(GROUPS_BASE)))   # the base is valid

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(group_mutation(), min_size=1, max_size=2))
    def case(muts):
        d = copy.deepcopy(GROUPS_BASE)
        for m in muts:
            try:
                apply(d, m)
            except (KeyError, IndexError, TypeError, AttributeError):
                pass
        tally.check(lambda: scene_from_dict(d))

    case()
    rec = tally.report(tmp_path, "groups")
    assert rec["errors"] > 0.5 * rec["cases"] and rec["distinct_fields"] >= 15
