"""Joint-vector convention used everywhere in whirl.

`q_leap  # (16,) [rad]` is in LEAP motor order: index 0-3, middle 4-7, ring 8-11, thumb 12-15.
Each finger is [MCP side (abduction), MCP forward (flexion), PIP, DIP]; the thumb is
[CMC, axial, MCP, IP]. Angles are radians with 0 = flat open hand (the simulator convention).
The real LEAP Hand reads 3.14 for the flat hand: `sim_to_real` / `real_to_sim` convert.

Manus ergonomics `ergonomics  # (20,) [deg]` are thumb, index, middle, ring, pinky, each
[MCPSpread, MCPStretch, PIPStretch, DIPStretch] (thumb: CMC spread, CMC flex, MCP flex, IP flex).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

N_JOINTS = 16
N_ERGONOMICS = 20
N_GLOVE_FINGERS = 5

#: Joint names in LEAP motor order; they are the joint names of `models/leap_hand_right.urdf`.
JOINT_NAMES: tuple[str, ...] = (
    "index_side", "index_flex", "index_pip", "index_dip",
    "middle_side", "middle_flex", "middle_pip", "middle_dip",
    "ring_side", "ring_flex", "ring_pip", "ring_dip",
    "thumb_cmc", "thumb_axl", "thumb_mcp", "thumb_ip",
)  # fmt: skip

#: LEAP fingers in the order of `LeapHandModel.fingertips`.
LEAP_FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")
#: Glove fingers in the order of the Manus ergonomics and of `GloveSample.tips`.
GLOVE_FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")

FINGER_JOINTS: dict[str, slice] = {
    "index": slice(0, 4),
    "middle": slice(4, 8),
    "ring": slice(8, 12),
    "thumb": slice(12, 16),
}
THUMB = slice(12, 16)
NON_THUMB = slice(0, 12)

#: For LEAP joint k, the glove ergonomics index that drives it (same finger, same slot).
#: Glove finger order is thumb, index, middle, ring, pinky; LEAP is index, middle, ring, thumb.
ERGO_INDEX_OF_JOINT: NDArray[np.int64] = np.array(
    [4 * 1 + j for j in range(4)]
    + [4 * 2 + j for j in range(4)]
    + [4 * 3 + j for j in range(4)]
    + [4 * 0 + j for j in range(4)],
    dtype=np.int64,
)
#: For each LEAP finger (index, middle, ring, thumb), its row in the glove's (5, 3) tips.
GLOVE_TIP_OF_LEAP_FINGER: NDArray[np.int64] = np.array([1, 2, 3, 0], dtype=np.int64)

#: Joint limits [rad] of the right LEAP Hand in the simulator convention (from the LEAP URDF).
Q_MIN: NDArray[np.float64] = np.array(
    [-1.047, -0.314, -0.506, -0.366] * 3 + [-0.349, -0.47, -1.20, -1.34], dtype=np.float64
)
Q_MAX: NDArray[np.float64] = np.array([1.047, 2.23, 1.885, 2.042] * 3 + [2.094, 2.443, 1.90, 1.88], dtype=np.float64)

REAL_OFFSET = math.pi


def sim_to_real(q_leap: ArrayLike) -> NDArray[np.float64]:
    """Simulator convention (0 = flat) to the real hand's motor convention (pi = flat)."""
    return np.asarray(q_leap, dtype=np.float64) + REAL_OFFSET


def real_to_sim(q_real: ArrayLike) -> NDArray[np.float64]:
    """Real hand's motor convention (pi = flat) to the simulator convention (0 = flat)."""
    return np.asarray(q_real, dtype=np.float64) - REAL_OFFSET


def clip_to_limits(q_leap: NDArray[np.float64], out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Clip a (16,) or (T, 16) joint array to the LEAP limits."""
    return np.clip(q_leap, Q_MIN, Q_MAX, out=out)
