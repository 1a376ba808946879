"""Which simulated scene and task belong to a task name, and the simulator's episode reset.

`sim_scene(task)` builds the workcell with that task's objects (the cube for the pick family, the brick
for `pick_lego`, the drawer cabinet for `pull_drawer`, cabinet, riser and cube for `long_horizon`);
`sim_task(rig, spec)` returns the task object that observes the object's state and judges success from
the simulator (`PickCube`, `PullDrawer`, `LongHorizon`), or
None when the task has no simulated counterpart yet. `EpisodeReset` puts the arm at the task's reset pose
(`tab:workspace`; the joint posture is solved once by IK), opens the hand (the calibration's open posture)
and re-randomises the objects: what an operator does between real episodes, done here by teleporting.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from calibration.reference import REFERENCE_Q
from retarget.errors import ConfigError
from teleop.episode import Outcome, TaskFeedback
from teleop.interfaces import ArmState, HandState
from teleop.sim.rig import SimRig
from teleop.sim.scene import FLANGE_SITE, Scene, build_scene
from teleop.workspace import SIMULATED_TASKS, TaskSpec

if TYPE_CHECKING:
    from teleop.sim.operator import Expert, GraspWatch

PICK_TASKS = ("pick_cube", "pick_lego", "pick_place")
DRAWER_TASKS = ("pull_drawer", "long_horizon")


class SimTask(Protocol):
    def state(self) -> NDArray[np.float64]: ...

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback: ...

    def reset(self, outcome: Outcome | None = None) -> object: ...


def sim_scene(task: str | None, meshes: str = "primitive") -> Scene:
    if task == "long_horizon":
        from teleop.sim.long_horizon import long_horizon_scene

        return long_horizon_scene(meshes=meshes)
    if task in DRAWER_TASKS:
        from teleop.sim.drawer import drawer_scene

        return drawer_scene(meshes=meshes)
    if task == "pick_lego":
        from teleop.sim.brick import Brick

        return build_scene(meshes=meshes, objects=(Brick(),))
    if task == "pick_place":
        from teleop.sim.place import TargetMat
        from teleop.sim.scene import Box

        return build_scene(meshes=meshes, objects=(Box(), TargetMat()))
    return build_scene(meshes=meshes)


def sim_task(rig: object, spec: TaskSpec, seed: int = 0) -> SimTask | None:
    """The simulated task for `spec` on `rig` (a `SimRig`), or None (a real robot, or no such task yet)."""
    if not isinstance(rig, SimRig):
        return None
    if spec.name in ("pick_cube", "pick_lego"):
        from teleop.sim.tasks import PickCube, pick_config

        return PickCube(rig, spec, pick_config(spec.name), seed=seed)
    if spec.name == "pick_place":
        from teleop.sim.place import PickPlace

        return PickPlace(rig, spec, seed=seed)
    if spec.name == "pull_drawer":
        from teleop.sim.drawer import PullDrawer

        return PullDrawer(rig, spec, seed=seed)
    if spec.name == "long_horizon":
        from teleop.sim.long_horizon import LongHorizon

        return LongHorizon(rig, spec, seed=seed)
    return None


def solve_reset_posture(rig: SimRig, T_base_ee: NDArray[np.float64], iterations: int = 400) -> NDArray[np.float64]:
    """Joint posture (7,) [rad] whose flange pose is `T_base_ee`, by damped IK from the home posture on the
    arm-only model; raises ConfigError when it does not converge to 1 mm / 0.01 rad."""
    model = rig.arm.ik_model
    cfg = mink.Configuration(model)
    cfg.update(np.asarray(rig.config.q_arm_home, dtype=np.float64))
    task = mink.FrameTask(FLANGE_SITE, "site", position_cost=1.0, orientation_cost=1.0, gain=1.0)
    task.set_target(mink.SE3.from_matrix(T_base_ee))
    posture = mink.PostureTask(model, cost=1e-3)
    posture.set_target(np.asarray(rig.config.q_arm_home, dtype=np.float64))
    limits = [mink.ConfigurationLimit(model)]
    for _ in range(iterations):
        v = mink.solve_ik(cfg, [task, posture], 0.05, "daqp", damping=1e-4, limits=limits)
        cfg.integrate_inplace(v, 0.05)
    err = task.compute_error(cfg)
    if np.linalg.norm(err[:3]) > 1e-3 or np.linalg.norm(err[3:]) > 1e-2:
        raise ConfigError(f"no joint posture reaches the reset pose (error {err}); is it inside the FR3's reach?")
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, FLANGE_SITE)
    assert site >= 0
    return cfg.q.copy()


class EpisodeReset:
    """Between episodes: arm to the reset pose, hand open, objects re-randomised (`task.reset`)."""

    def __init__(self, rig: SimRig, spec: TaskSpec, task: SimTask | None) -> None:
        self.rig, self.task = rig, task
        self.q_arm = solve_reset_posture(rig, spec.T_reset)
        # The LEAP's "open" calibration posture: what an operator's open hand retargets to, so the pedal's
        # rebase at the start of an episode (paper eq:teleop_rebase) adds no offset for an open glove.
        self.q_hand = np.asarray(REFERENCE_Q["open"], dtype=np.float64)
        self.resets = 0
        # the task state right after the last reset (the object's placement), before any physics step
        self.placement: NDArray[np.float64] = np.zeros(0)

    def __call__(self) -> None:
        self.rig.reset(self.q_arm, self.q_hand)
        if self.task is not None:
            self.task.reset()
            self.placement = self.task.state()
        self.resets += 1


@dataclass(frozen=True)
class OperatorHooks:
    """What the simulated operator needs to know about a task: which bodies it grasps, its key hand
    postures (for shaping the glove like the robot's hand), whether the object is held up and still graspable."""

    watch: GraspWatch
    mirror_postures: tuple[NDArray[np.float64], ...] | None
    lifted: Callable[[], bool] | None
    graspable: Callable[[], bool] | None
    watch_misses: bool = False  # a hand closed on no object is a failure to rescue (pick tasks)


def sim_expert(spec: TaskSpec, seed: int = 0, noisy: bool = True) -> Expert:
    """The scripted expert of a simulated task; `noisy` varies each episode (demonstrations differ)."""
    if spec.name in ("pick_cube", "pick_lego"):
        from teleop.sim.pick_expert import PickCubeExpert, expert_config

        return PickCubeExpert(spec, expert_config(spec.name, noisy), seed=seed)
    if spec.name == "pick_place":
        from teleop.sim.pick_expert import expert_config
        from teleop.sim.place_expert import PickPlaceExpert, PlaceExpertConfig

        return PickPlaceExpert(spec, PlaceExpertConfig(pick=expert_config("pick_cube", noisy)), seed=seed)
    if spec.name == "pull_drawer":
        from teleop.sim.drawer_expert import PullDrawerExpert, noisy_config

        return PullDrawerExpert(spec, noisy_config() if noisy else None, seed=seed)
    if spec.name == "long_horizon":
        from teleop.sim import long_horizon_expert as lhe

        return lhe.LongHorizonExpert(spec, lhe.noisy_config() if noisy else None, seed=seed)
    raise ConfigError(f"no scripted expert for task {spec.name!r}; simulated: {SIMULATED_TASKS}")


def task_phase(task: SimTask) -> Callable[[], str] | None:
    """The task's own stage, for tasks that have stages (long_horizon: pull | place | close | done), else None."""
    from teleop.sim.long_horizon import LongHorizon

    if isinstance(task, LongHorizon):
        return lambda: task.stage
    return None


#: When the operator (and the stage probe) counts an object as off its rest: a pick's object lifted this far
#: above its rest [m], a drawer opened this far [m].
LIFTED_M = 0.015
OPENED_M = 0.01


def operator_hooks(rig: SimRig, spec: TaskSpec, task: SimTask) -> OperatorHooks:
    from teleop.sim.operator import GraspWatch

    if spec.name in PICK_TASKS:
        from teleop.sim import pick_expert as pe
        from teleop.sim.place import PickPlace
        from teleop.sim.tasks import PickCube

        assert isinstance(task, PickCube)
        rest_z = float(task.state()[2])
        lo, hi = task.placement_region()

        def lifted() -> bool:
            return bool(task.state()[2] > rest_z + LIFTED_M)

        def graspable() -> bool:  # on the table, where the hand can reach it (and, pick_place, not placed)
            p = task.state()[:3]
            if isinstance(task, PickPlace) and task.in_target(p[:2]):
                return False  # put down where it belongs: a release, not a drop
            return bool(p[2] > rest_z - 0.01 and np.all(p[:2] >= lo - 0.02) and np.all(p[:2] <= hi + 0.02))

        return OperatorHooks(
            GraspWatch(rig, (task.config.body,)),
            (pe.ERGO_OPEN, pe.ERGO_PREGRASP, pe.ERGO_GRASP),
            lifted,
            graspable,
            watch_misses=True,
        )
    if spec.name == "pull_drawer":
        from teleop.sim import drawer_expert as de

        names = [mujoco.mj_id2name(rig.model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(rig.model.nbody)]
        handle = tuple(n for n in names if "handle" in n) or tuple(n for n in names if "drawer" in n)

        def opened() -> bool:
            return bool(task.state()[3] > OPENED_M)

        return OperatorHooks(GraspWatch(rig, handle), de.MIRROR_POSTURES, opened, None)
    if spec.name == "long_horizon":
        return _long_horizon_hooks(rig, task)
    raise ConfigError(f"no operator hooks for task {spec.name!r}")


def _long_horizon_hooks(rig: SimRig, task: SimTask) -> OperatorHooks:
    """`long_horizon`: the operator watches the cube and the drawer (its hand links touching either).

    Held: the cube carried (off the riser, not yet in the drawer), or the drawer being pulled (stage
    ``pull``: opened by more than 1 cm, less than `open_m`). Graspable (a lost hold worth a rescue): during
    the pull, a hook that slipped off the bar; afterwards the cube on the riser or above it (a cube let go
    of over the riser is still in the air when the hold is lost: it falls back onto it, as the pick's rule
    counts a cube above the table), and only once the hand has let go of the drawer (the hold on the bar
    ends, by design, when the opening passes `open_m`: that is the pull done, not a drop). A cube in the
    drawer, on the table or on the floor, or over them, is nothing to rescue.
    Failed closures (`watch_misses`) are judged on the pick's pre-grasp -> grasp path."""
    from teleop.sim import long_horizon_expert as lhe
    from teleop.sim.long_horizon import LongHorizon
    from teleop.sim.operator import GraspWatch

    assert isinstance(task, LongHorizon)
    c = task.config
    on_drawer = GraspWatch(rig, (f"{c.drawer}_drawer",))

    def lifted() -> bool:
        if task.cube_in_drawer():
            return False
        carried = float(task.cube_pos[2]) > task.riser_rest_z + LIFTED_M
        return carried or (task.stage == "pull" and task.opening > OPENED_M)

    riser_xy, riser_half_xy = np.asarray(task.riser.center_xy), np.asarray(task.riser.size[:2]) / 2

    def on_or_over_riser() -> bool:  # resting on its top, or above it (falling back onto it)
        p = task.cube_pos
        over = bool(np.all(np.abs(p[:2] - riser_xy) <= riser_half_xy))
        return over and float(p[2]) >= task.riser_rest_z - c.rest_tol_m

    def graspable() -> bool:
        if task.cube_in_drawer():
            return False
        if task.stage == "pull":
            return True
        return on_or_over_riser() and on_drawer.links_touching() == 0

    return OperatorHooks(
        GraspWatch(rig, (c.cube, f"{c.drawer}_drawer")), lhe.MIRROR_POSTURES, lifted, graspable, watch_misses=True
    )
