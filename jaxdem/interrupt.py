"""Ctrl-C during a run: a request to stop, honoured between chunks.

Python's own SIGINT handler raises KeyboardInterrupt at whatever bytecode the main
thread runs next. Inside a finalizer (``__del__``, a weakref callback, a garbage
collector callback: JAX and h5py run many) that exception is printed as "Exception
ignored" and dropped, and the run carried on to its end. Here the first SIGINT only
records the request (nothing is raised, so nothing can be dropped); the runner looks
at it after each chunk, once the chunk's frames and checkpoint are written, stops,
closes the file and raises :class:`Interrupted`. A second SIGINT calls the handler
that was there before (Python's: KeyboardInterrupt at once), for a chunk or a
compilation that takes too long; the file then keeps its last checkpoint.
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
    """Whether a stop was asked for (``requested``), set by the first SIGINT."""

    requested = False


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
            return previous(signum, frame)
        stop.requested = True
        with contextlib.suppress(OSError):   # os.write: no buffered stream to re-enter
            os.write(2, NOTICE)

    signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
