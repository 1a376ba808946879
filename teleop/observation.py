"""The state observation the policy sees (the default; an image encoder is an option for learning).

`obs  # (36 + k,)`:
- `[0:7]`   arm joint positions [rad];        `[7:14]` arm joint velocities [rad/s];
- `[14:17]` flange position, base frame [m];  `[17:20]` flange orientation, rotation vector relative to
  the task's reset orientation [rad] (the same parameterisation as the action);
- `[20:36]` hand joint positions `q_leap` [rad];
- `[36:]`   task state (object poses, drawer opening ...), from the task when there is one; where in it the
  3-D positions lie (object, handle), per task: `TASK_STATE_POSITIONS`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from teleop.action import matrix_to_rotvec
from teleop.interfaces import ArmState, HandState

ROBOT_OBS_DIM = 36
ARM_Q = slice(0, 7)  # arm joint positions [rad]
ARM_DQ = slice(7, 14)  # arm joint velocities [rad/s]
FLANGE_POS = slice(14, 17)  # the flange position [m]
FLANGE_ROT = slice(17, 20)  # the flange orientation, rotation vector from the reset orientation [rad]
HAND_Q = slice(20, 36)  # hand joint positions [rad]
TASK_STATE = slice(ROBOT_OBS_DIM, None)
#: The observation's named groups (a prior can be kept from seeing any, `learning.config.PriorConfig.hide`).
OBS_GROUPS: dict[str, slice] = {
    "arm_q": ARM_Q, "arm_dq": ARM_DQ, "flange_pos": FLANGE_POS,
    "flange_xy": slice(FLANGE_POS.start, FLANGE_POS.stop - 1), "flange_z": slice(FLANGE_POS.stop - 1, FLANGE_POS.stop),
    "flange_rot": FLANGE_ROT, "hand_q": HAND_Q, "task_state": TASK_STATE,
}  # fmt: skip

#: Per task, where in its task state a 3-D position [m] (base frame) starts: pick tasks the object (pose (7,),
#: position first), the drawer its handle (then the opening), the long-horizon task the handle and, at 4,
#: the cube (`teleop.sim`: each task's `state()`; a test checks them against the simulator).
TASK_STATE_POSITIONS: dict[str, tuple[int, ...]] = {
    "pick_cube": (0,),
    "pick_lego": (0,),
    "pick_place": (0,),
    "pull_drawer": (0,),
    "long_horizon": (0, 4),
}

#: Per task, the length of its task state (`teleop.sim`: each task's `state()`; the same test checks them).
TASK_STATE_DIMS: dict[str, int] = {
    "pick_cube": 7,
    "pick_lego": 7,
    "pick_place": 7,
    "pull_drawer": 4,
    "long_horizon": 11,
}


def build_observation(
    arm: ArmState, hand: HandState, R_reset: NDArray[np.float64], task_state: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    k = 0 if task_state is None else len(task_state)
    obs = np.empty(ROBOT_OBS_DIM + k)
    obs[ARM_Q] = arm.q
    obs[ARM_DQ] = arm.dq
    obs[FLANGE_POS] = arm.T_base_ee[:3, 3]
    obs[FLANGE_ROT] = matrix_to_rotvec(R_reset.T @ arm.T_base_ee[:3, :3])
    obs[HAND_Q] = hand.q
    if task_state is not None:
        obs[TASK_STATE] = task_state
    return obs
