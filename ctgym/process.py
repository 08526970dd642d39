"""Process lifetime: SIGTERM ends a command as Ctrl-C does, and worker processes end with their parent.

``sigterm_as_exit`` turns SIGTERM into ``SystemExit(143)`` in the main thread, so ``finally``
blocks run (temporary files removed, worker processes stopped). ``stop_on_signal`` instead
records the first SIGTERM or SIGINT, for a long loop to end at its next safe point (training
saves a checkpoint there). ``exit_with_parent`` is a worker pool's initializer: the worker ends
as soon as the process that started it is gone, however it went (SIGKILL and crashes included),
instead of waiting on a pipe forever.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

__all__ = [
    "PARENT_POLL_S",
    "StopRequest",
    "exit_with_parent",
    "ignore_stop_signals",
    "sigterm_as_exit",
    "stop_on_signal",
]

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


class StopRequest:
    """What ``stop_on_signal`` recorded: ``signum`` is the first SIGTERM or SIGINT received, or None."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def exit_status(self) -> int:
        """The shell's status for the signal (143 for SIGTERM, 130 for SIGINT)."""
        if self.signum is None:
            raise ValueError("no stop was requested")
        return 128 + self.signum


@contextmanager
def stop_on_signal():
    """Inside the block the first SIGTERM or SIGINT is recorded, not raised (main thread only).

    Yields a ``StopRequest`` for the loop to poll. A second signal ends at once, as without the
    block: SIGINT raises ``KeyboardInterrupt``, SIGTERM ``SystemExit(143)``. Outside the main
    thread (where Python delivers no signal) the request stays empty.
    """
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.signum is None:
            stop.signum = signum
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        else:
            raise SystemExit(128 + signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def ignore_stop_signals() -> None:
    """Ignore SIGTERM and SIGINT in this (worker) process: its parent, which ``stop_on_signal``
    lets finish its step, stops it; a Ctrl-C sent to the whole process group does not."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
