"""The deployment shift: a heavier object in the compiled model, refused where it means nothing."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.record.reader import session_files, session_metadata
from teleop.sim.registry import sim_scene
from teleop.sim.shift import SHIFT_BODIES, ObjectShift
from tools.experiment import LadderConfig
from tools.sim_session import HoldPolicy, SimSessionConfig, run_sim_session


def _resting_normal_force(model: mujoco.MjModel, body: int, seconds: float = 0.5) -> float:
    """The summed contact normal force [N] on `body` after it settles (nothing else touches it)."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    f6, total = np.zeros(6), 0.0
    for i in range(data.ncon):
        c = data.contact[i]
        if body in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]):
            mujoco.mj_contactForce(model, data, i, f6)
            total += f6[0]
    return total


@pytest.mark.parametrize("task", sorted(SHIFT_BODIES))
def test_mass_scale_scales_the_object_and_nothing_else(task: str) -> None:
    nominal = sim_scene(task).model
    model = sim_scene(task).model
    mass = ObjectShift(3.0).apply(model, task)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SHIFT_BODIES[task])
    assert mass == pytest.approx(3.0 * nominal.body_mass[body])
    np.testing.assert_allclose(model.body_inertia[body], 3.0 * nominal.body_inertia[body])
    others = np.arange(model.nbody) != body
    np.testing.assert_array_equal(model.body_mass[others], nominal.body_mass[others])
    np.testing.assert_array_equal(model.geom_friction, nominal.geom_friction)
    assert ObjectShift().apply(model, task) == pytest.approx(mass)  # the nominal shift changes nothing


def test_a_heavier_cube_presses_on_the_table_with_its_weight() -> None:
    model = sim_scene("pick_cube").model
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "cube")
    g = -model.opt.gravity[2]
    light = _resting_normal_force(model, body)
    assert light == pytest.approx(model.body_mass[body] * g, rel=0.02)
    mass = ObjectShift(4.0).apply(model, "pick_cube")
    assert _resting_normal_force(model, body) == pytest.approx(mass * g, rel=0.02)
    assert mass == pytest.approx(0.3)  # the 75 g cube, four times


@pytest.mark.parametrize("bad", [0.0, 0.05, 11.0, float("nan"), float("inf"), -2.0])
def test_a_mass_scale_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(ConfigError, match=r"mass_scale .* in \[0.1, 10\]"):
        ObjectShift(bad)


def test_a_shift_on_a_task_without_a_free_object_is_refused() -> None:
    model = sim_scene("pull_drawer").model
    with pytest.raises(ConfigError, match="pick task"):
        ObjectShift(2.0).apply(model, "pull_drawer")
    ObjectShift().apply(model, "pull_drawer")  # nominal: nothing to do anywhere
    with pytest.raises(ConfigError, match="object shift is for a pick task"):
        SimSessionConfig(task="pull_drawer", shift=ObjectShift(2.0))
    with pytest.raises(ConfigError, match="object shift is for a pick task"):
        LadderConfig(task="pull_drawer", object_mass_scale=2.0)
    with pytest.raises(ConfigError, match=r"--object-mass\) 20.0: mass_scale is a factor .* in \[0.1, 10\]"):
        LadderConfig(task="pick_cube", object_mass_scale=20.0)
    assert LadderConfig(task="pick_cube", object_mass_scale=3.0).shift == ObjectShift(3.0)


def test_a_session_meets_the_shifted_object_and_records_it(tmp_path: Path) -> None:
    cfg = SimSessionConfig(task="pick_cube", episodes=1, operator=False, record=str(tmp_path), shift=ObjectShift(2.0))
    run_sim_session(cfg, HoldPolicy())
    (path,) = session_files(tmp_path)
    assert "object mass 150 g (x2)" in session_metadata(path)["notes"]


def test_a_shifted_model_has_the_constants_of_one_compiled_heavier() -> None:
    """The solver's derived constants follow the mass: stale ones blew up a grasp of a 4x cube (2026-12-18)."""
    from teleop.sim.scene import Box, build_scene

    shifted = sim_scene("pick_cube").model
    ObjectShift(4.0).apply(shifted, "pick_cube")
    compiled = build_scene(objects=(Box(mass=4 * Box().mass),)).model
    for name in ("body_mass", "body_inertia", "body_invweight0", "dof_invweight0", "dof_M0"):
        np.testing.assert_allclose(getattr(shifted, name), getattr(compiled, name), rtol=1e-9, err_msg=name)


@pytest.mark.parametrize("task", sorted(SHIFT_BODIES))
def test_the_object_is_harder_to_push_by_the_factor(task: str) -> None:
    nominal = sim_scene(task).model
    model = sim_scene(task).model
    ObjectShift(2.5).apply(model, task)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SHIFT_BODIES[task])
    dofs = slice(int(model.body_dofadr[body]), int(model.body_dofadr[body]) + 6)  # its free joint
    np.testing.assert_allclose(model.dof_invweight0[dofs], nominal.dof_invweight0[dofs] / 2.5, rtol=1e-9)


def test_the_scripted_expert_lifts_a_4x_cube_without_a_physics_fault() -> None:
    cfg = SimSessionConfig(task="pick_cube", episodes=1, role="demonstrate", shift=ObjectShift(4.0))
    rep = run_sim_session(cfg)
    assert rep.faults == 0
    assert [e.outcome for e in rep.episodes] == ["success"]
