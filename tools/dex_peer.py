"""The peer in `whirl bench retarget`: dex-retargeting's vector retargeter (optional `bench` extra).

dex-retargeting (Qin et al., "AnyTeleop") solves, per frame, a Huber loss between human and robot
palm-to-fingertip vectors plus `norm_delta * |q - q_prev|^2`, with nlopt SLSQP on the LEAP URDF.
We drive it with the same targets our retargeters see: the glove fingertips mapped into the LEAP palm
frame by the calibration's palm transform (so `scaling_factor` is 1), thumb/index/middle/ring tip
vectors from `palm_lower`, the LEAP URDF's `*_tip_head` points as task links, and its low-pass filter
off (it would add latency and hide the optimiser's own accuracy). Joint angles come back in the URDF's
joint order ("0".."15" = LEAP motor index) and are returned in ours.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from calibration.calibration import Calibration
from retarget.base import Retargeter
from retarget.errors import ModelError
from retarget.glove import GloveSample
from retarget.leap_model import LeapHandModel
from retarget.result import RetargetResult

NAME = "dex_retargeting"
TASK_LINKS = ("thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head")


def default_urdf() -> Path:
    shared = Path(os.environ.get("WHIRL_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
    return shared / "urdf" / "leap_hand" / "leap_hand_right.urdf"


def unavailable_reason(urdf: Path) -> str | None:
    """Why the peer cannot run here, or None when it can."""
    try:
        import dex_retargeting  # noqa: F401
    except ImportError:
        return "dex-retargeting is not installed (pip install -e '.[bench]')"
    if not urdf.is_file():
        return f"no LEAP URDF at {urdf} (set WHIRL_SHARED or pass --dex-urdf)"
    return None


class DexVectorRetargeter(Retargeter):
    name = NAME

    def __init__(
        self,
        urdf: str | Path,
        calibration: Calibration | None = None,
        hand: LeapHandModel | None = None,
        norm_delta: float = 4e-3,
        huber_delta: float = 2e-2,
    ) -> None:
        super().__init__(calibration, hand)
        urdf = Path(urdf)
        reason = unavailable_reason(urdf)
        if reason is not None:
            raise ModelError(reason)
        import pinocchio as pin
        from dex_retargeting.retargeting_config import RetargetingConfig

        cfg: dict[str, Any] = {
            "type": "vector",
            "urdf_path": str(urdf),
            "target_origin_link_names": ["palm_lower"] * 4,
            "target_task_link_names": list(TASK_LINKS),
            "target_link_human_indices": [[0, 0, 0, 0], [4, 8, 12, 16]],  # unused: we pass vectors
            "scaling_factor": 1.0,
            "normal_delta": norm_delta,
            "huber_delta": huber_delta,
            "low_pass_alpha": -1.0,  # outside [0, 1]: no filter
        }
        try:
            self._dex = RetargetingConfig.from_dict(cfg).build()
        except Exception as exc:  # (the URDF parser and the optimiser's set-up raise what they raise)
            raise ModelError(
                f"{urdf}: dex-retargeting cannot build the LEAP vector retargeter from it ({type(exc).__name__}: "
                f"{exc}); it needs the right LEAP hand URDF, links palm_lower and {', '.join(TASK_LINKS)}"
            ) from exc
        names = list(self._dex.joint_names)
        try:
            self._to_ours = np.array([names.index(str(k)) for k in range(16)])
        except ValueError as exc:
            raise ModelError(f"{urdf} does not name its joints '0'..'15' by LEAP motor index: {names}") from exc
        model = pin.buildModelFromUrdf(str(urdf))
        data = model.createData()
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        # The optimiser's vectors live in the URDF root frame; ours in the palm (palm_lower) frame.
        self._R_root_palm = data.oMf[model.getFrameId("palm_lower")].rotation.copy()
        self._q0 = self._dex.last_qpos.copy()

    def _compute(self, sample: GloveSample) -> RetargetResult:
        tips_palm = self.calibration.palm.apply(sample.tips[:4])  # glove order: thumb, index, middle, ring
        vectors_root = tips_palm @ self._R_root_palm.T
        q_urdf = self._dex.retarget(vectors_root)
        return RetargetResult(np.asarray(q_urdf, dtype=np.float64)[self._to_ours], True)

    def reset(self) -> None:
        super().reset()
        self._dex.last_qpos = self._q0.copy()
