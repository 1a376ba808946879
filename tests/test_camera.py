"""The camera interface and the simulated camera (offscreen MuJoCo rendering + JPEG in a thread).

Skipped when the machine cannot create a headless GL context (no libEGL / Mesa).

``python tests/test_camera.py [seconds]`` runs the loop-impact measurement instead: a 120 Hz loop
(absolute deadlines, sleep + spin like `teleop.loop`) driving `SimRig.advance` with a moving arm target,
without cameras, with one and with two, reporting per-tick work and wake-up lateness p50/p99 and the
cameras' render/encode times.
"""

from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.camera import Camera, CameraFrame, CameraStats
from teleop.errors import DeviceConnectionError, NotConnectedError
from teleop.sim.camera import SimCamera, SimCameraConfig, camera_names
from teleop.sim.rig import ARM_HOME, SimRig

simplejpeg = pytest.importorskip("simplejpeg")


@pytest.fixture(scope="module")
def rig() -> SimRig:
    return SimRig()


@pytest.fixture(scope="module")
def egl(rig: SimRig) -> None:
    """Skip the rendering tests where no GL context can be made."""
    try:
        SimCamera(rig).connect().disconnect()
    except DeviceConnectionError as exc:
        pytest.skip(f"offscreen rendering unavailable: {exc}")


def _wait_frame(cam: Camera, timeout_s: float = 3.0) -> CameraFrame:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = cam.read()
        if frame is not None:
            return frame
        time.sleep(0.001)
    raise AssertionError(f"no frame within {timeout_s} s (stats {cam.stats})")


def _snap(cam: SimCamera, now: float) -> CameraFrame:
    """Force a capture at `now` (past any pacing deadline) and wait for its frame."""
    cam.capture(now)
    return _wait_frame(cam)


def _decode(frame: CameraFrame) -> np.ndarray:
    return simplejpeg.decode_jpeg(frame.data, colorspace="RGB")


# --- configuration and errors (no GL needed) ---------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"camera": ""},
        {"name": ""},
        {"width": 8},
        {"height": 5000},
        {"width": 160.0},
        {"fps": 0.0},
        {"fps": math.nan},
        {"fps": 500.0},
        {"jpeg_quality": 0},
        {"jpeg_quality": 101},
        {"backend": "vulkan"},
        {"shadows": 1},
        {"connect_timeout_s": 0.0},
        {"frame_timeout_s": 0.0},
    ],
)
def test_config_rejects_bad_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        SimCameraConfig(**kwargs)  # type: ignore[arg-type]


def test_config_defaults() -> None:
    cfg = SimCameraConfig()
    assert (cfg.camera, cfg.width, cfg.height, cfg.fps, cfg.jpeg_quality) == ("front", 160, 120, 30.0, 80)
    assert cfg.stream_name == "front"
    assert SimCameraConfig(camera="front", name="third_person").stream_name == "third_person"


def test_unknown_camera_lists_the_scene_cameras(rig: SimRig) -> None:
    assert {"front", "side", "top"} <= set(camera_names(rig.model))
    with pytest.raises(ConfigError, match=r"no camera 'nope'.*'front'.*'side'.*'top'"):
        SimCamera(rig, SimCameraConfig(camera="nope"))


def test_size_beyond_offscreen_buffer(rig: SimRig) -> None:
    with pytest.raises(ConfigError, match="offscreen buffer"):
        SimCamera(rig, SimCameraConfig(width=4000, height=3000))


def test_not_connected(rig: SimRig) -> None:
    cam = SimCamera(rig)
    with pytest.raises(NotConnectedError):
        cam.read()
    with pytest.raises(NotConnectedError):
        cam.capture(0.0)
    cam.disconnect()  # safe before connect


# --- rendering -----------------------------------------------------------------------------------------


def test_frames_arrive_at_fps_and_decode(rig: SimRig, egl: None) -> None:
    rig.reset()
    cfg = SimCameraConfig(camera="front", fps=30.0)
    duration_s = 1.0
    frames: list[CameraFrame] = []
    with SimCamera(rig, cfg) as cam:
        t0 = time.monotonic()
        k = 0
        # A 120 Hz loop on absolute deadlines, paced in real time, whose time is its deadlines (so what it
        # captures does not depend on how late a loaded machine wakes it; the renderer's pace still does).
        # The rig is not stepped (state is static).
        while True:
            deadline = t0 + k / 120.0
            if deadline > t0 + duration_s:
                break
            while (now := time.monotonic()) < deadline:
                time.sleep(min(0.001, deadline - now))
            cam.capture(deadline)
            frame = cam.read()
            if frame is not None:
                frames.append(frame)
            k += 1
        give_up = time.monotonic() + 30.0  # let the last capture finish (software rendering, loaded machine)
        while (s := cam.stats).encoded + s.dropped.get("busy", 0) < s.captured and time.monotonic() < give_up:
            time.sleep(0.05)
        if (last := cam.read()) is not None:
            frames.append(last)
        stats = cam.stats
        assert cam.read() is None  # nothing new since the last read
    assert isinstance(stats, CameraStats)
    assert stats.captured == int(duration_s * cfg.fps) + 1, stats  # deadlines 0, 1/30, ..., 1 s
    # Every capture is either encoded or dropped because the renderer was busy (slow CPU rendering).
    assert stats.encoded + stats.dropped.get("busy", 0) == stats.captured, stats
    # How many the renderer keeps up with depends on the machine's load (a benchmark's business); some must.
    assert stats.encoded >= 1, stats
    assert stats.read == len(frames) == stats.encoded - stats.dropped.get("unread", 0)
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    ts = [f.t for f in frames]
    assert np.all(np.diff(ts) > 0)
    assert all(t0 <= t <= t0 + duration_s for t in ts)
    f = frames[-1]
    assert (f.name, f.width, f.height, f.format) == ("front", 160, 120, "jpeg")
    img = _decode(f)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 10.0, "blank image"


def test_image_changes_when_the_arm_moves(rig: SimRig, egl: None) -> None:
    with SimCamera(rig, SimCameraConfig(camera="side", fps=30.0)) as cam:
        rig.reset()
        a = _decode(_snap(cam, 10.0)).astype(np.float64)
        assert cam.read() is None
        again = _decode(_snap(cam, 11.0)).astype(np.float64)
        q = np.asarray(ARM_HOME)
        q[0] += 0.6  # swing the arm about the base
        q[1] += 0.3
        rig.reset(q_arm=q)
        b = _decode(_snap(cam, 12.0)).astype(np.float64)
    rig.reset()
    assert np.abs(a - again).mean() < 1.0  # same state, same picture (up to JPEG noise)
    assert np.abs(a - b).mean() > 3.0 * max(np.abs(a - again).mean(), 0.5)


def test_frame_time_is_capture_time_and_drops_are_counted(rig: SimRig, egl: None) -> None:
    rig.reset()
    with SimCamera(rig, SimCameraConfig(camera="top", fps=10.0)) as cam:
        f = _snap(cam, 100.0)
        assert (f.t, f.seq) == (100.0, 0)
        cam.capture(100.05)  # before the next 10 Hz deadline (100.1): ignored
        time.sleep(0.2)
        assert cam.read() is None and cam.stats.captured == 1
        cam.capture(100.1)
        cam.capture(100.2)  # may replace 100.1 if the renderer had not started it ("busy")
        time.sleep(0.5)
        g = cam.read()
        assert g is not None and g.t == pytest.approx(100.2) and g.seq == 2
        s = cam.stats
        assert s.captured == 3 and s.encoded + s.dropped.get("busy", 0) == 3
        assert s.encoded == 3 or s.dropped.get("busy", 0) == 1
        assert s.dropped.get("unread", 0) == (1 if s.encoded == 3 else 0)
        assert cam.frame_times().shape == (s.encoded, 2)


def test_disconnect_stops_the_render_thread_and_reconnects(rig: SimRig, egl: None) -> None:
    cam = SimCamera(rig, SimCameraConfig(camera="front", name="third_person"))
    before = {t.name for t in threading.enumerate()}
    cam.connect()
    assert "sim-camera-third_person" in {t.name for t in threading.enumerate()}
    cam.disconnect()
    assert {t.name for t in threading.enumerate()} == before
    with pytest.raises(NotConnectedError):
        cam.read()
    with cam:  # a second session on the same object
        assert cam.stats.captured == 0
        assert _snap(cam, 5.0).name == "third_person"


def test_two_cameras_at_once(rig: SimRig, egl: None) -> None:
    rig.reset()
    with SimCamera(rig, SimCameraConfig(camera="front")) as c1, SimCamera(rig, SimCameraConfig(camera="side")) as c2:
        c1.capture(1.0)
        c2.capture(1.0)
        f1, f2 = _wait_frame(c1), _wait_frame(c2)
    assert (f1.name, f2.name) == ("front", "side")
    assert np.abs(_decode(f1).astype(float) - _decode(f2).astype(float)).mean() > 5.0


def test_a_lockstep_capture_whose_frame_never_comes_times_out(
    rig: SimRig, egl: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Lockstep (a simulated clock): `capture` waits for its frame; a render thread that stalls makes it raise
    DeviceTimeoutError after `frame_timeout_s` instead of hanging the experiment; the camera then stops."""
    import mujoco

    from teleop.errors import DeviceTimeoutError

    cfg = SimCameraConfig(camera="front", lockstep=True, frame_timeout_s=1.0, stop_timeout_s=10.0)
    with SimCamera(rig, cfg) as cam:
        gate = threading.Event()
        render = mujoco.mjr_render
        monkeypatch.setattr(mujoco, "mjr_render", lambda *a: (gate.wait(10.0), render(*a)))
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match=r"camera 'front': no frame within 1.0 s \(lockstep\)"):
            cam.capture(1.0)
        assert 0.95 < time.monotonic() - t0 < 3.0
        gate.set()


# --- measurement (not a test) ----------------------------------------------------------------------------


def measure_loop_impact(
    duration_s: float = 5.0, cameras: tuple[str, ...] = ("front", "side"), nice: int = SimCameraConfig.nice
) -> str:
    """Run a 120 Hz loop for `duration_s` with 0, 1 and 2 cameras (render threads at `nice`); return a
    report (ms)."""
    from mink import SE3

    rig = SimRig().connect()
    T_home = rig.arm.read().T_base_ee

    def run(cams: list[SimCamera]) -> tuple[np.ndarray, np.ndarray, int]:
        rig.reset()
        work, late = [], []
        overruns = 0
        period = 1.0 / 120.0
        t0 = time.monotonic() + 0.05
        for k in range(int(duration_s * 120)):
            deadline = t0 + k * period
            while (now := time.monotonic()) < deadline - 0.0004:
                time.sleep(max(0.0, deadline - now - 0.0004))
            while (now := time.monotonic()) < deadline:
                pass
            start = time.perf_counter()
            rig.advance(now)
            rig.hand.read()
            if k % 6 == 0:
                T = T_home.copy()
                T[:3, 3] += 0.05 * np.array([math.sin(now), math.cos(now) - 1.0, 0.5 * math.sin(2 * now)])
                rig.arm.read()
                rig.arm.command_pose(SE3.from_matrix(T).as_matrix())
            for c in cams:
                c.capture(now)
                c.read()
            end = time.perf_counter()
            work.append(end - start)
            late.append(now - deadline)
            if time.monotonic() > deadline + period:
                overruns += 1
        return np.asarray(work) * 1e3, np.asarray(late) * 1e3, overruns

    lines = []
    for n in range(len(cameras) + 1):
        cams = [SimCamera(rig, SimCameraConfig(camera=c, nice=nice)).connect() for c in cameras[:n]]
        try:
            work, late, over = run(cams)
        finally:
            for c in cams:
                c.disconnect()
        p = np.percentile
        line = (
            f"{n} camera(s): tick work p50 {p(work, 50):.3f} p99 {p(work, 99):.3f} max {work.max():.3f} ms; "
            f"wake lateness p50 {p(late, 50):.3f} p99 {p(late, 99):.3f} ms; overruns {over}/{len(work)}"
        )
        for c in cams:
            ft = c.frame_times()[3:] * 1e3  # the first frames include shader compilation
            s = c.stats
            line += (
                f"\n   {c.name}: render p50 {p(ft[:, 0], 50):.2f} p99 {p(ft[:, 0], 99):.2f} ms, encode p50 "
                f"{p(ft[:, 1], 50):.2f} p99 {p(ft[:, 1], 99):.2f} ms; captured {s.captured} encoded {s.encoded} "
                f"dropped {s.dropped}"
            )
        lines.append(line)
    rig.disconnect()
    return "\n".join(lines)


if __name__ == "__main__":
    args = sys.argv[1:]
    seconds = float(args[0]) if args else 5.0
    for nice in [int(a) for a in args[1:]] or [SimCameraConfig.nice]:
        sys.stdout.write(f"render threads at nice +{nice}:\n{measure_loop_impact(seconds, nice=nice)}\n")
