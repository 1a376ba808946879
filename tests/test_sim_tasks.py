"""Simulated task feedback: success and failure from the simulator state, resets, the observed task state."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.observation import TASK_STATE_DIMS, TASK_STATE_POSITIONS
from teleop.record import schema as S
from teleop.record.reader import read_session
from teleop.sim.pick_expert import (
    ERGO_GRASP,
    PickCubeExpert,
    PickExpertConfig,
    PickHarness,
    cube_hand_contacts,
    cube_penetration,
    evaluate_expert,
    run_episode,
)
from teleop.sim.registry import SIMULATED_TASKS, sim_scene, sim_task
from teleop.sim.rig import SimRig
from teleop.sim.tasks import GRASP_OFFSET_M, TASK_STATE_DIM, PickCube
from teleop.workspace import task_spec
from tools.teleop_run import TeleopRunConfig, run_teleop

TASK = task_spec("pick_cube")


def test_pick_cube_success_failure_and_reset() -> None:
    rig = SimRig()
    pick = PickCube(rig, TASK, seed=3)
    arm, hand = rig.arm.state(), rig.hand.state()
    assert pick(arm, hand).done is False and pick(arm, hand).reward == 0.0
    rest = pick.state()
    assert rest.shape == (TASK_STATE_DIM,)
    rig.data.qpos[pick._qadr + 2] = rest[2] + 0.06  # lifted 6 cm
    mujoco.mj_forward(rig.model, rig.data)
    fb = pick(arm, hand)
    assert fb.done and fb.reward == 1.0 and fb.outcome is Outcome.SUCCESS
    rig.data.qpos[pick._qadr + 2] = -0.1  # fell off the table
    fb = pick(arm, hand)
    assert fb.done and fb.reward == 0.0 and fb.outcome is Outcome.FAILURE
    spots = np.array([pick.reset() for _ in range(50)])
    centre = pick.placement_centre
    assert np.all(np.abs(spots - centre) <= TASK.object_randomization_m + 1e-12)
    assert spots.std(axis=0).min() > 0.03  # randomised, not fixed
    assert abs(pick.state()[2] - rest[2]) < 1e-12 and not pick(arm, hand).done


def test_teleop_observes_the_cube(tmp_path) -> None:
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=1.0, record=str(tmp_path)))
    s = read_session(report.recording)
    obs = np.array(s.messages[S.TRANSITION.topic][0]["obs"])
    assert obs.shape == (36 + TASK_STATE_DIM,)
    np.testing.assert_allclose(obs[36:39], (0.5, 0.0, 0.025), atol=0.01)  # the cube at its initial spot


def test_placements_inside_the_documented_region_and_reproducible() -> None:
    pick = PickCube(SimRig(), TASK, seed=7)
    lo, hi = pick.placement_region()
    # The documented region (teleop/sim/tasks.py): x 0.305..0.465, y -0.023..0.187 m.
    np.testing.assert_allclose(lo, (0.305, -0.023), atol=1e-9)
    np.testing.assert_allclose(hi, (0.465, 0.187), atol=1e-9)
    spots = np.array([pick.reset() for _ in range(200)])
    assert np.all(spots >= lo - 1e-12) and np.all(spots <= hi + 1e-12)
    assert np.all(np.abs(spots - pick.placement_centre) <= TASK.object_randomization_m + 1e-12)
    # The flange that grasps each spot lies 1 cm inside the workspace box.
    flange = spots - np.asarray(GRASP_OFFSET_M)
    assert np.all(flange >= np.asarray(TASK.workspace.lo[:2]) + 0.01 - 1e-9)
    assert np.all(flange <= np.asarray(TASK.workspace.hi[:2]) - 0.01 + 1e-9)
    assert (spots.max(axis=0) - spots.min(axis=0)).min() > 0.15  # spread over the region
    again = PickCube(SimRig(), TASK, seed=7)
    np.testing.assert_array_equal(spots, np.array([again.reset() for _ in range(200)]))
    other = PickCube(SimRig(), TASK, seed=8)
    assert not np.allclose(spots[:5], np.array([other.reset() for _ in range(5)]))


def test_expert_picks_random_placements() -> None:
    r = evaluate_expert(10, seed=0)
    assert r["successes"] >= 9, r["failures"]
    assert max(r["steps"]) < 200  # < 10 s at 20 Hz
    assert r["min_margin_m"] > 0.009  # commanded and measured flange ~1 cm inside the workspace box
    assert r["max_penetration_m"] < 0.005
    assert r["max_tilt_deg"] < 2.0  # the flange keeps the reset orientation


def test_noisy_expert_still_picks() -> None:
    cfg = PickExpertConfig(approach_noise_m=0.015, speed_noise=0.5, grasp_blend=1.0)
    r = evaluate_expert(4, seed=50, config=cfg)
    assert r["successes"] >= 3, r["failures"]
    assert r["min_margin_m"] > 0.009


def test_grasped_cube_is_held_by_contact_not_penetration() -> None:
    h = PickHarness(TASK, seed=3)
    expert = PickCubeExpert(TASK, seed=3)
    ep = run_episode(h, expert)
    assert ep.success, ep.reason
    z_lifted = h.pick.state()[2]
    # Keep holding the cube up for 1 s: it stays in the hand, on the finger pads.
    for _ in range(20):
        cmd = expert(h.pick.state(), h.rig.arm.state(), h.rig.hand.state())
        assert cmd.phase in ("lift", "done")
        h.step(cmd)
    z = h.pick.state()[2]
    assert z > 0.025 + 0.05 and z > z_lifted - 0.005
    touching = set(cube_hand_contacts(h.rig))
    assert {"hand/th_pad", "hand/if_pad"} <= touching, touching
    assert cube_penetration(h.rig) < 0.005
    table = mujoco.mj_name2id(h.rig.model, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    cube = mujoco.mj_name2id(h.rig.model, mujoco.mjtObj.mjOBJ_GEOM, "cube_geom")
    pairs = {(int(c.geom1), int(c.geom2)) for c in h.rig.data.contact[: h.rig.data.ncon]}
    assert (table, cube) not in pairs and (cube, table) not in pairs


def test_expert_commands_and_config() -> None:
    rig = SimRig()
    pick = PickCube(rig, TASK, seed=0)
    expert = PickCubeExpert(TASK, seed=0)
    cmd = expert(pick.state(), rig.arm.state(), rig.hand.state())
    assert cmd.p_target.shape == (3,) and cmd.ergonomics.shape == (20,) and cmd.phase == "approach"
    assert TASK.workspace.contains(cmd.p_target)
    assert ERGO_GRASP.shape == (20,) and np.all(np.abs(ERGO_GRASP) <= 90.0)
    for bad in ({"speed_scale": 0.0}, {"approach_noise_m": -0.01}, {"grasp_blend": 1.5}, {"close_steps": 0}):
        with pytest.raises(ConfigError):
            PickExpertConfig(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", SIMULATED_TASKS)
def test_task_state_positions_are_simulator_positions(name: str) -> None:
    """`TASK_STATE_POSITIONS` (what the relative prior measures from the flange): each names three entries of the
    task's state that are, in the arm's base frame, the position of a body or a site of the simulator."""
    rig = SimRig(sim_scene(name))
    task = sim_task(rig, task_spec(name), seed=1)
    assert task is not None
    task.reset()
    mujoco.mj_forward(rig.model, rig.data)
    state = task.state()
    assert state.shape == (TASK_STATE_DIMS[name],)
    T = rig.arm._T_base_world
    points = np.concatenate([rig.data.xpos, rig.data.site_xpos]) @ T[:3, :3].T + T[:3, 3]  # (bodies + sites, 3)
    for i in TASK_STATE_POSITIONS[name]:
        gap = np.linalg.norm(points - state[i : i + 3], axis=1).min()
        assert gap < 1e-9, (name, i, state)
