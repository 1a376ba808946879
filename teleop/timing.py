"""Loop timing statistics: period error, overruns, tick work and glove-sample-to-command latency."""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError


class _Series:
    """A loop timing series in fixed memory, allocated at construction (nothing per append).

    - The latest `recent` samples, exactly, in a ring (`last`, `since`: the UI's and the benches' windows).
    - Every sample's count in a log-spaced histogram: `percentile` over the whole run is exact (the ring's
      samples, `np.percentile`) while the run has no more than `recent` samples, and after that the value at that
      rank to within `REL_PRECISION` (0.5 %: the centre of a bin 1 % wide, from `LO` 0.1 us to `HI` 100 s; below
      `LO`, e.g. a simulated clock's 0, the smallest sample; above `HI` the largest). `max` is always exact.

    Sessions of hours kept every sample before (27 MB per series in 8 h at 120 Hz, growing by doubling copies).
    """

    LO, HI = 1e-7, 100.0  # [s] the histogram's range
    RATIO = 1.01  # one bin's upper / lower edge
    REL_PRECISION = RATIO**0.5 - 1  # of a percentile once the run outgrew the ring

    def __init__(self, recent: int = 65536) -> None:
        if recent < 1:
            raise ConfigError(f"a timing series keeps at least 1 recent sample, got {recent}")
        self._ring = np.empty(recent)
        self._inv_log_ratio = 1.0 / math.log(self.RATIO)
        self._bins = math.ceil(math.log(self.HI / self.LO) * self._inv_log_ratio)
        self._hist = np.zeros(self._bins + 2, dtype=np.int64)  # [0]: below LO, [-1]: at or above HI
        self.n = 0
        self.max = -math.inf
        self.min = math.inf

    def append(self, x: float) -> None:
        self._ring[self.n % len(self._ring)] = x
        self.n += 1
        if x > self.max:
            self.max = x
        if x < self.min:
            self.min = x
        if x >= self.HI or x != x:  # (a NaN: with the largest)
            i = self._bins + 1
        elif x < self.LO:
            i = 0
        else:
            i = min(int(math.log(x / self.LO) * self._inv_log_ratio), self._bins - 1) + 1
        self._hist[i] += 1

    @property
    def capacity(self) -> int:
        """How many of the latest samples are kept exactly."""
        return len(self._ring)

    def last(self, k: int) -> NDArray[np.float64]:
        """The latest min(k, kept) samples, oldest first (a copy)."""
        return self.since(max(0, self.n - k))

    def since(self, start: int) -> NDArray[np.float64]:
        """The samples from the `start`-th (0-based) on, oldest first (a copy); those no longer kept -> ConfigError."""
        cap = len(self._ring)
        if start < self.n - cap:
            raise ConfigError(
                f"sample {start} is no longer kept: a timing series keeps its latest {cap} (from {self.n - cap} on)"
            )
        idx = np.arange(max(start, 0), self.n) % cap
        return self._ring[idx]

    def percentile(self, q: float) -> float:
        """The q-th percentile of every sample of the run (see the class docstring for its precision); NaN if none."""
        if self.n == 0:
            return float("nan")
        if self.n <= len(self._ring):
            return float(np.percentile(self._ring[: self.n], q))
        rank = min(int(q / 100.0 * (self.n - 1)), self.n - 1)  # (0-based, of the sorted samples)
        i = int(np.searchsorted(np.cumsum(self._hist), rank, side="right"))
        if i == 0:
            return self.min
        if i == self._bins + 1:
            return self.max
        centre = self.LO * self.RATIO ** (i - 0.5)
        return min(max(centre, self.min), self.max)


def renice_this_thread(increment: int) -> None:
    """Lower the calling thread's CPU priority by `increment` nice levels, up to 19 (Linux threads have their own
    nice value; threads it creates later, such as Mesa llvmpipe's rasterizers, inherit it). Raising a niceness
    needs no privilege; where the OS has no per-thread niceness or refuses, nothing changes."""
    if not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except OSError:
        pass


def percentile(x: NDArray[np.float64], q: float) -> float:
    """The q-th percentile of `x`; NaN where it is empty."""
    return float(np.percentile(x, q)) if len(x) else float("nan")


class TimingStats:
    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.period_err = _Series()  # |tick start - deadline| [s]
        self.work = _Series()  # tick start -> end of the tick's work [s]
        self.glove_to_cmd = _Series()  # glove sample receipt -> hand command sent [s]
        self.overruns = 0  # ticks whose work ran past the next deadline
        self.skipped = 0  # deadlines skipped after an overrun
        self.skipped_control = 0  # 20 Hz deadlines lost: skipped and not served late (see teleop/loop.py)

    def summary(self) -> dict[str, Any]:
        e, w, g = self.period_err, self.work, self.glove_to_cmd
        return {
            "ticks": e.n,
            "rate_hz": 1.0 / self.period_s,
            "period_error_ms_p50": e.percentile(50) * 1e3,
            "period_error_ms_p99": e.percentile(99) * 1e3,
            "period_error_ms_max": e.max * 1e3 if e.n else float("nan"),
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped,
            "skipped_control_deadlines": self.skipped_control,
            "tick_work_ms_p50": w.percentile(50) * 1e3,
            "tick_work_ms_p99": w.percentile(99) * 1e3,
            "glove_to_command_ms_p50": g.percentile(50) * 1e3,
            "glove_to_command_ms_p99": g.percentile(99) * 1e3,
            "glove_samples_commanded": g.n,
        }


def wait_until(deadline: float, spin_s: float) -> None:
    """Sleep until `spin_s` before `deadline` (`time.monotonic()`), then spin (sleep wakes ~0.1 ms late)."""
    remaining = deadline - time.monotonic()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while time.monotonic() < deadline:
        pass


def bare_pacing(duration_s: float, rate_hz: float = 120.0, spin_s: float = 0.0004) -> dict[str, Any]:
    """The machine's own jitter: the loop's pacing with no work at all, for side-by-side figures."""
    period = 1.0 / rate_hz
    n = int(duration_s * rate_hz)
    err = np.empty(n)
    t0 = time.monotonic()
    for k in range(n):
        deadline = t0 + k * period
        wait_until(deadline, spin_s)
        err[k] = time.monotonic() - deadline
    e = err * 1e3
    return {
        "ticks": n,
        "period_error_ms_p50": percentile(e, 50),
        "period_error_ms_p99": percentile(e, 99),
        "period_error_ms_max": float(e.max()),
        "late_over_2ms": int((e > 2.0).sum()),
    }


@dataclass(frozen=True)
class LoopReport:
    timing: dict[str, Any]
    takeovers: int
    transitions: int
    human_transitions: int
    counters: dict[str, int]
    glove_dropped: dict[str, int]
    stopped_by: str  # duration | interrupt | estop | error: ...
    realtime: str = "off"  # scheduler of the loop thread
    outcomes: dict[str, int] = field(default_factory=dict)  # episodes by outcome
    recording: str | None = None  # the session file, when recorded
    unrecorded: str = ""  # why a recording asked for left no session file
    cameras: dict[str, dict[str, int]] = field(default_factory=dict)  # per stream: frames read, dropped, recoveries
    learner: dict[str, float] = field(default_factory=dict)  # an online learner's figures at its last update

    def format(self) -> str:
        t = self.timing
        lines = [
            f"ticks {t['ticks']} at {t['rate_hz']:.0f} Hz, stopped by {self.stopped_by}; scheduler {self.realtime}",
            f"period error p50 {t['period_error_ms_p50']:.3f} ms, p99 {t['period_error_ms_p99']:.3f} ms, "
            f"max {t['period_error_ms_max']:.3f} ms; overruns {t['overruns']}, deadlines skipped "
            f"{t['skipped_deadlines']}, 20 Hz steps lost {t['skipped_control_deadlines']}",
            f"tick work p50 {t['tick_work_ms_p50']:.3f} ms, p99 {t['tick_work_ms_p99']:.3f} ms",
            (
                f"glove-to-command latency p50 {t['glove_to_command_ms_p50']:.3f} ms, "
                f"p99 {t['glove_to_command_ms_p99']:.3f} ms ({t['glove_samples_commanded']} samples)"
                if t["glove_samples_commanded"]
                else "glove: no sample arrived (the hand held its pose; is the glove's publisher running?)"
            ),
            f"takeovers {self.takeovers}; transitions {self.transitions} ({self.human_transitions} human)",
        ]
        if self.counters:
            lines.append("counters: " + ", ".join(f"{k} {v}" for k, v in sorted(self.counters.items())))
        if self.outcomes:
            lines.append("episodes: " + ", ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items())))
        if self.learner:
            shown = [k for k in ("critic", "actor", "wm", "wm_intv", "alpha", "updates_per_s") if k in self.learner]
            lines.append("learner at its last update: " + ", ".join(f"{k} {self.learner[k]:.4g}" for k in shown))
        for name, counts in sorted(self.cameras.items()):
            lines.append(f"camera {name}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        if self.recording:
            lines.append(f"recorded {self.recording}")
        if self.unrecorded:
            lines.append(f"recorded nothing: {self.unrecorded}")
        if self.glove_dropped:
            lines.append("glove dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(self.glove_dropped.items())))
        return "\n".join(lines)
