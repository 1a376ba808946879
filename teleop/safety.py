"""Safety filters applied to every command, whoever issued it: hard workspace box, arm target lead,
joint limits and the hand's velocity limit."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError
from teleop.workspace import WorkspaceBox


@dataclass(frozen=True)
class SafetyConfig:
    #: The hard box is the task's workspace grown by this margin: leaving the task box is a task failure
    #: the operator is there to prevent; leaving the hard box is impossible.
    hard_box_margin_m: float = 0.03
    #: The arm target never leads the measured flange by more than this (no wind-up against contact).
    max_target_lead_m: float = 0.05
    #: Largest hand joint speed commanded [rad/s] (LEAP XC330 servos: ~ 10 rad/s no-load).
    hand_max_speed_rad_s: float = 8.0

    def __post_init__(self) -> None:
        for name in ("hard_box_margin_m", "max_target_lead_m", "hand_max_speed_rad_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):  # (an inf would switch the filter off)
                raise ConfigError(f"SafetyConfig.{name} must be finite and > 0, got {v}")

    def hard_box(self, task_box: WorkspaceBox) -> WorkspaceBox:
        m = self.hard_box_margin_m
        lo = (task_box.lo[0] - m, task_box.lo[1] - m, task_box.lo[2] - m)
        hi = (task_box.hi[0] + m, task_box.hi[1] + m, task_box.hi[2] + m)
        return WorkspaceBox(lo, hi)


class HandRateLimiter:
    """Joint limits, then at most `max_speed * dt` per joint per tick. `reset(q)` restarts from a pose."""

    def __init__(self, max_speed_rad_s: float, dt_s: float) -> None:
        self.max_step = max_speed_rad_s * dt_s
        self._prev = np.zeros(16)
        self._step = np.zeros(16)

    def reset(self, q_leap: NDArray[np.float64]) -> None:
        """Restart from `q_leap`; a pose with a NaN or inf keeps the previous one (a clip keeps NaN)."""
        if math.isfinite(float(q_leap.sum())):
            np.clip(q_leap, Q_MIN, Q_MAX, out=self._prev)

    def __call__(self, q_target: NDArray[np.float64]) -> NDArray[np.float64]:
        """The next command (a copy); limits the step from the previous command. A target with a NaN or inf holds
        the previous command (the limiter never takes one in: it would stay there)."""
        if not math.isfinite(float(q_target.sum())):
            return self._prev.copy()
        np.clip(q_target, Q_MIN, Q_MAX, out=self._step)
        self._step -= self._prev
        np.clip(self._step, -self.max_step, self.max_step, out=self._step)
        self._prev += self._step
        return self._prev.copy()

    @property
    def last(self) -> NDArray[np.float64]:
        return self._prev


def limit_lead(
    p_target: NDArray[np.float64], p_measured: NDArray[np.float64], max_lead_m: float
) -> tuple[NDArray[np.float64], bool]:
    d = p_target - p_measured
    n = float(np.linalg.norm(d))
    if n <= max_lead_m:
        return p_target, False
    return p_measured + d * (max_lead_m / n), True
