"""Session recording: round trip of every stream, kill -9 and recover, corruption, schema versions,
and the reader's transitions against a hand-built session."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from teleop.episode import Outcome
from teleop.mux import Mode, Transition
from teleop.record import schema as S
from teleop.record.reader import SchemaVersionError, load_transitions, read_session
from teleop.record.recorder import RecorderConfig, SessionMetadata, SessionRecorder
from teleop.record.repair import info, recover, verify
from teleop.scripted_operator import OperatorSchedule
from teleop.sink import ListSink
from tools.cli import main
from tools.teleop_run import TeleopRunConfig, run_teleop


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 4 s scripted session recorded to disk, with what the loop emitted kept in memory."""
    d = tmp_path_factory.mktemp("rec")
    sink = ListSink()
    cfg = TeleopRunConfig(
        scripted=True, duration_s=4.0, record=str(d), schedule=OperatorSchedule(first_s=0.5, every_s=2.0, hold_s=0.8)
    )
    report = run_teleop(cfg, sink)
    assert report.recording is not None
    return Path(report.recording), sink, report


def test_every_stream_round_trips(recorded) -> None:
    path, sink, report = recorded
    s = read_session(path)
    assert s.report.complete and not s.report.problems
    for topic in S.STREAMS:
        assert topic in s.messages, f"no {topic} in the file"
    trs = s.messages[S.TRANSITION.topic]
    assert len(trs) == len(sink.transitions) == report.transitions
    for rec, tr in zip(trs, sink.transitions, strict=True):
        np.testing.assert_array_equal(rec["action"], tr.action)  # floats survive JSON exactly
        np.testing.assert_array_equal(rec["obs"], tr.obs)
        assert rec["label"] == tr.label and rec["mode"] == tr.mode.value and rec["episode"] == tr.episode
    cmds = s.messages[S.HAND_COMMAND.topic]
    assert len(cmds) == len(sink.hand_commands)
    np.testing.assert_array_equal(cmds[-1]["q"], sink.hand_commands[-1][1])
    kinds = [e["kind"] for e in s.messages[S.EVENT.topic]]
    assert kinds == [e.kind for e in sink.events]
    assert [m["kind"] for m in s.messages[S.EPISODE.topic]] == [e[0] for e in sink.episodes]
    glove = s.messages[S.GLOVE.topic]
    assert len(glove) > 240 and len(glove[0]["ergonomics"]) == 20 and len(glove[0]["tips"]) == 15
    # The operator's stream holds exactly the human steps' executed actions.
    human = [tr for tr in sink.transitions if tr.mode is Mode.HUMAN]
    ops = s.messages[S.OPERATOR_ACTION.topic]
    assert len(ops) == len(human) > 0
    np.testing.assert_array_equal(ops[0]["action"], human[0].action)
    meta = s.metadata
    assert meta["format"] == S.FORMAT and meta["task"] == "pick_cube" and json.loads(meta["calibration"])
    assert s.messages[S.RECORDER.topic][-1]["dropped"] == {}


def test_standard_reader_and_schemas(recorded) -> None:
    path, _, _ = recorded
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        names = {sc.name for sc in summary.schemas.values()}
        assert {st.schema_name for st in S.STREAMS.values()} <= names
        for sc in summary.schemas.values():
            doc = json.loads(sc.data)
            assert sc.encoding == "jsonschema" and doc["x-whirl-version"] >= 1
        n = sum(1 for _ in r.iter_messages(topics=[S.TRANSITION.topic]))
    assert n > 0


def test_info_and_cli(recorded, capsys) -> None:
    path, sink, report = recorded
    d = info(path)
    assert d["complete"] and d["takeovers"] == report.takeovers
    # the rates are the loop's own (its timestamps) ...
    t_cmd = [t for t, _ in sink.hand_commands]
    span = t_cmd[-1] - t_cmd[0]
    hand_hz = d["streams"][S.HAND_COMMAND.topic]["rate_hz"]
    assert hand_hz == pytest.approx((len(t_cmd) - 1) / span, rel=1e-6)
    # ... its deadlines 120 Hz, counting the ones an overrun skipped (a slow machine skips some, never bunches) ...
    deadlines = len(t_cmd) - 1 + report.timing["skipped_deadlines"]
    assert deadlines / span == pytest.approx(120.0, rel=0.05)
    # ... and one transition (20 Hz) per six deadlines: each 20 Hz deadline is served (late, after an overrun)
    # or counted as lost
    t_tr = [tr.t for tr in sink.transitions]
    tr_hz = (len(t_tr) - 1) / (t_tr[-1] - t_tr[0])
    assert d["streams"][S.TRANSITION.topic]["rate_hz"] == pytest.approx(tr_hz, rel=1e-6)
    lost = report.timing["skipped_control_deadlines"]
    assert len(t_tr) + lost == pytest.approx(deadlines / 6, abs=1.5)
    assert main(["sessions", "info", str(path)]) == 0
    assert "/glove" in capsys.readouterr().out
    assert main(["sessions", "verify", str(path)]) == 0


def test_recover_refuses_before_writing_and_never_leaves_a_partial_file(recorded, tmp_path, capsys) -> None:
    from retarget.errors import OutputPathError, WhirlError

    path, _, _ = recorded
    out = tmp_path / "out" / "r.mcap"
    for bad, words in ((tmp_path / "none.mcap", "no such file"), (tmp_path, "a directory")):
        for _ in range(2):  # (a second try says the same: nothing was left behind)
            with pytest.raises(WhirlError, match=words):
                recover(bad, out)
            assert not out.exists() and not list(tmp_path.glob("out/*"))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["sessions", "recover", str(empty), "--output", str(out)]) == 2
    assert "error" in capsys.readouterr().err and not list(tmp_path.glob("out/*"))
    assert recover(path, out).messages > 0 and read_session(out).report.complete
    with pytest.raises(WhirlError, match="exists: recover writes a new file"):
        recover(path, out)
    with pytest.raises(OutputPathError, match="a part of .*r.mcap is a file, not a folder"):
        recover(path, out / "x.mcap")
    with pytest.raises(OutputPathError, match="/proc takes no new file"):  # (before any work, no partial file)
        recover(path, "/proc/r.mcap")


def test_messages_unlike_their_schema_are_reported_not_crashed_on(tmp_path) -> None:
    """A file from another program with whirl's topic names: verify and info name the messages and go on."""
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        for topic, msgs in (
            (S.EVENT.topic, [{"type": "note"}, {"t": 1.0, "kind": "takeover"}]),
            (S.TRANSITION.topic, [{"t": 0.0, "foo": 1}]),
            (
                S.EPISODE.topic,
                [
                    [1, 2],
                    {"t": 0.0, "kind": "begin", "episode": "zero"},
                    {"t": None, "kind": "begin", "episode": 0},
                    {"t": 0.0, "kind": "pause", "episode": 0},
                ],
            ),
            (S.HAND_COMMAND.topic, [{"t": 0.0, "q": [0.0] * 5}]),
        ):
            cid = w.register_channel(topic, "json", sid)
            for k, m in enumerate(msgs):
                w.add_message(cid, k, json.dumps(m).encode(), k)
        w.finish()
    problems = verify(p)
    assert any("/events left out: no 't'" in q for q in problems)
    assert any("/transition left out: no 'episode'" in q for q in problems)
    assert any("/episode left out: a JSON list, not an object" in q for q in problems)
    assert any("/episode left out: 'episode' is str" in q for q in problems)
    assert any("/episode left out: 't' is NoneType" in q for q in problems)  # (a time is never null)
    assert any("/episode left out: 'kind' is 'pause', not one of ['begin', 'end']" in q for q in problems)
    assert any("/hand/command left out: 'q' has 5 entries, not 16" in q for q in problems)
    d = info(p)
    assert d["takeovers"] == 1 and d["episodes"] == []


def test_truncated_files_read_and_recover(recorded, tmp_path) -> None:
    path, _, _ = recorded
    data = path.read_bytes()
    counts = []
    for frac in (0.2, 0.5, 0.8, 0.97):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        s = read_session(cut)
        assert not s.report.complete and s.report.problems
        counts.append(sum(len(v) for v in s.messages.values()))
        assert verify(cut)  # reported
        assert main(["sessions", "verify", str(cut)]) == 1
        fixed = tmp_path / f"fixed{frac}.mcap"
        rep = recover(cut, fixed)
        assert rep.messages == counts[-1]
        assert read_session(fixed).report.complete
        assert load_transitions(cut).incomplete == (str(cut),) and load_transitions(fixed).incomplete == ()
    assert counts == sorted(counts) and counts[0] > 0


def _byte_inside_middle_chunk(data: bytes) -> int:
    """The offset of the middle byte of the records of the MCAP chunk nearest the middle of `data` (walks the
    record framing: opcode u8, length u64; a chunk's body: start, end, uncompressed size u64, crc u32,
    compression string (u32 length + bytes), records (u64 length + bytes))."""
    pos, middles = 8, []
    while pos + 9 <= len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        if opcode == 0x06:  # Chunk
            body = pos + 9
            clen = int.from_bytes(data[body + 28 : body + 32], "little")
            rec = body + 32 + clen + 8
            rlen = int.from_bytes(data[rec - 8 : rec], "little")
            middles.append(rec + rlen // 2)
        pos += 9 + length
    assert middles, "no chunk in the recording"
    return min(middles, key=lambda k: abs(k - len(data) // 2))


def test_corrupt_byte_is_reported_not_crashed_on(recorded, tmp_path) -> None:
    path, _, _ = recorded
    data = bytearray(path.read_bytes())
    total = sum(len(v) for v in read_session(path).messages.values())
    # One byte inside the compressed records of the chunk nearest the file's middle. (A byte anywhere in the
    # middle may land in a message index instead, which a sequential read rightly does not need.)
    data[_byte_inside_middle_chunk(bytes(data))] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    s = read_session(bad)
    assert any("corrupt" in p or "unknown record" in p for p in s.report.problems), s.report.problems
    got = sum(len(v) for v in s.messages.values())
    assert 0.5 * total < got < total  # one chunk (about 0.2 s) lost, the rest read
    assert verify(bad)
    fixed = tmp_path / "fixed.mcap"
    assert recover(bad, fixed).messages == got
    assert not verify(fixed)


def test_newer_schema_version_is_refused(tmp_path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "future.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        doc = S.TRANSITION.schema() | {"x-whirl-version": 99}
        sid = w.register_schema(S.TRANSITION.schema_name, "jsonschema", json.dumps(doc).encode())
        cid = w.register_channel(S.TRANSITION.topic, "json", sid)
        w.add_message(cid, 1, b'{"t": 0}', 1)
        w.finish()
    with pytest.raises(SchemaVersionError, match=r"/transition uses whirl.Transition v99"):
        read_session(p)


def _tr(step, label, reward=0.0, done=False, available=True, prior=True, episode=0):
    a = np.full(22, float(step) + 0.5 * label)
    return Transition(
        t=float(step) * 0.05, obs=np.full(36, float(step)), action=a, prior_action=np.zeros(22) if prior else None,
        policy_action=np.ones(22), label=label, mode=Mode.HUMAN if label else Mode.AUTONOMOUS, clamped=False,
        reward=reward, done=done, episode=episode, step=step, label_available=available,
    )  # fmt: skip


def test_transitions_against_a_hand_built_session(tmp_path) -> None:
    p = tmp_path / "hand_built.mcap"
    with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim")) as rec:
        rec.episode_begin(0.0, 0, "pick_cube")
        steps = [_tr(0, 0), _tr(1, 1), _tr(2, 1, prior=False), _tr(3, 0), _tr(4, 0, reward=10.0, done=True)]
        for tr in steps:
            rec.transition(tr)
        rec.episode_end(0.25, 0, Outcome.SUCCESS, 5)
        rec.episode_begin(0.3, 1, "pick_cube")  # an autonomous episode with the pedal off: labels masked
        for k in range(3):
            rec.transition(_tr(k, 0, available=False, episode=1))
    b = load_transitions(p)
    assert len(b) == 4 + 2
    np.testing.assert_array_equal(b.label[:4], [0, 1, 1, 0])
    np.testing.assert_array_equal(b.next_label[:4], [1, 1, 0, 0])
    np.testing.assert_array_equal(b.reward[:4], [0, 0, 0, 10.0])
    np.testing.assert_array_equal(b.done[:4], [0, 0, 0, 1])
    np.testing.assert_array_equal(b.mask, [1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(b.action[1], steps[1].action)  # the operator's command on an intervention
    assert np.isnan(b.prior_action[2]).all() and not np.isnan(b.prior_action[1]).any()
    np.testing.assert_array_equal(b.next_obs[0], steps[1].obs)
    np.testing.assert_array_equal(b.episode, [0, 0, 0, 0, 1, 1])
    s = read_session(p)
    assert [e.outcome for e in s.episodes] == ["success", None]
    assert s.episodes[0].human_steps == 2


def test_a_non_finite_transition_is_recorded_and_left_out_of_the_batch_counted(tmp_path) -> None:
    """The recorder keeps what the loop gave it, NaN included (as null); `load_transitions` leaves out each pair it
    touches (o_k, a_k, o_{k+1}, r_{k+1}) and counts them. A NaN prior action is no defect (filled later)."""
    p = tmp_path / "nan.mcap"
    steps = [_tr(k, 0) for k in range(7)]
    steps[2].obs[5] = np.nan  # pairs (1, 2) and (2, 3)
    steps[4].action[0] = np.inf  # pair (4, 5)
    steps[6] = _tr(6, 0, reward=float("nan"), done=True)  # pair (5, 6)
    steps[0].prior_action[:] = np.nan  # kept
    with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim")) as rec:
        rec.episode_begin(0.0, 0, "pick_cube")
        for tr in steps:
            rec.transition(tr)
        rec.episode_end(0.35, 0, Outcome.SUCCESS, 7)
    raw = read_session(p).messages[S.TRANSITION.topic]
    assert len(raw) == 7 and raw[2]["obs"][5] is None  # (JSON has no NaN: null)
    b = load_transitions(p)
    np.testing.assert_array_equal(b.step, [0, 3])
    assert b.non_finite == 4 and np.isfinite(b.obs).all() and np.isfinite(b.next_obs).all()
    assert np.isnan(b.prior_action[0]).all()
    assert info(p)["non_finite_transitions"] == 3  # (steps 2, 4 and 6)


def test_sessions_info_counts_the_loops_bad_robot_readings(tmp_path) -> None:
    from teleop.mux import MuxEvent
    from teleop.record.repair import format_info

    p = tmp_path / "bad.mcap"
    with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim")) as rec:
        rec.event(MuxEvent(0.1, "bad_reading", detail="arm: dq, T_base_ee"))
        rec.event(MuxEvent(0.2, "bad_reading", detail="hand: q; arm: T_base_ee"))
        rec.event(MuxEvent(0.3, "takeover", np.zeros(16)))
    d = info(p)
    assert d["bad_robot_readings"] == {"arm": 2, "hand": 1} and d["takeovers"] == 1
    assert "robot readings with a NaN or inf (the last good one held): arm 2, hand 1" in format_info(d)
    assert read_session(p).messages[S.EVENT.topic][0]["detail"] == "arm: dq, T_base_ee"


def test_the_recorders_stats_are_on_the_loops_clock(tmp_path) -> None:
    """A simulated clock starts at 0 while the wall clock reads hours: the recorder's own stats messages, written
    while the loop starts up too, carry the loop's time, so the file's duration is the session's."""
    import time

    p = tmp_path / "sim.mcap"
    rec = SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim"), RecorderConfig(stats_interval_s=0.05))
    rec.start()
    time.sleep(0.3)  # (a loop that takes a while to start: several stats intervals before its first message)
    for k in range(20):
        rec.hand_command(0.05 * k, np.zeros(16))
    time.sleep(0.2)
    rec.stop()
    s = read_session(p)
    assert [m["t"] for m in s.messages[S.RECORDER.topic]][-1] == pytest.approx(0.95)
    assert info(p)["duration_s"] == pytest.approx(0.95, abs=1e-6)


def test_queue_overflow_drops_and_counts(tmp_path) -> None:
    p = tmp_path / "overflow.mcap"
    rec = SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim"), RecorderConfig(queue_capacity=100))
    for k in range(150):  # the writer is not running yet: the queue fills, the rest is dropped
        rec.hand_command(float(k), np.zeros(16))
    rec.start()
    rec.stop()
    s = read_session(p)
    assert len(s.messages[S.HAND_COMMAND.topic]) == 100
    assert s.messages[S.RECORDER.topic][-1]["dropped"] == {S.HAND_COMMAND.topic: 50}


def test_sigkill_mid_recording_loses_under_half_a_second(tmp_path) -> None:
    from tools.bench_record import record_and_kill

    d = tmp_path / "killed"
    t_kill = record_and_kill(d, after_s=1.3, min_bytes=100_000, duration_s=60.0)  # recording for a while, then kill
    path = next(d.glob("*.mcap"))
    assert verify(path)  # not complete
    fixed = tmp_path / "fixed.mcap"
    rep = recover(path, fixed)
    s = read_session(fixed)
    assert s.report.complete and rep.messages > 300  # (1.3 s of every stream: ~1000+ on an idle machine)
    last_ns = max(ts[-1] for ts in s.log_times.values())
    lost_s = t_kill - last_ns / 1e9
    assert 0.0 <= lost_s <= 0.5, f"lost {lost_s:.3f} s of data"
    assert len(load_transitions(fixed)) > 0


def test_sigterm_stops_teleop_as_ctrl_c_does(tmp_path) -> None:
    """SIGTERM (a service manager, `timeout`): the loop ends, its report is written and the file is closed whole."""
    import signal

    from tools.bench_record import record_and_signal

    out = tmp_path / "timing.json"
    _, rc = record_and_signal(tmp_path, 0.3, signal.SIGTERM, extra=("--json", str(out)))
    assert rc == 0 and json.loads(out.read_text())["ticks"] > 0
    (f,) = tmp_path.glob("*.mcap")
    assert verify(f) == [] and len(load_transitions(f)) > 0


def test_replay_starts_at_the_loops_first_read_not_at_connect(recorded) -> None:
    """What runs between connecting the replay devices and the loop's first tick (the simulator loading, a
    second on a loaded machine) must not shift the operator's timeline: the first read serves the first
    recorded message, stamped with the read's time."""
    import time

    from teleop.replay import open_replay

    path, _, _ = recorded
    first = read_session(path, topics=[S.GLOVE.topic]).messages[S.GLOVE.topic][0]
    glove, spacemouse, pedal, duration_s = open_replay(path)
    assert 0.0 < duration_s <= 4.0  # the recorded loop ran 4 s
    with glove, spacemouse, pedal:
        time.sleep(0.5)  # 60 recorded glove samples' worth
        t_read = time.monotonic()
        sample = glove.poll()
        assert sample is not None and 0.0 <= sample.t - t_read < 0.05
        np.testing.assert_array_equal(sample.ergonomics, first["ergonomics"])
        assert not pedal.read().engaged  # the first press is 0.5 s into the session


def test_replay_reproduces_the_operator(recorded, tmp_path) -> None:
    """The recorded glove, SpaceMouse and pedal streams drive the loop again: same takeovers, the same
    human steps within the pedal's timing, and the replayed run is recorded too."""
    from teleop.devices import DevicesConfig

    path, sink, report = recorded
    cfg = TeleopRunConfig(devices=DevicesConfig(replay=str(path)), duration_s=4.0, record=str(tmp_path))
    again = run_teleop(cfg)
    assert again.takeovers == report.takeovers
    # within the pedal's timing (2 steps), plus any 20 Hz steps either run lost to a stall on a loaded machine
    lost = sum(r.timing["skipped_control_deadlines"] for r in (report, again))
    assert abs(again.human_transitions - report.human_transitions) <= 2 + lost
    assert again.recording is not None and not verify(again.recording)
    devices = json.loads(read_session(again.recording, topics=()).metadata["devices"])
    assert (devices["glove"], devices["pedal"], devices["replay"]) == ("replay", "replay", str(path))
    with pytest.raises(Exception, match="choose one"):
        TeleopRunConfig(devices=DevicesConfig(replay=str(path)), scripted=True)


def test_a_replay_runs_on_the_task_it_was_recorded_on(recorded, capsys) -> None:
    path = recorded[0]
    assert main(["teleop", "--replay", str(path), "--task", "pull_drawer"]) == 2
    assert f"{path} was recorded on pick_cube: replay it there" in capsys.readouterr().err


def test_a_session_file_that_cannot_be_created_is_a_typed_error(tmp_path: Path) -> None:
    from teleop.record.recorder import RecordingError

    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    with pytest.raises(RecordingError, match=r"cannot create the session file .*file/s\.mcap: \[Errno"):
        SessionRecorder(not_a_dir / "s.mcap", SessionMetadata(task="pick_cube", robot="sim")).start()
    existing = tmp_path / "s.mcap"
    existing.write_bytes(b"kept")
    with pytest.raises(RecordingError, match="File exists"):  # never overwritten
        SessionRecorder(existing, SessionMetadata(task="pick_cube", robot="sim")).start()
    assert existing.read_bytes() == b"kept"


def test_a_recorder_whose_writer_fails_stops_the_loop_and_keeps_what_it_wrote(tmp_path, monkeypatch) -> None:
    import errno

    from teleop.record.recorder import RecordingError

    write = SessionRecorder._write
    calls = [0]

    def full_disk(self, topic, t, obj) -> None:
        calls[0] += 1
        if calls[0] > 1500:  # (about a second of every stream)
            raise OSError(errno.ENOSPC, "No space left on device")
        write(self, topic, t, obj)

    monkeypatch.setattr(SessionRecorder, "_write", full_disk)
    sink = ListSink()
    report = run_teleop(TeleopRunConfig(scripted=True, duration_s=20.0, record=str(tmp_path)), sink)
    assert report.stopped_by.startswith("error: SinkFailedError: the session recorder stopped writing")
    assert "No space left on device" in report.stopped_by and "whirl sessions recover" in report.stopped_by
    assert report.recording is not None and report.transitions < 20 * 20 / 2  # stopped, not run to its end
    fixed = tmp_path / "fixed.mcap"
    rep = recover(report.recording, fixed)
    assert rep.messages > 1000 and read_session(fixed).report.complete

    calls[0] = 1500  # a recorder used alone: its stop() raises it
    rec = SessionRecorder(tmp_path / "alone.mcap", SessionMetadata(task="pick_cube", robot="sim")).start()
    rec.hand_command(0.0, np.zeros(16))
    with pytest.raises(RecordingError, match="the session recorder stopped writing .*alone.mcap"):
        rec.stop()


def test_replay_serves_every_recorded_message_in_order_and_catches_up_when_far_behind() -> None:
    from teleop.replay import ReplayClock, _Stream

    now = [0.0]
    clock = ReplayClock(0.0)
    clock.recorded_now = lambda: now[0]  # type: ignore[method-assign]
    times = [0.000, 0.0075, 0.0083, 0.016, 0.0249]  # (a loop reads one a tick: two may fall within one tick)
    s = _Stream([{"t": t} for t in times], clock)
    served = []
    for k in range(6):  # ticks at 8.3 ms
        now[0] = k / 120 + 0.0001
        m = s.next_due()
        served.append(None if m is None else m["t"])
    assert served == [0.0, 0.0075, 0.0083, 0.016, 0.0249, None]  # (the newest due would have lost 0.0075)
    s = _Stream([{"t": 0.001 * k} for k in range(200)], clock)
    now[0] = 0.1495  # a stalled replay: the oldest due is 150 ms behind
    assert s.next_due() == {"t": 0.149} and s.next_due() is None


def test_a_file_that_cannot_close_is_the_recorders_error_not_a_thread_traceback(tmp_path, capsys) -> None:
    from teleop.record.recorder import RecordingError

    class NoSpace:  # (a full disk: the last buffered bytes cannot go out at close)
        def __init__(self, f) -> None:  # type: ignore[no-untyped-def]
            self.f = f

        def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
            return getattr(self.f, name)

        def close(self) -> None:
            self.f.close()
            raise OSError(28, "No space left on device")

    rec = SessionRecorder(tmp_path / "s.mcap", SessionMetadata(task="pick_cube", robot="sim")).start()
    rec._file = NoSpace(rec._file)  # type: ignore[assignment]
    with pytest.raises(RecordingError, match=r"stopped writing .*s\.mcap: OSError: \[Errno 28\] No space left"):
        rec.stop()
    assert "Exception in thread" not in capsys.readouterr().err


def test_sessions_info_and_verify_keep_no_message_of_a_long_file(tmp_path) -> None:
    """`whirl sessions info` and `verify` decoded every message of the file into memory: 600 MB peak for a 10 min
    session (90 MB file), past a 24 GB machine's memory for an 8 h one. Now one pass that keeps none: their peak
    is the same for a file 8 times as long (past the size of one chunk, what it holds at a time)."""
    import tracemalloc

    from teleop.interfaces import HandState

    def write(p: Path, seconds: int) -> None:
        cfg = RecorderConfig(queue_capacity=1_000_000)
        with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim"), cfg) as rec:
            for k in range(seconds * 120):
                t = k / 120
                rec.hand_state(HandState(t, np.full(16, 0.1), np.zeros(16), np.zeros(16)))
                if k % 6 == 0:
                    ep, step = divmod(k // 6, 100)
                    label = step % 2
                    rec.transition(
                        Transition(
                            t, np.zeros(36), np.zeros(22), None, None, label, Mode.HUMAN, False, episode=ep, step=step
                        )
                    )
                if k % 600 == 0:
                    rec.episode_begin(t, k // 600, "pick_cube")
                if k % 600 == 599:
                    rec.episode_end(t, k // 600, Outcome.TIMEOUT, 100)

    peaks = []
    for seconds in (20, 160):
        p = tmp_path / f"s{seconds}.mcap"
        write(p, seconds)
        tracemalloc.start()
        d, problems = info(p), verify(p)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert problems == [] and d["streams"][S.HAND_STATE.topic]["messages"] == seconds * 120
        assert len(d["episodes"]) == seconds // 5 and d["episodes"][-1]["steps"] == 100
        assert d["episodes"][0]["human_steps"] == 50 and d["duration_s"] == pytest.approx(seconds - 1 / 120)
    assert peaks[1] < 1.5 * peaks[0] + 200_000, peaks  # (decoding all of them: 8 times as much)


def test_session_metadata_reads_the_file_up_to_its_first_message(tmp_path, monkeypatch) -> None:
    """The metadata record precedes every message: a long file was decompressed whole to read it (`whirl train`
    asks it of every session file)."""
    import teleop.record.scan as scan_module
    from teleop.interfaces import HandState
    from teleop.record.reader import session_metadata

    p = tmp_path / "long.mcap"
    cfg = RecorderConfig(queue_capacity=100_000, chunk_size=4096)
    with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim"), cfg) as rec:
        for k in range(3000):
            rec.hand_state(HandState(k / 120, np.full(16, 0.1), np.zeros(16), np.zeros(16)))
    chunks = []
    parse = scan_module._chunk_records
    monkeypatch.setattr(scan_module, "_chunk_records", lambda body: chunks.append(1) or parse(body))
    assert session_metadata(p)["task"] == "pick_cube"
    assert len(chunks) == 1
    chunks.clear()
    assert read_session(p, topics=()).metadata["task"] == "pick_cube" and len(chunks) > 20  # (the whole file)


def test_a_scan_hands_back_the_pages_it_has_read(tmp_path, monkeypatch) -> None:
    """The file's map kept every page the scan had read resident: a long session's whole file counted in the
    reader's RSS (`whirl sessions verify` of an 8 h session: gigabytes). Now each `RELEASE_BYTES` read is let go."""
    import mmap

    import teleop.record.scan as scan_module
    from teleop.interfaces import HandState

    p = tmp_path / "long.mcap"
    cfg = RecorderConfig(queue_capacity=100_000, chunk_size=4096)
    with SessionRecorder(p, SessionMetadata(task="pick_cube", robot="sim"), cfg) as rec:
        for k in range(3000):
            rec.hand_state(HandState(k / 120, np.full(16, 0.1), np.zeros(16), np.zeros(16)))
    released: list[tuple[int, int]] = []
    release = scan_module._release
    monkeypatch.setattr(scan_module, "RELEASE_BYTES", 4 * mmap.PAGESIZE)
    monkeypatch.setattr(scan_module, "_release", lambda mm, a, b: released.append((a, b)) or release(mm, a, b))
    assert info(p)["streams"][S.HAND_STATE.topic]["messages"] == 3000
    size = p.stat().st_size
    assert released[0][0] == 0 and all(b == c for (_, b), (c, _) in itertools.pairwise(released))
    assert all(a % mmap.PAGESIZE == 0 == b % mmap.PAGESIZE for a, b in released)
    assert released[-1][1] > size - 4 * mmap.PAGESIZE - 4096  # (all but the last window: held at most that much)
