"""pick_lego: the brick (an irregular, non-convex object), its task, the expert's grasp, demonstrations through the
real device path."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.sim.brick import PITCH_M, Brick
from teleop.sim.pick_expert import PickHarness, cube_hand_contacts, evaluate_expert, expert_config, run_episode
from teleop.sim.registry import sim_expert, sim_scene, sim_task
from teleop.sim.rig import SimRig
from teleop.sim.tasks import BRICK_GRASP_OFFSET_M, PickCube, pick_config
from teleop.workspace import SIMULATED_TASKS, task_spec

TASK = task_spec("pick_lego")


def _brick_geoms(model: mujoco.MjModel) -> list[int]:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "brick")
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]


def test_brick_is_a_hollow_studded_shell_of_abs() -> None:
    scene = sim_scene("pick_lego")
    m = scene.model
    geoms = _brick_geoms(m)
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms}
    assert len(geoms) == 1 + 4 + 8 + 3 and {"brick_top", "brick_wall_py", "brick_stud7", "brick_tube2"} <= names
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "brick")
    # The shell's volume by hand: top 64x32x2.5, walls (2 x 64 + 2 x 27) x 2.5 x 21.5, 8 studs, 3 tubes [mm^3].
    b = Brick()
    wall_h = b.height - b.wall
    v = (64 * 32 * 2.5 + (2 * 64 + 2 * 27) * 2.5 * wall_h * 1e3) * 1e-9
    v += 8 * np.pi * b.stud_radius**2 * b.stud_height + 3 * np.pi * b.tube_radius**2 * wall_h
    assert m.body_mass[bid] == pytest.approx(1050.0 * v, rel=1e-6)
    assert 0.02 < m.body_mass[bid] < 0.04
    assert b.size == (4 * PITCH_M, 2 * PITCH_M, 0.024)
    # Open underneath: the point 5 mm above the brick's bottom, between the walls and the tubes, is outside every geom.
    rig = SimRig(scene)
    mujoco.mj_forward(m, rig.data)
    p = rig.data.xpos[bid] + np.array([0.008, 0.0, -0.012 + 0.005])
    for g in geoms:
        d = rig.data
        local = d.geom_xmat[g].reshape(3, 3).T @ (p - d.geom_xpos[g])
        size = m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            assert np.any(np.abs(local) > size)
        else:
            assert np.hypot(local[0], local[1]) > size[0] or abs(local[2]) > size[1]


def test_brick_rests_flat_and_its_task_judges_from_the_simulator() -> None:
    rig = SimRig(sim_scene("pick_lego"))
    task = sim_task(rig, TASK, seed=2)
    assert isinstance(task, PickCube) and task.config.body == "brick"
    rest = task.state()
    rig.step(500)  # 1 s on the table: it stays put
    np.testing.assert_allclose(task.state()[:3], rest[:3], atol=5e-4)
    arm, hand = rig.arm.state(), rig.hand.state()
    assert not task(arm, hand).done
    rig.data.qpos[task._qadr + 2] = rest[2] + 0.06
    mujoco.mj_forward(rig.model, rig.data)
    fb = task(arm, hand)
    assert fb.done and fb.outcome is Outcome.SUCCESS
    lo, hi = task.placement_region()
    spots = np.array([task.reset() for _ in range(100)])
    assert np.all(spots >= lo - 1e-12) and np.all(spots <= hi + 1e-12)
    flange = spots - np.asarray(BRICK_GRASP_OFFSET_M)  # the grasping flange stays 1 cm inside the box
    assert np.all(flange >= np.asarray(TASK.workspace.lo[:2]) + 0.01 - 1e-9)
    assert np.all(flange <= np.asarray(TASK.workspace.hi[:2]) - 0.01 + 1e-9)


def test_expert_grasps_the_brick_across_its_narrow_side() -> None:
    r = evaluate_expert(
        6, seed=10, config=expert_config("pick_lego", noisy=True), task=TASK,
        scene_overrides={"objects": (Brick(),)}, pick=pick_config("pick_lego"),
    )  # fmt: skip
    assert r["successes"] >= 5, r["failures"]
    assert r["min_margin_m"] > 0.009 and r["max_penetration_m"] < 0.008
    h = PickHarness(TASK, seed=4, scene=sim_scene("pick_lego"), pick=pick_config("pick_lego"))
    ep = run_episode(h, sim_expert(TASK, seed=4, noisy=False))  # type: ignore[arg-type]
    assert ep.success, ep.reason
    touching = set(cube_hand_contacts(h.rig, "brick"))
    assert "hand/th_pad" in touching and ({"hand/if_pad", "hand/mf_pad"} & touching), touching


def test_pick_lego_is_simulated_and_its_brick_validated() -> None:
    assert "pick_lego" in SIMULATED_TASKS
    for bad in ({"studs": (0, 2)}, {"height": 0.5}, {"wall": 0.0}, {"stud_radius": 0.01}, {"density": 1.0}):
        with pytest.raises(ConfigError):
            Brick(**bad)  # type: ignore[arg-type]


def test_whirl_demos_pick_lego_through_the_devices(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from teleop.record.reader import load_transitions, session_files
    from tools.cli import main

    assert main(["demos", "--task", "pick_lego", "--n", "2", "--output", str(tmp_path)]) == 0
    batch = load_transitions(session_files(tmp_path), outcomes=("success",))
    assert len(batch.episodes) == 2 and batch.label.mean() > 0.95
    assert batch.obs.shape[1] == 36 + 7  # proprio + the brick's pose
