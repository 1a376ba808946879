"""A diverged simulation is counted once, ends its episode as a fault (a truncation), and is not learned from."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from learning import online
from teleop.episode import EpisodeTracker, Outcome, TaskFeedback
from teleop.interfaces import ArmState
from teleop.mux import Mode, Transition
from teleop.record.reader import load_transitions, read_session, session_files
from teleop.sim.fault import FAULT_FEEDBACK, FaultGuard, guarded
from teleop.sim.registry import sim_scene
from teleop.sim.rig import SimRig
from teleop.sink import ListSink
from tools.sim_session import HoldPolicy, SimSessionConfig, run_sim_session
from tools.teleop_run import TeleopRunConfig, run_teleop


def _cube_dof(rig: SimRig) -> int:
    body = mujoco.mj_name2id(rig.model, mujoco.mjtObj.mjOBJ_BODY, "cube")
    return int(rig.model.body_dofadr[body])


def test_the_rig_counts_a_divergence_once_and_keeps_its_clock() -> None:
    rig = SimRig(sim_scene("pick_cube"))
    q_hand = rig.hand.q_target + 0.3
    rig.hand.set_target(q_hand)
    rig.step(10)
    assert rig.physics_faults == 0
    t0 = rig.data.time
    rig.data.qvel[_cube_dof(rig) + 2] = np.nan
    rig.step(5)
    assert rig.physics_faults == 1
    assert rig.data.time == pytest.approx(t0 + 5 * rig.dt)  # MuJoCo's own reset restarted it at 0
    assert np.all(np.isfinite(rig.data.qpos))
    # The robot stands where it was commanded (not at MuJoCo's qpos0), at rest.
    assert not np.allclose(rig.model.qpos0[rig.arm._qadr], rig.arm.q_target)
    np.testing.assert_allclose(rig.arm.state().q, rig.arm.q_target, atol=1e-3)
    np.testing.assert_allclose(rig.hand.state().q, rig.hand.q_target, atol=2e-2)
    assert np.abs(rig.data.qvel).max() < 0.5
    rig.step(5)
    assert rig.physics_faults == 1  # counted once; a clean step adds nothing


def test_the_guard_ends_the_episode_once_per_fault() -> None:
    rig = SimRig(sim_scene("pick_cube"))
    ok = TaskFeedback(0.5, False)
    guard = FaultGuard(rig, lambda arm, hand: ok)
    arm, hand = rig.arm.state(), rig.hand.state()
    assert guard(arm, hand) is ok
    rig.physics_faults += 1
    assert guard(arm, hand) is FAULT_FEEDBACK and guard.faults == 1
    assert guard(arm, hand) is ok
    assert guarded(object(), guard) is guard  # not a simulator: the monitor as it is
    assert guarded(rig, None) is None


def test_a_fault_is_a_truncation_not_a_verdict() -> None:
    ep = EpisodeTracker(horizon=10)
    ep.begin()
    assert ep.outcome(FAULT_FEEDBACK) is Outcome.FAULT
    assert not FAULT_FEEDBACK.done and FAULT_FEEDBACK.reward == 0.0


def test_a_session_ends_a_diverged_episode_as_a_fault(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    step, calls = SimRig.step, [0]

    def diverge_once(self: SimRig, n: int = 1) -> None:
        calls[0] += 1
        if calls[0] == 300:  # 2.5 s into the first episode (120 Hz ticks)
            self.data.qvel[_cube_dof(self) + 2] = np.inf
        step(self, n)

    monkeypatch.setattr(SimRig, "step", diverge_once)
    cfg = SimSessionConfig(task="pick_cube", episodes=2, operator=False, record=str(tmp_path))
    rep = run_sim_session(cfg, HoldPolicy())
    first, second = rep.episodes
    assert (first.outcome, second.outcome) == ("fault", "timeout")
    assert rep.faults == 1 and rep.summary()["physics_faults"] == 1 and rep.successes == 0
    assert 40 < first.steps < 60  # it ended at the control step after the divergence
    (path,) = session_files(tmp_path)
    assert [e.outcome for e in read_session(path).episodes] == ["fault", "timeout"]
    pairs = load_transitions(path)
    per_episode = np.bincount(pairs.episode)
    assert per_episode.tolist() == [first.steps - 2, second.steps - 1]  # not the pair into the diverged state


def _steps(episode: int, n: int, **last: object) -> list[Transition]:
    obs, a = np.zeros(3), np.zeros(22)
    trs = [Transition(0.05 * k, obs, a, a, a, 0, Mode.AUTONOMOUS, False, episode=episode, step=k) for k in range(n)]
    trs[-1] = dataclasses.replace(trs[-1], **last)  # type: ignore[arg-type]
    return trs


def _pairs(pairer: online.StepPairer, trs: list[Transition]) -> list[tuple[int, int, int]]:
    return [(p.episode, p.step, q.step) for p, q in filter(None, map(pairer.pair, trs))]


def test_the_pairing_rule() -> None:
    pairer = online.StepPairer()
    assert _pairs(pairer, _steps(0, 4)) == [(0, 0, 1), (0, 1, 2), (0, 2, 3)]
    pairer.reset()
    assert _pairs(pairer, _steps(0, 4, truncated=True, fault=True)) == [(0, 0, 1), (0, 1, 2)]  # not into a fault
    assert _pairs(pairer, _steps(1, 2)) == [(1, 0, 1)]  # and nothing from it into the next episode
    assert _pairs(pairer, _steps(2, 2, done=True) + _steps(2, 3)[2:]) == [(2, 0, 1)]  # nothing after a terminal step
    assert _pairs(pairer, _steps(3, 3)[::2]) == []  # a skipped step pairs nothing


def test_the_online_learners_pair_nothing_into_a_fault(monkeypatch: pytest.MonkeyPatch) -> None:
    added: list[tuple[Transition, Transition]] = []
    monkeypatch.setattr(online, "add_pairs", lambda replay, pairs, images=None: added.extend(pairs) or len(pairs))

    class Replay:
        sizes = (0,)
        image_shape = None

    from types import SimpleNamespace

    from learning.config import ImageConfig

    agent = SimpleNamespace(config=SimpleNamespace(images=ImageConfig()))  # (a run without cameras)
    sync = online.SyncLearner(agent=agent, replay=Replay(), min_rows=10**9)  # type: ignore[arg-type]
    # The threaded learner's loop side only queues pairs for its thread (not started here).
    threaded = object.__new__(online.OnlineLearner)
    threaded._pairer, threaded._pending, threaded._lock = online.StepPairer(), [], threading.Lock()
    threaded.frames, threaded._pending_frames = None, []  # (a run without cameras)
    for learner in (sync, threaded):
        for tr in _steps(0, 4, truncated=True, fault=True):
            learner.transition(tr)
    assert [(p.step, q.step) for p, q in added] == [(0, 1), (1, 2)]
    assert [(p.step, q.step) for p, q in threaded._pending] == [(0, 1), (1, 2)]


def test_the_ladder_report_sums_the_cells_faults_and_says_when_none_were_counted() -> None:
    from tools.ladder_report import _faults_text, physics_faults

    cells = {
        "bc": {0: {"eval": {"physics_faults": 1}}, 1: {"eval": {"physics_faults": 0}}},
        "whirl": {0: {"train": {"physics_faults": 2}, "eval": {"physics_faults": 0}}},
    }
    assert physics_faults(cells) == {"train": 2, "eval": 1}
    assert physics_faults({"bc": {0: {"eval": {"successes": 3}}}}) is None  # cells before the count existed
    assert "not counted" in _faults_text(None) and "2 training, 1 evaluation" in _faults_text({"train": 2, "eval": 1})


class _ArmSink(ListSink):
    def __init__(self) -> None:
        super().__init__()
        self.arm_states: list[ArmState] = []

    def arm_state(self, state: ArmState) -> None:
        self.arm_states.append(state)


def test_interactive_teleop_ends_a_diverged_episode_and_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`whirl teleop` on the simulator: a divergence mid-episode ends that episode as a fault, the robot stands
    at its commands (not at MuJoCo's zero posture), the loop goes on with a new episode, and the recording
    holds everything, with no transition pair into the diverged state."""
    step, calls = SimRig.step, [0]
    seen: dict[str, Any] = {}

    def diverge_once(self: SimRig, n: int = 1) -> None:
        calls[0] += 1
        if calls[0] == 120:  # about 1 s into the first episode (one call per 120 Hz tick)
            seen["before"] = self.arm.state().q.copy()
            self.data.qvel[_cube_dof(self) + 2] = np.inf
        step(self, n)
        if calls[0] == 120:
            seen["after"], seen["target"] = self.arm.state().q.copy(), self.arm.q_target.copy()
            seen["t"], seen["faults"] = self.data.time, self.physics_faults

    monkeypatch.setattr(SimRig, "step", diverge_once)
    sink = _ArmSink()
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=2.5, record=str(tmp_path)), sink)
    assert report.stopped_by == "duration"
    assert seen["faults"] == 1
    assert report.outcomes.get("fault") == 1
    ends = [e for e in sink.episodes if e[0] == "end"]
    begins = [e for e in sink.episodes if e[0] == "begin"]
    assert ends[0][3] == Outcome.FAULT.value and len(begins) == len(ends) >= 2  # a new episode ran to the end
    # At rest where it was commanded, a small step from where it stood: MuJoCo's reset put it at qpos0.
    np.testing.assert_allclose(seen["after"], seen["target"], atol=1e-3)
    assert np.abs(seen["after"] - seen["before"]).max() < 0.05
    assert all(np.all(np.isfinite(s.q)) for s in sink.arm_states)
    # The episode's transitions stop at the tick the fault was seen; the next episode starts clean.
    by_episode = np.bincount([tr.episode for tr in sink.transitions])
    assert sink.transitions[by_episode[0] - 1].fault and sink.transitions[by_episode[0] - 1].truncated
    assert not any(tr.fault for tr in sink.transitions[by_episode[0] :])
    # Nothing recorded is lost, and no pair leads into the fault.
    (path,) = session_files(tmp_path)
    session = read_session(path)
    assert session.episodes[0].outcome == "fault"
    pairs = load_transitions(path)
    assert np.bincount(pairs.episode)[0] == by_episode[0] - 2
