"""The retargeter interface: glove sample in, 16 LEAP joint commands out, never raising in the loop."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import result as R
from retarget.convention import ERGO_INDEX_OF_JOINT, Q_MAX, Q_MIN
from retarget.errors import ConfigError
from retarget.glove import GloveSample
from retarget.leap_model import LeapHandModel
from retarget.result import RetargetResult


class Retargeter(ABC):
    """Subclasses implement `_compute`; the guard here handles bad, stale and reordered input.

    `stale_after_s`: a sample older than this relative to `now` (when given) is stale.
    """

    name: str = "base"

    def __init__(
        self, calibration: Calibration | None = None, hand: LeapHandModel | None = None, stale_after_s: float = 0.05
    ) -> None:
        if not stale_after_s > 0:
            raise ConfigError(f"stale_after_s must be > 0, got {stale_after_s}")
        self.calibration = calibration or Calibration.nominal()
        self.hand = hand or LeapHandModel()
        self.stale_after_s = stale_after_s
        cal = self.calibration
        self._gain = cal.gain_rad_per_deg.copy()
        self._offset = cal.offset_rad.copy()
        self._ergo_index = ERGO_INDEX_OF_JOINT
        self._last_q = np.zeros(16)
        self._last_t = -math.inf
        self._last: RetargetResult | None = None
        self.dropped = 0  # samples refused (non-finite, stale, out of order, internal error)

    def affine(self, ergonomics: NDArray[np.float64], out: NDArray[np.float64]) -> NDArray[np.float64]:
        """All 16 joints through the per-joint affine map, clipped (paper `eq:finger_mapping`)."""
        np.take(ergonomics, self._ergo_index, out=out)
        out *= self._gain
        out += self._offset
        np.clip(out, Q_MIN, Q_MAX, out=out)
        return out

    def retarget(self, sample: GloveSample, now: float | None = None) -> RetargetResult:
        if sample.t < self._last_t:
            return self._refuse(R.OUT_OF_ORDER)
        if now is not None and now - sample.t > self.stale_after_s:
            return self._refuse(R.STALE)
        if sample.t == self._last_t and self._last is not None:
            return self._last
        if not (math.isfinite(float(sample.ergonomics.sum())) and math.isfinite(float(sample.tips.sum()))):
            return self._refuse(R.NON_FINITE)
        try:
            res = self._compute(sample)
        except Exception as exc:  # the loop must keep its last safe command whatever happens
            return self._refuse(f"{R.INTERNAL}: {type(exc).__name__}: {exc}")
        if not math.isfinite(float(res.q.sum())):  # a solver's NaN must reach neither the hand nor the warm start
            self.seed(self._last_q)
            return self._refuse(R.NON_FINITE_OUTPUT)
        self._last_t = sample.t
        self._last_q = res.q
        self._last = res
        return res

    def _refuse(self, reason: str) -> RetargetResult:
        self.dropped += 1
        return RetargetResult(self._last_q, False, reason)

    def reset(self) -> None:
        """Forget the stream (time order, warm starts)."""
        self._last_t = -math.inf
        self._last = None

    @abstractmethod
    def _compute(self, sample: GloveSample) -> RetargetResult: ...

    def memoryless(self, sample: GloveSample) -> NDArray[np.float64]:
        """R(g) as a deterministic function of this one sample (no warm start, no smoothing);
        the rebase anchor. Raises on bad input: call it only with a validated sample."""
        q = np.zeros(16)
        return self.affine(sample.ergonomics, q)

    def warm_up(self) -> None:
        """Run every code path once (JIT compilation, caches) on a synthetic sample, then forget it.
        Call before a real-time loop starts: the first call in a process takes ~0.3 s with numba's cache,
        and 8 s or more on a fresh install, which compiles the kernels (`retarget/kernels.py`)."""
        from retarget.synthetic_glove import SyntheticGlove

        s = SyntheticGlove(seed=0).hold("half", seconds=0.05).sample(0)
        self.memoryless(s)
        self.retarget(s)
        self.reset()
        self.dropped = 0

    def seed(self, q_leap: NDArray[np.float64]) -> None:  # noqa: B027 - optional hook
        """Restart any warm start from this pose (called at a takeover)."""
