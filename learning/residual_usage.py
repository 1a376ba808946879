"""How much of its range a trained residual uses, measured where the policy acts (a `LoopSink`).

Per policy-controlled transition with a prior action, from the executed policy's request `a` and the prior's
`a_bc` (both (22,), `teleop.action` layout):

- arm: |a[0:6] - a_bc[0:6]| / arm_scale per dimension (1 = the residual's full scale, 1.5 mm / 1.5 mrad);
- synergies: |z_hand| / synergy_scale per coefficient, z_hand = W h with h the hand residual before its
  per-joint smooth clip, h = hand_scale * atanh((a - a_bc)[6:22] / hand_scale) (the rows of W are orthonormal).

A trained residual near 0 on both means the policy is the prior: whatever the learner did, it did not act.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import InvalidInputError
from teleop.action import ARM, HAND
from teleop.mux import Transition
from teleop.sink import LoopSink


class ResidualUsage(LoopSink):
    def __init__(self, synergy: NDArray[np.float64], arm_scale: float, synergy_scale: float, hand_scale: float) -> None:
        W = np.asarray(synergy, dtype=np.float64)
        if W.ndim != 2 or W.shape[1] != 16:
            raise InvalidInputError(f"synergy basis must be (K, 16), got {W.shape}")
        if min(arm_scale, synergy_scale, hand_scale) <= 0:
            raise InvalidInputError("arm_scale, synergy_scale and hand_scale must be > 0")
        self.W, self.arm_scale, self.synergy_scale, self.hand_scale = W, arm_scale, synergy_scale, hand_scale
        self._arm: list[NDArray[np.float64]] = []
        self._syn: list[NDArray[np.float64]] = []

    def transition(self, tr: Transition) -> None:
        if tr.label or tr.prior_action is None or tr.policy_action is None:
            return  # the operator drove, or no policy ran
        d = np.asarray(tr.policy_action, dtype=np.float64) - np.asarray(tr.prior_action, dtype=np.float64)
        if not np.isfinite(d).all():
            return
        hs = self.hand_scale
        h = hs * np.arctanh(np.clip(d[HAND] / hs, -1.0 + 1e-9, 1.0 - 1e-9))
        self._arm.append(np.abs(d[ARM]) / self.arm_scale)
        self._syn.append(np.abs(self.W @ h) / self.synergy_scale)

    def summary(self) -> dict[str, Any]:
        """{"steps", "arm_mean", "arm_p95", "synergy_mean", "synergy_p95"} as fractions of full scale (over
        steps and dimensions); the means also per dimension ("arm_mean_per_dim", "synergy_mean_per_dim")."""
        if not self._arm:
            return {"steps": 0}
        arm, syn = np.stack(self._arm), np.stack(self._syn)
        return {
            "steps": len(arm),
            "arm_mean": float(arm.mean()),
            "arm_p95": float(np.percentile(arm, 95)),
            "synergy_mean": float(syn.mean()),
            "synergy_p95": float(np.percentile(syn, 95)),
            "arm_mean_per_dim": arm.mean(0).tolist(),
            "synergy_mean_per_dim": syn.mean(0).tolist(),
        }
