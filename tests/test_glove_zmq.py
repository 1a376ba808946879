"""Manus glove over ZeroMQ: wire formats, the driver and the stand-in publisher over real loopback sockets."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import msgpack
import numpy as np
import pytest

from retarget.errors import ConfigError
from retarget.glove import GloveSample
from retarget.synthetic_glove import HumanHand, SyntheticGlove
from teleop.errors import DeviceConnectionError, NotConnectedError, ProtocolError
from teleop.glove import wire
from teleop.glove.manus_zmq import ManusZmqConfig, ManusZmqGlove
from teleop.glove.standin import GlovePublisher, hand_frame_nodes, synthesize_skeleton

DEADLINE_S = 3.0
ROOT_POS = (0.12, 1.05, -0.31)
ROOT_QUAT = (0.3, -0.2, 0.5, 0.7)


@pytest.fixture(scope="module")
def traj():
    return SyntheticGlove(seed=3).demo(seconds=2.0)


def poll_until(
    glove: ManusZmqGlove, pred: Callable[[GloveSample], bool] = lambda s: True, deadline_s: float = DEADLINE_S
) -> GloveSample:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        s = glove.poll()
        if s is not None and pred(s):
            return s
        time.sleep(0.0005)
    raise AssertionError(f"no matching sample within {deadline_s} s; stats {glove.stats}")


def wait_for(cond: Callable[[], bool], glove: ManusZmqGlove, deadline_s: float = DEADLINE_S) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        glove.poll()
        if cond():
            return
        time.sleep(0.0005)
    raise AssertionError(f"condition not met within {deadline_s} s; stats {glove.stats}")


@pytest.fixture
def pair(traj) -> Iterator[Callable[..., tuple[GlovePublisher, ManusZmqGlove]]]:
    made: list[tuple[GlovePublisher, ManusZmqGlove]] = []

    def make(pub_kw: dict | None = None, **cfg) -> tuple[GlovePublisher, ManusZmqGlove]:
        pub = GlovePublisher(traj, **(pub_kw or {}))
        glove = ManusZmqGlove(ManusZmqConfig(address=pub.endpoint, **cfg)).connect()
        made.append((pub, glove))
        assert pub.wait_for_peer(DEADLINE_S)
        return pub, glove

    yield make
    for pub, glove in made:
        pub.stop()
        glove.disconnect()


# ------------------------------------------------------------------------------------------- wire


def test_ergonomics_csv_round_trip(traj):
    left, right = traj.ergonomics[5], traj.ergonomics[9]
    payload = wire.encode_ergonomics_csv(left, right)
    assert payload.count(b",") == 39 and not payload.endswith(b",")
    frame = wire.parse_any(payload)
    assert isinstance(frame, wire.ErgonomicsFrame)
    np.testing.assert_array_equal(frame.left, [float(f"{v:.3f}") for v in left])
    np.testing.assert_array_equal(frame.of("right"), [float(f"{v:.3f}") for v in right])
    exact = wire.parse_ergonomics_csv(wire.encode_ergonomics_csv(left, right, decimals=None))
    np.testing.assert_array_equal(exact.left, left)


@pytest.mark.parametrize("n_gloves", [1, 2])
def test_skeleton_csv_round_trip(traj, n_gloves):
    nodes = synthesize_skeleton(
        HumanHand(), traj.ergonomics[7], traj.tips[7], wire.axis_map_matrix(wire.DEFAULT_AXIS_MAP["right"]),
        np.array(ROOT_POS), np.array(ROOT_QUAT),
    )  # fmt: skip
    gloves = [wire.SkeletonGlove("6bb82ce1", nodes), wire.SkeletonGlove("B8852964".lower(), nodes + 1.0)][:n_gloves]
    payload = wire.encode_skeleton_csv(gloves)
    assert payload.count(b",") + 1 == 176 * n_gloves
    parsed = wire.parse_any(payload)
    assert isinstance(parsed, tuple) and len(parsed) == n_gloves
    assert [g.glove_id for g in parsed] == [g.glove_id for g in gloves]
    for got, sent in zip(parsed, gloves, strict=True):
        np.testing.assert_allclose(got.nodes, sent.nodes, atol=5e-4 + 1e-12)
    exact = wire.parse_skeleton_csv(wire.encode_skeleton_csv(gloves, decimals=None))
    np.testing.assert_array_equal(exact[0].nodes, nodes)


def test_msgpack_round_trip_is_exact(traj):
    payload = wire.encode_msgpack(12.5, "left", traj.ergonomics[3], traj.tips[3], seq=42)
    frame = wire.parse_any(payload)
    assert isinstance(frame, wire.MsgpackFrame)
    assert (frame.t, frame.hand, frame.seq) == (12.5, "left", 42)
    np.testing.assert_array_equal(frame.ergonomics, traj.ergonomics[3])
    np.testing.assert_array_equal(frame.tips, traj.tips[3])
    raw = msgpack.unpackb(payload)
    assert raw["v"] == 1 and len(raw["ergo"]) == 20 and len(raw["tips"]) == 15


@pytest.mark.parametrize(
    ("payload", "error", "words"),
    [
        (b"", wire.MalformedMessageError, "empty"),
        (b"1.0,2.0,3.0", wire.FieldCountError, "valid: 40"),
        (b",".join([b"1.0"] * 39), wire.FieldCountError, "39"),
        (b",".join([b"1.0"] * 20 + [b"x"] + [b"1.0"] * 19), wire.MalformedMessageError, "field 20"),
        (b",".join([b"1.0"] * 12 + [b"nan"] + [b"1.0"] * 27), wire.NonFiniteValueError, "field 12"),
        (b",".join([b"1.0"] * 12 + [b"inf"] + [b"1.0"] * 27), wire.NonFiniteValueError, "inf"),
        (b",".join([b"zz"] + [b"0.0"] * 175), wire.MalformedMessageError, "hexadecimal"),
        (b"hello", wire.MalformedMessageError, "neither"),
    ],
)
def test_csv_parse_errors(payload, error, words):
    with pytest.raises(error, match=words) as exc:
        wire.parse_any(payload)
    assert isinstance(exc.value, ProtocolError)


def test_msgpack_parse_errors(traj):
    good = msgpack.unpackb(wire.encode_msgpack(1.0, "right", traj.ergonomics[0], traj.tips[0]))
    cases = [
        ({**good, "v": 2}, wire.UnsupportedVersionError, "version 2"),
        ({k: v for k, v in good.items() if k != "v"}, wire.MalformedMessageError, "no version"),
        ({**good, "ergo": good["ergo"][:19]}, wire.FieldCountError, "20 values, got 19"),
        ({**good, "tips": [*good["tips"][:4], math.nan, *good["tips"][5:]]}, wire.NonFiniteValueError, "index 4"),
        ({**good, "hand": "both"}, wire.MalformedMessageError, "hand"),
        ({**good, "ergo": ["a"] * 20}, wire.MalformedMessageError, "numbers"),
        ({**good, "t": "now"}, wire.MalformedMessageError, "'t'"),
    ]
    for msg, error, words in cases:
        with pytest.raises(error, match=words):
            wire.parse_msgpack(msgpack.packb(msg))
    with pytest.raises(wire.MalformedMessageError):
        wire.parse_msgpack(msgpack.packb(good)[:-5])
    with pytest.raises(wire.MalformedMessageError, match="map"):
        wire.parse_msgpack(msgpack.packb([1, 2]))


def test_skeleton_to_tips_undoes_root_pose_and_axis_map(traj):
    for hand in ("right", "left"):
        M = wire.axis_map_matrix(wire.DEFAULT_AXIS_MAP[hand])
        nodes = synthesize_skeleton(HumanHand(), traj.ergonomics[11], traj.tips[11], M, np.array(ROOT_POS),
                                    np.array(ROOT_QUAT))  # fmt: skip
        np.testing.assert_allclose(wire.skeleton_to_tips(nodes, M), traj.tips[11], atol=1e-12)
    # Default map: a flat right hand with the root unrotated points along Manus +z, thumb toward -x, back up +y.
    M = wire.axis_map_matrix(("+z", "-x", "+y"))
    assert np.linalg.det(M) == pytest.approx(-1.0)
    np.testing.assert_array_equal(M @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(M @ [-1, 0, 0], [0, 1, 0])
    # The synthetic skeleton's chain kinematics reproduce the HumanHand tips exactly.
    pos, rot = hand_frame_nodes(HumanHand(), traj.ergonomics[20])
    np.testing.assert_allclose(pos[list(wire.SKELETON_TIP_NODES)], HumanHand().fingertips(traj.ergonomics[20]),
                               atol=1e-15)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    q = wire.matrix_to_quat(wire.quat_to_matrix(ROOT_QUAT))
    np.testing.assert_allclose(q, np.array(ROOT_QUAT) / np.linalg.norm(ROOT_QUAT), atol=1e-12)


@pytest.mark.parametrize("spec", [("+x", "+x", "+y"), ("x", "+y", "+z"), ("+x", "+y"), ("+w", "+y", "+z")])
def test_bad_axis_map_is_a_config_error(spec):
    with pytest.raises(ConfigError, match="valid"):
        wire.axis_map_matrix(spec)


# ----------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        ({"hand": "both"}, "right"),
        ({"format": "json"}, "msgpack"),
        ({"address": "localhost:8000"}, "tcp://"),
        ({"stale_after_s": 0.0}, "stale_after_s"),
        ({"rcvhwm": 0}, "rcvhwm"),
        ({"glove_id": "xyz"}, "hexadecimal"),
        ({"axis_map": ("+x", "+x", "+z")}, "repeats"),
        ({"tip_nodes": (4, 9, 14, 19, 25)}, "tip_nodes"),
        ({"address": "tcp://127.0.0.1:99999"}, r"a TCP port is 1 to 65535, got '99999'"),
        ({"address": "tcp://127.0.0.1:0"}, r"a TCP port is 1 to 65535, got '0'"),  # (connect: port 0 is no port)
        ({"address": "tcp://127.0.0.1:99999", "bind": True}, r"a TCP port is 0 to 65535"),
    ],
)
def test_config_validation(kw, words):
    with pytest.raises(ConfigError, match=words):
        ManusZmqConfig(**kw)


def test_not_connected_and_bad_address():
    glove = ManusZmqGlove(ManusZmqConfig())
    with pytest.raises(NotConnectedError):
        glove.poll()
    with pytest.raises(ConfigError, match="a TCP port is 1 to 65535, got ''"):
        ManusZmqConfig(address="tcp://no-such-transport:")
    with pytest.raises(DeviceConnectionError, match="connect .*check the endpoint"):
        ManusZmqGlove(ManusZmqConfig(address="nosuch://127.0.0.1:8000")).connect()
    with pytest.raises(DeviceConnectionError, match="bind"):
        ManusZmqGlove(ManusZmqConfig(address="tcp://256.1.1.1:9", bind=True)).connect()
    with GlovePublisher(fmt="msgpack") as pub:  # a port already bound by someone else
        with pytest.raises(DeviceConnectionError, match="bind .*another process .* is bound there"):
            ManusZmqGlove(ManusZmqConfig(address=pub.endpoint, bind=True)).connect()
    assert not glove.connected
    glove.disconnect()  # safe when never connected


# ------------------------------------------------------------------------------- driver + publisher


def test_msgpack_stream_equals_what_was_sent(pair, traj):
    pub, glove = pair({"fmt": "msgpack"})
    for i in (0, 17, 233):
        pub.send_frame(i)
        s = poll_until(glove)
        np.testing.assert_array_equal(s.ergonomics, traj.ergonomics[i])
        np.testing.assert_allclose(s.tips, traj.tips[i], atol=1e-9, rtol=0)
        assert not glove.last_tips_from_model
        assert glove.last_sender_time is not None and glove.last_sender_time <= s.t
    assert glove.stats.received == 3 and glove.stats.dropped_total == 0
    assert glove.stats.last_seq == 2


@pytest.mark.parametrize("decimals", [3, 9])
def test_bridge_stream_equals_what_was_sent(pair, traj, decimals):
    pub, glove = pair({"fmt": "bridge", "decimals": decimals, "root_position": ROOT_POS, "root_quat": ROOT_QUAT})
    # %.3f: 0.5 mm per coordinate plus the rounded root quaternion (1e-3 x 0.2 m); %.9f: float noise.
    tol = 2e-3 if decimals == 3 else 1e-8
    for i in (4, 120, 199):
        pub.send_frame(i)  # skeleton, then ergonomics
        want = np.array([float(f"{v:.{decimals}f}") for v in traj.ergonomics[i]])
        s = poll_until(glove, lambda s: np.array_equal(s.ergonomics, want))
        np.testing.assert_array_equal(s.ergonomics, want)  # exactly the values on the wire
        np.testing.assert_allclose(s.tips, traj.tips[i], atol=tol, rtol=0)
        assert not glove.last_tips_from_model
    assert glove.stats.tips_from_model == 0 and glove.stats.dropped_total == 0


def test_ergonomics_only_stream_uses_the_flagged_tip_model(pair, traj):
    pub, glove = pair({"fmt": "ergonomics_csv", "hand": "left"}, hand="left")
    pub.send_frame(50)
    s = poll_until(glove)
    want = np.array([float(f"{v:.3f}") for v in traj.ergonomics[50]])
    np.testing.assert_array_equal(s.ergonomics, want)
    np.testing.assert_allclose(s.tips, HumanHand().fingertips(want), atol=1e-12)
    assert glove.last_tips_from_model and glove.stats.tips_from_model == 1
    pub.send_raw(wire.encode_ergonomics_csv(np.zeros(20), traj.ergonomics[50]))  # left glove not connected
    wait_for(lambda: glove.stats.dropped.get("glove_absent", 0) == 1, glove)


def test_skeleton_format_requires_a_fresh_skeleton(pair, traj):
    pub, glove = pair({"fmt": "ergonomics_csv"}, format="skeleton_csv")
    pub.send_frame(1)
    wait_for(lambda: glove.stats.dropped.get("skeleton_stale", 0) == 1, glove)
    pub2, glove2 = pair({"fmt": "skeleton_csv"}, format="msgpack")
    pub2.send_frame(1)
    wait_for(lambda: glove2.stats.dropped.get("unexpected_format", 0) == 1, glove2)


def test_two_glove_skeleton_selects_by_glove_id(pair, traj):
    pub, glove = pair({"fmt": "bridge", "other_glove_id": "b8852964", "decimals": 9}, glove_id="6BB82CE1")
    pub.send_frame(30)
    s = poll_until(glove, lambda s: glove.stats.tips_from_skeleton > 0)
    np.testing.assert_allclose(s.tips, traj.tips[30], atol=1e-8)
    pub2, glove2 = pair({"fmt": "bridge", "other_glove_id": "b8852964"})
    pub2.send_frame(30)
    wait_for(lambda: glove2.stats.dropped.get("ambiguous_glove", 0) == 1, glove2)


@pytest.mark.parametrize(
    ("fmt", "faults"),
    [
        ("msgpack", {"malformed": "malformed", "short": "wrong_count", "nan": "non_finite",
                     "wrong_hand": "wrong_hand", "bad_version": "unknown_version", "zero_tips": "tips_degenerate"}),
        ("bridge", {"malformed": "malformed", "short": "wrong_count", "nan": "non_finite",
                    "wrong_hand": "wrong_glove", "zero_tips": "tips_degenerate"}),
        ("skeleton_csv", {"malformed": "malformed", "short": "wrong_count", "nan": "non_finite",
                          "zero_tips": "tips_degenerate"}),
    ],
)  # fmt: skip
def test_faults_are_dropped_counted_and_the_stream_continues(pair, traj, fmt, faults):
    pub, glove = pair({"fmt": fmt}, glove_id="6bb82ce1")

    def valid() -> int:  # a skeleton-only stream yields no samples (no ergonomics) but valid skeletons
        return glove.stats.samples + glove.stats.skeletons

    pub.start()
    wait_for(lambda: valid() > 0, glove)
    for fault in faults:
        pub.inject(fault)
    expected = {reason: list(faults.values()).count(reason) for reason in faults.values()}
    wait_for(lambda: all(glove.stats.dropped.get(r, 0) >= n for r, n in expected.items()), glove)
    assert glove.stats.dropped == expected
    before = valid()
    wait_for(lambda: valid() > before + 3, glove)  # the stream continues


def test_stale_after_pause_and_fresh_after_resume(pair):
    pub, glove = pair({"fmt": "msgpack"}, stale_after_s=0.05)
    assert glove.is_stale(time.monotonic()) and glove.last_receive_time is None
    pub.start()
    poll_until(glove)
    assert not glove.is_stale(glove.last_receive_time)
    pub.pause()
    glove.poll()  # drain what was queued before the pause
    paused_at = time.monotonic()
    wait_for(lambda: glove.is_stale(time.monotonic()), glove)
    assert time.monotonic() - paused_at >= 0.05 - 1e-3
    assert glove.poll() is None
    pub.resume()
    poll_until(glove)
    assert not glove.is_stale(time.monotonic())


def test_driver_binds_and_publisher_connects(traj):
    glove = ManusZmqGlove(ManusZmqConfig(address="tcp://127.0.0.1:0", bind=True)).connect()
    try:
        pub = GlovePublisher(traj, address=glove.endpoint, bind=False, fmt="msgpack")
        with pub:
            s = poll_until(glove)
            assert s.ergonomics.shape == (20,) and s.tips.shape == (5, 3)
    finally:
        glove.disconnect()
    assert not glove.connected


def test_publish_to_poll_latency(pair, traj, record_property):
    pub, glove = pair({"fmt": "msgpack"})
    pub.start()
    lat: list[float] = []
    end = time.monotonic() + DEADLINE_S
    while len(lat) < 100 and time.monotonic() < end:
        s = glove.poll()
        if s is not None and glove.last_sender_time is not None:
            lat.append(s.t - glove.last_sender_time)
        time.sleep(0.0002)
    assert len(lat) >= 50, glove.stats
    p50, p99 = np.percentile(lat, [50, 99]) * 1e3
    record_property("latency_ms_p50", round(float(p50), 3))
    record_property("latency_ms_p99", round(float(p99), 3))
    print(f"publish->poll latency over {len(lat)} samples: p50 {p50:.3f} ms, p99 {p99:.3f} ms")
    assert 0 <= p50 < 20 and p99 < 100  # loopback; generous so that loaded CI machines do not flake
    assert glove.stats.seq_gaps == 0


# -- the stand-in publisher in its own process ---------------------------------------------------------------


def _record_children(monkeypatch: pytest.MonkeyPatch) -> list:
    import subprocess

    import teleop.glove.standin_process as standin_process

    started: list[subprocess.Popen[bytes]] = []
    real_popen = subprocess.Popen

    def popen(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        proc = real_popen(*args, **kwargs)  # type: ignore[call-overload]
        started.append(proc)
        return proc

    monkeypatch.setattr(standin_process.subprocess, "Popen", popen)
    return started


def test_publisher_process_that_does_not_come_up_times_out_and_leaves_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from teleop.errors import DeviceTimeoutError
    from teleop.glove.standin_process import GlovePublisherProcess

    started = _record_children(monkeypatch)
    pub = GlovePublisherProcess()
    pub._cmd = [sys.executable, "-c", "import time; time.sleep(30)"]  # never prints its endpoint
    t0 = time.monotonic()
    try:
        with pytest.raises(DeviceTimeoutError, match=r"did not print its endpoint within 1.0 s"):
            pub.start(timeout_s=1.0)
        assert time.monotonic() - t0 < 20.0  # (not the child's 30 s)
        assert not pub.running and len(started) == 1 and started[0].poll() is not None
        assert started[0].stdout is not None and started[0].stdout.closed
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait(5.0)
    with pytest.raises(ConfigError, match="timeout_s must be"):
        pub.start(timeout_s=0.0)


def test_publisher_process_that_fails_says_why_and_leaves_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from teleop.glove.standin_process import GlovePublisherProcess

    started = _record_children(monkeypatch)
    pub = GlovePublisherProcess()
    pub._cmd = [sys.executable, "-c", "import sys; print('hello'); sys.stderr.write('no socket for you'); sys.exit(3)"]
    with pytest.raises(DeviceConnectionError, match="failed to start: hello"):
        pub.start(timeout_s=20.0)
    pub._cmd = [sys.executable, "-c", "import sys; raise SystemExit('the socket is taken')"]
    with pytest.raises(DeviceConnectionError, match="failed to start: the socket is taken$"):  # (its last lines)
        pub.start(timeout_s=20.0)
    with pytest.raises(ConfigError, match="timeout_s must be a finite time"):
        pub.start(timeout_s=True)
    assert not pub.running and started[0].returncode is not None and pub._stderr.closed


def test_publisher_process_streams_to_the_driver_and_stops() -> None:
    from teleop.glove.standin_process import GlovePublisherProcess

    with GlovePublisherProcess(seed=1, seconds=2.0, fmt="bridge") as pub:
        assert pub.running and pub.endpoint.startswith("tcp://127.0.0.1:")
        proc = pub._proc
        with ManusZmqGlove(ManusZmqConfig(address=pub.endpoint, bind=False, hand="right")) as glove:
            poll_until(glove, deadline_s=20.0)
    assert not pub.running and proc is not None and proc.poll() is not None


def test_a_stand_in_process_that_writes_much_to_stderr_keeps_running(tmp_path) -> None:
    """Its stderr was a pipe nobody read while it ran: 64 kB of warnings and the child stopped in its write."""
    import sys

    from teleop.glove.standin_process import GlovePublisherProcess

    script = tmp_path / "chatty.py"
    script.write_text(
        "import sys\nsys.stderr.write('w' * 200_000)\nsys.stderr.flush()\n"
        "print('endpoint tcp://127.0.0.1:1', flush=True)\nsys.stdin.read()\n"
    )
    pub = GlovePublisherProcess()
    pub._cmd = [sys.executable, str(script)]
    with pub.start(timeout_s=30.0):
        assert pub.endpoint == "tcp://127.0.0.1:1" and pub.running
    assert not pub.running
