"""The hybrid, morphology-routed retargeter (paper Section 3.1, `app:retargeter`):
index, middle and ring by the per-joint affine map; the thumb by damped Gauss-Newton fingertip IK
with the opposition-direction term, warm-started from the previous frame."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import kernels
from retarget.base import Retargeter
from retarget.convention import THUMB
from retarget.glove import GloveSample
from retarget.leap_model import LeapHandModel
from retarget.result import RetargetResult
from retarget.thumb_ik import ThumbIK, ThumbIKConfig

#: Below this thumb-to-index distance the glove gives no opposition direction (coincident tips, all-zero tips):
#: the frame's thumb IK then runs without the opposition term (its gradient and residual vanish at m = 0).
MIN_OPPOSITION_M = 1e-4


class HybridRetargeter(Retargeter):
    name = "hybrid"

    def __init__(
        self,
        calibration: Calibration | None = None,
        hand: LeapHandModel | None = None,
        thumb: ThumbIKConfig | None = None,
        stale_after_s: float = 0.05,
    ) -> None:
        super().__init__(calibration, hand, stale_after_s)
        self.ik = ThumbIK(self.hand.finger_chain("thumb"), thumb)
        index = self.hand.finger_chain("index")
        k = index.constants
        self._index_consts = (k.R_fixed, k.t_fixed, k.axes, k.tip_local)
        self._index_chain_order = np.argsort(index._perm)  # motor-ordered index joints -> chain order
        palm = self.calibration.palm
        self._sR = palm.scale * palm.rotation  # x_L = sR x_G + t
        self._R = palm.rotation
        self._t = palm.translation_m
        # Per-frame buffers.
        self._q_index_chain = np.zeros(4)
        self._x_idx = np.zeros(3)
        self._ws = kernels.workspace()
        self._J_unused = np.zeros((3, 4))
        self._target = np.zeros(3)
        self._m = np.zeros(3)
        self._d = np.zeros(3)
        self._q_th_prev = self.ik.cold_start.copy()  # (a reset restarts the running solve there)

    def _index_tip(self, q16: NDArray[np.float64]) -> NDArray[np.float64]:
        np.take(q16[0:4], self._index_chain_order, out=self._q_index_chain)
        kernels.chain_tip_jacobian(
            *self._index_consts, self._q_index_chain, self._ws, self._x_idx, self._J_unused, False
        )
        return self._x_idx

    def _thumb_targets(self, tips_glove: NDArray[np.float64]) -> None:
        th, idx = tips_glove[0], tips_glove[1]
        np.dot(self._sR, th, out=self._target)
        self._target += self._t
        np.subtract(idx, th, out=self._d)
        np.dot(self._R, self._d, out=self._m)
        n = np.sqrt(self._m @ self._m)
        if n < MIN_OPPOSITION_M:  # thumb and index tip (nearly) at one point: no direction; m = 0 drops the term
            self._m[:] = 0.0
        else:
            self._m /= n

    def _compute(self, sample: GloveSample) -> RetargetResult:
        q = self.affine(sample.ergonomics, np.empty(16))
        self._thumb_targets(sample.tips)
        self.ik.solve_into(self._target, self._m, self._index_tip(q), self._q_th_prev, smooth=True)
        q[THUMB] = self.ik.q
        self._q_th_prev[:] = self.ik.q
        st = self.ik.stats
        return RetargetResult(q, True, "", int(st[0]), float(st[1]), float(st[2]))

    def memoryless(self, sample: GloveSample) -> NDArray[np.float64]:
        q = self.affine(sample.ergonomics, np.zeros(16))
        self._thumb_targets(sample.tips)
        self.ik.solve_cold_into(self._target, self._m, self._index_tip(q))
        q[THUMB] = self.ik.q
        return q

    def warm_up(self) -> None:
        super().warm_up()
        self.ik.warm_up()  # (the warm-up sample's thumb is within reach: the anchor's fallback has not run)

    def seed(self, q_leap: NDArray[np.float64]) -> None:
        self._q_th_prev[:] = q_leap[THUMB]

    def reset(self) -> None:
        super().reset()
        self._q_th_prev[:] = self.ik.cold_start
