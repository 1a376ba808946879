"""Lock-step simulated sessions: the simulated clock, the episode reset and the simulated operator."""

from __future__ import annotations

import numpy as np
import pytest

from retarget.errors import ConfigError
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
    with pytest.raises(Exception, match="must be finite and >= 0"):
        OperatorConfig(lookahead_s=-1.0)
    with pytest.raises(Exception, match="miss_near_m must be finite and >= 0"):
        OperatorConfig(miss_near_m=-0.1)
    with pytest.raises(Exception, match="miss_closure"):
        OperatorConfig(miss_closure=0.0)
    with pytest.raises(Exception, match="posture_noise_deg must be finite and >= 0, got nan"):
        OperatorConfig(posture_noise_deg=float("nan"))  # (a NaN passes a `< 0` test)
    with pytest.raises(Exception, match="reaction_delay_s must be \\(lo, hi\\)"):
        OperatorConfig(reaction_delay_s=(0.1,))  # type: ignore[arg-type]
    with pytest.raises(Exception, match="gain and max_takeover_s must be finite"):
        OperatorConfig(gain=float("inf"))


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
    assert rep.episodes[0].phase == ""  # a pick task has no stages of its own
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


class ExpertPolicy:
    """The pick expert's plan, retargeted, as a policy; with `miss_m` its grasp point is that far (+y) beside the
    cube, so it descends next to it, closes its hand on air and lifts it empty (the seen failure of weak priors)."""

    def __init__(self, miss_m: float = 0.0) -> None:
        from dataclasses import replace

        from calibration.calibration import Calibration
        from retarget import make_retargeter
        from retarget.synthetic_glove import HumanHand
        from teleop.sim.pick_expert import GRASP_OFFSET_M, PickCubeExpert, PickExpertConfig

        self.spec = task_spec("pick_cube")
        off = (GRASP_OFFSET_M[0], GRASP_OFFSET_M[1] + miss_m)
        self.expert = PickCubeExpert(self.spec, replace(PickExpertConfig(), grasp_offset_m=off))
        self.retargeter = make_retargeter("hybrid", Calibration.nominal())
        self.human = HumanHand()
        self.t = 0.0

    def reset(self) -> None:
        self.expert.reset()

    def plan(self, obs: np.ndarray) -> np.ndarray:
        from expert_policy import expert_action

        self.t += 0.05
        return expert_action(self.expert, self.retargeter, self.human, self.t, obs, self.spec.R_reset, 7)

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        a = self.plan(obs)
        return PolicyOutput(a, prior_action=a.copy())


class DroppingPolicy(ExpertPolicy):
    """Picks the cube like the expert (its plan, retargeted), then stops and opens its fingers once the cube is
    2.5 cm up: it drops the object while it is still graspable, the second situation of the operator's procedure."""

    def __init__(self) -> None:
        super().__init__()
        self.rest_z: float | None = None
        self.dropped = False

    def reset(self) -> None:
        super().reset()
        self.rest_z = None

    def __call__(self, obs: np.ndarray) -> PolicyOutput:
        from calibration.reference import REFERENCE_Q

        cube = obs[36:43]
        if self.rest_z is None:
            self.rest_z = float(cube[2])
        a = self.plan(obs)
        if cube[2] > self.rest_z + 0.025 and not self.dropped:
            self.dropped = True
            self.p_hold = obs[14:17].copy()  # stop and let go
        if self.dropped:  # the fingers let go (opened), the thumb stays
            a[ARM_POS] = self.p_hold
            q = obs[20:36].copy()
            q[:12] = REFERENCE_Q["open"][:12]
            a[HAND] = q
        return PolicyOutput(a, prior_action=a.copy())


def test_operator_recovers_a_dropped_cube_and_releases_once_it_is_held_again() -> None:
    sink = Transitions()
    policy = DroppingPolicy()
    rep = run_sim_session(SimSessionConfig(task="pick_cube", episodes=1, seed=2), policy, sinks=(sink,))
    assert policy.dropped
    assert rep.operator_takeovers["drop"] >= 1 and rep.operator_takeovers["workspace"] == 0
    labels = np.array([t.label for t in sink.items])
    first = int(np.argmax(labels))
    z = np.array([t.obs[38] for t in sink.items])
    rest = z[0]
    # The policy had lifted the cube and let it fall before the operator took over (no preemptive correction).
    assert z[:first].max() > rest + 0.02
    assert labels[: int(np.argmax(z > rest + 0.02))].sum() == 0
    # The operator re-grasped it: while it drove, the cube was lifted again, then it let go.
    human = np.flatnonzero(labels)
    assert z[human].max() > rest + 0.015
    # ... and let go once it was held again: a human segment followed by the policy's.
    assert np.any((labels[:-1] == 1) & (labels[1:] == 0))


def test_operator_rescues_a_grasp_that_closed_on_air_and_releases_once_held() -> None:
    sink = Transitions()
    policy = ExpertPolicy(miss_m=0.06)
    rep = run_sim_session(SimSessionConfig(task="pick_cube", episodes=1, seed=2), policy, sinks=(sink,))
    assert rep.operator_takeovers["miss"] >= 1 and rep.operator_takeovers["drop"] == 0
    labels = np.array([t.label for t in sink.items])
    first = int(np.argmax(labels))
    z = np.array([t.obs[38] for t in sink.items])
    rest = z[0]
    # Not preemptive: the policy's hand had closed on air (past the threshold, on the operator's own measure) for
    # longer than the dwell before the first press, and the cube was never up.
    from teleop.sim import pick_expert as pe
    from teleop.sim.operator import OperatorConfig, SimulatedOperator

    _, q_table = SimulatedOperator._mirror_table([pe.ERGO_OPEN, pe.ERGO_PREGRASP, pe.ERGO_GRASP])
    q_pre, d = q_table[11], q_table[21] - q_table[11]
    closure = np.array([(t.obs[20:36] - q_pre) @ d / (d @ d) for t in sink.items[:first]])
    cfg = OperatorConfig()
    assert (closure >= cfg.miss_closure).sum() * 0.05 >= cfg.miss_dwell_s + cfg.reaction_delay_s[0] - 0.05
    assert z[:first].max() < rest + 0.015
    # The operator grasped it and let go once it was held: the cube went up under the operator and the episode
    # ended in a success (the operator's lift).
    human = np.flatnonzero(labels)
    assert z[human].max() > rest + 0.01  # (it lets go at rest + 0.015: the held rule)
    assert rep.episodes[0].outcome == "success"


def test_a_hand_closed_on_the_cube_is_not_a_miss_and_the_expert_never_triggers_one() -> None:
    # The expert's plan as the policy (it holds the cube, with its fingers short of the grasp posture): no takeover.
    rep = run_sim_session(SimSessionConfig(task="pick_cube", episodes=2, seed=4), ExpertPolicy())
    assert sum(rep.operator_takeovers.values()) == 0
    assert [e.outcome for e in rep.episodes] == ["success", "success"]


def test_whirl_demos_records_sessions_that_train_finds(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from teleop.record.reader import load_transitions, session_files, session_metadata
    from tools.cli import main

    assert main(["demos", "--task", "pick_cube", "--n", "2", "--output", str(tmp_path / "demos")]) == 0
    files = session_files(tmp_path / "demos")
    assert len(files) == 1 and session_metadata(files[0])["kind"] == "demonstration"
    batch = load_transitions(files, outcomes=("success",))
    assert len(batch.episodes) >= 2 and batch.label.mean() > 0.95  # the expert drove (pedal down)
    from teleop.record.repair import info

    span = float(batch.next_t.max() - batch.t.min())  # [s] simulated
    assert abs(info(files[0])["duration_s"] - span) < 1.0  # (the recorder's own stats on the loop's clock too)
    out = tmp_path / "run"
    rc = main(["train", "--sessions", str(tmp_path / "demos"), "--method", "bc", "--steps", "2", "--prior-steps", "5",
               "--output", str(out)])  # fmt: skip
    assert rc == 0
    import json

    assert json.loads((out / "config.json").read_text())["demos"] == [str(files[0])]
    assert list((out / "tb").glob("events.out.tfevents.*"))


def test_demonstrations_without_the_task_state_train_a_robot_only_run(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`whirl demos --no-task-state`: the observations hold the robot's 36 entries alone (the operator still sees the
    simulator); a run trained on them drives the loop and is evaluated without a task state."""
    from teleop.record.reader import load_transitions, session_files, session_metadata
    from tools.cli import main
    from tools.evaluate import evaluate_run
    from tools.teleop_run import TeleopRunConfig, run_teleop

    argv = ["demos", "--task", "pick_cube", "--n", "1", "--no-task-state", "--output", str(tmp_path / "demos")]
    assert main(argv) == 0
    files = session_files(tmp_path / "demos")
    assert "observations without the task state" in session_metadata(files[0])["notes"]
    batch = load_transitions(files, outcomes=("success",))
    assert batch.obs.shape[1] == 36 and len(batch.episodes) == 1
    out = tmp_path / "run"
    argv = ["train", "--sessions", str(tmp_path / "demos"), "--method", "bc", "--steps", "1", "--prior-steps", "5",
            "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=1.0, policy=str(out)))  # no task state given it
    assert report.counters.get("bad_policy_action", 0) == 0
    r = evaluate_run(out, episodes=1, seed=5, horizon=30)
    assert r["task"] == "pick_cube" and r["task_state"] is False and r["episodes"] == 1 and r["cameras"] == []
    assert r["session"]["transitions"] <= 30  # (the horizon given)
    with pytest.raises(ConfigError, match="episodes must be >= 1, got 0"):
        evaluate_run(out, episodes=0)
    # demonstrations without the task state for sessions with it: refused before any file is written
    from retarget.errors import InvalidInputError
    from tools.train import train

    run_teleop(TeleopRunConfig(scripted=True, duration_s=1.0, record=str(tmp_path / "with_state")))
    with pytest.raises(InvalidInputError, match="demonstrations' observations have 36 entries, the sessions' 43"):
        train([str(tmp_path / "with_state")], [str(tmp_path / "demos")], "bc", 1, str(tmp_path / "mixed"))
    assert not (tmp_path / "mixed").exists()


def test_a_demonstrator_pressing_with_an_open_hand_still_grasps() -> None:
    """The demonstrator presses at once, its glove still open: the thumb's rebase anchor is the cold solve of an
    out-of-reach target. Seed 3's tremor at that press once left the thumb on another branch for the whole
    session, and its expert lifted the cube in none of 60 episodes (the ladder could not prepare that seed)."""
    from tools.sim_session import SimSessionConfig, run_sim_session

    cfg = SimSessionConfig(task="pick_cube", episodes=2, successes=2, role="demonstrate", seed=3)
    rep = run_sim_session(cfg)
    assert [e.outcome for e in rep.episodes] == ["success", "success"]


def test_ctrl_c_in_a_simulated_session_aborts_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """An experiment's session interrupted (Ctrl-C) raises instead of returning its part as the whole (a ladder
    cell or an evaluation would be stored from it); its recording is closed and readable."""
    from teleop.record.repair import verify
    from tools.sim_session import SimSessionConfig, run_sim_session

    calls = [0]

    def policy(obs):  # type: ignore[no-untyped-def]
        calls[0] += 1
        if calls[0] == 30:
            raise KeyboardInterrupt
        return None

    with pytest.raises(KeyboardInterrupt):
        run_sim_session(SimSessionConfig(task="pick_cube", episodes=3, operator=False, record=str(tmp_path)), policy)
    (f,) = tmp_path.glob("*.mcap")
    assert verify(f) == []


def test_a_policy_that_raises_voids_an_experiments_session() -> None:
    """The teleop loop holds the arm when its policy raises and goes on; an experiment's rollouts would then be the
    held arm's, not the policy's: the session raises, naming the error."""
    from tools.sim_session import SimSessionConfig, run_sim_session

    def broken(obs):  # type: ignore[no-untyped-def]
        raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")

    with pytest.raises(RuntimeError, match=r"the policy raised on \d+ steps: RuntimeError: mat1 and mat2"):
        run_sim_session(SimSessionConfig(task="pick_cube", episodes=1, operator=False, horizon=5), broken)
