"""Simulated task state and feedback for the teleop loop: the object pose the policy observes, and the
reward/termination the recorder logs (paper `tab:workspace`; success is judged from the simulator
state, never from the policy's internals).

`PickCube`: success when the object's (the cube's; for `pick_lego` the brick's, `pick_config`) centre is
`lift_m` above where it rests (reward 1, terminal);
failure when it leaves the table (falls off) (terminal, reward 0); reward 0 otherwise (sparse).

Placement (`PickCube.reset`): the cube is put back at rest at a random spot, uniform over the part of the
square +-`object_randomization_m` around the grasp point under the reset pose (the reset flange (x, y)
plus `GRASP_OFFSET_M`, where the cube's centre is when the hand grasps it, see
`teleop.sim.pick_expert`) from which a grasp keeps the flange `workspace_margin_m` inside the task's
workspace box: the cube region is the box's (x, y) face shrunk by the margin and shifted by the grasp
offset (the fingers close ahead of the flange), intersected with the table's reach box. For
`pick_cube` (box x 0.32..0.62, y -0.08..0.16 m; reset flange (0.34, 0.09) m; +-0.15 m; margin 0.01 m;
offset (-0.025, +0.037) m) the cube's centre lies in x 0.305..0.465 m, y -0.023..0.187 m (base frame;
the flange lies in x 0.33..0.49, y -0.06..0.15 m when it grasps).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.episode import Outcome, TaskFeedback
from teleop.interfaces import ArmState, HandState
from teleop.sim.rig import SimRig
from teleop.workspace import TaskSpec

TASK_STATE_DIM = 7  # cube position [m] (base frame) and orientation quaternion (w, x, y, z)
#: Cube centre minus flange position (x, y) [m], base frame, when the hand (at the pick family's reset
#: orientation, fingers toward +y) grasps the cube: the tripod of `teleop.sim.pick_expert` closes
#: 2.5 cm to -x (between thumb and index) and 3.7 cm ahead (+y) of the flange axis.
GRASP_OFFSET_M: tuple[float, float] = (-0.025, 0.037)


@dataclass(frozen=True)
class PickCubeConfig:
    body: str = "cube"
    lift_m: float = 0.05  # success: the cube's centre this far above its resting height
    fell_below_m: float = -0.02  # failure: the centre below the table top (it fell off)
    reach_lo: tuple[float, float] = (0.25, -0.25)  # [m] where a cube may be placed on the table (x, y)
    reach_hi: tuple[float, float] = (0.65, 0.30)
    grasp_offset_m: tuple[float, float] = GRASP_OFFSET_M  # cube centre - flange (x, y) at the grasp [m]
    workspace_margin_m: float = 0.01  # the grasping flange stays this far inside the workspace box [m]

    def __post_init__(self) -> None:
        if not self.lift_m > 0:
            raise ConfigError(f"lift_m must be > 0, got {self.lift_m}")
        if not 0.0 <= self.workspace_margin_m < 0.05:
            raise ConfigError(f"workspace_margin_m must be in [0, 0.05) m, got {self.workspace_margin_m}")


class PickCube:
    def __init__(self, rig: SimRig, task: TaskSpec, config: PickCubeConfig | None = None, seed: int = 0) -> None:
        self.rig, self.task = rig, task
        self.config = c = config or PickCubeConfig()
        m = rig.model
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c.body)
        if bid < 0:
            raise ConfigError(f"the scene has no body {c.body!r}; objects: {list(rig.scene.object_bodies)}")
        jid = int(m.body_jntadr[bid])
        if jid < 0 or m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_FREE:
            raise ConfigError(f"body {c.body!r} has no free joint")
        self._qadr = int(m.jnt_qposadr[jid])
        self._dadr = int(m.jnt_dofadr[jid])
        self._bid = bid
        self._rest_z = float(rig.data.qpos[self._qadr + 2])
        self._rng = np.random.default_rng(seed)
        self._state = np.zeros(TASK_STATE_DIM)

    def state(self) -> NDArray[np.float64]:
        """The cube pose (7,) from the simulator (a copy)."""
        self._state[:] = self.rig.data.qpos[self._qadr : self._qadr + 7]
        return self._state.copy()

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback:
        z = float(self.rig.data.qpos[self._qadr + 2])
        if z - self._rest_z >= self.config.lift_m:
            return TaskFeedback(1.0, True, Outcome.SUCCESS)
        if z < self.config.fell_below_m:
            return TaskFeedback(0.0, True, Outcome.FAILURE)
        return TaskFeedback()

    @property
    def placement_centre(self) -> NDArray[np.float64]:
        """The grasp point under the reset pose (x, y) [m]: reset flange + grasp offset."""
        return np.asarray(self.task.reset_ee_m[:2]) + np.asarray(self.config.grasp_offset_m)

    def placement_region(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lo, hi) (x, y) [m] of the cube placements (see the module docstring)."""
        c, ws = self.config, self.task.workspace
        r = self.task.object_randomization_m
        off = np.asarray(c.grasp_offset_m)
        centre = self.placement_centre
        lo = np.maximum(np.maximum(centre - r, np.asarray(ws.lo[:2]) + c.workspace_margin_m + off), c.reach_lo)
        hi = np.minimum(np.minimum(centre + r, np.asarray(ws.hi[:2]) - c.workspace_margin_m + off), c.reach_hi)
        if np.any(lo > hi):
            raise ConfigError(f"task {self.task.name!r}: no cube placement keeps the grasp inside the workspace")
        return lo, hi

    def reset(self, outcome: Outcome | None = None) -> NDArray[np.float64]:
        """Put the cube at a new random spot (uniform over `placement_region`), at rest; -> its (x, y)."""
        d = self.rig.data
        lo, hi = self.placement_region()
        xy = self._rng.uniform(lo, hi)
        d.qpos[self._qadr : self._qadr + 3] = (xy[0], xy[1], self._rest_z)
        d.qpos[self._qadr + 3 : self._qadr + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[self._dadr : self._dadr + 6] = 0.0
        mujoco.mj_forward(self.rig.model, d)
        return xy


#: Brick centre minus flange (x, y) [m] at the grasp (`pick_lego`): 5 mm further to -x than the cube's centre,
#: which keeps the middle finger (at flange x +0.003 m) 1 cm inside the brick's end, and 2 mm nearer the palm,
#: so the thumb presses its wall as deep as the fingers press theirs. Chosen on the expert's success with the
#: demonstrations' noise, 40 placements: (-0.025, 0.037) 38/40, (-0.019, 0.037) 19/20, (-0.025, 0.032) 16/20,
#: (-0.030, 0.035) 40/40 (also 40/40 at friction 1.0).
BRICK_GRASP_OFFSET_M: tuple[float, float] = (-0.030, 0.035)


def pick_config(task_name: str) -> PickCubeConfig:
    """The object of a pick-family task: the cube, or for ``pick_lego`` the brick (`teleop.sim.brick`)."""
    if task_name == "pick_lego":
        return PickCubeConfig(body="brick", grasp_offset_m=BRICK_GRASP_OFFSET_M)
    return PickCubeConfig()
