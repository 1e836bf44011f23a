"""Ctrl-C at a safe point: a KeyboardInterrupt raised once a block that must not be cut is
done, not inside it. Imports nothing heavy: the command line uses it before torch is loaded."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["interrupt_after"]


@contextmanager
def interrupt_after() -> Iterator[None]:
    """A Ctrl-C (SIGINT) during the block is raised as KeyboardInterrupt when it ends.

    For blocks that a KeyboardInterrupt would leave half done: torch's import (an import guard
    may swallow it, so the run goes on, or modules are left half made, which can kill the
    interpreter at exit), or the start of a reader process (the forkserver forks it later
    all the same, and it dies with a traceback on the pool its owner has shut down).
    Outside the main thread, where Python never handles signals, it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    handler = signal.signal(signal.SIGINT, lambda number, frame: came.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)
    if came:
        raise KeyboardInterrupt
