"""Stop requests during a run: Ctrl-C (SIGINT) and, in the command line, SIGTERM,
honoured between chunks.

Python's own SIGINT handler raises KeyboardInterrupt at whatever bytecode the main
thread runs next. Inside a finalizer (``__del__``, a weakref callback, a garbage
collector callback: JAX and h5py run many) that exception is printed as "Exception
ignored" and dropped, and the run carried on to its end. Here the first stop signal
only records the request and which signal made it (nothing is raised, so nothing can
be dropped); the runner looks at it after each chunk, once the chunk's frames and
checkpoint are written, stops, closes the file (releasing its lock) and raises
:class:`Interrupted`, which names the signal.

A second stop signal, for a chunk or a compilation that takes too long, stops at once:
in the command line (:func:`command_line`) the process prints what its file keeps and
exits on the spot with status 128 + that signal's number (130 for Ctrl-C, 143 for
SIGTERM; a KeyboardInterrupt could land in a finalizer and be dropped too); called
from Python, a second Ctrl-C goes to the handler that was there before (Python's:
KeyboardInterrupt). The file then keeps its last checkpoint, as after ``kill -9``.

SIGTERM is what batch schedulers (Slurm, PBS, Kubernetes) send before a SIGKILL a grace
period later, so the command line takes it as a Ctrl-C: the chunk in progress is kept
and the process ends with the conventional status. Called from Python, SIGTERM is left
as the caller has it: it is the process's signal, not the run's, and an application
that embeds jaxdem (a server, a notebook kernel, a job framework) has its own way to
shut down, which an exception raised in its place could be caught and never honoured.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading

NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


def signal_name(signum: int) -> str:
    """How messages name a stop signal: "Ctrl-C" (SIGINT) or "SIGTERM"."""
    return NAMES.get(signum) or signal.Signals(signum).name


class Interrupted(KeyboardInterrupt):
    """A run stopped between two chunks by a stop signal (``signum``: SIGINT, Ctrl-C,
    or in the command line SIGTERM): its file holds every frame up to the checkpoint
    of the last chunk (``frames_kept``) and can be resumed. ``status``: the command
    line's exit status, 128 + ``signum``."""

    def __init__(self, message, *, frames_kept=None, signum=signal.SIGINT):
        super().__init__(message)
        self.frames_kept = frames_kept
        self.signum = int(signum)

    @property
    def status(self) -> int:
        return 128 + self.signum


class StopRequest:
    """Which signal asked for a stop (``signum``, None while none did; ``requested``),
    set by the first stop signal, and what the run's file keeps should it stop at once
    (``kept``, kept current by the runner)."""

    signum = None
    kept = "no checkpoint was written yet: start the run again (--overwrite)"

    @property
    def requested(self) -> bool:
        return self.signum is not None


_COMMAND_LINE = False   # within command_line()


@contextlib.contextmanager
def command_line():
    """Within it, SIGTERM is a stop request as Ctrl-C is, and a second stop signal of
    either kind ends the process at once (status 128 + its number), after one line on
    stderr saying what the file keeps: the command line's choice, where nothing is
    left to clean up that a later ``--resume`` needs."""
    global _COMMAND_LINE
    before, _COMMAND_LINE = _COMMAND_LINE, True
    try:
        yield
    finally:
        _COMMAND_LINE = before


def _say(text: str) -> None:
    with contextlib.suppress(OSError):   # os.write: no buffered stream to re-enter
        os.write(2, text.encode())


def _taken(signum: int, previous) -> bool:
    """Whether a stop request replaces ``previous``, the handler of ``signum``: a
    Python handler; for SIGTERM, the system's default too (SIGTERM's own, which kills).
    SIG_IGN (a parent's choice: a background job's SIGINT) and SIGINT's SIG_DFL stay."""
    return callable(previous) or (signum == signal.SIGTERM and previous == signal.SIG_DFL)


@contextlib.contextmanager
def stop_on_interrupt():
    """Within it, the first Ctrl-C (and in the command line, :func:`command_line`, the
    first SIGTERM) sets ``signum`` of the yielded :class:`StopRequest` and says so on
    stderr; a second one ends the process at once in the command line, else goes to
    the previous handler. Outside the main thread, or for a signal ignored or left to
    the system (see :func:`_taken`), nothing is changed."""
    stop = StopRequest()
    main = threading.current_thread() is threading.main_thread()
    signums = (signal.SIGINT, signal.SIGTERM) if _COMMAND_LINE else (signal.SIGINT,)
    previous = {s: signal.getsignal(s) for s in signums} if main else {}
    taken = [s for s, h in previous.items() if _taken(s, h)]

    def handler(signum, frame):
        name = signal_name(signum)
        if stop.requested:
            if _COMMAND_LINE or not callable(previous[signum]):
                first = signal_name(stop.signum)
                what = f"second {name}" if first == name else f"{name} after {first}"
                _say(f"jaxdem: interrupted at once ({what}); {stop.kept}\n")
                os._exit(128 + signum)
            return previous[signum](signum, frame)
        stop.signum = signum
        _say(f"jaxdem: {name}: stopping after this chunk (its checkpoint is written first); "
             f"{name} again stops at once\n")

    for s in taken:
        signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s in taken:
            signal.signal(s, previous[s])
