"""A deployment shift: the object a pick task's policy meets after its demonstrations were recorded is heavier
(or lighter) than the one it was shown.

`ObjectShift(mass_scale)` scales, in the compiled model, the mass and the inertia of the task's object body
together (the same shape and mass distribution, denser), and recomputes the model's derived constants
(`mj_setConst`). Only mass: a more slippery object is not one
coefficient here, since MuJoCo takes the larger of two geoms' friction for their contact (the fingertip pads'
1.0 against the cube's 1.0), so lowering the object's alone changes some contacts and not others.

The ladder applies a shift to its training and evaluation sessions and never to its demonstrations
(`LadderConfig.object_mass_scale`): the prior was fitted on the nominal object, the residual has to make up
the difference. The nominal shift (1) changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from retarget.errors import ConfigError
from teleop.sim.registry import PICK_TASKS
from teleop.sim.tasks import pick_config

#: The object body of each task a shift applies to: the pick tasks' object (`pick_config`).
SHIFT_BODIES = {task: pick_config(task).body for task in PICK_TASKS}


@dataclass(frozen=True)
class ObjectShift:
    mass_scale: float = 1.0  # object mass (and inertia) / nominal

    def __post_init__(self) -> None:
        if not (np.isfinite(self.mass_scale) and 0.1 <= self.mass_scale <= 10.0):
            raise ConfigError(f"mass_scale is a factor on the nominal mass in [0.1, 10], got {self.mass_scale}")

    @property
    def nominal(self) -> bool:
        return self.mass_scale == 1.0

    def check(self, task: str) -> None:
        """Raise ConfigError when this shift means nothing for `task` (a non-nominal shift of a task without one
        free object to shift)."""
        if not self.nominal and task not in SHIFT_BODIES:
            raise ConfigError(f"an object shift is for a pick task's object ({', '.join(SHIFT_BODIES)}), not {task!r}")

    def apply(self, model: mujoco.MjModel, task: str) -> float:
        """Scale `task`'s object in `model` in place (once, right after the model is built); returns the
        object's mass [kg] after the shift (NaN for a task without one, when nominal)."""
        self.check(task)
        if task not in SHIFT_BODIES:
            return float("nan")
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SHIFT_BODIES[task])
        if body < 0:
            raise ConfigError(f"the scene has no body {SHIFT_BODIES[task]!r} for task {task!r}")
        if not self.nominal:
            model.body_mass[body] *= self.mass_scale
            model.body_inertia[body] *= self.mass_scale
            # The compiler's derived constants (body_invweight0, dof_invweight0, ...: the constraint solver's
            # per-contact scaling) were computed for the nominal mass; stale, a grasp of a 4x cube blew the
            # physics up (2026-12-18). mj_setConst recomputes them as compiling the heavier object would.
            mujoco.mj_setConst(model, mujoco.MjData(model))
        return float(model.body_mass[body])
