"""The extension points of docs/architecture.md, exercised as a user would use them:
a force term of one's own added to a scene, a kernel of one's own (a C++ source built
by jaxdem.native.compile_source) as such a term, and the one declaration of the
material parameters that Params, the build and the sweep derive from; and the size
rule of the run path's functions."""
import ast
import ctypes
import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxdem as jd
from jaxdem import coefficients as K
from jaxdem import native as NV
from jaxdem import terms as T
from jaxdem.model import Params
from jaxdem.sweep import SWEEPABLE
from jaxdem.terms import Contribution

G = np.array([0.0, 0.0, -9.81])


def pull(model, inp):
    """A toy term: the weight m g of every particle, as a force of its own."""
    return Contribution(force=inp.d.mass[:, None] * jnp.asarray(G, inp.x0.dtype))


def _scene(**run):
    grain = jd.Material("grain", density=2500.0, young=1e7, friction=0.3, damping_ratio=0.1)
    bed = jd.Body("bed", "grain", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.04, 0.02), radius=0.005)
    floor = jd.Plane("floor", point=(0, 0, -0.0051), normal=(0, 0, 1), young=1e7)
    return jd.Scene([grain], [bed], [floor], run=jd.Run(precision="float64", dt=1e-5, **run))


def test_a_term_of_ones_own_is_summed_like_gravity(x64):
    """A user's term (``build(scene, extra_terms=(pull,))``) enters the step's sum of
    forces: the grains under ``pull`` and no gravity move as the grains of the same
    scene under run.gravity. Reference: the gravity run; equal to 1e-12 of the travel
    (the two sum the same forces in another order)."""
    own = jd.build(_scene(), extra_terms=(pull,))
    ref = jd.build(_scene(gravity=tuple(G)))
    assert own.terms[-1] is pull and pull in own.stress_terms
    p, q = own.params(), ref.params()
    a = jax.jit(own.run, static_argnums=2)(p, own.init_state(p), 200, own.topology())
    b = jax.jit(ref.run, static_argnums=2)(q, ref.init_state(q), 200, ref.topology())
    travel = float(jnp.max(jnp.abs(b.u)))
    assert travel > 1e-6
    assert float(jnp.max(jnp.abs(a.u - b.u))) <= 1e-12 * travel


DRAG_CC = r"""
// Linear drag f = -c m v on every particle (docs/architecture.md, "Adding a kernel")
#include "bindings.h"
namespace ffi = xla::ffi;

template <ffi::DataType DT>
ffi::Error Drag(ffi::Buffer<DT> mb, ffi::Buffer<DT> vb, ffi::ResultBuffer<DT> fb, double c) {
  using T = ffi::NativeType<DT>;
  const T *m = mb.typed_data(), *v = vb.typed_data();
  T* f = fb->typed_data();
  for (int64_t i = 0; i < mb.element_count(); ++i)
    for (int k = 0; k < 3; ++k) f[3 * i + k] = (T(-c) * m[i]) * v[3 * i + k];
  return ffi::Error::Success();
}

#if JAXDEM_F64 && JAXDEM_PART0
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemDragF64, Drag<ffi::F64>,
                              ffi::Ffi::Bind() ARG_T(ffi::F64) ARG_T(ffi::F64) RET_T(ffi::F64).Attr<double>("c"));
#endif
"""


def drag(model, inp):
    """Linear drag -c m v, c = 5 1/s, in JAX: all of it dissipative."""
    f = -5.0 * inp.d.mass[:, None] * inp.v
    return Contribution(force=f, dissipative=f)


@T.with_derivatives_of(drag)
def drag_kernel(model, inp):
    """:func:`drag` by the kernel of ``DRAG_CC``; its derivatives are those of drag."""
    f = jax.ffi.ffi_call("test_drag_F64", jax.ShapeDtypeStruct(inp.v.shape, inp.v.dtype))(
        inp.d.mass, inp.v, c=np.float64(5.0))
    return Contribution(force=f, dissipative=f)


@pytest.mark.skipif(not NV.available() or shutil.which(NV.os.environ.get("CXX") or "g++") is None,
                    reason="no C++ compiler: pure-JAX path only")
def test_a_kernel_of_ones_own_runs_and_differentiates_as_its_jax_term(tmp_path, x64):
    """A user's kernel: a C++ source built by ``native.compile_source``, registered
    with ``jax.ffi``, and a term calling it whose derivatives are the JAX term's
    (``terms.with_derivatives_of``). Reference: the same scene with the JAX ``drag``
    term: the run equal to round-off (1e-12 of the travel; the kernel computes the same
    products) and the gradient of the final kinetic energy with respect to the grains'
    density (the bed's contacts with the floor and with each other depend on it) equal to
    1e-9 (the JAX term's jvp in both; the primal sums differ at round-off)."""
    cc = tmp_path / "drag.cc"
    cc.write_text(DRAG_CC)
    lib = ctypes.cdll.LoadLibrary(str(NV.compile_source(cc, "F64")))
    jax.ffi.register_ffi_target("test_drag_F64", jax.ffi.pycapsule(lib.JaxdemDragF64), platform="cpu")
    own = jd.build(_scene(gravity=tuple(G)), extra_terms=(drag_kernel,))
    ref = jd.build(_scene(gravity=tuple(G)), extra_terms=(drag,))

    def kinetic(model, state, topology, density):
        p = model.params()
        p = dataclasses.replace(p, density=p.density.at[0].set(density))
        s = model.run(p, state, 100, topology)
        return jnp.sum(s.v ** 2), s   # 2 / m of the kinetic energy (one material)

    runs = [jax.jit(jax.value_and_grad(lambda r, st, tp, m=m: kinetic(m, st, tp, r), has_aux=True))(
        2500.0, m.init_state(m.params()), m.topology()) for m in (own, ref)]
    (_, a), ga = runs[0]
    (_, b), gb = runs[1]
    travel = float(jnp.max(jnp.abs(b.u)))
    assert travel > 1e-7
    assert float(jnp.max(jnp.abs(a.u - b.u))) <= 1e-12 * travel
    assert abs(float(ga) - float(gb)) <= 1e-9 * abs(float(gb)) and float(gb) != 0.0


def test_material_parameters_are_declared_once():
    """Every entry of coefficients.MATERIAL_PARAMS is a Material attribute, a Params
    field of the same name and a sweepable key, with a known mixing rule; and the
    build copies each of them from the scene unchanged."""
    mat = jd.Material("m", density=1000.0, young=2e7, friction=0.4)
    params = {f.name for f in dataclasses.fields(Params)}
    for p in K.MATERIAL_PARAMS:
        assert hasattr(mat, p.name) and p.name in params
        assert p.key in SWEEPABLE["materials"]
        assert p.mix is None or p.mix in K.MIXING_RULES
    assert len(SWEEPABLE["materials"]) == len(K.MATERIAL_PARAMS)
    body = jd.Body("b", "m", lattice="cubic", lo=(0, 0, 0), hi=(0.02, 0.02, 0.02), radius=0.005)
    model = jd.build(jd.Scene([mat], [body], run=jd.Run(dt=1e-6)))
    for p in K.MATERIAL_PARAMS:
        assert float(model.a["params"][p.name][0]) == float(getattr(mat, p.name)), p.name


@pytest.mark.parametrize("name,a,b,want", [("e_prime", 3.0, 6.0, 4.0), ("friction", 0.2, 0.5, 0.2),
                                           ("damage_band", 0.1, 0.3, 0.3), ("damping_ratio", 0.1, 0.3, 0.2)])
def test_mixing_rules(name, a, b, want):
    """The pair value of each rule, by hand: series 2 E1 E2 / (E1 + E2), min, max, mean."""
    assert K.mixed(name, a, b) == pytest.approx(want, rel=1e-15)
    tab = K.pair_table(name, np.array([a, b]))
    assert tab[0, 1] == tab[1, 0] == pytest.approx(want, rel=1e-15)


#: the longest function of the run path (lines from ``def`` to its end, docstring included)
MAX_FUNCTION_LINES = 60


def test_run_path_functions_are_short():
    """No function under jaxdem/ (but the benchmark tooling of jaxdem/benchmarks/) is
    longer than MAX_FUNCTION_LINES, so that each says one thing and its name says
    what. Reference: the source itself, parsed (ast: a function's lines run from its
    ``def`` to its last statement)."""
    root = Path(jd.__file__).parent
    files = [f for f in sorted(root.rglob("*.py")) if "benchmarks" not in f.relative_to(root).parts]
    assert len(files) > 30   # the package's modules, not an empty glob
    long = [f"{f.relative_to(root)}: {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for f in files for n in ast.walk(ast.parse(f.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, "split into helpers that say what they do: " + "; ".join(long)
