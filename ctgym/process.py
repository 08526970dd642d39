"""Process lifetime: SIGTERM ends a command as Ctrl-C does, and worker processes end with their parent.

``sigterm_as_exit`` turns SIGTERM into ``SystemExit(143)`` in the main thread, so ``finally``
blocks run (temporary files removed, worker processes stopped). ``exit_with_parent`` is a
worker pool's initializer: the worker ends as soon as the process that started it is gone,
however it went (SIGKILL and crashes included), instead of waiting on a pipe forever.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

__all__ = ["PARENT_POLL_S", "exit_with_parent", "sigterm_as_exit"]

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive, s (where the OS does not signal it at once)."""

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


@contextmanager
def sigterm_as_exit():
    """SIGTERM raises ``SystemExit(143)`` inside the block, so cleanup handlers run (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def exit_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid`` (the process that started it) ends.

    On Linux the kernel sends SIGKILL at the parent's death (``PR_SET_PDEATHSIG``); everywhere a
    daemon thread also checks every ``PARENT_POLL_S`` whether this process has been handed to
    another parent, and exits if so.
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl in this C library: the thread below still watches
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="ctgym-watch-parent", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)  # no cleanup: the parent that would read our results is gone
