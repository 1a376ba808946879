"""The learning commands end to end on a short recorded session: synergies, prior, train, resume, bench."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from learning.synergy import SynergyBasis
from retarget.errors import InvalidInputError
from tools.cli import main
from tools.teleop_run import TeleopRunConfig, run_teleop
from tools.train import train


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    d = tmp_path_factory.mktemp("sessions")
    run_teleop(TeleopRunConfig(scripted=True, duration_s=5.0, record=str(d)))
    return d


def test_synergies_prior_train_resume(sessions, tmp_path, capsys) -> None:
    w = tmp_path / "W.npz"
    assert main(["synergies", "fit", "--sessions", str(sessions), "--k", "3", "--output", str(w)]) == 0
    basis = SynergyBasis.load(w)
    np.testing.assert_allclose(basis.components @ basis.components.T, np.eye(3), atol=1e-9)
    assert (
        main(["train", "prior", "--sessions", str(sessions), "--output", str(tmp_path / "p.pt"), "--steps", "30"]) == 0
    )
    assert "prior: 30 steps" in capsys.readouterr().out
    victim = sorted(sessions.glob("*.mcap"))[0]
    before = victim.read_bytes()
    for cmd in (["train", "prior"], ["synergies", "fit"]):  # (an output that is a session read would replace it)
        assert main([*cmd, "--sessions", str(sessions), "--output", str(victim)]) == 2
        assert "is one of the sessions read" in capsys.readouterr().err and victim.read_bytes() == before
    run = tmp_path / "run"
    args = ["train", "--sessions", str(sessions), "--method", "whirl", "--prior-steps", "20", "--output", str(run)]
    assert main([*args, "--steps", "20"]) == 0
    assert json.loads((run / "progress.json").read_text())["step"] == 20
    assert main([*args, "--steps", "30", "--resume"]) == 0
    assert json.loads((run / "progress.json").read_text())["step"] == 30
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [20, 30] and all(np.isfinite(x["critic"]) for x in lines)
    assert json.loads((run / "config.json").read_text())["learner"]["method"]["use_world_model"] is True
    from learning.precision import native_bf16

    assert json.loads((run / "config.json").read_text())["learner"]["bf16"] is native_bf16()  # --precision auto


def test_prior_measures_the_sessions_task_positions(sessions, tmp_path, monkeypatch) -> None:
    """The relative prior sees the positions of the recorded task (`TASK_STATE_POSITIONS`): the cube's for
    pick_cube, the handle's and the cube's for long_horizon."""
    from learning.prior import BehaviourPrior

    lh = tmp_path / "lh"
    run_teleop(TeleopRunConfig(scripted=True, duration_s=1.5, task="long_horizon", record=str(lh)))
    for d, objects, task_dim in ((sessions, (0,), 7), (lh, (0, 4), 11)):
        out = tmp_path / f"{d.name}.pt"
        assert main(["train", "prior", "--sessions", str(d), "--output", str(out), "--steps", "3"]) == 0
        net = BehaviourPrior.load(out).policy
        assert net.objects == objects and net.net[0].in_features == 36 + task_dim + 3 * len(objects)
    run = tmp_path / "run"
    import tools.train as train_mod

    reads: list[str] = []
    real = train_mod.session_metadata
    monkeypatch.setattr(train_mod, "session_metadata", lambda f: reads.append(str(f)) or real(f))
    assert main(["train", "--sessions", str(lh), "--method", "bc", "--prior-steps", "3", "--steps", "1",
                 "--output", str(run)]) == 0  # fmt: skip
    assert json.loads((run / "config.json").read_text())["learner"]["prior"]["objects"] == [0, 4]
    from learning.online import run_task

    assert run_task(run) == "long_horizon" and run_task(tmp_path / "nothing") is None
    # teleop --policy without --task drives the run's own task (pick_cube's observations would be refused: 43 != 47)
    assert main(["teleop", "--policy", str(run), "--duration", "0.3"]) == 0
    assert len(reads) == len(set(reads)) == len(list(lh.glob("*.mcap")))  # each session's metadata read once
    # sessions of two tasks: one basis of their hand postures (shared across tasks), but no prior or run
    assert main(["synergies", "fit", "--sessions", str(sessions), str(lh), "--output", str(tmp_path / "W.npz")]) == 0
    from retarget.errors import ConfigError
    from teleop.record.reader import load_transitions

    with pytest.raises(ConfigError, match=r"recorded on several tasks \(pick_cube: .*; long_horizon: .*one task"):
        train([str(sessions), str(lh)], None, "bc", 1, str(tmp_path / "mixed"))
    assert not (tmp_path / "mixed").exists()
    with pytest.raises(InvalidInputError, match=r"observations differ in size \(.* 43 entries, .* 47 entries\)"):
        load_transitions([sessions, lh])


def test_a_resume_keeps_the_runs_settings_and_refuses_others(sessions, tmp_path, capsys) -> None:
    """A resume with another prior setting or seed is refused before anything is written; one with nothing left
    to train says so and leaves the run as it was; a checkpoint without its prior is not trained on another."""
    from retarget.errors import ConfigError

    run = tmp_path / "run"
    train([str(sessions)], None, "residual_rl", 4, str(run), prior_steps=5, log_every=2)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["learner"]["prior"]["steps"] == 5  # (the prior as fitted)
    assert all(p.startswith("/") for p in cfg["sessions"])  # (absolute: read again from other folders)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(ConfigError, match=r"other settings .*learner.prior.chunk 10 -> 5"):
        train([str(sessions)], None, "residual_rl", 8, str(run), resume=True, prior_chunk=5)
    with pytest.raises(ConfigError, match=r"other settings .*learner.seed 0 -> 3"):
        train([str(sessions)], None, "residual_rl", 8, str(run), resume=True, seed=3)
    out = train([str(sessions)], None, "residual_rl", 4, str(run), resume=True)
    assert out["trained"] == 0 and out["steps"] == 4 and "nothing to train" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # (nothing rewritten)
    out = train([str(sessions)], None, "residual_rl", 6, str(run), resume=True, prior_steps=50, log_every=2)
    assert out["trained"] == 2 and json.loads((run / "config.json").read_text())["learner"]["prior"]["steps"] == 5
    # a run from an older whirl, whose config lacks settings added since, resumes with their defaults
    cfg = json.loads((run / "config.json").read_text())
    del cfg["learner"]["prior"]["hide"], cfg["learner"]["images"]
    (run / "config.json").write_text(json.dumps(cfg))
    assert train([str(sessions)], None, "residual_rl", 7, str(run), resume=True)["trained"] == 1
    (run / "prior.pt").unlink()
    with pytest.raises(ConfigError, match="has agent.pt but no prior.pt"):
        train([str(sessions)], None, "residual_rl", 8, str(run), resume=True)
    with pytest.raises(ConfigError, match="is a file: a run is a folder"):
        train([str(sessions)], None, "bc", 1, str(run / "config.json"))
    with pytest.raises(ConfigError, match="a file is in the way of the folder"):
        train([str(sessions)], None, "bc", 1, str(run / "config.json" / "x"))
    (run / "agent.pt").unlink()
    train([str(sessions)], None, "residual_rl", 2, str(run), resume=True, prior_steps=3)  # (nothing trained: afresh)
    # the files of a run without its config.json are never overwritten
    (run / "config.json").unlink()
    for resume in (False, True):
        with pytest.raises(ConfigError, match="holds a run's agent.pt and prior.pt but no config.json"):
            train([str(sessions)], None, "residual_rl", 2, str(run), resume=resume)


def test_a_run_evaluated_on_a_task_of_other_observations_is_refused(sessions, tmp_path) -> None:
    from retarget.errors import ConfigError
    from tools.evaluate import evaluate_run

    run = tmp_path / "run"
    train([str(sessions)], None, "bc", 1, str(run), prior_steps=2)
    with pytest.raises(ConfigError, match="trained on 43-entry observations; pull_drawer with its task state gives 40"):
        evaluate_run(run, episodes=1, task="pull_drawer")
    from tools.placebo import placebo

    with pytest.raises(ConfigError, match="config.json is not a readable ladder config .*TypeError"):
        placebo(run, draws=1)  # (a `whirl train` run folder is no ladder)


def test_a_start_that_fails_leaves_nothing_that_blocks_the_next(sessions, tmp_path) -> None:
    from learning.online import load_run
    from retarget.errors import ConfigError

    run = tmp_path / "run"
    with pytest.raises(ConfigError, match="chunk"):
        train([str(sessions)], None, "whirl", 2, str(run), prior_chunk=0)
    with pytest.raises(ConfigError, match="--prior-steps must be >= 1"):
        train([str(sessions)], None, "whirl", 2, str(run), prior_steps=0)
    assert not run.exists()
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"method": "whirl"}))  # (a start that died before its prior)
    train([str(sessions)], None, "whirl", 2, str(run), prior_steps=3)
    assert load_run(run)[0].updates == 2
    (run / "agent.pt").unlink()
    with pytest.raises(ConfigError, match="has no agent.pt: its training stopped before the first checkpoint"):
        load_run(run)


def test_prior_hide_from_the_command_line(sessions, tmp_path) -> None:
    from learning.prior import BehaviourPrior

    out = tmp_path / "p.pt"
    args = ["train", "prior", "--sessions", str(sessions), "--output", str(out), "--steps", "3", "--hide", "arm_dq"]
    assert main([*args, "--chunk", "3"]) == 0
    alone = BehaviourPrior.load(out)
    assert alone.config.hide == ("arm_dq",) and alone.config.chunk == 3 == alone.policy.chunk
    run = tmp_path / "run"
    assert main(["train", "--sessions", str(sessions), "--method", "bc", "--prior-steps", "3", "--steps", "1",
                 "--prior-hide", "arm_dq,hand_q", "--prior-chunk", "4", "--output", str(run)]) == 0  # fmt: skip
    prior_cfg = json.loads((run / "config.json").read_text())["learner"]["prior"]
    assert prior_cfg["hide"] == ["arm_dq", "hand_q"] and prior_cfg["chunk"] == 4
    net = BehaviourPrior.load(run / "prior.pt").policy
    assert net.net[0].in_features == 36 + 7 + 3 - 7 - 16 and net.chunk == 4
    assert main([*args[:-1], "velocity"]) == 2  # a typed error, listing the groups


def test_train_precision_is_recorded_and_checked(sessions, tmp_path) -> None:
    args = ["train", "--sessions", str(sessions), "--method", "resfit", "--prior-steps", "5", "--steps", "2"]
    assert main([*args, "--precision", "bf16", "--output", str(tmp_path / "b")]) == 0
    assert json.loads((tmp_path / "b" / "config.json").read_text())["learner"]["bf16"] is True
    with pytest.raises(SystemExit):  # argparse: not a choice
        main([*args, "--precision", "fp16", "--output", str(tmp_path / "c")])


def test_train_resumes_after_a_crash(sessions, tmp_path, capsys) -> None:
    """Killed after a metrics line but before its checkpoint: the resume starts from the checkpoint's update
    count, drops the half-written line and the lines past it, and a damaged checkpoint is a typed error."""
    run = tmp_path / "run"
    args = ["train", "--sessions", str(sessions), "--method", "residual_rl", "--prior-steps", "5", "--output", str(run)]
    assert main([*args, "--steps", "10"]) == 0
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": 60, "critic": 1.0}) + "\n" + '{"step": 7')  # past the checkpoint, then cut
    (run / "progress.json").write_text('{"step": 6')  # cut short too: never read back
    assert main([*args, "--steps", "15", "--resume"]) == 0
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [10, 15]
    assert json.loads((run / "progress.json").read_text())["step"] == 15
    raw = (run / "agent.pt").read_bytes()
    (run / "agent.pt").write_bytes(raw[: len(raw) // 3])
    capsys.readouterr()
    assert main([*args, "--steps", "20", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "agent.pt: unreadable agent checkpoint" in err and "delete it to train the run afresh" in err


def test_train_needs_sessions(tmp_path) -> None:
    with pytest.raises(InvalidInputError, match="no session files"):
        train([str(tmp_path)], None, "whirl", 1, str(tmp_path / "run"))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "learner", "--steps", "0"], "steps must be >= 1, warmup >= 0 and threads >= 1, got 0, 10"),
        (["bench", "ui", "--seconds", "0"], r"seconds must be >= 1 \(at most 3600\) and tabs >= 0"),
        (["bench", "ui", "--seconds", "inf"], r"seconds must be >= 1 \(at most 3600\)"),
        (["bench", "ui", "--tabs", "-1"], r"seconds must be >= 1 \(at most 3600\) and tabs >= 0"),
        (["bench", "record", "--kills", "-1"], "kills must be >= 1"),
        (["bench", "loop", "--bare", "-1"], r"bare_s \(--bare\) must be 0 \(no bare pacing\) or 1 to 3600 s"),
        (["bench", "loop", "--bare", "0.001"], r"bare_s \(--bare\) must be 0"),
        (["bench", "loop", "--bare", "nan"], r"bare_s \(--bare\) must be 0"),
        (["bench", "loop", "--duration", "inf"], "--duration must be > 0 s and at most 24 h"),
        (["bench", "record", "--seconds", "inf"], "seconds must be 1 to 3600"),
        (["teleop", "--duration", "1", "--cameras", "wrist,wrist"], "cameras must be distinct"),
        (["teleop", "--duration", "1", "--cameras", "wrist", "--camera-fps", "nan"], "camera_fps must be 1 to 120"),
        (["teleop", "--ui", "--policy", "R"], "--ui drives a scripted autonomous motion"),
        (["teleop", "--ui", "--ui-host", "nohost.invalid"], "no address this machine knows"),
        (["train", "prior", "--sessions", "S", "--output", "P", "--steps", "0"], "the prior's steps, chunk and batch"),
        (["train", "prior", "--sessions", "S", "--output", "P", "--chunk", "0"], "the prior's steps, chunk and batch"),
        (["train", "--sessions", "S", "--method", "whirl", "--steps", "-2", "--output", "R"], "steps must be >= 1"),
        (["train", "--sessions", "S", "--method", "whirl", "--prior-steps", "0", "--output", "R"], "prior-steps must"),
        (["demos", "--n", "-1", "--output", "R"], r"--n \(successful demonstrations\) must be >= 1, got -1"),
        (["demos", "--n", "2", "--max-episodes", "0", "--output", "R"], "--max-episodes must be >= --n"),
        (["train", "prior", "--sessions", "S", "--output", "S"], "is a folder: give a file path"),
        (["synergies", "fit", "--sessions", "S", "--output", "S"], "is a folder: give a file path"),
    ],
)
def test_bad_counts_are_refused_before_any_work(argv, message, sessions, tmp_path, capsys) -> None:
    """Each refused before it runs anything (no loop, no browser, no training), with what was wrong."""
    argv = [str(sessions) if a == "S" else str(tmp_path / a) if a in ("P", "R") else a for a in argv]
    assert main(argv) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not list(tmp_path.iterdir())  # nothing written


def test_a_run_is_never_overwritten(sessions, tmp_path, capsys) -> None:
    run = tmp_path / "run"
    args = ["train", "--sessions", str(sessions), "--prior-steps", "5", "--steps", "2", "--output", str(run)]
    assert main([*args, "--method", "residual_rl"]) == 0
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main([*args, "--method", "whirl"]) == 2
    assert "already holds a residual_rl run: --resume continues it" in capsys.readouterr().err
    assert main([*args, "--method", "whirl", "--resume"]) == 2
    assert "--resume continues it as --method residual_rl, not whirl" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # untouched
    (run / "config.json").write_text("{")
    assert main([*args, "--method", "residual_rl", "--resume"]) == 2
    assert "config.json is unreadable" in capsys.readouterr().err


def test_a_truncated_session_trains_on_what_it_holds_and_says_so(sessions, tmp_path, capsys) -> None:
    """A recording cut short (a crash) is still a recording: its readable transitions are used, the run names
    the file and warns; a whole session gives no such list."""
    from teleop.record.reader import load_transitions

    src = next(sessions.glob("*.mcap"))
    cut = tmp_path / "cut" / src.name
    cut.parent.mkdir()
    data = src.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = train([str(cut.parent)], None, "residual_rl", 2, str(tmp_path / "run"), prior_steps=2)
    assert out["incomplete_sessions"] == [str(cut)] and out["dropped_non_finite"] == {"sessions": 0, "replay": 0}
    assert f"warning: {cut} is truncated or damaged" in capsys.readouterr().err
    whole = load_transitions(sessions)
    assert whole.incomplete == () and 0 < out["transitions"] < len(whole)


def test_demonstrations_beside_hil_sessions_each_reach_their_buffers(sessions, tmp_path, capsys) -> None:
    """A folder of `whirl demos` recordings and teleop sessions with takeovers (the usual one after a day at the
    rig): the demonstrations seed the demonstration buffer, the takeovers the intervention buffer (the teleop
    sessions were added as demonstrations, their takeovers lost, and the demonstrations left out of replay)."""
    import shutil

    from tools.sim_session import record_demos

    mixed = tmp_path / "mixed"
    record_demos("pick_cube", 1, mixed, seed=0)
    for f in sessions.glob("*.mcap"):
        shutil.copy(f, mixed / f.name)
    common = dict(method="whirl", steps=1, prior_steps=3)
    rows = train([str(mixed)], None, output=str(tmp_path / "run"), **common)["replay_rows"]  # type: ignore[arg-type]
    assert rows["demonstrations"] > 0 and rows["intervention"] > 0 and rows["autonomous"] > 0
    alone = train([str(sessions)], None, output=str(tmp_path / "alone"), **common)["replay_rows"]  # type: ignore[arg-type]
    # sessions none of which is told apart as demonstrations: the episodes a policy drove in part are HIL data (all
    # of them went into the demonstration buffer, their takeovers lost), those the operator drove throughout
    # demonstrations
    assert alone["demonstrations"] == 0 and alone["intervention"] > 0 and alone["autonomous"] > 0
    from learning.online import OnlineLearner, RunPolicy

    seeded = OnlineLearner(RunPolicy(tmp_path / "alone")).replay.sizes  # (online: the run's demonstrations alone)
    assert seeded == (0, 0, 0)
    from learning.replay import operated_throughout
    from learning.synthetic import synthetic_batch

    b = synthetic_batch(episodes=3, steps=10, seed=0)
    b.label[:] = np.where(b.episode == 1, 1.0, 0.0)
    b.label[b.episode == 2] = 1.0
    b.label[np.flatnonzero(b.episode == 2)[4]] = 0.0  # (a policy's step in episode 2)
    assert (operated_throughout(b) == (b.episode == 1)).all()
    err = capsys.readouterr().err  # (a person's sessions as demonstrations: their episodes' ends are told)
    assert err.count("note: the demonstrations hold 1 episodes (aborted 1); every one is fit") == 1
    with pytest.raises(InvalidInputError, match="no transitions of episodes that ended in success"):
        train([str(sessions)], None, output=str(tmp_path / "s"), demo_outcomes="success", **common)  # type: ignore[arg-type]
    assert main(["train", "--sessions", str(mixed), "--demo-outcomes", "all", "--prior-steps", "3", "--steps", "1",
                 "--output", str(tmp_path / "all")]) == 0  # fmt: skip
    assert "note:" not in capsys.readouterr().err


def test_train_prior_fits_the_demonstrations_successes_as_train_does(sessions, tmp_path, monkeypatch, capsys) -> None:
    """`whirl demos` records its failed episodes too: `train prior` fit them (`train`'s prior did not)."""
    import tools.train as train_mod
    from tools.sim_session import record_demos

    demos = tmp_path / "demos"
    record_demos("pick_cube", 1, demos, seed=3)
    asked: list[object] = []
    real = train_mod.load_transitions
    monkeypatch.setattr(train_mod, "load_transitions", lambda f, o=None: asked.append(o) or real(f, o))
    for d, how in ((demos, "auto"), (demos, "all"), (sessions, "auto"), (sessions, "success")):
        argv = ["train", "prior", "--sessions", str(d), "--steps", "2", "--demo-outcomes", how]
        assert main([*argv, "--output", str(tmp_path / f"{len(asked)}.pt")]) == (2 if how == "success" else 0)
    assert asked == [("success",), None, None, ("success",)]
    err = capsys.readouterr().err  # (a teleop session's episodes: all fit, and told)
    assert err.count("note: the demonstrations hold 1 episodes (aborted 1)") == 1
    assert "no transitions of episodes that ended in success" in err


def _tensorboard_steps_on_disk(logdir) -> list[int]:
    """The steps of the scalar events the files under `logdir` hold now (read as TensorBoard reads them)."""
    pb = pytest.importorskip("tensorboard.compat.proto.event_pb2")
    import struct

    steps = []
    for f in sorted(logdir.glob("events.out.tfevents.*")):
        data, i = f.read_bytes(), 0
        while i + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = pb.Event.FromString(data[i + 12 : i + 12 + n])
            if event.summary.value:
                steps.append(event.step)
            i += 16 + n
    return steps


def test_every_checkpointed_step_is_in_tensorboard_when_the_checkpoint_is_written(
    sessions, tmp_path, monkeypatch
) -> None:
    """A run killed (SIGKILL) after a checkpoint has that checkpoint's logged steps in its TensorBoard files as in
    metrics.jsonl, so a resume, which goes on from the checkpoint, leaves no hole in either."""
    from learning.agent import WhirlAgent

    run, seen = tmp_path / "run", []
    save = WhirlAgent.save

    def save_and_look(self, path):  # type: ignore[no-untyped-def]
        logged = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
        seen.append((logged, _tensorboard_steps_on_disk(run / "tb")))
        return save(self, path)

    monkeypatch.setattr(WhirlAgent, "save", save_and_look)
    train([str(sessions)], None, "residual_rl", 8, str(run), log_every=2, checkpoint_every=2, prior_steps=5)
    assert [logged for logged, _ in seen][:4] == [[2], [2, 4], [2, 4, 6], [2, 4, 6, 8]]
    assert all(logged == on_disk for logged, on_disk in seen), seen


def test_a_resume_drops_what_was_logged_past_its_checkpoint(sessions, tmp_path, monkeypatch) -> None:
    """Checkpoints every 4 updates, metrics every 2, killed before the last save: the resume goes on from the
    checkpoint, and neither metrics.jsonl nor TensorBoard keeps the lost updates' lines beside the new ones."""
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    from learning.agent import WhirlAgent

    run = tmp_path / "run"
    save, saves = WhirlAgent.save, [0]

    def killed_at_the_end(self, path):  # type: ignore[no-untyped-def]
        saves[0] += 1
        if saves[0] == 2:  # (after the checkpoint at 4, the one at the end of 6 updates)
            raise KeyboardInterrupt
        return save(self, path)

    monkeypatch.setattr(WhirlAgent, "save", killed_at_the_end)
    common = dict(log_every=2, checkpoint_every=4, prior_steps=5)
    with pytest.raises(KeyboardInterrupt):
        train([str(sessions)], None, "residual_rl", 6, str(run), **common)  # type: ignore[arg-type]
    assert json.loads((run / "progress.json").read_text())["step"] == 4
    train([str(sessions)], None, "residual_rl", 8, str(run), resume=True, **common)  # type: ignore[arg-type]
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [2, 4, 6, 8]
    acc = ea.EventAccumulator(str(run / "tb"))
    acc.Reload()
    scalars = acc.Scalars("critic")
    assert [e.step for e in scalars] == [2, 4, 6, 8]  # (the killed run's 6 purged: the resumed run's 6 only)
    assert scalars[2].value == pytest.approx(lines[2]["critic"], rel=1e-6)


def test_the_progress_bar_in_a_log_is_a_line_per_tenth_of_the_run(sessions, tmp_path, capsys) -> None:
    """stderr that is no terminal (a log file, a pipe): whole lines, about ten, no carriage returns."""
    train([str(sessions)], None, "residual_rl", 40, str(tmp_path / "run"), log_every=2, prior_steps=5)
    err = capsys.readouterr().err
    bars = [x for x in err.splitlines() if x.startswith("[")]
    assert "\r" not in err and 10 <= len(bars) <= 11 and err.endswith("\n"), err
    assert bars[0].startswith("[" + "#" * 3 + " " * 27 + "] 4/40 ") and "upd/s critic " in bars[0]
    assert bars[-1].startswith("[##############################] 40/40 ")
