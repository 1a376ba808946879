"""A scripted expert for `pick_place`: the pick of `PickCubeExpert`, then carry, lower, let go and retreat.

Decisions come from the simulator state only (the cube pose, the measured flange and hand). After the pick
(the pick expert's ``done``: the cube is up), the phases are:
- ``carry``: at the lift height, the flange to above the place pose (the target's centre minus the grasp
  offset, kept inside the margin box);
- ``lower``: down to `place_height_m` (the held cube's bottom ~1 cm above the table);
- ``release``: the hand opens to the pre-grasp posture over `release_steps` steps (the cube drops the last
  centimetre), then `settle_steps` steps still;
- ``retreat``: straight up by `retreat_m`; ``done`` then (holds).
If the cube is seen back on the table while carried (dropped), the expert starts the pick over from where the
cube lies: what a demonstrator does.

`evaluate_place_expert` runs it in the fast `ExpertHarness` on fresh rigs (for its tests and tuning).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState
from teleop.sim.expert_harness import ExpertCommand, ExpertHarness, step_toward
from teleop.sim.pick_expert import ERGO_PREGRASP, PickCubeExpert, PickExpertConfig
from teleop.sim.place import PLACE_TARGET_XY, PickPlace
from teleop.workspace import TaskSpec


@dataclass(frozen=True)
class PlaceExpertConfig:
    pick: PickExpertConfig = field(default_factory=PickExpertConfig)
    target_xy: tuple[float, float] = PLACE_TARGET_XY  # where the cube's centre goes [m]
    place_height_m: float = 0.215  # flange z when letting go [m] (the cube ~1 cm above the table)
    release_steps: int = 6
    settle_steps: int = 6
    retreat_m: float = 0.06
    xy_tolerance_m: float = 0.005  # carry done when the flange is this close (x, y) [m]
    rest_z_m: float = 0.025  # the cube's centre when it rests on the table [m]
    dropped_below_m: float = 0.01  # while carried, the cube counts as back on the table this close to rest [m]

    def __post_init__(self) -> None:
        if not 0.19 <= self.place_height_m <= 0.4:
            raise ConfigError(f"place_height_m must be in [0.19, 0.4] m, got {self.place_height_m}")
        if self.release_steps < 1 or self.settle_steps < 0 or not 0.0 < self.retreat_m <= 0.2:
            raise ConfigError("release_steps must be >= 1, settle_steps >= 0, retreat_m in (0, 0.2] m")


class PickPlaceExpert:
    def __init__(self, task: TaskSpec, config: PlaceExpertConfig | None = None, seed: int = 0) -> None:
        self.config = c = config or PlaceExpertConfig()
        self.task = task
        self.picker = PickCubeExpert(task, c.pick, seed=seed)
        self._lo = np.asarray(task.workspace.lo) + c.pick.box_margin_m
        self._hi = np.asarray(task.workspace.hi) - c.pick.box_margin_m
        self.reset()

    def reset(self) -> None:
        self.picker.reset()
        self.phase = "approach"
        self._k = 0
        self._p_cmd: NDArray[np.float64] | None = None
        self._retreat_z = 0.0

    def _set(self, phase: str) -> None:
        self.phase, self._k = phase, 0

    def __call__(self, cube_pose: NDArray[np.float64], arm: ArmState, hand: HandState) -> ExpertCommand:
        c = self.config
        if self.phase == "carry" and cube_pose[2] < c.rest_z_m + c.dropped_below_m:
            self.picker.reset()  # dropped on the way: pick it up again
            self._set("approach")
        if self.phase not in ("carry", "lower", "release", "retreat", "done"):
            cmd = self.picker(cube_pose, arm, hand)
            self.phase = cmd.phase
            if cmd.phase != "done":
                return cmd
            self._p_cmd = cmd.p_target.copy()
            self._set("carry")
        assert self._p_cmd is not None
        p_meas = arm.T_base_ee[:3, 3]
        grasp = self.picker.grasp_posture
        place_xy = np.clip(np.asarray(c.target_xy) - self.picker.grasp_offset, self._lo[:2], self._hi[:2])
        ergo = grasp
        goal = self._p_cmd.copy()
        if self.phase == "carry":
            goal = np.array([place_xy[0], place_xy[1], self._p_cmd[2]])
            if np.abs(p_meas[:2] - place_xy).max() < c.xy_tolerance_m:
                self._set("lower")
        if self.phase == "lower":
            goal = np.array([place_xy[0], place_xy[1], c.place_height_m])
            if p_meas[2] < c.place_height_m + 0.004:
                self._set("release")
        if self.phase == "release":
            goal = np.array([self._p_cmd[0], self._p_cmd[1], c.place_height_m])
            s = min(1.0, (self._k + 1) / c.release_steps)
            ergo = (1.0 - s) * grasp + s * ERGO_PREGRASP
            if self._k >= c.release_steps + c.settle_steps:
                self._retreat_z = p_meas[2] + c.retreat_m
                self._set("retreat")
        if self.phase in ("retreat", "done"):
            goal = np.array([self._p_cmd[0], self._p_cmd[1], self._retreat_z])
            ergo = ERGO_PREGRASP
            if self.phase == "retreat" and p_meas[2] > self._retreat_z - 0.01:
                self._set("done")
        self._k += 1
        self._p_cmd = step_toward(self._p_cmd, goal, self.picker.step_m, self._lo, self._hi)  # the pick's speed
        return ExpertCommand(self._p_cmd.copy(), np.array(ergo, dtype=np.float64), self.phase)


def evaluate_place_expert(n: int, seed: int = 0, config: PlaceExpertConfig | None = None) -> dict[str, Any]:
    """`n` episodes (placement seeds `seed ..`) -> {"n", "successes", "steps", "failures": [(seed, reason)]}."""
    from teleop.sim.pick_expert import ERGO_OPEN
    from teleop.sim.registry import sim_scene
    from teleop.sim.rig import SimRig
    from teleop.workspace import task_spec

    task = task_spec("pick_place")
    steps: list[int] = []
    failures: list[tuple[int, str]] = []
    for s in range(seed, seed + n):
        rig = SimRig(sim_scene("pick_place"))
        place = PickPlace(rig, task, seed=s)
        h = ExpertHarness(task, rig, place, ERGO_OPEN)
        h.reset()
        expert = PickPlaceExpert(task, config, seed=s)
        k = 0
        while k < task.horizon:
            k += 1
            h.step(expert(place.state(), rig.arm.state(), rig.hand.state()))
            fb = place(rig.arm.state(), rig.hand.state())
            if fb.done:
                break
        steps.append(k)
        if fb.outcome is not Outcome.SUCCESS:
            xy = np.round(place.state()[:2], 3)
            failures.append((s, f"{fb.outcome} in phase {expert.phase}, cube at {xy}, held {place.hand_touching()}"))
    return {"n": n, "successes": n - len(failures), "steps": steps, "failures": failures}
