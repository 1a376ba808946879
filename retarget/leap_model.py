"""Kinematics of the right LEAP Hand (the project's own URDF) through pinocchio.

Everything here takes and returns joint vectors in LEAP motor order (see `convention`);
pinocchio's own joint order (depth-first through the URDF tree) stays inside this module.
Positions are in the palm frame: x distal (along the fingers), y radial (toward the thumb),
z dorsal (out of the back of the hand); metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from retarget.convention import JOINT_NAMES, LEAP_FINGERS, N_JOINTS
from retarget.errors import InvalidInputError, ModelError

DEFAULT_URDF = "leap_hand_right.urdf"
TIP_FRAMES: tuple[str, ...] = tuple(f"{f}_tip" for f in LEAP_FINGERS)
#: Link frames of the model, one per body of the Menagerie MJCF (same names there).
LINK_FRAMES: tuple[str, ...] = (
    "palm",
    "if_bs", "if_px", "if_md", "if_ds",
    "mf_bs", "mf_px", "mf_md", "mf_ds",
    "rf_bs", "rf_px", "rf_md", "rf_ds",
    "th_mp", "th_bs", "th_px", "th_ds",
)  # fmt: skip


def default_urdf_path() -> Path:
    return Path(str(resources.files("retarget") / "models" / DEFAULT_URDF))


class LeapHandModel:
    """Forward kinematics and fingertip Jacobians of the whole 16-DoF hand."""

    def __init__(self, urdf_path: str | Path | None = None) -> None:
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        if not path.is_file():
            raise ModelError(f"LEAP hand model file not found: {path}")
        try:
            self.model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise ModelError(f"cannot parse LEAP hand model {path}: {exc}") from exc
        self.path = path
        names = list(self.model.names)[1:]
        missing = [n for n in JOINT_NAMES if n not in names]
        if missing or self.model.nq != N_JOINTS:
            raise ModelError(
                f"{path} must have exactly the 16 revolute joints {list(JOINT_NAMES)}; "
                f"missing {missing}, nq={self.model.nq}"
            )
        # pin_index[k] is where LEAP motor k sits in pinocchio's q.
        self.pin_index = np.array(
            [self.model.joints[self.model.getJointId(n)].idx_q for n in JOINT_NAMES], dtype=np.int64
        )
        self.q_min = self.model.lowerPositionLimit[self.pin_index].copy()
        self.q_max = self.model.upperPositionLimit[self.pin_index].copy()
        self.data = self.model.createData()
        self._frame_ids = {name: self._frame_id(name) for name in TIP_FRAMES + LINK_FRAMES}
        self._q_pin = np.zeros(N_JOINTS)

    def _frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise ModelError(f"{self.path} has no frame {name!r}; expected {list(TIP_FRAMES + LINK_FRAMES)}")
        return int(self.model.getFrameId(name))

    def to_pinocchio(self, q_leap: NDArray[np.float64]) -> NDArray[np.float64]:
        q = np.asarray(q_leap, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise InvalidInputError(f"q_leap must have shape (16,), got {q.shape}")
        self._q_pin[self.pin_index] = q
        return self._q_pin

    def _fk(self, q_leap: NDArray[np.float64]) -> None:
        pin.framesForwardKinematics(self.model, self.data, self.to_pinocchio(q_leap))

    def fingertips(self, q_leap: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fingertip points `(4, 3) [m]` in the palm frame, order index, middle, ring, thumb."""
        self._fk(q_leap)
        return np.array([self.data.oMf[self._frame_ids[f]].translation for f in TIP_FRAMES])

    def link_placements(self, q_leap: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        """Homogeneous transforms `T_palm_link  # (4, 4)` of every link frame in LINK_FRAMES."""
        self._fk(q_leap)
        return {name: self.data.oMf[self._frame_ids[name]].homogeneous.copy() for name in LINK_FRAMES}

    def fingertip_jacobian(self, q_leap: NDArray[np.float64], finger: str) -> NDArray[np.float64]:
        """Position Jacobian `(3, 16)` of one fingertip in the palm frame, columns in motor order."""
        if finger not in LEAP_FINGERS:
            raise InvalidInputError(f"unknown finger {finger!r}; valid: {list(LEAP_FINGERS)}")
        J = pin.computeFrameJacobian(
            self.model,
            self.data,
            self.to_pinocchio(q_leap),
            self._frame_ids[f"{finger}_tip"],
            pin.LOCAL_WORLD_ALIGNED,
        )
        return np.ascontiguousarray(J[:3, self.pin_index])

    def finger_chain(self, finger: str) -> FingerChain:
        """A 4-DoF model of one finger alone, for hot loops (no 16-DoF work per call)."""
        return FingerChain(self, finger)


@dataclass(frozen=True)
class TipAndJacobian:
    x: NDArray[np.float64]  # (3,) [m] fingertip in the palm frame
    J: NDArray[np.float64]  # (3, 4) [m/rad] d x / d q_finger


@dataclass(frozen=True)
class ChainConstants:
    """A 4-joint chain for `retarget.kernels` (joints in chain order, parent to child)."""

    R_fixed: NDArray[np.float64]  # (12, 4): four stacked 3x3 placement rotations, last column unused
    t_fixed: NDArray[np.float64]  # (4, 3) [m] placement translations
    axes: NDArray[np.float64]  # (4, 3) unit joint axes in their own frames
    tip_local: NDArray[np.float64]  # (3,) [m] fingertip point in the last joint's frame


class FingerChain:
    """One finger's 4 joints as a reduced pinocchio model (the other 12 joints are locked at 0;
    fingers hang independently off the palm, so this is exact for the fingertip)."""

    def __init__(self, hand: LeapHandModel, finger: str) -> None:
        if finger not in LEAP_FINGERS:
            raise InvalidInputError(f"unknown finger {finger!r}; valid: {list(LEAP_FINGERS)}")
        own = [n for n in JOINT_NAMES if n.startswith(finger)]
        lock = [hand.model.getJointId(n) for n in JOINT_NAMES if n not in own]
        self.model = pin.buildReducedModel(hand.model, lock, np.zeros(N_JOINTS))
        self.data = self.model.createData()
        # Our 4 joints sit in motor order in the reduced q (checked, not assumed).
        order = [self.model.joints[self.model.getJointId(n)].idx_q for n in own]
        self._perm = np.array(order, dtype=np.int64)
        self._identity = bool(np.array_equal(self._perm, np.arange(4)))
        self.frame_id = int(self.model.getFrameId(f"{finger}_tip"))
        self.q_min = hand.q_min[[JOINT_NAMES.index(n) for n in own]].copy()
        self.q_max = hand.q_max[[JOINT_NAMES.index(n) for n in own]].copy()
        self._q = np.zeros(4)
        self._lwa = pin.LOCAL_WORLD_ALIGNED
        self.constants = self._chain_constants()

    def _chain_constants(self) -> ChainConstants:
        """Fixed placements, joint axes and tip point of the chain in pinocchio's (= chain) order,
        for the compiled kernels."""
        m, d = self.model, self.model.createData()
        R_fixed = np.zeros((12, 4))
        t_fixed = np.zeros((4, 3))
        axes = np.zeros((4, 3))
        for k in range(1, 5):
            if m.parents[k] != k - 1:
                raise ModelError("finger chain joints must form a serial chain")
            M = m.jointPlacements[k]
            R_fixed[3 * (k - 1) : 3 * k, :3] = M.rotation
            t_fixed[k - 1] = M.translation
            q = np.zeros(4)
            q[m.joints[k].idx_q] = 0.5
            pin.forwardKinematics(m, d, q)
            motion = M.rotation.T @ d.liMi[k].rotation
            axes[k - 1] = pin.log3(motion) / 0.5
        frame = m.frames[self.frame_id]
        if frame.parentJoint != 4:
            raise ModelError("the fingertip frame must hang off the last joint of its finger")
        return ChainConstants(R_fixed, t_fixed, axes, frame.placement.translation.copy())

    def _reduced(self, q4: NDArray[np.float64]) -> NDArray[np.float64]:
        if self._identity:
            return q4
        self._q[self._perm] = q4
        return self._q

    def tip(self, q4: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fingertip `(3,) [m]` in the palm frame (a fresh array)."""
        pin.framesForwardKinematics(self.model, self.data, self._reduced(q4))
        return self.data.oMf[self.frame_id].translation.copy()

    def tip_and_jacobian(self, q4: NDArray[np.float64]) -> TipAndJacobian:
        J6 = pin.computeFrameJacobian(self.model, self.data, self._reduced(q4), self.frame_id, self._lwa)
        J = J6[:3] if self._identity else J6[:3][:, self._perm]
        return TipAndJacobian(self.data.oMf[self.frame_id].translation, J)
