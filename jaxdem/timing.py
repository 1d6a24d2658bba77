"""Where a run's wall time goes: building the model, compiling, stepping, writing the
output (the last line of ``jaxdem run`` and the result file's ``time_*`` attributes).

Compilation is what JAX itself reports through :mod:`jax.monitoring`: the seconds
spent tracing functions to jaxprs, lowering them and compiling them with XLA (or
loading them from the persistent compilation cache, :mod:`jaxdem.cache`), wherever
they happen (the first chunk, the model's build, the last frame). Every other phase
is wall time less the compilation inside it, so the phases add up to the total.
"""
from __future__ import annotations

import time

#: the jax.monitoring duration events that are compilation (recorded only for
#: top-level programs: a jit traced inside another is not counted twice)
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
PHASES = ("build", "compile", "stepping", "output", "other")

_compile_total = 0.0
_listening = False


def _on_duration(name, seconds, **kw):
    global _compile_total
    if name in COMPILE_EVENTS:
        _compile_total += seconds


def compile_seconds() -> float:
    """Seconds of compilation in this process since the first call."""
    global _listening
    if not _listening:
        import jax.monitoring
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        _listening = True
    return _compile_total


class PhaseClock:
    """Wall time split into :data:`PHASES`: :meth:`lap` gives the time since the
    previous lap to a phase, less the compilation in it, which goes to ``compile``."""

    def __init__(self):
        self._c = compile_seconds()
        self.start = self._t = time.perf_counter()
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self.particle_steps = 0

    def lap(self, phase: str = "other", particle_steps: int = 0) -> None:
        t, c = time.perf_counter(), compile_seconds()
        self.seconds["compile"] += c - self._c
        self.seconds[phase] += max(0.0, t - self._t - (c - self._c))
        self._t, self._c = t, c
        self.particle_steps += particle_steps

    def summary(self) -> dict:
        """``time_<phase>`` and ``time_total`` [s] up to now (the time since the last
        lap is ``other``) and ``step_rate``: particle-steps per second of stepping."""
        self.lap()
        s = self.seconds["stepping"]
        return {**{f"time_{k}": v for k, v in self.seconds.items()},
                "time_total": self._t - self.start,
                "step_rate": self.particle_steps / s if s > 0 else 0.0}


def line(t: dict) -> str:
    """The one-line summary of :meth:`PhaseClock.summary`."""
    return (f"time: build {t['time_build']:.2f} s, compile {t['time_compile']:.2f} s, "
            f"stepping {t['time_stepping']:.2f} s, output {t['time_output']:.2f} s, "
            f"other {t['time_other']:.2f} s (total {t['time_total']:.2f} s); "
            f"{t['step_rate']:.3g} particle-steps/s")
