"""Ctrl-C during a run: SIGINT only sets a flag, which the run checks before every jitted call.

Python's default handler raises ``KeyboardInterrupt`` at whatever bytecode the main thread runs
next. In a JAX process that is often code where the exception is dropped: JAX's
``gc.callbacks`` hook (``_xla_gc_callback``; printed as "Exception ignored" and lost) or a bare
``except:`` in its tracing code, so the run went on to the end and exited 0 (measured: 9 of 140
interrupts at random times were lost). A flag cannot be lost that way, and :class:`Interrupted`
is then raised from ordinary code, between two jitted calls (at most about 0.1 s apart for a
256-case chunk), after every finished chunk has been handed over. A second Ctrl-C raises at
once. SIGINT that was ignored when the run started (a background job) stays ignored.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["Interrupted", "deferred_sigint", "request", "requested", "check"]

_EVENT = threading.Event()
_DEPTH = [0]


class Interrupted(KeyboardInterrupt):
    """Raised by a run stopped with Ctrl-C (or :func:`request`); chunks finished before it have
    been handed to ``on_chunk``."""


def request() -> None:
    """Ask the running tuning call to stop at its next check (what Ctrl-C does)."""
    _EVENT.set()


def requested() -> bool:
    """Whether a stop has been asked for in the current run."""
    return _EVENT.is_set()


def check() -> None:
    """Raise :class:`Interrupted` if a stop has been asked for."""
    if _EVENT.is_set():
        raise Interrupted("interrupted")


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """Within the block (the outermost one, on the main thread), SIGINT calls :func:`request`;
    a second SIGINT raises ``KeyboardInterrupt`` at once. The flag is cleared on entry and on
    exit, so a stop asked of one run never reaches a later call."""
    outermost = _DEPTH[0] == 0
    _DEPTH[0] += 1
    installed = False
    previous = None
    try:
        if outermost:
            _EVENT.clear()
            if threading.current_thread() is threading.main_thread():
                previous = signal.getsignal(signal.SIGINT)
                if previous is not signal.SIG_IGN:

                    def handler(signum, frame):
                        if _EVENT.is_set():
                            raise KeyboardInterrupt
                        _EVENT.set()

                    signal.signal(signal.SIGINT, handler)
                    installed = True
        yield
    finally:
        _DEPTH[0] -= 1
        if outermost:
            _EVENT.clear()
        if installed:
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
