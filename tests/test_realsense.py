"""The RealSense driver on its SDK stand-in (and, where pyrealsense2 is installed, against the real SDK's API)."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.camera import camera_counts
from teleop.devices import CAMERA_CHOICES, DevicesConfig, open_devices
from teleop.errors import DeviceConnectionError
from teleop.realsense import RealSenseCamera, RealSenseConfig, list_realsense
from teleop.realsense_emulator import EmulatedDevice, EmulatedRealSense, pattern, pattern_number
from teleop.realsense_worker import CaptureClock, SetupError, load_sdk

simplejpeg = pytest.importorskip("simplejpeg")

SERIAL = "230322270001"


def _emu(**fault: object) -> EmulatedRealSense:
    return EmulatedRealSense((EmulatedDevice(SERIAL, "Intel RealSense D405", **fault),))  # type: ignore[arg-type]


def _frames(cam: RealSenseCamera, seconds: float) -> list[tuple[float, int, int, float]]:
    """(capture t, frame number, number read from the pattern, read time) of every frame read in `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        f = cam.read()
        if f is not None:
            rgb = simplejpeg.decode_jpeg(f.data)
            assert rgb.shape == (f.height, f.width, 3)
            out.append((f.t, f.seq, pattern_number(rgb), time.monotonic()))
        time.sleep(1 / 240)
    return out


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": ""}, "name must be"),
        ({"serial": " "}, "serial must be"),
        ({"width": 8}, "width must be"),
        ({"fps": 30.5}, "fps must be an int"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"stall_timeout_s": 0.0}, "stall_timeout_s"),
        ({"watchdog_frames": 2}, r"watchdog_frames must be an int in \[3, 10000\]"),
    ],
)
def test_config_refuses_bad_values(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        RealSenseConfig(**kwargs)  # type: ignore[arg-type]


def test_pattern_survives_jpeg() -> None:
    for n in (0, 1, 2, 255, 4097, 65535):
        jpeg = simplejpeg.encode_jpeg(pattern(n, 640, 480), quality=80, colorspace="RGB")
        assert pattern_number(simplejpeg.decode_jpeg(jpeg)) == n


def test_capture_clock_maps_each_domain() -> None:
    rs = _emu()
    clock = CaptureClock(rs)
    arrival = time.monotonic()
    wall = arrival + (time.time() - time.monotonic())
    # global time: host ms since the epoch, 20 ms before the arrival
    t = clock.to_monotonic((wall - 0.020) * 1e3, rs.timestamp_domain.global_time, arrival)
    assert t == pytest.approx(arrival - 0.020, abs=1e-3)
    # hardware clock: offset = the smallest arrival - stamp seen, leaking 1e-4 s per s
    hw = rs.timestamp_domain.hardware_clock
    assert clock.to_monotonic(1000.0, hw, 100.030) == pytest.approx(100.030)  # offset 99.030
    assert clock.to_monotonic(1033.0, hw, 100.080) == pytest.approx(1.033 + 99.030 + 1e-4 * 0.050)  # slower delivery
    assert clock.to_monotonic(1066.0, hw, 100.090) == pytest.approx(100.090)  # faster: offset 99.024
    assert clock.to_monotonic(1100.0, hw, 100.130) == pytest.approx(1.100 + 99.024 + 1e-4 * 0.040)
    assert clock.to_monotonic(5.0, hw, 101.0) == pytest.approx(101.0)  # the device clock restarted: offset anew
    # a stamp after its arrival is clamped to the arrival
    assert clock.to_monotonic((wall + 1.0) * 1e3, rs.timestamp_domain.global_time, arrival) == arrival


def test_frames_arrive_in_order_with_their_times_and_gaps_counted() -> None:
    with RealSenseCamera(RealSenseConfig(name="wrist"), sdk=_emu(drop_every=5, latency_s=0.015)) as cam:
        assert cam.info["serial"] == SERIAL and (cam.info["width"], cam.info["height"]) == (640, 480)
        frames = _frames(cam, 1.5)
        stats = cam.stats
    ts, seqs, drawn, read_at = (np.array(c) for c in zip(*frames, strict=True))
    assert len(frames) >= 25  # 30 Hz less one in five, on a loaded machine
    assert (seqs == drawn).all()  # each frame carries the image it was sent with
    assert (np.diff(seqs) > 0).all() and (np.diff(ts) > 0).all()
    assert not any(s % 5 == 0 for s in seqs)  # the emulator's lost frames never arrive
    assert ((read_at - ts) >= 0.014).all()  # taken before it arrived (the emulated transport's 15 ms)
    assert np.median(read_at - ts) < 0.1
    assert np.median(np.diff(ts)[np.diff(seqs) == 1]) == pytest.approx(1 / 30, abs=3e-3)  # exposure times
    lost = sum(1 for n in range(int(seqs[0]), int(seqs[-1]) + 1) if n % 5 == 0)
    assert stats.dropped.get("sdk", 0) >= lost  # every gap in the frame numbers counted
    assert stats.dropped.get("sdk", 0) + stats.received >= seqs[-1] - seqs[0] + 1
    assert stats.read == len(frames) and stats.restarts == 0 and stats.worker_exits == 0


def test_hardware_clock_frames_are_spaced_at_the_frame_rate() -> None:
    emu = _emu(domain="hardware_clock", drift_ppm=50.0)
    with RealSenseCamera(RealSenseConfig(name="wrist", fps=60, width=424, height=240), sdk=emu) as cam:
        frames = _frames(cam, 1.0)
    ts, seqs, _, read_at = (np.array(c) for c in zip(*frames, strict=True))
    assert (ts <= read_at).all()
    steps = np.diff(ts)[np.diff(seqs) == 1]
    assert np.median(steps) == pytest.approx(1 / 60, abs=1e-3)


def test_a_stalled_stream_is_restarted_without_raising() -> None:
    cfg = RealSenseConfig(name="wrist", stall_timeout_s=0.3, restart_backoff_s=0.05)
    with RealSenseCamera(cfg, sdk=_emu(stall_after_s=0.4)) as cam:
        frames = _frames(cam, 2.0)
        stats = cam.stats
    assert stats.restarts == 1 and stats.worker_exits == 0
    ts = np.array([f[0] for f in frames])
    assert np.diff(ts).max() > 0.3  # the stall, then frames again
    assert ts[-1] > ts[0] + 1.2
    assert (np.diff([f[1] for f in frames]) < 0).sum() == 1  # frame numbers started again with the new pipeline


def test_an_unplugged_camera_is_waited_for_and_streams_again() -> None:
    cfg = RealSenseConfig(name="wrist", stall_timeout_s=0.3, restart_backoff_s=0.1)
    with RealSenseCamera(cfg, sdk=_emu(unplug_at_s=0.5, replug_after_s=0.8)) as cam:
        frames = _frames(cam, 2.5)
        stats = cam.stats
        assert frames[-1][0] > time.monotonic() - 0.6  # streaming again at the end
    assert stats.restarts == 1
    gap = np.diff([f[0] for f in frames]).max()
    assert 0.7 < gap < 1.8


def test_a_killed_capture_process_is_started_again() -> None:
    cfg = RealSenseConfig(name="wrist", restart_backoff_s=0.05)
    with RealSenseCamera(cfg, sdk=_emu()) as cam:
        assert cam.wait_frame(5.0) is not None
        proc = cam._proc
        assert proc is not None
        os.kill(proc.pid, signal.SIGKILL)
        time.sleep(0.2)
        frames = _frames(cam, 2.0)
        stats = cam.stats
        assert cam._proc is not proc and cam._proc is not None and cam._proc.poll() is None
    assert stats.worker_exits == 1
    assert len(frames) > 10
    assert proc.poll() is not None


def test_a_malformed_message_is_dropped_and_counted() -> None:
    import struct

    from teleop.realsense_worker import FRAME_HEADER

    with RealSenseCamera(RealSenseConfig(name="wrist"), sdk=_emu()) as cam:
        for msg in (
            b"S{not json",
            b"R[1, 2]",
            b"X",
            b"F" + b"short",
            b"F" + FRAME_HEADER.pack(math.nan, 1, 640, 480) + b"\xff",
        ):
            cam._handle(msg)
        assert cam.stats.dropped["bad_message"] == 5
        assert struct.calcsize("<dqII") == FRAME_HEADER.size
        assert cam.wait_frame(5.0) is not None  # the stream goes on


def test_disconnect_ends_the_capture_process() -> None:
    cam = RealSenseCamera(RealSenseConfig(name="wrist"), sdk=_emu()).connect()
    proc = cam._proc
    assert proc is not None
    cam.disconnect()
    assert proc.poll() is not None
    cam.disconnect()  # (twice is fine)


@pytest.mark.parametrize(
    ("devices", "cfg", "match"),
    [
        ((), {}, "no RealSense connected"),
        ((EmulatedDevice(SERIAL),), {"serial": "999"}, r"no RealSense with serial '999'; connected: .*230322270001"),
        ((EmulatedDevice(SERIAL), EmulatedDevice("230322270002")), {}, "2 RealSense connected, name one by serial"),
        ((EmulatedDevice(SERIAL, "Intel RealSense D405"),), {"width": 1920, "height": 1080}, "1080@30; it has: "),
    ],
)  # fmt: skip
def test_connect_says_what_is_wrong(devices: tuple[EmulatedDevice, ...], cfg: dict[str, object], match: str) -> None:
    cam = RealSenseCamera(RealSenseConfig(name="wrist", **cfg), sdk=EmulatedRealSense(devices))  # type: ignore[arg-type]
    with pytest.raises(DeviceConnectionError, match=match) as info:
        cam.connect()
    assert str(info.value).count("USB 3 cable") <= 1  # (the hint once: the worker's message had it too)
    assert not cam.connected and (cam._proc is None or cam._proc.poll() is not None)
    with pytest.raises(DeviceConnectionError, match="pick a listed size|rs-enumerate-devices"):
        cam.connect()


def test_read_before_connect_raises() -> None:
    from teleop.errors import NotConnectedError

    with pytest.raises(NotConnectedError):
        RealSenseCamera(RealSenseConfig(), sdk=_emu()).read()
    with pytest.raises(ConfigError, match="sdk must be"):
        RealSenseCamera(RealSenseConfig(), sdk="librealsense")
    with pytest.raises(SetupError, match="unknown SDK"):
        load_sdk("librealsense")


def test_list_shows_devices_and_profiles() -> None:
    listed = list_realsense(EmulatedRealSense((EmulatedDevice(SERIAL, "Intel RealSense D405"), EmulatedDevice("2"))))
    assert [d["serial"] for d in listed] == [SERIAL, "2"]
    assert "640x480@30" in listed[0]["color_profiles"] and "1920x1080@30" not in listed[0]["color_profiles"]
    assert "1920x1080@30" in listed[1]["color_profiles"]


# --- the real SDK (pyrealsense2) -----------------------------------------------------------------------------

_WORKER_USES = {  # every pyrealsense2 class member teleop.realsense_worker calls
    "context": ["query_devices"],
    "device": ["get_info", "query_sensors"],
    "sensor": ["get_stream_profiles"],
    "stream_profile": ["stream_type", "format", "fps", "as_video_stream_profile"],
    "video_stream_profile": ["width", "height"],
    "pipeline": ["start", "stop", "try_wait_for_frames"],
    "config": ["enable_device", "enable_stream"],
    "composite_frame": ["get_color_frame"],
    "frame": ["get_frame_number", "get_timestamp", "get_frame_timestamp_domain", "get_data", "__bool__"],
    "camera_info": ["serial_number", "name", "firmware_version"],
    "stream": ["color"],
    "format": ["rgb8"],
    "timestamp_domain": ["global_time", "system_time", "hardware_clock"],
}


def test_the_worker_uses_only_what_pyrealsense2_has() -> None:
    rs = pytest.importorskip("pyrealsense2", reason="pip install pyrealsense2 (the dev extra has it)")
    for cls, members in _WORKER_USES.items():
        for m in members:
            assert hasattr(getattr(rs, cls), m), f"pyrealsense2.{cls} has no {m}"
    emu = _emu()  # and the stand-in answers the same calls
    ctx = emu.context()
    (dev,) = ctx.query_devices()
    (sensor,) = dev.query_sensors()
    profile = sensor.get_stream_profiles()[0]
    for obj, cls in ((ctx, "context"), (dev, "device"), (sensor, "sensor"), (profile, "stream_profile")):
        assert all(hasattr(obj, m) for m in _WORKER_USES[cls])
    for enum_name in ("camera_info", "stream", "format", "timestamp_domain"):
        assert all(hasattr(getattr(emu, enum_name), m) for m in _WORKER_USES[enum_name])


def test_the_real_sdk_without_a_device_says_so_quickly() -> None:
    pytest.importorskip("pyrealsense2", reason="pip install pyrealsense2 (the dev extra has it)")
    if list_realsense():
        pytest.skip("a RealSense is connected here")
    t0 = time.monotonic()
    with pytest.raises(DeviceConnectionError, match="no RealSense connected"):
        RealSenseCamera(RealSenseConfig(name="wrist")).connect()
    assert time.monotonic() - t0 < 10  # (the SDK's own start() waits 15 s holding the GIL; we ask first)


# --- the rig's device choice ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"camera_device": "usb"}, "camera_device must be one of"),
        ({"robot": "real", "camera_device": "sim"}, "needs robot 'sim'"),
        ({"cameras": ("wrist",), "camera_serials": (("front", "1"),)}, r"names \['front'\], which are not"),
        ({"cameras": ("wrist",), "camera_serials": (("wrist", "1"), ("wrist", "2"))}, "names a camera twice"),
        ({"robot": "real", "cameras": ("wrist", "front"), "camera_serials": (("wrist", "1"),)}, "missing: .'front'"),
        ({"camera_device": "emulated", "cameras": ("wrist",), "camera_fps": 29.97}, "integer rate"),
    ],
)  # fmt: skip
def test_devices_config_refuses_bad_camera_choices(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DevicesConfig(**kwargs)  # type: ignore[arg-type]


def test_cli_choices_match() -> None:
    from tools.cli import CAMERA_CHOICES as CLI_CHOICES

    assert CLI_CHOICES == CAMERA_CHOICES


def test_teleop_records_emulated_realsense_streams(tmp_path: Path) -> None:
    """The whole path: the loop with two emulated RealSense cameras, recorded, read back, decoded for learning."""
    from learning.images import ImageConfig, session_images
    from teleop.record.reader import read_session
    from tools.teleop_run import TeleopRunConfig, run_teleop

    devices = DevicesConfig(cameras=("wrist", "front"), camera_device="emulated", camera_size=(640, 480))
    report = run_teleop(TeleopRunConfig(devices=devices, scripted=True, duration_s=3.0, record=str(tmp_path)))
    assert report.stopped_by == "duration"
    assert report.recording is not None
    assert set(report.cameras) == {"wrist", "front"} and report.cameras["wrist"]["read"] >= 60
    s = read_session(report.recording, topics=["/camera/wrist", "/camera/front"])
    note = json.loads(s.metadata["devices"])["cameras"] if "devices" in s.metadata else ""
    assert note.startswith("emulated: wrist=900000000000 (Intel RealSense D405, firmware"), note
    for topic in ("/camera/wrist", "/camera/front"):
        msgs = s.messages[topic]
        assert len(msgs) >= 60
        seqs = [m["seq"] for m in msgs]
        assert seqs == sorted(seqs)
        rgb = simplejpeg.decode_jpeg(base64.b64decode(msgs[-1]["data"]))
        assert rgb.shape == (480, 640, 3) and pattern_number(rgb) == seqs[-1]
    times = np.linspace(s.messages["/camera/wrist"][5]["t"] + 0.05, s.messages["/camera/wrist"][-5]["t"], 20)
    images, ok = session_images(report.recording, times, ImageConfig(cameras=("wrist", "front")))
    assert ok.all() and images.shape == (20, 2, 3, 60, 80)


def test_open_devices_leaves_out_a_missing_optional_camera() -> None:
    cfg = DevicesConfig(cameras=("wrist",), camera_device="realsense", cameras_optional=True)
    pytest.importorskip("pyrealsense2", reason="pip install pyrealsense2 (the dev extra has it)")
    if list_realsense():
        pytest.skip("a RealSense is connected here")
    with ExitStack() as stack, pytest.warns(UserWarning, match="recording without the wrist camera"):
        d = open_devices(cfg, stack)
        assert d.cameras == []


def test_bench_loop_with_emulated_cameras_is_not_compared_with_a_run_without(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.cli import main

    base = tmp_path / "base.json"
    assert main(["bench", "loop", "--duration", "0.5", "--bare", "0", "--save", str(base)]) == 0
    out = tmp_path / "cam.json"
    args = ["bench", "loop", "--duration", "1.5", "--bare", "0", "--cameras", "wrist", "--camera-device", "emulated"]
    assert main([*args, "--json", str(out), "--compare", str(base)]) == 2  # (refused before it runs)
    assert (
        "measured with --duration 0.5 no --cameras --camera-device sim, this run with --duration 1.5 --cameras "
        "wrist --camera-device emulated: figures of unlike runs do not compare" in capsys.readouterr().err
    )
    assert not out.exists() and main([*args, "--json", str(out)]) == 0
    res = json.loads(out.read_text())["cameras"]
    assert res["device"] == "emulated" and res["streams"] == ["wrist"] and res["counters"]["wrist"]["read"] >= 20


def test_disconnect_during_a_restart_ends_the_new_capture_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """The race: the reader is starting a new capture process (the old one died) when disconnect() comes."""
    import subprocess
    import threading

    import teleop.realsense as realsense

    started: list[subprocess.Popen[bytes]] = []
    real_popen = subprocess.Popen
    restarting = threading.Event()
    cam = RealSenseCamera(RealSenseConfig(name="wrist", restart_backoff_s=0.01), sdk=_emu())

    def popen(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        if started:  # the restart: let disconnect() begin before the child exists
            restarting.set()
            assert cam._closing.wait(10.0)
        proc = real_popen(*args, **kwargs)  # type: ignore[call-overload]
        started.append(proc)
        return proc

    monkeypatch.setattr(realsense.subprocess, "Popen", popen)
    cam.connect()
    try:
        assert cam.wait_frame(10.0) is not None
        os.kill(started[0].pid, signal.SIGKILL)
        assert restarting.wait(10.0)
    finally:
        try:
            cam.disconnect()
        finally:
            alive = [p.pid for p in started if p.poll() is None]
            for p in started:
                if p.poll() is None:
                    p.kill()
                    p.wait(5.0)
    assert len(started) == 2 and alive == []


def test_a_hung_capture_process_is_noticed_killed_and_started_again() -> None:
    """SIGSTOP: the child neither streams nor ends (as one stuck in the SDK); the watchdog replaces it."""
    cfg = RealSenseConfig(name="wrist", watchdog_frames=12, restart_backoff_s=0.05)  # 0.4 s at 30 Hz
    assert cfg.watchdog_s == pytest.approx(0.4)
    with RealSenseCamera(cfg, sdk=_emu()) as cam:
        assert cam.wait_frame(10.0) is not None
        hung = cam._proc
        assert hung is not None
        os.kill(hung.pid, signal.SIGSTOP)
        try:
            deadline = time.monotonic() + 20.0
            while cam.stats.hangs == 0 and time.monotonic() < deadline:
                time.sleep(0.02)
            stats = cam.stats
            assert stats.hangs >= 1 and stats.stale >= 1 and stats.worker_exits == 0
            assert hung.wait(5.0) == -signal.SIGKILL  # the hung one was killed, not left stopped
            assert cam.wait_frame(20.0) is not None  # a new capture process streams
            assert cam._proc is not hung and cam.stats.stale_since is None
            assert camera_counts(cam.stats)["hangs"] >= 1  # in the loop's report
        finally:
            if hung.poll() is None:
                hung.kill()
                hung.wait(5.0)


def test_a_stale_stream_is_reported_while_the_capture_process_recovers_it() -> None:
    """No frames, but the child is alive (its heartbeat): stale, counted once, not killed."""
    cfg = RealSenseConfig(name="wrist", watchdog_frames=15, stall_timeout_s=2.0, restart_backoff_s=0.05)
    with RealSenseCamera(cfg, sdk=_emu(stall_after_s=0.5)) as cam:
        deadline = time.monotonic() + 20.0
        while cam.stats.stale_since is None and time.monotonic() < deadline:
            cam.read()
            time.sleep(0.01)
        stale = cam.stats
        assert stale.stale == 1 and stale.stale_since is not None and stale.hangs == 0
        while cam.stats.restarts == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert cam.wait_frame(10.0) is not None
        stats = cam.stats
    assert stats.stale == 1 and stats.stale_since is None  # fresh again with the restarted pipeline
    assert stats.hangs == 0 and stats.worker_exits == 0 and stats.restarts == 1


def test_a_first_frame_slower_than_the_watchdog_is_not_a_stale_stream() -> None:
    """A start's first frame may take the SDK seconds: it was counted stale after the watchdog's 0.4 s."""
    cfg = RealSenseConfig(name="wrist", watchdog_frames=12, stall_timeout_s=3.0, connect_timeout_s=5.0)
    with RealSenseCamera(cfg, sdk=_emu(latency_s=1.0)) as cam:  # (every frame 1 s after its exposure)
        assert cam.wait_frame(10.0) is not None
        time.sleep(0.3)
        stats = cam.stats
    assert stats.stale == 0 and stats.hangs == 0 and stats.restarts == 0
