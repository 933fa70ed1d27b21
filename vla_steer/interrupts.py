"""A Ctrl-C that long work cannot lose.

Python raises KeyboardInterrupt at the next bytecode after SIGINT arrives. When that bytecode is
inside a ``__del__``, a weakref or GC callback, or a callback from native code (MuJoCo rendering,
HDF5), the exception is printed as "Exception ignored in ..." or cleared, and the work goes on: a
``vla-steer collect`` interrupted that way once ran all its 200 episodes and exited 0. While
:func:`latched_interrupts` is open, SIGINT still raises at once as usual and is also remembered;
the long loops call :func:`raise_if_interrupted` between units of work (an episode, a file) and
stop there if the first KeyboardInterrupt was lost.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

_pending = threading.Event()  # set only by the handler, which is installed only while latched


def _on_sigint(signum: int, frame: Any) -> None:
    _pending.set()
    raise KeyboardInterrupt


@contextmanager
def latched_interrupts() -> Iterator[None]:
    """While open, SIGINT raises KeyboardInterrupt and is remembered for :func:`raise_if_interrupted`.

    Only the main thread can install a signal handler; elsewhere, or where SIGINT is ignored (a
    background job of a non-interactive shell), this changes nothing.
    """
    installable = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT) if installable else None
    if not installable or previous is signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, _on_sigint)
    _pending.clear()
    try:
        yield
    finally:
        _pending.clear()
        signal.signal(signal.SIGINT, previous)


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if a SIGINT arrived while :func:`latched_interrupts` was open (again,
    if the first was swallowed; a caught-and-handled one is raised again too: call this only where
    stopping is what a Ctrl-C should do)."""
    if _pending.is_set():
        raise KeyboardInterrupt
