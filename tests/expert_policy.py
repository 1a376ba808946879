"""For the simulated-session tests: a scripted expert's plan, read from a policy's observation, as its action."""

from __future__ import annotations

from typing import Any

import numpy as np

from teleop.action import ACTION_DIM, ARM_POS, ARM_ROT, HAND, rotvec_to_matrix

TASK_STATE_START = 36  # obs index of the task state (teleop.observation)


def expert_action(
    expert: Any, retargeter: Any, human: Any, t: float, obs: np.ndarray, R_reset: np.ndarray, task_dim: int
) -> np.ndarray:
    """The expert's flange target and its glove posture retargeted (the hand targets an operator's glove would
    give), from the observation's arm, hand and task state at time `t` [s]. -> action (22,)."""
    from retarget.glove import GloveSample
    from teleop.interfaces import ArmState, HandState

    T_base_ee = np.eye(4)
    T_base_ee[:3, :3] = R_reset @ rotvec_to_matrix(obs[17:20])
    T_base_ee[:3, 3] = obs[14:17]
    arm = ArmState(t, obs[0:7], obs[7:14], T_base_ee)
    hand = HandState(t, obs[20:36], np.zeros(16), np.zeros(16))
    cmd = expert(obs[TASK_STATE_START : TASK_STATE_START + task_dim], arm, hand)
    res = retargeter.retarget(GloveSample(t, cmd.ergonomics, human.fingertips(cmd.ergonomics)))
    a = np.empty(ACTION_DIM)
    a[ARM_POS] = cmd.p_target
    a[ARM_ROT] = 0.0
    a[HAND] = res.q if res.ok else obs[20:36]
    return a
