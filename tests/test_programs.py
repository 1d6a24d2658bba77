"""What a run compiles: one program for every chunk of a run (the shorter last chunk
and the last frame included) beside the initial half step, counted with the compile
events JAX reports through jax.monitoring (the suite runs without the persistent
cache, so every program compiles here)."""
import dataclasses

import jax.monitoring
import numpy as np
import pytest

import jaxdem as jd
from conftest import two_spheres

_compiled = []


def _on_event(name, seconds, **kw):
    if name == "/jax/core/compile/backend_compile_duration":
        _compiled.append(kw.get("fun_name", ""))


jax.monitoring.register_event_duration_secs_listener(_on_event)


def _run(chunk_steps, t_end=0.0025):
    """The two grains of conftest.two_spheres (they meet about 1 ms in), frames every
    0.25 ms (10 frame intervals of 250 steps)."""
    sc = two_spheres(v=1.0)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=t_end, dt=1e-6, frame_interval=2.5e-4,
                                                         chunk_steps=chunk_steps))
    del _compiled[:]
    res = jd.simulate(sc)
    return res, list(_compiled)


@pytest.fixture(scope="module")
def runs():
    """The run in chunks of 3 frame intervals (4 chunks, the last of 1 interval, which
    also observes the last frame), of 5 (2 chunks, then the last frame: a call of no
    steps) and of all 10 at once: {chunk_steps: (result, programs compiled)}."""
    return {n: _run(n) for n in (750, 1250, 10_000)}


def test_a_run_compiles_one_chunk_program(runs):
    """Each run compiles the chunk program once and the initial half step once, and
    records 11 frames, the last at t_end."""
    for n, (res, compiled) in runs.items():
        assert compiled.count("jit(run_chunk)") == 1, (n, compiled)
        assert compiled.count("jit(_start)") == 1, (n, compiled)
        t = res.frames["time"]
        assert len(t) == 11 and t[-1] == pytest.approx(0.0025, rel=1e-9), n
        assert res.n_steps == 2500


def test_chunking_does_not_change_the_result(runs):
    """The same run in chunks of 3, 5 and 10 frame intervals: the same frames and the
    same final state, bit for bit (float64, the scene's precision; the chunk length
    changes only how many blocks one call of the program steps, and masked blocks step
    nothing)."""
    b = runs[10_000][0]
    for n in (750, 1250):
        a = runs[n][0]
        for k in ("position", "velocity", "kinetic", "elastic", "dissipated", "time"):
            np.testing.assert_array_equal(a.frames[k], b.frames[k], err_msg=f"{n}: {k}")
        np.testing.assert_array_equal(np.asarray(a.state.u), np.asarray(b.state.u))
    assert float(np.max(b.frames["elastic"])) > 0   # the grains met
