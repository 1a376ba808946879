"""long_horizon: the scene (narrow cabinet, riser, cube), the stages and the end-to-end outcome set from the
simulator state, the reset, the expert's pull-place-close, demonstrations through the real device path."""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.action import ACTION_DIM, ARM_POS, ARM_ROT, HAND
from teleop.episode import Outcome
from teleop.mux import PolicyOutput, Transition
from teleop.sim.long_horizon import (
    CUBE_GRASP_OFFSET_M,
    LONG_HORIZON_DRAWER,
    RISER_CENTER_XY,
    TASK_STATE_DIM,
    LongHorizon,
    LongHorizonConfig,
    Riser,
    long_horizon_scene,
)
from teleop.sim.long_horizon_expert import (
    LongHorizonExpert,
    LongHorizonExpertConfig,
    LongHorizonHarness,
    evaluate_expert,
    noisy_config,
    run_episode,
)
from teleop.sim.registry import operator_hooks, sim_expert, sim_scene, sim_task, solve_reset_posture
from teleop.sim.rig import SimRig
from teleop.sink import LoopSink
from teleop.workspace import SIMULATED_TASKS, task_spec

TASK = task_spec("long_horizon")


@pytest.fixture(scope="module")
def rig() -> SimRig:
    r = SimRig(long_horizon_scene(cameras=False))
    r.reset(solve_reset_posture(r, TASK.T_reset))
    return r


def _put_cube(task: LongHorizon, p: np.ndarray) -> None:
    d = task.rig.data
    d.qpos[task._qadr : task._qadr + 3] = p
    d.qvel[task._dadr : task._dadr + 6] = 0.0
    mujoco.mj_forward(task.rig.model, d)


def _set_opening(task: LongHorizon, opening: float, cube_x_drawer: float | None = None) -> None:
    """Slide the drawer to `opening` [m] (teleported); the cube (a free body) stays where it is unless
    `cube_x_drawer` puts it back inside, at that drawer-frame x [m]."""
    task.rig.data.qpos[task.pull._qadr] = opening
    mujoco.mj_forward(task.rig.model, task.rig.data)
    if cube_x_drawer is not None:
        _put_cube(task, _in_drawer_world(task, cube_x_drawer))


def _in_drawer_world(task: LongHorizon, x_drawer: float) -> np.ndarray:
    """World position of a cube resting in the drawer at drawer-frame x `x_drawer`, on its centre line."""
    d = task.rig.data
    R = d.xmat[task._drawer_bid].reshape(3, 3)
    p = d.xpos[task._drawer_bid] + R @ np.array([x_drawer, 0.0, 0.0])
    return np.array([p[0], p[1], task.drawer_rest_z])


def _feedback(task: LongHorizon, rig: SimRig):  # type: ignore[no-untyped-def]
    return task(rig.arm.state(), rig.hand.state())


def test_scene_builds_with_the_riser_and_the_cube_clear_of_the_cabinet(rig: SimRig) -> None:
    assert set(rig.scene.object_bodies) == {"drawer", "riser", "cube"}
    task = LongHorizon(rig, TASK, seed=0)
    s = task.state()
    assert s.shape == (TASK_STATE_DIM,)
    np.testing.assert_allclose(s[:3], LONG_HORIZON_DRAWER.handle_world(task.pull.cabinet_xy), atol=1e-9)
    assert task.riser_rest_z == pytest.approx(Riser().top_z + 0.025)
    # the flange's grasp height (cube centre + 0.18 m) is above the workspace floor with the expert's margin
    assert task.riser_rest_z + 0.18 >= TASK.workspace.lo[2] + 0.011
    rig.step(100)  # nothing moves by itself: the cube stands on the riser, the drawer stays shut
    assert task.cube_on_riser() and task.opening < 1e-4 and task.stage == "pull"
    assert not _feedback(task, rig).done


def test_success_only_when_opened_cube_inside_closed_and_let_go(rig: SimRig) -> None:
    task = LongHorizon(rig, TASK, seed=1)
    task.reset()
    c = task.config
    # closed without ever opening, cube still on the riser: nothing
    assert not _feedback(task, rig).done and task.stage == "pull"
    _set_opening(task, 0.15)
    assert task.stage == "place" and not _feedback(task, rig).done  # opened, the cube not in yet
    x = 0.15 - c.place_in_front_m
    _put_cube(task, _in_drawer_world(task, x))
    assert task.cube_in_drawer() and task.stage == "close"
    assert not _feedback(task, rig).done  # inside, but the drawer still open
    _set_opening(task, c.closed_m + 0.005, x)
    assert task.cube_in_drawer() and not _feedback(task, rig).done  # not shut enough
    _set_opening(task, c.closed_m * 0.5, x)
    fb = _feedback(task, rig)
    assert fb.done and fb.reward == 1.0 and fb.outcome is Outcome.SUCCESS and task.stage == "done"


def test_no_success_when_closed_without_the_cube_or_never_opened(rig: SimRig) -> None:
    task = LongHorizon(rig, TASK, seed=2)
    task.reset()
    _set_opening(task, 0.15)
    assert not _feedback(task, rig).done
    _set_opening(task, 0.0)  # opened and shut again with the cube still on the riser
    fb = _feedback(task, rig)
    assert not fb.done and task.stage == "place" and task.cube_on_riser()
    # a cube held above the (shut) drawer's floor height but outside its box: not inside
    _put_cube(task, np.array([*task.cube_pos[:2], task.drawer_rest_z]))
    assert not task.cube_in_drawer()
    # the cube in the drawer's box while the drawer was never opened past `open_m` in this episode
    task.reset()
    _set_opening(task, 0.10, 0.05)
    _set_opening(task, 0.0, 0.05)
    assert task.cube_in_drawer() and not task.opened and not _feedback(task, rig).done


def test_no_success_while_the_hand_touches_the_cube() -> None:
    rig = SimRig(long_horizon_scene(cameras=False))
    task = LongHorizon(rig, TASK, seed=3)
    task.reset()
    _set_opening(task, 0.15)
    assert task.opened
    _put_cube(task, _in_drawer_world(task, 0.07))
    _set_opening(task, 0.0, 0.07)
    rig.step(20)
    assert task.cube_in_drawer() and _feedback(task, rig).outcome is Outcome.SUCCESS
    orig = task.hand_touching_cube
    task.hand_touching_cube = lambda: True  # type: ignore[method-assign]
    try:
        assert not _feedback(task, rig).done
    finally:
        task.hand_touching_cube = orig  # type: ignore[method-assign]


def test_failure_when_the_cube_falls_off_the_table_or_the_riser(rig: SimRig) -> None:
    task = LongHorizon(rig, TASK, seed=4)
    task.reset()
    _put_cube(task, np.array([0.4, -0.3, -0.05]))  # below the table top: fell off
    fb = _feedback(task, rig)
    assert fb.done and fb.outcome is Outcome.FAILURE and fb.reward == 0.0
    task.reset()
    _put_cube(task, np.array([0.4, 0.2, 0.025]))  # on the table beside the riser: out of the flange's reach
    fb = _feedback(task, rig)
    assert fb.done and fb.outcome is Outcome.FAILURE
    task.reset()
    _put_cube(task, np.array([*task.cube_pos[:2], 0.15]))  # carried up in the air: nothing yet
    assert not _feedback(task, rig).done


def test_reset_is_reproducible_randomised_and_closes_the_drawer(rig: SimRig) -> None:
    a, b = LongHorizon(rig, TASK, seed=7), LongHorizon(rig, TASK, seed=7)
    spots_a, spots_b = [], []
    for _ in range(30):
        spots_a.append((a.reset(), a.pull.cabinet_xy))
    for _ in range(30):
        spots_b.append((b.reset(), b.pull.cabinet_xy))
    cube_a = np.array([s[0] for s in spots_a])
    cab_a = np.array([s[1] for s in spots_a])
    np.testing.assert_array_equal(cube_a, np.array([s[0] for s in spots_b]))
    r = TASK.object_randomization_m
    off = cube_a - np.asarray(RISER_CENTER_XY)
    assert np.all(np.abs(off) <= r + 1e-12) and off.std(axis=0).min() > 0.02  # +-5 cm per axis
    lim = a.randomization_limits()
    assert np.all(np.abs(cab_a - np.asarray(LONG_HORIZON_DRAWER.pos)) <= lim + 1e-12)
    _set_opening(a, 0.12)
    _put_cube(a, _in_drawer_world(a, 0.05))
    a.reset()
    assert a.opening == 0.0 and a.cube_on_riser() and not a.opened and a.stage == "pull"


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="open_m"):
        LongHorizonConfig(open_m=0.5)
    with pytest.raises(ConfigError, match="closed_m"):
        LongHorizonConfig(closed_m=0.2)
    with pytest.raises(ConfigError, match="riser size"):
        Riser(size=(0.2, 0.2, 0.5))
    with pytest.raises(ConfigError, match="carry_z_m"):
        LongHorizonExpertConfig(carry_z_m=0.9)
    with pytest.raises(ConfigError, match="place_open_m"):
        LongHorizonExpertConfig(place_open_m=0.1)  # below the task's open_m
    with pytest.raises(ConfigError, match="regrasp_xy_m"):
        LongHorizonExpertConfig(regrasp_xy_m=0.1)  # a pick straight from 10 cm off could sweep the hand low


def test_expert_pulls_places_and_closes_in_one_episode() -> None:
    h = LongHorizonHarness(TASK, seed=11)
    expert = LongHorizonExpert(TASK, noisy_config(), seed=11)
    ep = run_episode(h, expert)
    assert ep.success, ep.reason
    assert ep.steps < TASK.horizon and ep.min_margin_m > 0.0  # the flange never left the workspace box
    order = ["pull", "pick_close", "carry", "let_go", "push"]
    assert all(p in ep.phases for p in order) and [ep.phases[p] for p in order] == sorted(ep.phases[p] for p in order)
    assert h.lh.opened and h.lh.cube_in_drawer() and h.lh.opening <= h.lh.config.closed_m


def test_expert_resumes_from_the_stage_the_scene_shows(rig: SimRig) -> None:
    task = LongHorizon(rig, TASK, seed=5)
    task.reset()
    expert = LongHorizonExpert(TASK, seed=5)
    arm, hand = rig.arm.state(), rig.hand.state()
    assert expert(task.state(), arm, hand).phase == "approach"  # drawer shut: the pull
    _set_opening(task, 0.14)
    expert.reset()
    assert expert(task.state(), arm, hand).phase == "approach"  # opened, not far enough for the place: pull on
    _set_opening(task, 0.15)
    expert.reset()
    assert expert(task.state(), arm, hand).phase == "transit"  # opened: the pick
    # opened, the flange already over the cube's grasp pose (a rescue after a drop): the pick, without the transit
    T_over = arm.T_base_ee.copy()
    T_over[:3, 3] = (*(task.cube_pos[:2] - np.asarray(CUBE_GRASP_OFFSET_M[:2]) + 0.01), 0.28)
    expert.reset()
    assert expert(task.state(), replace(arm, T_base_ee=T_over), hand).phase == "pick_approach"
    T_over[0, 3] += 0.03  # 4 cm off: the transit (up to the carry height, then over)
    expert.reset()
    assert expert(task.state(), replace(arm, T_base_ee=T_over), hand).phase == "transit"
    _put_cube(task, _in_drawer_world(task, 0.07))
    expert.reset()
    assert expert.cube_in_drawer(task.state()) and expert(task.state(), arm, hand).phase == "close_approach"


def test_registry_wires_the_task_and_its_operator_hooks() -> None:
    assert "long_horizon" in SIMULATED_TASKS and TASK.horizon == 2100
    rig = SimRig(sim_scene("long_horizon"))
    task = sim_task(rig, TASK, seed=0)
    assert isinstance(task, LongHorizon)
    assert isinstance(sim_expert(TASK, seed=0), LongHorizonExpert)
    rig.reset(solve_reset_posture(rig, TASK.T_reset))  # (the home posture's hand would touch the opened drawer)
    task.reset()
    hooks = operator_hooks(rig, TASK, task)
    assert hooks.graspable is not None and hooks.lifted is not None and hooks.watch_misses
    assert hooks.graspable() and not hooks.lifted()  # the pull stage: a slipped hook is rescued
    _set_opening(task, 0.15)
    assert hooks.graspable() and not hooks.lifted()  # opened: the cube on the riser is graspable
    _put_cube(task, np.array([*task.cube_pos[:2], 0.2]))
    assert hooks.lifted()  # carried
    _put_cube(task, np.array([*RISER_CENTER_XY, 0.15]))
    assert hooks.graspable()  # let go of over the riser: it falls back onto it (a drop, seen as the hand lets go)
    _put_cube(task, np.array([RISER_CENTER_XY[0], RISER_CENTER_XY[1] - 0.15, 0.15]))
    assert not hooks.graspable()  # over the table beside the riser: it lands out of reach
    _put_cube(task, np.array([RISER_CENTER_XY[0], RISER_CENTER_XY[1] - 0.15, 0.025]))
    assert not hooks.graspable()  # on the table
    _put_cube(task, _in_drawer_world(task, 0.07))
    assert not hooks.graspable() and not hooks.lifted()  # put in: a release, not a drop


def test_evaluate_expert_summary() -> None:
    r = evaluate_expert(1, seed=5)
    assert r["episodes"] == 1 and r["successes"] == 1 and r["failures"] == [] and r["min_margin_m"] > 0.0


def test_whirl_demos_long_horizon_through_the_devices(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from teleop.record.reader import load_transitions, session_files
    from tools.cli import main

    assert main(["demos", "--task", "long_horizon", "--n", "1", "--output", str(tmp_path)]) == 0
    batch = load_transitions(session_files(tmp_path), outcomes=("success",))
    assert len(batch.episodes) == 1 and batch.reward.sum() == 1.0 and batch.done[-1]


def test_operator_hooks_see_no_drop_in_a_clean_expert_episode() -> None:
    """The hold on the bar ends when the pull is done and the hold on the cube when it is put in: neither is a
    drop for the operator's rule (held, then not held while graspable)."""
    from teleop.sim.operator import OperatorConfig

    h = LongHorizonHarness(TASK, seed=0)
    expert = LongHorizonExpert(TASK, noisy_config(), seed=0)
    h.reset()
    expert.reset()
    hooks = operator_hooks(h.rig, TASK, h.lh)
    assert hooks.lifted is not None and hooks.graspable is not None
    was_held, drops, held_in = False, [], set()
    for _ in range(TASK.horizon):
        cmd = expert(h.lh.state(), h.rig.arm.state(), h.rig.hand.state())
        h.step(cmd)
        held = hooks.watch.links_touching() >= OperatorConfig().held_links and hooks.lifted()
        if held:
            held_in.add(cmd.phase)
        if was_held and not held and hooks.graspable():
            drops.append(cmd.phase)
        was_held = held
        if h.lh(h.rig.arm.state(), h.rig.hand.state()).done:
            break
    assert h.lh.stage == "done" and drops == []
    assert {"pull", "carry"} <= held_in  # it did see both holds


# --- the simulated operator's rescues on long_horizon, through the whole device path (run_sim_session) --------


class _Transitions(LoopSink):
    def __init__(self) -> None:
        self.items: list[Transition] = []

    def transition(self, tr: Transition) -> None:
        self.items.append(tr)


class LongHorizonExpertPolicy:
    """The long_horizon expert's plan as a policy: its flange target, and its glove posture retargeted (the hand
    targets an operator's glove would give)."""

    def __init__(self, seed: int = 0) -> None:
        from calibration.calibration import Calibration
        from retarget import make_retargeter
        from retarget.synthetic_glove import HumanHand

        self.expert = LongHorizonExpert(TASK, seed=seed)
        self.retargeter = make_retargeter("hybrid", Calibration.nominal())
        self.human = HumanHand()
        self.t = 0.0  # [s] (the retargeter's and the expert's clock: 20 Hz steps)

    def reset(self) -> None:
        self.expert.reset()

    def plan(self, obs: np.ndarray) -> np.ndarray:
        from expert_policy import expert_action

        self.t += 0.05
        return expert_action(self.expert, self.retargeter, self.human, self.t, obs, TASK.R_reset, TASK_STATE_DIM)

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        a = self.plan(obs)
        return PolicyOutput(a, prior_action=a.copy())


#: obs indices (teleop.observation): flange position [m], drawer opening [m], cube centre [m] (base frame)
_EE, _OPENING, _CUBE = slice(14, 17), 36 + 3, slice(36 + 4, 36 + 7)


class DroppingPolicy(LongHorizonExpertPolicy):
    """Does the task like the expert (pull, then the pick) until the cube is 2.5 cm off the riser, then stops and
    opens its fingers (the thumb stays): the cube falls back onto the riser, outside the opened drawer and still
    graspable. Once it is up again (the operator's re-grasp) the policy carries on with the plan where it
    stopped (carry, place, close)."""

    def __init__(self) -> None:
        super().__init__()
        self.rest_z = Riser().top_z + 0.025  # [m] the cube's centre on the riser
        self.k = 0  # 20 Hz steps (= transition index: the policy runs during takeovers too)
        self.drop_step: int | None = None
        self.resume_step: int | None = None
        self._landed = False
        self._p_hold = np.zeros(3)

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        from calibration.reference import REFERENCE_Q

        z = float(obs[_CUBE][2])
        if self.drop_step is None:
            a = self.plan(obs)
            if self.expert.phase in ("pick_lift", "raise") and z > self.rest_z + 0.025:
                self.drop_step, self._p_hold = self.k, obs[_EE].copy()
        elif self.resume_step is not None:
            a = self.plan(obs)
        if self.drop_step is not None and self.resume_step is None:
            self._landed |= z < self.rest_z + 0.005
            if self._landed and z > self.rest_z + 0.015:
                self.resume_step = self.k
                a = self.plan(obs)
            else:  # stop and let go: the fingers open, the thumb stays
                a = np.empty(ACTION_DIM)
                a[ARM_POS], a[ARM_ROT] = self._p_hold, 0.0
                q = obs[20:36].copy()
                q[:12] = REFERENCE_Q["open"][:12]
                a[HAND] = q
        self.k += 1
        return PolicyOutput(a, prior_action=a.copy())


def _operator_drove(tr: Transition) -> bool:
    """The executed action is not the policy's (queried during takeovers too): the operator's command."""
    assert tr.policy_action is not None
    return not np.allclose(tr.action, tr.policy_action)


def _one_takeover(labels: np.ndarray) -> tuple[int, int]:
    """(first, last) transition index of the only human segment; fails unless there is exactly one."""
    human = np.flatnonzero(labels)
    assert len(human) > 0, "the operator never took over"
    first, last = int(human[0]), int(human[-1])
    assert np.all(labels[first : last + 1] == 1), "more than one takeover"
    return first, last


def test_operator_rescues_a_cube_dropped_back_onto_the_riser_and_releases_once_it_is_held() -> None:
    from teleop.sim.operator import OperatorConfig
    from tools.sim_session import SimSessionConfig, run_sim_session

    sink, policy = _Transitions(), DroppingPolicy()
    rep = run_sim_session(SimSessionConfig(task="long_horizon", episodes=1, seed=2), policy, sinks=(sink,))
    assert policy.drop_step is not None and policy.resume_step is not None
    assert rep.operator_takeovers == {"workspace": 0, "drop": 1, "miss": 0, "demo": 0} and rep.operator_gave_up == 0
    items = sink.items
    assert all(t.label_available for t in items)  # the pedal was live: the labels are supervision
    labels = np.array([t.label for t in items])
    first, last = _one_takeover(labels)
    ep = rep.episodes[0]
    assert ep.takeovers == 1 and ep.human_steps == last - first + 1
    assert ep.phase in ("place", "close", "done")  # the task's own stage at the end: past the pull
    z = np.array([t.obs[_CUBE][2] for t in items])
    rest, tol = policy.rest_z, LongHorizonConfig().rest_tol_m
    # The policy had opened the drawer and lifted the cube before it let go; nobody stepped in meanwhile.
    assert items[policy.drop_step].obs[_OPENING] >= LongHorizonConfig().open_m
    assert z[policy.drop_step] > rest + 0.025 and labels[: policy.drop_step + 1].sum() == 0
    # The press came after the operator's reaction time (it noticed the lost hold at the drop at the earliest) ...
    assert (first - policy.drop_step) * 0.05 >= OperatorConfig().reaction_delay_s[0] - 0.05
    # ... with the cube lying on the riser again: graspable (not in the drawer, not on the table).
    cube = items[first].obs[_CUBE]
    on_riser = np.all(np.abs(cube[:2] - np.asarray(RISER_CENTER_XY)) <= np.asarray(Riser().size[:2]) / 2)
    assert on_riser and abs(cube[2] - rest) <= tol
    # Through the devices (its commands are the executed actions, not the policy's open fingers) the operator
    # picked it up again, and let go of the pedal as soon as it was held: within a step of the cube's rise.
    assert any(_operator_drove(t) for t in items[first : last + 1])
    up = first + int(np.argmax(z[first:] > rest + 0.015))
    assert z[up] > rest + 0.015 and up <= last + 1 and last <= up + 1
    assert z[last + 1] > rest + 0.01  # still held when the policy took over again
    # It picked the cube up from where the hand was (over it): no detour up to the height for moves across the
    # drawer, so the rescue is a re-grasp, well inside the operator's patience.
    carry_z = LongHorizonExpertConfig().carry_z_m
    assert max(t.obs[_EE][2] for t in items[first : last + 1]) < carry_z - 0.1
    assert (last - first + 1) * 0.05 < OperatorConfig().max_takeover_s / 2
    # The episode went on under the policy (no second takeover): cube put in, drawer shut.
    assert ep.outcome == "success" and ep.steps > last + 1


class DriftThenTaskPolicy(LongHorizonExpertPolicy, LoopSink):
    """Pushes the flange straight up (+z) at ~5 cm/s from the reset pose, toward the workspace box's ceiling (a
    policy about to leave the box); once the operator has taken over and let go again it does the task like
    the expert. (A LoopSink: it follows the executed transitions, as `learning.online.AgentPolicy` does.)"""

    def __init__(self) -> None:
        super().__init__()
        self.drifting = True
        self._pressed = False

    def transition(self, tr: Transition) -> None:
        if self._pressed and not tr.label:
            self.drifting = False
        self._pressed = bool(tr.label)

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        if not self.drifting:
            return super().__call__(obs)
        a = np.empty(ACTION_DIM)
        a[ARM_POS] = obs[_EE] + np.array([0.0, 0.0, 0.01])
        a[ARM_ROT] = 0.0
        a[HAND] = obs[20:36]
        return PolicyOutput(a, prior_action=a.copy())


def test_operator_takes_over_before_the_box_ceiling_is_left_and_releases_inside() -> None:
    from teleop.sim.operator import OperatorConfig
    from tools.sim_session import SimSessionConfig, run_sim_session

    sink, policy = _Transitions(), DriftThenTaskPolicy()
    rep = run_sim_session(SimSessionConfig(task="long_horizon", episodes=1, seed=1), policy, sinks=(sink,))
    assert rep.operator_takeovers == {"workspace": 1, "drop": 0, "miss": 0, "demo": 0} and rep.operator_gave_up == 0
    items = sink.items
    labels = np.array([t.label for t in items])
    first, last = _one_takeover(labels)
    assert rep.episodes[0].takeovers == 1 and rep.episodes[0].human_steps == last - first + 1
    ee = np.stack([t.obs[_EE] for t in items])
    lo, hi = np.asarray(TASK.workspace.lo), np.asarray(TASK.workspace.hi)
    # Not preemptive: the policy drove up to the ceiling, the press came with the flange at it (reaction delay).
    assert first > 0 and ee[first - 1, 2] > hi[2] - 0.02
    cross = int(np.argmax(ee[:, 2] > hi[2]))
    assert ee[cross, 2] > hi[2] and (first - cross) * 0.05 <= OperatorConfig().reaction_delay_s[1] + 0.1
    # Never past the mux's hard box (task box + 3 cm), and the drift stopped by the takeover: a small overshoot.
    assert ee[:, 2].max() < hi[2] + 0.02
    # While the operator drives (its SpaceMouse command is the action): back down into the box ...
    assert ee[last, 2] < ee[first, 2] and all(_operator_drove(t) for t in items[first:last])
    # ... released inside, by its release margin, and the policy had it from there on (no second takeover).
    m = OperatorConfig().release_margin_m
    assert np.all(ee[last + 1] >= lo) and ee[last + 1, 2] <= hi[2] - m + 0.005
    assert not policy.drifting and rep.episodes[0].outcome == "success"
