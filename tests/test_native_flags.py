"""The fused kernels' flag bits: the named constants of the C++ sources (namespaces
``contact_flag``, ``bond_flag``, ``wall_flag`` of kernels.cc, ``granular_flag`` of
extras.cc) against the IntFlag classes of jaxdem.native (ContactFlag, BondFlag,
WallFlag, GranularFlag), and no bit tested by its number.

Reference: the C++ source itself, parsed. These tests need no compiler: they read
the sources (jaxdem.native.SOURCES and HEADERS) as text, so they run (and guard the
names) where the kernels cannot be built.
"""
import re

import numpy as np
import pytest

from jaxdem import native as NV

SOURCE = "\n".join(f.read_text() for f in NV.SOURCES + NV.HEADERS)
CLASSES = {"contact": NV.ContactFlag, "bond": NV.BondFlag, "wall": NV.WallFlag,
           "granular": NV.GranularFlag}

# bitwise tests and sets built from integer literals: `x & 4`, `x | 2`, `c ? 1 : 0`
LITERAL_BITS = [
    re.compile(r"(?<!&)&(?![&=])\s*\(?\s*(?:0[xX][0-9a-fA-F]+|\d)"),
    re.compile(r"(?<!\|)\|(?![|=])\s*\(?\s*(?:0[xX][0-9a-fA-F]+|\d)"),
    re.compile(r"\?\s*[1-9]\d*\s*:\s*0\b"),
]


def _code(src):
    """The source without comments or string literals (the words there are not code)."""
    src = re.sub(r"/\*.*?\*/", " ", src, flags=re.S)
    src = re.sub(r"//[^\n]*", " ", src)
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', src)


def _cxx_flags(src):
    """{kernel: {NAME: value}} from the ``namespace <kernel>_flag { constexpr T kName =
    N, ...; }`` blocks, kName read as NAME (kHasD0 -> HAS_D0)."""
    out = {}
    for ns, body in re.findall(r"namespace\s+(\w+)_flag\s*\{(.*?)\}", _code(src), flags=re.S):
        consts = {}
        for decl in re.findall(r"constexpr\s+[\w:]+\s+([^;]*);", body):
            for name, value in re.findall(r"k(\w+)\s*=\s*(\w+)", decl):
                consts[re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()] = int(value, 0)
        out[ns] = consts
    return out


def test_cxx_flag_constants_equal_the_python_intflags():
    """Every constant of the sources' ``<kernel>_flag`` namespaces is the member of the
    same name of the kernel's IntFlag class, with the same value, and the other way
    round; each kernel's bits are distinct powers of two."""
    cxx = _cxx_flags(SOURCE)
    assert set(cxx) == set(CLASSES), sorted(cxx)
    for kernel, cls in CLASSES.items():
        py = {m.name: int(m.value) for m in cls}
        assert cxx[kernel] == py, (kernel, cxx[kernel], py)
        values = list(py.values())
        assert len(set(values)) == len(values) and all(v > 0 and v & (v - 1) == 0 for v in values)


def test_the_parser_reads_the_forms_it_must():
    """_cxx_flags on declarations of both forms (one per line, several per line), so
    that a change of layout in the sources cannot make the comparison above vacuous."""
    src = """namespace contact_flag {
    constexpr int64_t kDamping = 1;  // a comment
    constexpr int64_t kFriction = 2, kExclusive = 0x4;
    }  // namespace contact_flag
    namespace bond_flag { constexpr int kHasD0 = 4; }"""
    assert _cxx_flags(src) == {"contact": {"DAMPING": 1, "FRICTION": 2, "EXCLUSIVE": 4},
                               "bond": {"HAS_D0": 4}}


def test_no_literal_flag_bits_in_the_kernels():
    """The sources test and build flag sets by name only: no ``& N``, ``| N`` or
    ``? N : 0`` with an integer literal N in its code (comments aside). The patterns
    catch the literal forms (checked on samples) and not the named ones."""
    code = _code(SOURCE)
    hits = [(p.pattern, code[max(0, m.start() - 40):m.end() + 10])
            for p in LITERAL_BITS for m in p.finditer(code)]
    assert not hits, hits
    for bad in ("flags & 1", "wf[b] & 4", "(F & 2) != 0", "(damping ? 1 : 0) | (fracture ? 2 : 0)",
                "f |2", "x & 0x4"):
        assert any(p.search(bad) for p in LITERAL_BITS), bad
    for good in ("flags & contact_flag::kDamping", "wf[b] & wall_flag::kBox", "a && 1 < n",
                 "(wa & ~wb) == 0", "x || 0", "c ? 0 : (d ? 1 : 2)"):
        assert not any(p.search(good) for p in LITERAL_BITS), good


def test_module_aliases_and_shared_damping_bit():
    """The module names jaxdem.model combines (DAMPING, FRICTION, EXCLUSIVE for the
    contact kernel; DAMPING, FRACTURE for the bond kernel) are the IntFlag members, and
    BondFlag.DAMPING has the value of ContactFlag.DAMPING, since the model passes
    ``NV.DAMPING`` to the bond kernel too."""
    assert NV.DAMPING is NV.ContactFlag.DAMPING
    assert NV.FRICTION is NV.ContactFlag.FRICTION
    assert NV.EXCLUSIVE is NV.ContactFlag.EXCLUSIVE
    assert NV.FRACTURE is NV.BondFlag.FRACTURE
    assert int(NV.BondFlag.DAMPING) == int(NV.ContactFlag.DAMPING)
    assert NV.BondFlag(NV.DAMPING * True + NV.FRACTURE * True) == NV.BondFlag.DAMPING | NV.BondFlag.FRACTURE


@pytest.mark.parametrize("kind", ["plane", "box"])
@pytest.mark.parametrize("damping", [False, True])
@pytest.mark.parametrize("friction", [False, True])
def test_wall_flags_of_a_config(kind, damping, friction):
    """jaxdem.native.wall_flags, the per-boundary ints the walls kernel reads: the
    WallFlag members of (kind, dashpot, friction), one int32 per boundary in order."""
    cfg = (("plane", False, False), (kind, damping, friction), ("box", True, True))
    wf = NV.wall_flags(cfg)
    assert wf.dtype == np.int32 and wf.shape == (3,)
    want = ((NV.WallFlag.BOX if kind == "box" else 0) | (NV.WallFlag.DAMPING if damping else 0)
            | (NV.WallFlag.FRICTION if friction else 0))
    assert list(wf) == [0, int(want), int(NV.WallFlag.BOX | NV.WallFlag.DAMPING | NV.WallFlag.FRICTION)]
