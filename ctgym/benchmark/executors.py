"""Where episodes run: this process, local worker processes, or Ray tasks.

Every executor takes a list of ``EpisodeTask`` and yields ``(task, record, volume)`` as
episodes finish, in any order; the driver writes the results, so a Ray worker on another
machine needs no shared file system.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
from collections.abc import Generator, Sequence

import numpy as np

from ctgym.benchmark.episode import EpisodeTask, run_task
from ctgym.errors import ConfigError

__all__ = ["EXECUTORS", "RAY_CONNECT_TIMEOUT_S", "check_ray_address", "execute", "init_ray", "ray_available"]

EXECUTORS = ("local", "ray")

RAY_INSTALL = 'pip install -e ".[ray]"  (or: pip install "ray>=2.9")'


RAY_CONNECT_TIMEOUT_S = 5.0
"""How long ``check_ray_address`` waits for a cluster's head to accept a connection, s."""


def check_ray_address(address: str | None) -> None:
    """Refuse a Ray address whose head does not accept a TCP connection within
    ``RAY_CONNECT_TIMEOUT_S`` (``ray.init`` would wait minutes on it, printing retries).

    ``HOST:PORT`` (the GCS of ``ray start --head``, port 6379 by default) and
    ``ray://HOST:PORT`` (Ray Client, 10001) are checked; ``None`` (a local instance), ``auto`` and
    ``local`` are left to Ray. Raises ``ConfigError`` naming the address, what failed and the forms
    allowed.
    """
    if address is None or address in ("auto", "local"):
        return
    forms = "HOST:PORT of a running head (ray start --head; 6379 by default), ray://HOST:PORT (Ray Client), or auto"
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--ray-address {address!r} is not an address; allowed: {forms}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        if isinstance(exc, TimeoutError):
            reason = f"no answer within {RAY_CONNECT_TIMEOUT_S:g} s"
        else:
            reason = exc.strerror or type(exc).__name__
        message = f"--ray-address {address!r}: no Ray head answers there ({reason}); allowed: {forms}"
        raise ConfigError(message) from None


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _local(tasks: Sequence[EpisodeTask], workers: int) -> Generator[tuple[EpisodeTask, dict, np.ndarray], None, None]:
    if workers == 1:
        for task in tasks:
            yield (task, *run_task(task))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from ctgym.process import exit_with_parent

    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context("spawn"), initializer=exit_with_parent, initargs=(os.getpid(),)
    )
    pending = {pool.submit(run_task, task): task for task in tasks}
    try:
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                task = pending.pop(future)
                yield (task, *future.result())
    finally:  # interrupted or failed: queued episodes are dropped, running ones stopped
        if pending:
            _stop_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)


def _stop_workers(pool) -> None:
    """Terminate a process pool's workers (their episodes are lost) and wait for them to exit."""
    # the pool's own processes: ProcessPoolExecutor has no public way to stop running work
    # before Python 3.14 (terminate_workers)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
            p.join()


def _ray(
    tasks: Sequence[EpisodeTask], workers: int, address: str | None
) -> Generator[tuple[EpisodeTask, dict, np.ndarray], None, None]:
    import ray

    started = init_ray(address, workers)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        refs = {remote.remote(task.as_dict()): task for task in tasks}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                task = refs.pop(ref)
                record, volume = ray.get(ref)
                yield task, record, volume
    finally:
        for ref in refs:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def init_ray(address: str | None, cpus: int | None = None) -> bool:
    """Connect to the Ray cluster at ``address``, or start a local instance with ``cpus`` CPUs
    (None: the CPUs this process may use) where ``address`` is None, unless Ray is already
    initialised; True where this call did it (the caller then shuts it down). SIGTERM keeps the
    handler it had."""
    import ray

    if ray.is_initialized():
        return False
    check_ray_address(address)
    sigterm = signal.getsignal(signal.SIGTERM)
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=cpus or _cpus(), include_dashboard=False, log_to_driver=False)
    _restore_sigterm(sigterm)
    return True


def _restore_sigterm(handler) -> None:
    """Put back the SIGTERM handler ``ray.init`` replaced with its own (``sys.exit(15)``, or an abort
    in its C++ core), so that SIGTERM stops a Ray command as it stops a local one."""
    if handler is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def execute(
    tasks: Sequence[EpisodeTask], *, executor: str = "local", workers: int | None = None, address: str | None = None
) -> Generator[tuple[EpisodeTask, dict, np.ndarray], None, None]:
    """Run ``tasks``; yield ``(task, record, volume)`` as each finishes.

    Returns a generator: closing it before the end (an interruption, an error) stops the
    episodes still running (local workers terminated, Ray tasks cancelled). Local workers also
    end on their own when this process dies (``ctgym.process.exit_with_parent``).

    Args:
        executor: ``"local"`` (worker processes; one worker runs in this process) or ``"ray"``.
        workers: parallel episodes (local processes, or the CPUs of a local Ray instance);
            ``None``: the CPUs this process may use, at most one per task.
        address: an existing Ray cluster's address (``ray.init(address=...)``); ``None``
            starts a local instance with ``workers`` CPUs.
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"unknown executor {executor!r}; allowed: {', '.join(EXECUTORS)}")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    if executor == "ray" and not ray_available():
        raise ConfigError(f"--executor ray needs Ray, which is not installed; install it with {RAY_INSTALL}")
    if not tasks:
        return (item for item in ())
    workers = int(workers) if workers is not None else max(1, min(len(tasks), _cpus()))
    if executor == "ray":
        return _ray(tasks, workers, address)
    return _local(tasks, min(workers, len(tasks)))
