"""The simulated `pull_drawer` task: the cabinet and its slide joint, the task feedback and reset, the expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.sim.drawer import TASK_STATE_DIM, Drawer, PullDrawer, PullDrawerConfig, drawer_scene
from teleop.sim.drawer_expert import DrawerHarness, PullDrawerExpert, evaluate_expert, noisy_config, run_episode
from teleop.sim.registry import solve_reset_posture
from teleop.sim.rig import SimRig
from teleop.workspace import task_spec

TASK = task_spec("pull_drawer")


@pytest.fixture(scope="module")
def rig() -> SimRig:
    r = SimRig(drawer_scene(cameras=False))
    r.reset(solve_reset_posture(r, TASK.T_reset))
    return r


def _id(rig: SimRig, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(rig.model, kind, name)
    assert i >= 0, name
    return i


def test_scene_builds_with_a_documented_slide(rig: SimRig) -> None:
    m = rig.model
    d = Drawer()
    assert "drawer" in rig.scene.object_bodies
    assert m.body_mocapid[_id(rig, mujoco.mjtObj.mjOBJ_BODY, "drawer")] >= 0  # the cabinet is a mocap body
    j = _id(rig, mujoco.mjtObj.mjOBJ_JOINT, "drawer_slide")
    assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE and m.jnt_limited[j]
    np.testing.assert_allclose(m.jnt_range[j], (0.0, d.slide_range))
    assert d.slide_range == pytest.approx(0.20)
    dof = m.jnt_dofadr[j]
    assert m.dof_damping[dof] > 0 and m.dof_frictionloss[dof] > 0
    for g in ("drawer_handle", "drawer_front", "drawer_carcass_top"):
        _id(rig, mujoco.mjtObj.mjOBJ_GEOM, g)
    # The handle is where the dataclass says, and high enough for a flange above z = 0.38 m.
    site = _id(rig, mujoco.mjtObj.mjOBJ_SITE, "drawer_handle_site")
    np.testing.assert_allclose(rig.data.site_xpos[site], d.handle_world(), atol=1e-9)
    assert d.handle_height + 0.165 > TASK.workspace.lo[2] + 0.04


def test_drawer_validation() -> None:
    with pytest.raises(ConfigError):
        Drawer(slide_range=0.5)
    with pytest.raises(ConfigError):
        Drawer(handle_height=0.5)
    with pytest.raises(ConfigError):
        Drawer(name="")
    with pytest.raises(ConfigError):
        PullDrawerConfig(success_m=0.0)


def test_slide_opens_when_pulled_and_stops_at_its_range(rig: SimRig) -> None:
    pull = PullDrawer(rig, TASK, seed=0)
    body = _id(rig, mujoco.mjtObj.mjOBJ_BODY, "drawer_drawer")
    direction = pull.drawer.pull_direction
    rig.reset(solve_reset_posture(rig, TASK.T_reset))
    pull.reset()
    try:
        rig.data.xfrc_applied[body, :3] = 1.0 * direction  # below the 2 N friction loss: it stays shut
        rig.step(250)
        assert pull.opening < 0.002
        rig.data.xfrc_applied[body, :3] = 4.0 * direction  # (4 - 2) N / 5 N s/m: 0.4 m/s
        rig.step(250)
        assert 0.03 < pull.opening < Drawer().slide_range
        rig.step(1500)
        assert pull.opening == pytest.approx(Drawer().slide_range, abs=0.005)  # at the joint limit
        np.testing.assert_allclose(
            pull.handle_pos - Drawer().handle_world(pull.cabinet_xy), pull.opening * direction, atol=0.003
        )
    finally:
        rig.data.xfrc_applied[body] = 0.0


def test_feedback_reports_success_only_past_the_distance(rig: SimRig) -> None:
    pull = PullDrawer(rig, TASK, seed=1)
    pull.reset()
    arm, hand = rig.arm.state(), rig.hand.state()
    s = pull.state()
    assert s.shape == (TASK_STATE_DIM,) and s[3] == 0.0
    fb = pull(arm, hand)
    assert not fb.done and fb.reward == 0.0
    for opening, done in ((0.05, False), (0.0995, False), (0.10, True), (0.15, True)):
        rig.data.qpos[pull._qadr] = opening
        mujoco.mj_forward(rig.model, rig.data)
        fb = pull(arm, hand)
        assert fb.done is done and fb.reward == (1.0 if done else 0.0)
        assert fb.outcome is (Outcome.SUCCESS if done else None)
        assert pull.state()[3] == pytest.approx(opening)


def test_reset_is_reproducible_and_within_range(rig: SimRig) -> None:
    a, b = PullDrawer(rig, TASK, seed=7), PullDrawer(rig, TASK, seed=7)
    spots_a = np.array([a.reset() for _ in range(40)])
    spots_b = np.array([b.reset() for _ in range(40)])
    np.testing.assert_array_equal(spots_a, spots_b)
    other = np.array([PullDrawer(rig, TASK, seed=8).reset() for _ in range(3)])
    assert not np.allclose(other, spots_a[:3])
    off = spots_a - np.asarray(Drawer().pos)
    lim = a.randomization_limits()
    assert np.all(np.abs(off) <= lim + 1e-12) and np.all(lim <= TASK.object_randomization_m)
    assert lim[1] == pytest.approx(TASK.object_randomization_m) and off[:, 1].std() > 0.02  # randomised across
    rig.data.qpos[a._qadr] = 0.08
    a.reset()
    assert a.opening == 0.0 and rig.data.qvel[a._dadr] == 0.0
    np.testing.assert_allclose(a.state()[:3], Drawer().handle_world(a.cabinet_xy), atol=1e-9)


def test_expert_opens_the_drawer() -> None:
    h = DrawerHarness(TASK, seed=3)
    expert = PullDrawerExpert(TASK, noisy_config(), seed=3)
    episodes = [run_episode(h, expert) for _ in range(10)]
    assert sum(e.success for e in episodes) >= 9, [e.reason for e in episodes]
    assert all(e.steps <= TASK.horizon for e in episodes)
    assert min(e.min_margin_m for e in episodes) > 0.0  # the flange never left the workspace box
    assert all("pull" in e.phases for e in episodes if e.success)  # opened by the hook, not by accident


def test_evaluate_expert_summary() -> None:
    r = evaluate_expert(2, seed=5)
    assert r["episodes"] == 2 and len(r["steps"]) == 2 and r["successes"] == 2
    assert r["min_margin_m"] > 0.0 and r["failures"] == []
