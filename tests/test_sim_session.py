"""Lock-step simulated sessions: the simulated clock, the episode reset and the simulated operator."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.action import ACTION_DIM, ARM_POS, ARM_ROT, HAND
from teleop.clock import SimulatedClock
from teleop.mux import PolicyOutput, Transition
from teleop.sim.operator import OperatorConfig, _twist_to_axes
from teleop.sink import LoopSink
from teleop.spacemouse import SpaceMouseConfig, axes_to_twist
from teleop.workspace import task_spec
from tools.sim_session import HoldPolicy, SimSessionConfig, run_sim_session


class Transitions(LoopSink):
    def __init__(self) -> None:
        self.items: list[Transition] = []

    def transition(self, tr: Transition) -> None:
        self.items.append(tr)


class DriftPolicy:
    """Pushes the flange toward +x out of the workspace box at 5 cm/s (a policy about to violate it)."""

    def __init__(self) -> None:
        self.k = 0

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        self.k += 1
        a = np.empty(ACTION_DIM)
        a[ARM_POS] = obs[14:17] + np.array([0.0025, 0.0, 0.0]) * 4
        a[ARM_ROT] = 0.0
        a[HAND] = obs[20:36]
        return PolicyOutput(a, prior_action=a.copy())

    def reset(self) -> None:
        self.k = 0


def test_simulated_clock_jumps_to_deadlines_and_never_back() -> None:
    c = SimulatedClock(5.0)
    c.wait_until(5.25)
    assert c.now() == 5.25 and c() == 5.25
    c.wait_until(1.0)
    assert c.now() == 5.25


@pytest.mark.parametrize("deadzone", [0.0, 0.05, 0.2])
def test_operator_cap_deflection_inverts_the_driver_mapping(deadzone: float) -> None:
    cfg = SpaceMouseConfig(deadzone=deadzone)
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = rng.uniform(-0.1, 0.1, 3)
        twist = axes_to_twist(_twist_to_axes(v, cfg), cfg)
        np.testing.assert_allclose(twist[:3], v, atol=1e-12)
        np.testing.assert_allclose(twist[3:], 0.0, atol=1e-12)
    fast = axes_to_twist(_twist_to_axes(np.array([1.0, 0.0, 0.0]), cfg), cfg)  # beyond full speed: saturates
    assert np.isclose(np.abs(fast[:3]).max(), cfg.max_linear_speed_mps)


def test_operator_config_is_validated() -> None:
    with pytest.raises(Exception, match="reaction_delay_s"):
        OperatorConfig(reaction_delay_s=(0.5, 0.1))
    with pytest.raises(Exception, match="must be >= 0"):
        OperatorConfig(lookahead_s=-1.0)


def test_autonomous_session_is_faster_than_real_time_and_deterministic() -> None:
    runs = []
    for _ in range(2):
        sink = Transitions()
        rep = run_sim_session(SimSessionConfig(task="pick_cube", episodes=1, operator=False, seed=3), HoldPolicy(),
                              sinks=(sink,))  # fmt: skip
        runs.append((rep, sink.items))
    rep, items = runs[0]
    H = task_spec("pick_cube").horizon
    assert [e.steps for e in rep.episodes] == [H] and rep.episodes[0].outcome == "timeout"
    assert rep.transitions == H and rep.episodes[0].human_steps == 0
    assert rep.sim_s == pytest.approx(H / 20.0, abs=0.1)
    assert rep.sim_s / rep.wall_s > 1.0  # faster than the 20 Hz robot
    assert all(not t.label_available for t in items)  # the pedal is not read: labels unavailable
    # The first observation is the task's reset pose (the episode reset runs before the first episode).
    np.testing.assert_allclose(items[0].obs[14:17], task_spec("pick_cube").reset_ee_m, atol=2e-3)
    obs_a = np.stack([t.obs for t in items])
    obs_b = np.stack([t.obs for t in runs[1][1]])
    np.testing.assert_array_equal(obs_a, obs_b)  # same seed, same session, bit for bit


def test_operator_takes_over_before_the_workspace_box_is_left_and_releases_inside() -> None:
    sink = Transitions()
    spec = task_spec("pick_cube")
    rep = run_sim_session(SimSessionConfig(task="pick_cube", episodes=1, seed=1), DriftPolicy(), sinks=(sink,))
    assert rep.operator_takeovers["workspace"] >= 1 and rep.operator_takeovers["drop"] == 0
    labels = np.array([t.label for t in sink.items])
    assert labels.any() and not labels.all()
    first = int(np.argmax(labels))
    # Reaction delay: the policy is still in control for a few steps after the operator noticed.
    assert first > 0 and sink.items[first - 1].label == 0
    x = np.array([t.obs[14] for t in sink.items])
    hi = spec.workspace.hi[0]
    assert x.max() < hi + 0.03  # never past the mux's hard box (task box + 3 cm)
    # While the operator drives, the action is its SpaceMouse command: back into the box.
    human = [t for t in sink.items if t.label]
    assert human[-1].obs[14] < human[0].obs[14]
    # Released inside: the step after each takeover ends is back under the policy, inside the box.
    ends = np.flatnonzero((labels[:-1] == 1) & (labels[1:] == 0))
    assert len(ends) >= 1
    assert all(sink.items[i + 1].obs[14] <= hi for i in ends)
    assert rep.episodes[0].human_steps == int(labels.sum())
