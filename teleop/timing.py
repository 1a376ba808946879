"""Loop timing statistics: period error, overruns, tick work and glove-sample-to-command latency."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


class _Series:
    """A growable float buffer (amortised, no per-append allocation)."""

    def __init__(self, capacity: int = 8192) -> None:
        self._a = np.empty(capacity)
        self.n = 0

    def append(self, x: float) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty(len(self._a))])
        self._a[self.n] = x
        self.n += 1

    @property
    def values(self) -> NDArray[np.float64]:
        return self._a[: self.n]


def _pct(x: NDArray[np.float64], q: float) -> float:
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
        e, w, g = (s.values * 1e3 for s in (self.period_err, self.work, self.glove_to_cmd))
        return {
            "ticks": self.period_err.n,
            "rate_hz": 1.0 / self.period_s,
            "period_error_ms_p50": _pct(e, 50),
            "period_error_ms_p99": _pct(e, 99),
            "period_error_ms_max": float(e.max()) if len(e) else float("nan"),
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped,
            "skipped_control_deadlines": self.skipped_control,
            "tick_work_ms_p50": _pct(w, 50),
            "tick_work_ms_p99": _pct(w, 99),
            "glove_to_command_ms_p50": _pct(g, 50),
            "glove_to_command_ms_p99": _pct(g, 99),
            "glove_samples_commanded": self.glove_to_cmd.n,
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
        "period_error_ms_p50": _pct(e, 50),
        "period_error_ms_p99": _pct(e, 99),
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
