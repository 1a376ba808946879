"""Delta-joint rebase at a takeover (paper `eq:teleop_rebase_main`, `eq:teleop_rebase`):
q_cmd(t) = clip(q_robot(t0) + R(g_t) - R(g_t0)).

The anchor R(g_t0) is the retargeter's memoryless solve (cold start, no smoothing; the hybrid's thumb
falls back to a grid of starts where its target is out of reach, `ThumbIK.solve_cold_into`), so it is a
deterministic function of g_t0 that tremor does not swing between branches; the running retargeter is
re-seeded from the anchor, so at t0 the delta is exactly zero and the first command is the robot's pose."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from retarget import result as R
from retarget.base import Retargeter
from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import InvalidInputError, WhirlError
from retarget.glove import GloveSample
from retarget.result import RetargetResult


class RebaseNotEngagedError(WhirlError):
    """`command` was called before `takeover`."""


class DeltaRebase:
    def __init__(self, retargeter: Retargeter) -> None:
        self.retargeter = retargeter
        self._q_robot0 = np.zeros(16)
        self._anchor = np.zeros(16)
        self._last_cmd = np.zeros(16)
        self.engaged = False

    def takeover(self, q_robot: NDArray[np.float64], sample: GloveSample) -> RetargetResult:
        """Anchor at the robot's hand pose `q_robot  # (16,) [rad]` and this glove sample; -> the first command,
        the robot's pose. A sample that is not finite, or whose anchor is not, is refused (`ok` False, the rebase not
        engaged, the command the robot's pose): take over again with the next sample."""
        q_robot = np.asarray(q_robot, dtype=np.float64)
        if q_robot.shape != (16,) or not np.isfinite(q_robot).all():
            raise InvalidInputError(f"q_robot must be a finite (16,) joint vector, got shape {q_robot.shape}")
        self._q_robot0 = np.clip(q_robot, Q_MIN, Q_MAX)
        self._last_cmd = self._q_robot0.copy()
        if not (np.isfinite(sample.ergonomics).all() and np.isfinite(sample.tips).all()):
            return RetargetResult(self._last_cmd.copy(), False, R.NON_FINITE)  # not engaged: try the next sample
        anchor = self.retargeter.memoryless(sample)
        if not np.isfinite(anchor).all():  # (every later command would be NaN: q_robot0 + R(g) - anchor)
            return RetargetResult(self._last_cmd.copy(), False, R.NON_FINITE_OUTPUT)
        self._anchor = anchor
        self.retargeter.reset()
        self.retargeter.seed(self._anchor)
        self.retargeter.retarget(sample)  # consume g_t0 so the stream continues from it
        self._last_cmd = self._q_robot0.copy()
        self.engaged = True
        return RetargetResult(self._last_cmd.copy(), True)

    def command(self, sample: GloveSample, now: float | None = None) -> RetargetResult:
        if not self.engaged:
            raise RebaseNotEngagedError("call takeover(q_robot, sample) before command(sample)")
        r = self.retargeter.retarget(sample, now)
        if not r.ok:
            return RetargetResult(self._last_cmd.copy(), False, r.reason)
        q = self._q_robot0 + (r.q - self._anchor)
        np.clip(q, Q_MIN, Q_MAX, out=q)
        self._last_cmd = q
        return RetargetResult(q, True, "", r.thumb_iters, r.thumb_err_m, r.opposition_residual)

    def release(self) -> None:
        self.engaged = False
