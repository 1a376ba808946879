"""The process pool of the experiment commands (ladder, placebo, prior-spread, residual-parts, squeeze).

Workers are spawned (a fresh interpreter: no forked torch or MuJoCo state), run one torch thread each, and on
Linux end with the process that started them (`PR_SET_PDEATHSIG`): a ladder killed with SIGTERM or SIGKILL
leaves no worker behind to go on training on the cores, writing cells into a folder whose run has ended.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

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


def worker_pool(jobs: int) -> ProcessPoolExecutor:
    """`jobs` spawned workers set up by `init_worker`."""
    return ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=init_worker)
