"""The experiment commands' worker pool: its workers end with the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from tools.worker_pool import die_with_parent, worker_pool

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat.split(")")[-1].split()[0] != "Z"  # (a zombie has ended; its parent's reaper is gone)


def test_a_worker_ends_when_its_ladder_is_killed(tmp_path: Path) -> None:
    pid_file = tmp_path / "worker.pid"
    parent = textwrap.dedent(
        f"""
        import os, time
        from pathlib import Path
        from tools.worker_pool import worker_pool

        def work():
            Path({str(pid_file)!r}).write_text(str(os.getpid()))
            time.sleep(120)

        if __name__ == "__main__":
            with worker_pool(1) as pool:
                pool.submit(work).result()
        """
    )
    script = tmp_path / "ladder.py"
    script.write_text(parent)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, str(script)], env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not pid_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        assert _alive(worker)
        proc.send_signal(signal.SIGKILL)  # no handler runs: only the kernel can end the worker now
        proc.wait(10)
        deadline = time.monotonic() + 10
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker)
    finally:
        proc.kill()


def test_outside_a_pool_it_does_nothing() -> None:
    assert die_with_parent() is False  # (the test process is nobody's pool worker)


def test_an_interrupted_pool_drops_its_queue_and_ends_its_workers() -> None:
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt), worker_pool(1) as pool:
        worker = pool.submit(os.getpid).result()
        jobs = [pool.submit(time.sleep, 60) for _ in range(5)]
        time.sleep(0.5)  # (the first has started)
        raise KeyboardInterrupt  # Ctrl-C in the ladder's wait for its cells
    assert time.monotonic() - t0 < 30  # without the stop: the five sleeps first, 300 s
    assert not _alive(worker)
    for job in jobs:  # none ran to its end: cancelled in the queue, or its worker ended under it
        assert job.cancelled() or isinstance(job.exception(timeout=10), BrokenProcessPool)
    # One runs and the executor's call queue holds at most two more (max_workers + 1): those three may
    # end BrokenProcessPool, whichever the feeder thread had moved; the rest were still ours to cancel.
    assert all(job.cancelled() for job in jobs[3:])


def test_a_pool_left_normally_waits_for_its_jobs() -> None:
    with worker_pool(2) as pool:
        jobs = [pool.submit(pow, 2, k) for k in range(6)]
    assert [j.result(timeout=0) for j in jobs] == [1, 2, 4, 8, 16, 32]
