"""Shared helpers: small scenes for the physics tests.

Physics tests that compare against analytic values run in float64 inside
``jax.enable_x64(True)`` (jaxdem never flips x64 globally)."""
from __future__ import annotations

import os

import numpy as np
import pytest

import jax

import jaxdem as jd

# the suite runs without the persistent compilation cache that jaxdem.simulate switches
# on (jaxdem.cache; tests/test_compilation_cache.py tests it): nothing is written to
# ~/.cache/jaxdem/xla. JAXDEM_COMPILATION_CACHE=1 runs the suite with it.
os.environ.setdefault("JAXDEM_COMPILATION_CACHE", "0")


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def grain(name="grain", **kw):
    base = dict(name=name, density=2500.0, young=1.0e7)
    base.update(kw)
    return jd.Material(**base)


def two_spheres(R=0.01, v=0.05, gap=0.001, **mat):
    """Two equal grains approaching head-on along x with speeds +-v."""
    pos = np.array([[-R - gap, 0.0, 0.0], [R + gap, 0.0, 0.0]])
    bodies = [jd.Body("a", "grain", lattice="explicit", positions=pos[:1], radius=R, velocity=(v, 0, 0)),
              jd.Body("b", "grain", lattice="explicit", positions=pos[1:], radius=R, velocity=(-v, 0, 0))]
    return jd.Scene(materials=[grain(**mat)], bodies=bodies, run=jd.Run(precision="float64"))


def run_frames(model, params, state, n_frames, spf=1, spr=1):
    """Frames of every ``spf`` steps through the jitted chunk function."""
    fn = jax.jit(model.chunk, static_argnums=(2, 3, 4))
    st, frames, reac = fn(params, state, n_frames, spf, spr, model.topology())
    return st, jax.tree_util.tree_map(np.asarray, frames), np.asarray(reac)
