"""A trained run drives the loop's AUTONOMOUS mode while the online learner keeps training it."""

from __future__ import annotations

import numpy as np
import pytest

from learning.online import RunPolicy, load_run
from retarget.errors import ConfigError
from teleop.record import schema as S
from teleop.record.reader import read_session
from tools.teleop_run import TeleopRunConfig, run_teleop
from tools.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    sessions = tmp_path_factory.mktemp("sessions")
    run_teleop(TeleopRunConfig(scripted=True, duration_s=5.0, record=str(sessions)))
    out = tmp_path_factory.mktemp("run")
    train([str(sessions)], None, "whirl", 10, str(out), prior_steps=50)
    return out


def test_policy_drives_and_learner_trains(run_dir, tmp_path) -> None:
    before = (run_dir / "agent.pt").stat().st_mtime_ns
    cfg = TeleopRunConfig(scripted=True, duration_s=5.0, policy=str(run_dir), learn=True, record=str(tmp_path))
    report = run_teleop(cfg)
    assert report.counters["learner_rows"] > 50 and report.counters["learner_updates"] > 0
    assert (run_dir / "agent.pt").stat().st_mtime_ns > before  # saved at the end
    assert {"critic", "actor", "wm", "updates_per_s"} <= set(report.learner)  # (the report printed no loss)
    assert "learner at its last update: critic " in report.format()
    s = read_session(report.recording)
    trs = s.messages[S.TRANSITION.topic]
    auto = [t for t in trs if t["mode"] == "autonomous"]
    assert auto and all(t["prior_action"] is not None for t in auto)  # a_bc from the prior is recorded
    load_run(run_dir)  # still loads


def test_policy_output_and_errors(run_dir, tmp_path) -> None:
    p = RunPolicy(run_dir)
    out = p(np.zeros(p.obs_dim))
    assert out.action.shape == (22,) and out.prior_action is not None
    assert np.abs(out.action[:6] - out.prior_action[:6]).max() <= 1.5e-3 + 1e-9  # the arm residual's scale
    with pytest.raises(ConfigError, match="not a whirl run folder"):
        RunPolicy(tmp_path)
    import shutil

    edited = tmp_path / "edited"
    shutil.copytree(run_dir, edited)
    (edited / "config.json").write_text('{"method": "whirl",')  # cut short
    with pytest.raises(ConfigError, match=r"edited/config\.json is unreadable \(truncated or edited\?\)"):
        RunPolicy(edited)
    (edited / "config.json").write_text('{"method": "sac"}')
    with pytest.raises(ConfigError, match="unknown method 'sac'; valid: bc, resfit, residual_rl, whirl, whirl_ai0"):
        RunPolicy(edited)
    with pytest.raises(ConfigError, match="--learn needs --policy"):
        run_teleop(TeleopRunConfig(scripted=True, duration_s=1.0, learn=True))
    # a run trained on pick_cube's observations (36 robot + 7 task state) cannot drive the drawer (4)
    with pytest.raises(ConfigError, match=r"trained on 43-entry observations .* --task pull_drawer .* gives 40"):
        run_teleop(TeleopRunConfig(scripted=True, duration_s=1.0, policy=str(run_dir), task="pull_drawer"))


def test_a_learner_that_fails_is_reported_and_keeps_its_last_checkpoint(run_dir, tmp_path, monkeypatch) -> None:
    """The learner thread's error was raised after the run by stop(): the report was lost, the updates before it
    too (the run was saved only at its end), and nobody was told while the robot ran on."""
    import json
    import shutil

    import learning.online as online
    from learning.agent import WhirlAgent

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    real_init, real_update = online.OnlineLearner.__init__, WhirlAgent.update
    monkeypatch.setattr(online.OnlineLearner, "__init__", lambda self, p, **kw: real_init(self, p, save_every=2, **kw))
    calls = [0]

    def update(self, batch):  # type: ignore[no-untyped-def]
        calls[0] += 1
        if calls[0] > 3:  # (few: a loaded machine's learner may do only a handful of updates in the run)
            raise FloatingPointError("the critic loss is NaN")
        return real_update(self, batch)

    monkeypatch.setattr(WhirlAgent, "update", update)
    updates_before = json.loads((run / "progress.json").read_text())["step"]
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=5.0, policy=str(run), learn=True))
    assert report.stopped_by.startswith("error: the online learner stopped at update 3 on FloatingPointError")
    assert "the run folder keeps update 2 of this run (the loop: duration)" in report.stopped_by
    assert report.counters["learner_updates"] == 3 and report.transitions > 0  # (the loop ran on)
    assert json.loads((run / "progress.json").read_text())["step"] == updates_before + 2
    load_run(run)


def test_online_updates_are_logged_in_the_run_as_offline_ones(run_dir, tmp_path) -> None:
    """metrics.jsonl lines (marked online) and TensorBoard scalars at the run's update count, every `log_every`."""
    import json
    import os
    import shutil
    import time

    from learning.online import LEARNER_NICE, OnlineLearner

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    offline = (run / "metrics.jsonl").read_text().splitlines()
    start = load_run(run)[0].updates
    learner = OnlineLearner(RunPolicy(run), log_every=2)
    from teleop.record.reader import load_transitions

    # (rows to learn from without a loop: the run's sessions, HIL data, none of it seeds the demonstration buffer)
    learner.replay.add_transitions(load_transitions(json.loads((run / "config.json").read_text())["sessions"]))
    learner.start()
    deadline = time.monotonic() + 300
    while learner.updates < 6 and time.monotonic() < deadline and learner.error is None:
        time.sleep(0.05)
    assert learner.native_id is not None  # the learner thread runs LEARNER_NICE below the loop's priority
    assert os.getpriority(os.PRIO_PROCESS, learner.native_id) == min(
        19, os.getpriority(os.PRIO_PROCESS, 0) + LEARNER_NICE
    )
    learner.stop()
    learner.save()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert lines[: len(offline)] == offline
    online = [json.loads(x) for x in lines[len(offline) :]]
    assert len(online) == learner.updates // 2 >= 3
    assert [r["step"] for r in online] == [start + 2 * (i + 1) for i in range(len(online))]
    assert all(r["online"] is True and "critic" in r and "updates_per_s" in r for r in online)
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = ea.EventAccumulator(str(run / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("critic")][-len(online) :] == [r["step"] for r in online]
    assert json.loads((run / "progress.json").read_text())["step"] == start + learner.updates


def test_a_learn_session_goes_on_with_the_online_rows_of_the_last(run_dir, tmp_path) -> None:
    """The online buffers were lost between `--learn` sessions (the next started from the demonstrations alone)."""
    import shutil

    from learning.online import ONLINE_REPLAY, OnlineLearner
    from retarget.errors import CheckpointError

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    (run / ONLINE_REPLAY).unlink(missing_ok=True)
    first = run_teleop(TeleopRunConfig(scripted=True, duration_s=3.0, policy=str(run), learn=True))
    assert first.counters["learner_rows_kept_from_before"] == 0 and first.counters["learner_rows"] > 0
    again = OnlineLearner(RunPolicy(run))
    assert again.kept_rows == first.counters["learner_rows"]
    before = {k: v.clone() for k, v in again.replay.buffers[1].data.items()}
    again.save()  # (and back: the same rows, in the same order)
    third = OnlineLearner(RunPolicy(run))
    assert all((third.replay.buffers[1].data[k] == v).all() for k, v in before.items())
    (run / ONLINE_REPLAY).write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(CheckpointError, match="online_replay.npz.*delete it to start the online buffers afresh"):
        OnlineLearner(RunPolicy(run))


def test_a_run_that_cannot_be_saved_at_the_end_is_reported(run_dir, tmp_path, monkeypatch) -> None:
    """A full disk at the end of a --learn session was a raw traceback with the loop's report lost."""
    import shutil

    import learning.online as online

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)

    def full(self):  # type: ignore[no-untyped-def]
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos")

    monkeypatch.setattr(online.OnlineLearner, "save", full)
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=2.0, policy=str(run), learn=True))
    assert report.stopped_by.startswith("error: the run could not be saved at the end (RuntimeError: [enforce fail")
    assert "the run folder keeps none of this session's updates (the loop: duration)" in report.stopped_by


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"save_every": 0}, r"save_every must be an int >= 1 update, got 0"),
        ({"log_every": 2.5}, r"log_every must be an int >= 1 update, got 2.5"),
        ({"nice": 20}, r"nice must be an int in 0..19 .*, got 20"),
        ({"nice": True}, r"nice must be an int in 0..19 .*, got True"),
    ],
)
def test_learner_settings_are_checked_before_the_run_is_read(tmp_path, kwargs, match) -> None:
    from learning.online import OnlineLearner

    with pytest.raises(ConfigError, match=match):
        OnlineLearner(RunPolicy.__new__(RunPolicy), **kwargs)  # (no run is read: the settings fail first)
