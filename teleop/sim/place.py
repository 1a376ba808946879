"""`pick_place`: pick the cube up and put it down inside a target region on the table.

The target (`TargetMat`) is a 12 x 12 cm square marked on the table top (visual only: a 1 mm mat that
nothing collides with), fixed at `PLACE_TARGET_XY`: 16 cm to the left (+y) of the pick family's grasp
point under the reset pose, where the paper's `pick_place` workspace box reaches further left than
`pick_cube`'s (y up to 0.31 m). The policy observes the cube's pose (as for `pick_cube`); the target does
not move, so it needs no observation.

`PickPlace` (a `PickCube`): the cube is placed like `pick_cube`'s, uniformly over the region where a grasp
keeps the flange 1 cm inside the workspace box, but never on or near the target (rejection: its centre
at least `clear_m` outside the square). Success (reward 1, terminal): the cube rests inside the target
(its centre within the square, at its rest height, slower than 2 cm/s) and the hand has let go (no hand
link touches it). Failure: it fell off the table. Anything else runs to the horizon (600 steps, 30 s).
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
from teleop.sim.scene import HandContact, SceneObject
from teleop.sim.tasks import PickCube, PickCubeConfig
from teleop.workspace import TaskSpec

#: Centre of the target square in the base frame (x, y) [m].
PLACE_TARGET_XY: tuple[float, float] = (0.33, 0.29)
PLACE_TARGET_HALF_M = 0.06


@dataclass(frozen=True)
class TargetMat(SceneObject):
    """The target square: a static, visual-only mat on the table (body `name`, geom ``f"{name}_mat"``)."""

    name: str = "target"
    center_xy: tuple[float, float] = PLACE_TARGET_XY
    half_m: float = PLACE_TARGET_HALF_M
    rgba: tuple[float, float, float, float] = (0.2, 0.6, 0.3, 0.6)

    def __post_init__(self) -> None:
        if not 0.02 <= self.half_m <= 0.2:
            raise ConfigError(f"target half size must be in [0.02, 0.2] m, got {self.half_m}")

    def add_to(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name=self.name, pos=[*self.center_xy, 0.0005])
        body.add_geom(
            name=f"{self.name}_mat", type=mujoco.mjtGeom.mjGEOM_BOX, size=[self.half_m, self.half_m, 0.0005],
            contype=0, conaffinity=0, rgba=list(self.rgba), group=1,
        )  # fmt: skip


@dataclass(frozen=True)
class PickPlaceConfig:
    target_xy: tuple[float, float] = PLACE_TARGET_XY
    target_half_m: float = PLACE_TARGET_HALF_M
    clear_m: float = 0.04  # a placement's centre stays this far outside the target square [m]
    rest_tol_m: float = 0.005  # success: the cube's centre within this of its rest height [m] ...
    still_mps: float = 0.02  # ... and slower than this [m/s]

    def __post_init__(self) -> None:
        if not (0.0 < self.target_half_m and self.clear_m >= 0.0 and self.rest_tol_m > 0.0 and self.still_mps > 0.0):
            raise ConfigError("target_half_m, rest_tol_m and still_mps must be > 0 and clear_m >= 0")


class PickPlace(PickCube):
    def __init__(
        self, rig: SimRig, task: TaskSpec, config: PickPlaceConfig | None = None, seed: int = 0,
        pick: PickCubeConfig | None = None,
    ) -> None:  # fmt: skip
        super().__init__(rig, task, pick, seed=seed)
        self.place = config or PickPlaceConfig()
        m = rig.model
        self._hand_on_cube = HandContact(m, self._bid)
        lo, hi = self.placement_region()
        t, r = np.asarray(self.place.target_xy), self.place.target_half_m + self.place.clear_m
        if np.all(lo >= t - r) and np.all(hi <= t + r):
            raise ConfigError(f"task {task.name!r}: every cube placement lies on the target")

    def in_target(self, xy: NDArray[np.float64]) -> bool:
        return bool(np.all(np.abs(np.asarray(xy) - self.place.target_xy) <= self.place.target_half_m))

    def hand_touching(self) -> bool:
        return self._hand_on_cube(self.rig.data)

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback:
        d = self.rig.data
        p = d.qpos[self._qadr : self._qadr + 3]
        if p[2] < self.config.fell_below_m:
            return TaskFeedback(0.0, True, Outcome.FAILURE)
        resting = abs(p[2] - self._rest_z) <= self.place.rest_tol_m
        still = float(np.linalg.norm(d.qvel[self._dadr : self._dadr + 3])) < self.place.still_mps
        if resting and still and self.in_target(p[:2]) and not self.hand_touching():
            return TaskFeedback(1.0, True, Outcome.SUCCESS)
        return TaskFeedback()

    def reset(self, outcome: Outcome | None = None) -> NDArray[np.float64]:
        """A random spot as for `pick_cube`, off the target (rejection sampling)."""
        t, r = np.asarray(self.place.target_xy), self.place.target_half_m + self.place.clear_m
        while True:
            xy = super().reset(outcome)
            if np.any(np.abs(xy - t) > r):
                return xy
