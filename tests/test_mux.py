"""The takeover mux through scripted takeover/release sequences, safety filters and watchdogs."""

from __future__ import annotations

import numpy as np
import pytest

from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError
from retarget.glove import GloveSample
from retarget.hybrid import HybridRetargeter
from retarget.synthetic_glove import SyntheticGlove
from teleop.action import (
    ACTION_DIM,
    HAND,
    action_to_pose,
    matrix_to_rotvec,
    pose_to_action,
    rotvec_to_matrix,
)
from teleop.interfaces import ArmState, HandState, SpaceMouseState
from teleop.mux import Mode, MuxConfig, PolicyOutput, TakeoverMux
from teleop.workspace import TASKS, task_spec

TASK = task_spec("pick_cube")
DT = 1.0 / 120.0


def arm_state(t: float, p=(0.4, 0.05, 0.35)) -> ArmState:
    T = TASK.T_reset.copy()
    T[:3, 3] = p
    return ArmState(t, np.zeros(7), np.zeros(7), T)


def hand_state(t: float, q=None) -> HandState:
    q = np.full(16, 0.3) if q is None else q
    return HandState(t, np.asarray(q, dtype=float), np.zeros(16), np.zeros(16))


def samples(seconds=2.0, t0=0.0) -> list[GloveSample]:
    return list(SyntheticGlove(seed=3).script([("open", 0.0, 0.2), ("power", 1.0, 0.5)], t0=t0).samples())[
        : int(seconds * 120)
    ]


class ConstPolicy:
    def __init__(self, a):
        self.a = np.asarray(a, dtype=float)
        self.calls = 0

    def __call__(self, obs):
        self.calls += 1
        return PolicyOutput(self.a.copy(), prior_action=self.a * 0.5)


def policy_action(p=(0.45, 0.0, 0.3), q_hand=0.5):
    T = TASK.T_reset.copy()
    T[:3, 3] = p
    return pose_to_action(T, np.full(16, q_hand), TASK.R_reset)


@pytest.fixture()
def mux():
    m = TakeoverMux(HybridRetargeter(), TASK)
    m.initialise(arm_state(0.0), hand_state(0.0))
    return m


def test_rotvec_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        w = rng.normal(size=3)
        w *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(w)
        R = rotvec_to_matrix(w)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(matrix_to_rotvec(R), w, atol=1e-6)
    w = np.array([0.0, 0.0, np.pi - 1e-7])
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(rotvec_to_matrix(w))), rotvec_to_matrix(w), atol=1e-6)


def test_action_pose_round_trip() -> None:
    T = TASK.T_reset.copy()
    T[:3, :3] = T[:3, :3] @ rotvec_to_matrix(np.array([0.1, -0.2, 0.3]))
    T[:3, 3] = (0.5, 0.1, 0.3)
    a = pose_to_action(T, np.linspace(0, 1, 16), TASK.R_reset)
    assert a.shape == (ACTION_DIM,)
    np.testing.assert_allclose(action_to_pose(a, TASK.R_reset), T, atol=1e-12)
    np.testing.assert_allclose(a[HAND], np.linspace(0, 1, 16))


def test_takeover_first_command_is_robot_pose_then_follows_glove(mux: TakeoverMux) -> None:
    gs = samples()
    q_robot = np.clip(np.linspace(0.1, 0.9, 16), Q_MIN, Q_MAX)
    hs = hand_state(gs[0].t, q_robot)
    mux.set_pedal(gs[0].t, True, arm_state(gs[0].t), hs)
    assert mux.mode is Mode.HUMAN and mux.takeovers == 1
    q0 = mux.hand_tick(gs[0].t, gs[0], hs)
    np.testing.assert_array_equal(q0, q_robot)  # no jump at the takeover
    # Later commands move by the retargeted increment (the glove closes into a power grasp):
    # the same stream through a retargeter seeded the way the rebase seeds it.
    ref = HybridRetargeter()
    anchor = ref.memoryless(gs[0])
    ref.reset()
    ref.seed(anchor)
    ref.retarget(gs[0])
    for s in gs[1:]:
        q = mux.hand_tick(s.t, s, hs)
        r = ref.retarget(s)
    expected = np.clip(q_robot + r.q - anchor, Q_MIN, Q_MAX)
    np.testing.assert_allclose(q, expected, atol=1e-9)  # the 8 rad/s rate limit has long caught up
    assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)


def test_a_takeover_on_a_non_finite_glove_sample_holds_and_rebases_on_the_next(mux: TakeoverMux) -> None:
    """The rebase anchor cannot come from a NaN sample (every later command would be NaN): the hand holds the
    robot's pose, the refusal is counted once, and the next sample anchors the rebase."""
    gs = samples(0.5)
    q_robot = np.clip(np.linspace(0.1, 0.9, 16), Q_MIN, Q_MAX)
    hs = hand_state(gs[0].t, q_robot)
    mux.set_pedal(gs[0].t, True, arm_state(gs[0].t), hs)
    ergo = gs[0].ergonomics.copy()
    ergo[4] = np.nan
    bad = GloveSample.trusted(gs[0].t, ergo, gs[0].tips)
    np.testing.assert_array_equal(mux.hand_tick(gs[0].t, bad, hs), q_robot)
    np.testing.assert_array_equal(mux.hand_tick(gs[0].t + 0.004, None, hs), q_robot)  # (not tried twice)
    assert mux.counters == {"rebase_non_finite_input": 1} and not mux.rebase.engaged
    np.testing.assert_array_equal(mux.hand_tick(gs[1].t, gs[1], hs), q_robot)  # the rebase: no jump
    assert mux.rebase.engaged and [e.kind for e in mux.events] == ["takeover", "rebase"]
    for s in gs[2:]:
        q = mux.hand_tick(s.t, s, hs)
    assert np.isfinite(q).all() and not np.array_equal(q, q_robot)


def test_labels_and_stored_actions(mux: TakeoverMux) -> None:
    pol = ConstPolicy(policy_action())
    gs = samples(1.0)
    arm = arm_state(0.0, p=(0.43, 0.0, 0.31))
    tr = mux.control_tick(0.0, np.zeros(36), arm, None, pol)
    assert tr.label == 0 and tr.mode is Mode.AUTONOMOUS
    np.testing.assert_allclose(tr.action, pol.a, atol=1e-12)
    np.testing.assert_allclose(tr.prior_action, pol.a * 0.5)
    # Take over: the arm target restarts at the measured pose and integrates the operator's twist.
    t = gs[0].t
    mux.set_pedal(t, True, arm, hand_state(t))
    mux.hand_tick(t, gs[0], hand_state(t))
    twist = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.2])
    sm = SpaceMouseState(t, twist, (False, False))
    tr = mux.control_tick(t, np.zeros(36), arm, sm, pol)
    assert tr.label == 1 and tr.mode is Mode.HUMAN
    np.testing.assert_allclose(tr.action[:3], arm.T_base_ee[:3, 3] + twist[:3] * 0.05, atol=1e-12)
    R = action_to_pose(tr.action, TASK.R_reset)[:3, :3]
    np.testing.assert_allclose(R, rotvec_to_matrix(twist[3:] * 0.05) @ arm.T_base_ee[:3, :3], atol=1e-12)
    np.testing.assert_allclose(tr.policy_action, pol.a)  # what the policy wanted is kept apart
    assert not np.allclose(tr.action, pol.a)
    # Release: the policy drives from the next tick.
    mux.set_pedal(t + 0.1, False, arm, hand_state(t))
    tr = mux.control_tick(t + 0.1, np.zeros(36), arm, sm, pol)
    assert tr.label == 0
    np.testing.assert_allclose(tr.action[HAND], pol.a[HAND])
    kinds = [e.kind for e in mux.events]
    assert kinds == ["takeover", "rebase", "release"]


def test_glove_watchdog_holds_the_hand(mux: TakeoverMux) -> None:
    gs = samples(1.0)
    hs = hand_state(0.0)
    mux.set_pedal(gs[0].t, True, arm_state(0.0), hs)
    for s in gs[:60]:
        q = mux.hand_tick(s.t, s, hs)
    t_last = gs[59].t
    held = [mux.hand_tick(t_last + 0.051 + i * DT, None, hs) for i in range(20)]
    assert all(np.array_equal(h, held[0]) for h in held)
    assert mux.counters["glove_stale_ticks"] == 20
    assert "glove_stale" in [e.kind for e in mux.events]
    # Within the threshold the last command is still tracked (no false stale).
    assert np.allclose(held[0], q, atol=8.0 * DT * 6)


def test_no_fresh_glove_at_takeover_holds_then_rebases(mux: TakeoverMux) -> None:
    gs = samples(1.0, t0=10.0)
    q_robot = np.full(16, 0.2)
    hs = hand_state(9.0, q_robot)
    mux.set_pedal(9.0, True, arm_state(9.0), hs)
    np.testing.assert_array_equal(mux.hand_tick(9.0, None, hs), np.clip(q_robot, Q_MIN, Q_MAX))
    q_now = np.full(16, 0.25)
    q = mux.hand_tick(gs[0].t, gs[0], hand_state(gs[0].t, q_now))
    np.testing.assert_array_equal(q, np.clip(q_now, Q_MIN, Q_MAX))  # anchored when the glove came back


def test_spacemouse_stale_gives_zero_twist(mux: TakeoverMux) -> None:
    arm = arm_state(0.0)
    mux.set_pedal(0.0, True, arm, hand_state(0.0))
    old = SpaceMouseState(-1.0, np.array([0.1, 0.1, 0.1, 0.0, 0.0, 0.0]), ())
    tr = mux.control_tick(0.0, np.zeros(36), arm, old, None)
    np.testing.assert_allclose(tr.action[:3], arm.T_base_ee[:3, 3])
    assert mux.counters["spacemouse_stale_ticks"] == 1


def test_a_non_finite_spacemouse_twist_moves_nothing(mux: TakeoverMux) -> None:
    arm = arm_state(0.0)
    mux.initialise(arm, hand_state(0.0))
    mux.set_pedal(0.0, True, arm, hand_state(0.0))
    for k, bad in enumerate((np.nan, np.inf)):
        twist = np.array([0.1, 0.0, 0.0, 0.0, 0.0, bad])
        tr = mux.control_tick(0.05 * k, np.zeros(36), arm, SpaceMouseState(0.05 * k, twist, ()), None)
        np.testing.assert_allclose(tr.action[:3], arm.T_base_ee[:3, 3])  # held, finite
        assert np.isfinite(mux.arm_target).all()
    assert mux.counters["non_finite_spacemouse"] == 2


def test_a_policy_that_raises_is_counted_and_the_arm_held(mux: TakeoverMux) -> None:
    """A policy's exception (a bug, an input it cannot take) holds the last target; one event per run of errors."""
    calls = [0]

    def flaky(obs: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if calls[0] in (2, 3):
            raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")
        return policy_action(p=(0.45, 0.0, 0.3))

    arm = arm_state(0.0, p=(0.45, 0.0, 0.3))
    first = mux.control_tick(0.0, np.zeros(36), arm, None, flaky)
    for k in (1, 2):
        tr = mux.control_tick(0.05 * k, np.zeros(36), arm, None, flaky)
        np.testing.assert_array_equal(tr.action[:6], first.action[:6])
        assert tr.policy_action is None
    mux.control_tick(0.15, np.zeros(36), arm, None, flaky)
    assert mux.counters == {"policy_error": 2}
    assert [e.kind for e in mux.events] == ["policy_error"] and "mat1 and mat2" in mux.last_policy_error


def test_the_hand_rate_limiter_never_takes_in_a_nan() -> None:
    from teleop.safety import HandRateLimiter

    lim = HandRateLimiter(8.0, 1 / 120)
    lim.reset(np.full(16, 0.3))
    q = np.full(16, 0.3)
    np.testing.assert_array_equal(lim(np.full(16, np.nan)), np.clip(q, Q_MIN, Q_MAX))
    lim.reset(np.full(16, np.inf))  # (kept: the previous pose)
    assert np.isfinite(lim(np.zeros(16))).all()


def test_workspace_clamp_and_lead_limit(mux: TakeoverMux) -> None:
    box = mux.hard_box
    arm = arm_state(0.0, p=(box.hi[0] - 0.01, 0.05, 0.35))
    far = policy_action(p=(box.hi[0] + 0.5, 0.05, 0.35))
    tr = mux.control_tick(0.0, np.zeros(36), arm, None, ConstPolicy(far))
    assert tr.clamped and tr.action[0] == pytest.approx(box.hi[0])
    assert box.hi[0] == pytest.approx(TASKS["pick_cube"].workspace.hi[0] + 0.03)
    # A target far from the measured flange is pulled within max_target_lead_m of it.
    tr = mux.control_tick(
        0.05, np.zeros(36), arm_state(0.05, p=(0.4, 0.0, 0.3)), None, ConstPolicy(policy_action((0.4, 0.0, 0.45)))
    )
    assert tr.clamped and np.linalg.norm(tr.action[:3] - (0.4, 0.0, 0.3)) == pytest.approx(0.05)


def test_bad_policy_action_holds_the_last_target(mux: TakeoverMux) -> None:
    good = ConstPolicy(policy_action())
    arm = arm_state(0.0)
    first = mux.control_tick(0.0, np.zeros(36), arm, None, good)
    for bad in (np.full(ACTION_DIM, np.nan), np.zeros(5), "left"):
        tr = mux.control_tick(0.05, np.zeros(36), arm, None, lambda obs, b=bad: b)
        np.testing.assert_allclose(tr.action, first.action)
        assert tr.policy_action is None
    assert mux.counters["bad_policy_action"] == 3
    # None: the policy has no action this step (a policy that sees cameras, no frame yet): held, counted, no event
    events = len(mux.events)
    tr = mux.control_tick(0.1, np.zeros(36), arm, None, lambda obs: None)
    np.testing.assert_allclose(tr.action, first.action)
    assert tr.policy_action is None and tr.prior_action is None
    assert mux.counters["policy_no_action"] == 1 and mux.counters["bad_policy_action"] == 3
    assert len(mux.events) == events


def test_a_non_finite_observation_is_not_given_to_the_policy(mux: TakeoverMux) -> None:
    """A NaN or inf in the observation (e.g. a task-state sensor's) is counted, the policy is not asked (its
    temporal ensembling would keep the NaN for a chunk) and the last target is held."""
    pol = ConstPolicy(policy_action())
    arm = arm_state(0.0)
    first = mux.control_tick(0.0, np.zeros(36), arm, None, pol)
    for k, bad in enumerate((np.nan, np.inf, -np.inf)):
        obs = np.zeros(36)
        obs[35] = bad
        tr = mux.control_tick(0.05 * (k + 1), obs, arm, None, pol)
        np.testing.assert_allclose(tr.action, first.action)
        assert tr.policy_action is None and tr.prior_action is None
    assert pol.calls == 1 and mux.counters["non_finite_observation"] == 3
    mux.control_tick(0.2, np.zeros(36), arm, None, pol)
    assert pol.calls == 2


def test_hand_rate_limit(mux: TakeoverMux) -> None:
    a = policy_action(q_hand=0.0)
    a[HAND] = Q_MAX
    mux.control_tick(0.0, np.zeros(36), arm_state(0.0), None, ConstPolicy(a))
    q_prev = mux.hand_tick(0.0, None, hand_state(0.0))
    q = mux.hand_tick(DT, None, hand_state(DT))
    assert np.abs(q - q_prev).max() <= 8.0 * DT + 1e-12


def test_estop_holds_and_ignores_the_pedal(mux: TakeoverMux) -> None:
    hs = hand_state(0.0, np.full(16, 0.4))
    arm = arm_state(0.0, p=(0.45, 0.0, 0.3))
    mux.estop(0.0, hs, arm, "test")
    mux.set_pedal(0.01, True, arm, hs)
    assert mux.mode is Mode.ESTOP
    np.testing.assert_allclose(mux.hand_tick(0.01, None, hs), np.clip(np.full(16, 0.4), Q_MIN, Q_MAX))
    tr = mux.control_tick(0.05, np.zeros(36), arm, None, ConstPolicy(policy_action()))
    np.testing.assert_allclose(tr.action[:3], (0.45, 0.0, 0.3))
    mux.clear_estop(0.1)
    assert mux.mode is Mode.AUTONOMOUS


def test_estop_without_a_measured_state_keeps_the_targets(mux: TakeoverMux) -> None:
    """The loop's emergency stop when no good reading of the robot exists: the targets stay as they were."""
    hs = hand_state(0.0, np.full(16, 0.4))
    arm = arm_state(0.0, p=(0.45, 0.0, 0.3))
    mux.initialise(arm, hs)
    mux.estop(0.1, None, None, "no state")
    assert mux.mode is Mode.ESTOP and mux.events[-1].q_hand is None and mux.events[-1].detail == "no state"
    np.testing.assert_array_equal(mux.arm_target, arm.T_base_ee)
    np.testing.assert_allclose(mux.hand_tick(0.11, None, hs), np.clip(np.full(16, 0.4), Q_MIN, Q_MAX))


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="integer multiple"):
        MuxConfig(hand_rate_hz=100.0, control_rate_hz=30.0)
    with pytest.raises(ConfigError, match="unknown task"):
        task_spec("juggle")
    from teleop.loop import LoopConfig
    from teleop.safety import SafetyConfig

    for bad in ({"hand_rate_hz": float("inf")}, {"control_rate_hz": float("nan")}, {"hand_rate_hz": "120"}):
        with pytest.raises(ConfigError, match="MuxConfig rates must be numbers"):
            MuxConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_target_lead_m must be finite and > 0"):
        SafetyConfig(max_target_lead_m=float("inf"))  # (an inf lead limit is no limit)
    with pytest.raises(ConfigError, match="spin_s must be in"):
        LoopConfig(spin_s=float("nan"))
    with pytest.raises(ConfigError, match="gil_switch_interval_s must be in"):
        LoopConfig(gil_switch_interval_s=0.0)


def test_a_tick_before_initialise_is_refused() -> None:
    from teleop.mux import MuxNotInitialisedError

    m = TakeoverMux(HybridRetargeter(), TASK)
    with pytest.raises(MuxNotInitialisedError, match="initialise"):
        m.hand_tick(0.0, None, hand_state(0.0, np.full(16, 0.8)))
    with pytest.raises(MuxNotInitialisedError, match="initialise"):
        m.control_tick(0.0, np.zeros(36), arm_state(0.0), None, None)
