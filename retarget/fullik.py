"""Baseline: full-hand fingertip IK, all four LEAP fingertips solved every frame over all 16 joints.

The objective is the one of dex-retargeting's position optimizer: a Huber loss on each fingertip
error (delta 2 cm) plus `norm_delta * |q - q_prev|^2`, minimised within the joint limits from a
warm start, here with scipy's L-BFGS-B and analytic gradients through pinocchio.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from calibration.calibration import Calibration
from retarget.base import Retargeter
from retarget.convention import GLOVE_TIP_OF_LEAP_FINGER, LEAP_FINGERS, Q_MAX, Q_MIN
from retarget.glove import GloveSample
from retarget.leap_model import LeapHandModel
from retarget.result import RetargetResult


class FullIKRetargeter(Retargeter):
    name = "fullik"

    def __init__(
        self,
        calibration: Calibration | None = None,
        hand: LeapHandModel | None = None,
        huber_delta_m: float = 0.02,
        norm_delta: float = 4e-3,
        max_iters: int = 100,
        stale_after_s: float = 0.05,
    ) -> None:
        super().__init__(calibration, hand, stale_after_s)
        self.huber_delta_m = huber_delta_m
        self.norm_delta = norm_delta
        self.max_iters = max_iters
        self._bounds = list(zip(Q_MIN, Q_MAX, strict=False))
        self._q_prev = np.clip(np.zeros(16), Q_MIN, Q_MAX)
        self._last_iters = 0

    def _objective(self, q: NDArray[np.float64], targets: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        tips = self.hand.fingertips(q)
        err = tips - targets  # (4, 3)
        d = self.huber_delta_m
        f = 0.0
        grad = 2 * self.norm_delta * (q - self._q_prev)
        f += self.norm_delta * float((q - self._q_prev) @ (q - self._q_prev))
        for i, finger in enumerate(LEAP_FINGERS):
            r = float(np.linalg.norm(err[i]))
            if r <= d:
                f += 0.5 * r * r
                dr = err[i]
            else:
                f += d * (r - 0.5 * d)
                dr = d * err[i] / r
            grad += self.hand.fingertip_jacobian(q, finger).T @ dr
        return f, grad

    def _compute(self, sample: GloveSample) -> RetargetResult:
        targets = self.calibration.palm.apply(sample.tips[GLOVE_TIP_OF_LEAP_FINGER])
        sol = minimize(
            self._objective,
            self._q_prev,
            args=(targets,),
            jac=True,
            method="L-BFGS-B",
            bounds=self._bounds,
            options={"maxiter": self.max_iters, "ftol": 1e-12, "gtol": 1e-9},
        )
        q = np.clip(sol.x, Q_MIN, Q_MAX)
        self._q_prev = q.copy()
        err = float(np.linalg.norm(self.hand.fingertips(q)[3] - targets[3]))
        return RetargetResult(q, True, "", int(sol.nit), err, float("nan"))

    def seed(self, q_leap: NDArray[np.float64]) -> None:
        self._q_prev = np.clip(q_leap, Q_MIN, Q_MAX).copy()

    def reset(self) -> None:
        super().reset()
        self._q_prev = np.zeros(16)

    def memoryless(self, sample: GloveSample) -> NDArray[np.float64]:
        saved = self._q_prev
        self._q_prev = np.zeros(16)
        try:
            return self._compute(sample).q
        finally:
            self._q_prev = saved
