"""Ctrl-C during a run: a request to stop, honoured between chunks.

Python's own SIGINT handler raises KeyboardInterrupt at whatever bytecode the main
thread runs next. Inside a finalizer (``__del__``, a weakref callback, a garbage
collector callback: JAX and h5py run many) that exception is printed as "Exception
ignored" and dropped, and the run carried on to its end. Here the first SIGINT only
records the request (nothing is raised, so nothing can be dropped); the runner looks
at it after each chunk, once the chunk's frames and checkpoint are written, stops,
closes the file and raises :class:`Interrupted`. A second SIGINT, for a chunk or a
compilation that takes too long, stops at once: in the command line
(:func:`exit_at_once`) the process prints what its file keeps and exits with status
130 on the spot (a KeyboardInterrupt could land in a finalizer and be dropped too);
called from Python, it goes to the handler that was there before (Python's:
KeyboardInterrupt). The file then keeps its last checkpoint, as after ``kill -9``.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading


class Interrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C between two chunks: its file holds every frame up to
    the checkpoint of the last chunk (``frames_kept``) and can be resumed."""

    def __init__(self, message, *, frames_kept=None):
        super().__init__(message)
        self.frames_kept = frames_kept


class StopRequest:
    """Whether a stop was asked for (``requested``), set by the first SIGINT, and what
    the run's file keeps should it stop at once (``kept``, kept current by the runner)."""

    requested = False
    kept = "no checkpoint was written yet: start the run again (--overwrite)"


_EXIT_AT_ONCE = [False]


@contextlib.contextmanager
def exit_at_once():
    """Within it, a second SIGINT ends the process at once (status 130), after one line
    on stderr saying what the file keeps: the command line's choice, where nothing is
    left to clean up that a later ``--resume`` needs."""
    before, _EXIT_AT_ONCE[0] = _EXIT_AT_ONCE[0], True
    try:
        yield
    finally:
        _EXIT_AT_ONCE[0] = before


NOTICE = b"jaxdem: Ctrl-C: stopping after this chunk (its checkpoint is written first); Ctrl-C again stops at once\n"


@contextlib.contextmanager
def stop_on_interrupt():
    """Within it, the first SIGINT sets ``requested`` of the yielded
    :class:`StopRequest` (and says so on stderr); a second one goes to the previous
    handler. Outside the main thread, or where SIGINT is ignored or left to the
    system (SIG_IGN, SIG_DFL: a parent's choice), nothing is changed."""
    stop = StopRequest()
    previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    if not callable(previous):
        yield stop
        return

    def handler(signum, frame):
        if stop.requested:
            if _EXIT_AT_ONCE[0]:
                with contextlib.suppress(OSError):
                    os.write(2, f"jaxdem: interrupted at once (second Ctrl-C); {stop.kept}\n".encode())
                os._exit(130)
            return previous(signum, frame)
        stop.requested = True
        with contextlib.suppress(OSError):   # os.write: no buffered stream to re-enter
            os.write(2, NOTICE)

    signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
