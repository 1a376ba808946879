"""pick_place: the target region, success only for a cube put down inside it and let go, placements off the
target, the expert's pick-carry-place, demonstrations through the real device path."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.sim.pick_expert import expert_config
from teleop.sim.place import PLACE_TARGET_HALF_M, PLACE_TARGET_XY, PickPlace, PickPlaceConfig, TargetMat
from teleop.sim.place_expert import PlaceExpertConfig, evaluate_place_expert
from teleop.sim.registry import operator_hooks, sim_scene, sim_task
from teleop.sim.rig import SimRig
from teleop.workspace import SIMULATED_TASKS, task_spec

TASK = task_spec("pick_place")


def _put(task: PickPlace, xy: tuple[float, float], z: float) -> None:
    d = task.rig.data
    d.qpos[task._qadr : task._qadr + 3] = (*xy, z)
    d.qvel[task._dadr : task._dadr + 6] = 0.0
    mujoco.mj_forward(task.rig.model, d)


def test_success_only_when_put_down_inside_the_target_and_let_go() -> None:
    rig = SimRig(sim_scene("pick_place"))
    task = sim_task(rig, TASK, seed=0)
    assert isinstance(task, PickPlace)
    arm, hand = rig.arm.state(), rig.hand.state()
    rest = float(task.state()[2])
    assert not task(arm, hand).done  # at its start spot, off the target
    _put(task, PLACE_TARGET_XY, rest)
    fb = task(arm, hand)
    assert fb.done and fb.reward == 1.0 and fb.outcome is Outcome.SUCCESS
    _put(task, PLACE_TARGET_XY, rest + 0.05)  # above the target (still carried): not yet
    assert not task(arm, hand).done
    edge = (PLACE_TARGET_XY[0] + PLACE_TARGET_HALF_M + 0.01, PLACE_TARGET_XY[1])
    _put(task, edge, rest)  # just outside the square
    assert not task(arm, hand).done
    rig.data.qvel[task._dadr] = 0.1  # inside but still sliding
    _put(task, PLACE_TARGET_XY, rest)
    rig.data.qvel[task._dadr] = 0.1
    assert not task(arm, hand).done
    _put(task, PLACE_TARGET_XY, -0.1)  # fell off the table
    fb = task(arm, hand)
    assert fb.done and fb.outcome is Outcome.FAILURE


def test_placements_never_on_the_target_and_the_target_is_visual_only() -> None:
    rig = SimRig(sim_scene("pick_place"))
    task = sim_task(rig, TASK, seed=3)
    assert isinstance(task, PickPlace)
    r = task.place.target_half_m + task.place.clear_m
    spots = np.array([task.reset() for _ in range(300)])
    assert np.all(np.any(np.abs(spots - np.asarray(PLACE_TARGET_XY)) > r, axis=1))
    lo, hi = task.placement_region()
    assert np.all(spots >= lo - 1e-12) and np.all(spots <= hi + 1e-12)
    g = mujoco.mj_name2id(rig.model, mujoco.mjtObj.mjOBJ_GEOM, "target_mat")
    assert g >= 0 and rig.model.geom_contype[g] == 0 and rig.model.geom_conaffinity[g] == 0
    # the place pose keeps the flange inside the workspace box
    flange = np.asarray(PLACE_TARGET_XY) - np.asarray(task.config.grasp_offset_m)
    assert TASK.workspace.contains(np.array([*flange, 0.25]))


def test_a_cube_put_down_in_the_target_is_not_graspable_for_the_operator() -> None:
    rig = SimRig(sim_scene("pick_place"))
    task = sim_task(rig, TASK, seed=0)
    assert isinstance(task, PickPlace)
    task.reset()
    hooks = operator_hooks(rig, TASK, task)
    assert hooks.graspable is not None and hooks.graspable()  # at a start spot: a drop there is rescued
    _put(task, PLACE_TARGET_XY, float(task.state()[2]))
    assert not hooks.graspable()  # put down where it belongs: a release, not a drop


def test_expert_picks_carries_and_places() -> None:
    r = evaluate_place_expert(4, seed=20, config=PlaceExpertConfig(pick=expert_config("pick_cube", noisy=True)))
    assert r["successes"] >= 3, r["failures"]
    assert max(r["steps"]) < TASK.horizon


def test_pick_place_is_simulated_and_validated() -> None:
    assert "pick_place" in SIMULATED_TASKS and TASK.horizon == 600
    with pytest.raises(ConfigError):
        TargetMat(half_m=0.0)
    with pytest.raises(ConfigError):
        PickPlaceConfig(rest_tol_m=0.0)
    with pytest.raises(ConfigError):
        PlaceExpertConfig(place_height_m=0.1)


def test_whirl_demos_pick_place_through_the_devices(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from teleop.record.reader import load_transitions, session_files
    from tools.cli import main

    assert main(["demos", "--task", "pick_place", "--n", "1", "--output", str(tmp_path)]) == 0
    batch = load_transitions(session_files(tmp_path), outcomes=("success",))
    assert len(batch.episodes) == 1 and batch.label.mean() > 0.95
    assert batch.reward.sum() == 1.0 and batch.done[-1]  # one success, at the end
