"""The glove stand-in in its own process, the way the real Manus bridge runs beside the loop: the
publisher then competes with the loop for CPU only, not for the interpreter lock.

`python -m teleop.glove.standin_process --seed S --fmt bridge` builds the synthetic trajectory, binds its
PUSH socket, prints `endpoint <address>` on stdout and publishes until its stdin closes.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from types import TracebackType
from typing import IO, Self

from retarget.errors import ConfigError
from teleop.errors import DeviceConnectionError, DeviceTimeoutError


class GlovePublisherProcess:
    """`GlovePublisher` of `SyntheticGlove(seed).demo(seconds)` in a child process; `endpoint` to connect to."""

    def __init__(
        self, seed: int = 0, seconds: float = 20.0, fmt: str = "bridge", address: str = "tcp://127.0.0.1:0"
    ) -> None:
        argv = ["--seed", str(seed), "--seconds", str(seconds), "--fmt", fmt, "--address", address]
        self._cmd = [sys.executable, "-m", "teleop.glove.standin_process", *argv]
        self._proc: subprocess.Popen[bytes] | None = None
        self.endpoint = ""

    def start(self, timeout_s: float = 60.0) -> Self:
        """Start the child and wait up to `timeout_s` for its endpoint line (it builds the trajectory first).
        Raises `DeviceTimeoutError` when it did not come up in time, `DeviceConnectionError` when it failed; no
        process is left running then."""
        if isinstance(timeout_s, bool) or not (
            isinstance(timeout_s, int | float) and math.isfinite(timeout_s) and timeout_s > 0
        ):
            raise ConfigError(f"timeout_s must be a finite time > 0 [s], got {timeout_s!r}")
        if self._proc is not None:
            return self
        # (its stderr to a file: a pipe nobody reads while it runs would stop a child that writes 64 kB to it)
        self._stderr = tempfile.TemporaryFile()
        proc = subprocess.Popen(self._cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr)
        assert proc.stdout is not None
        try:
            line = _read_line(proc.stdout.fileno(), time.monotonic() + timeout_s)
            if line is None:
                raise DeviceTimeoutError(
                    f"glove stand-in process did not print its endpoint within {timeout_s} s (a loaded machine: "
                    "pass a longer timeout_s)"
                )
        except BaseException:
            _end(proc, self._stderr, kill=True)
            raise
        if not line.startswith("endpoint "):
            err = _end(proc, self._stderr, kill=True)
            last = err.strip().splitlines()[-3:]  # (a traceback's last lines: where and what)
            raise DeviceConnectionError(f"glove stand-in process failed to start: {line or ' | '.join(last)}")
        self._proc, self.endpoint = proc, line.split(" ", 1)[1]
        return self

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            _end(proc, self._stderr, kill=False)

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def _read_line(fd: int, deadline: float) -> str | None:
    """The child's first stdout line (without its end; all it wrote if it ended first); None at `deadline`."""
    data = b""
    while b"\n" not in data:
        if not select.select([fd], [], [], max(deadline - time.monotonic(), 0.0))[0]:
            return None
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\n", 1)[0].decode(errors="replace").strip()


def _end(proc: subprocess.Popen[bytes], stderr: IO[bytes], *, kill: bool) -> str:
    """End the child (its stdin's EOF asks it to; `kill`: at once), reap it, close its pipes and its stderr file;
    -> what it wrote to stderr."""
    if kill:
        proc.kill()
    try:
        proc.communicate(timeout=5.0)  # (closes stdin first: the child's signal to stop)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=5.0)
    stderr.seek(0)
    err = stderr.read().decode(errors="replace")
    stderr.close()
    return err


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="publish a synthetic glove stream like the Manus bridge")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--fmt", default="bridge")
    p.add_argument("--address", default="tcp://127.0.0.1:0")
    a = p.parse_args(argv)
    from retarget.synthetic_glove import SyntheticGlove
    from teleop.glove.standin import GlovePublisher

    pub = GlovePublisher(SyntheticGlove(seed=a.seed).demo(a.seconds), address=a.address, fmt=a.fmt, loop=True)
    print(f"endpoint {pub.endpoint}", flush=True)
    pub.start()
    try:
        sys.stdin.read()  # returns when the parent closes our stdin (or dies)
    finally:
        pub.stop()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
