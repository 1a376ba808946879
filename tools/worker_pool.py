"""The process pool of the experiment commands (ladder, placebo, prior-spread, residual-parts, squeeze).

Workers are spawned (a fresh interpreter: no forked torch or MuJoCo state), run one torch thread each, and on
Linux end with the process that started them (`PR_SET_PDEATHSIG`): a ladder killed with SIGTERM or SIGKILL
leaves no worker behind to go on training on the cores, writing cells into a folder whose run has ended.
A pool left by an exception (Ctrl-C, `Terminated`, an error its caller lets through) drops the jobs not yet
started and stops its workers at once; `ProcessPoolExecutor`'s own exit would first run every queued job to its
end (hours of cells). (The ladder catches a failed cell's error itself, so the other cells still run.)
`sigterm_raises()` turns SIGTERM into `Terminated`, so a killed command cleans up and logs like an interrupted one.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from types import FrameType

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> bool:
    """Ask the kernel to send this process SIGTERM when its parent ends; exit now if it already has.
    -> whether the request was made (Linux with glibc); a no-op elsewhere."""
    parent = multiprocessing.parent_process()
    if not sys.platform.startswith("linux") or parent is None:
        return False
    try:
        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    if prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() != parent.pid:  # (the parent ended before the request: nobody is waiting for this worker)
        os._exit(1)
    return True


def init_worker() -> None:
    """A worker's set-up: one torch intra-op thread (the cores are the pool's), and `die_with_parent`."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    die_with_parent()


@contextlib.contextmanager
def worker_pool(jobs: int) -> Iterator[ProcessPoolExecutor]:
    """`jobs` spawned workers set up by `init_worker`; on leaving the block normally, waits for every job. On an
    exception, cancels the queued jobs and ends the workers (their running jobs are lost; results are written
    atomically, so a resume redoes them), then re-raises."""
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=init_worker)
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def stop_pool(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """Cancel the pool's queued jobs and end its workers: SIGTERM, then SIGKILL after `grace_s`."""
    workers = list((getattr(pool, "_processes", None) or {}).values())  # (no public handle before Python 3.14)
    pool.shutdown(wait=False, cancel_futures=True)
    for w in workers:
        if w.is_alive():
            w.terminate()
    for w in workers:
        w.join(grace_s)
        if w.is_alive():
            w.kill()
            w.join(grace_s)


class Terminated(BaseException):
    """The process was sent SIGTERM (raised by `sigterm_raises`; like KeyboardInterrupt, not an `Exception`)."""


@contextlib.contextmanager
def sigterm_raises(error: type[BaseException] = Terminated) -> Iterator[None]:
    """Within the block SIGTERM raises `error` (default `Terminated`) in the main thread (a no-op elsewhere);
    restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        raise error(f"signal {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)  # (None: set outside Python)
