"""Intel RealSense (D405 wrist, D435 third-person) as a `Camera`: the SDK in a capture process, frames as JPEG.

`RealSenseCamera(RealSenseConfig(name="wrist", serial="230322270000"))` streams the device's RGB8 color stream
(640 x 480 at 30 Hz by default, the rate the paper records). `connect()` starts the capture process
(`python -m teleop.realsense_worker`: why a process, the byte protocol and the timestamp mapping are explained
there) and
returns once it streams, or raises `DeviceConnectionError` saying what is wrong: the SDK missing, no device or
not this serial (listing the connected ones), a size and rate the device does not offer (listing the ones it
does). A reader thread takes the child's messages (a blocking pipe read: no GIL held while it waits) and keeps
the newest frame; `read()` takes it without blocking, as the loop's other cameras do.

While streaming nothing raises into the control loop: a stalled stream is restarted by the child (counted in
`stats.restarts`), a capture process that dies is started again after `restart_backoff_s` (counted in
`stats.worker_exits`), frames the SDK never delivered show as gaps in its frame numbers (`dropped["sdk"]`), a
frame replaced before `read()` took it as ``dropped["unread"]``, a malformed message as
``dropped["bad_message"]``. A policy that needs the images holds its last safe command meanwhile.

Watchdog (`RealSenseConfig.watchdog_s`: `watchdog_frames` frame periods, 30 by default = 1 s at 30 Hz, never
under 0.25 s; a capture process's first frame may take `connect_timeout_s`): no frame for that long makes the
stream stale (`stats.stale` counts the episodes,
`stats.stale_since` is the time of the last frame until the next one arrives). The child says it is alive
while it has no frame to send (a heartbeat every quarter of the watchdog time, also while it waits for a
re-plugged device); a capture process that sent nothing at all for the watchdog time (stopped, or stuck in an
SDK call), or for `connect_timeout_s` while it restarts its pipeline, is hung: it is killed and started again
(`stats.hangs`). The counters reach the loop's report through `camera_counts` like the others.

`sdk`: ``"pyrealsense2"`` (the default, the real SDK: `pip install pyrealsense2`) or an `EmulatedRealSense`
(`teleop.realsense_emulator`: virtual cameras with test-pattern images and scripted faults), which the child
rebuilds from its JSON: the same code path either way.
"""

from __future__ import annotations

import json
import logging
import math
import os
import select
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from retarget.errors import ConfigError
from teleop.camera import Camera, CameraFrame, CameraStats
from teleop.errors import DeviceConnectionError, DeviceTimeoutError
from teleop.realsense_emulator import EmulatedRealSense
from teleop.realsense_worker import FRAME_HEADER, LENGTH, MSG_ERROR, MSG_FRAME, MSG_READY, MSG_STATUS, WorkerConfig

_log = logging.getLogger(__name__)

_HINTS = {
    "sdk_missing": "install the SDK's binding: pip install 'whirl[realsense]' (pyrealsense2)",
    "not_found": "check the USB 3 cable and port, `rs-enumerate-devices`, and the udev rules "
    "(librealsense's 99-realsense-libusb.rules); name each camera by serial (--camera-serial wrist=SERIAL)",
    "profile": "pick a listed size and rate (--camera-size, --camera-fps)",
    "sdk": "the SDK refused: is another program (realsense-viewer, a ROS node) holding the camera?",
}


@dataclass(frozen=True)
class RealSenseConfig:
    """One RealSense color stream. `name` is the stream name frames carry ("wrist", "front"); `serial` the
    device's serial number (None: the only connected device)."""

    name: str = "wrist"
    serial: str | None = None
    width: int = 640  # [px]
    height: int = 480  # [px]
    fps: int = 30  # [Hz] an SDK rate the device offers (5, 15, 30, 60 ...)
    jpeg_quality: int = 80  # [1, 100]
    connect_timeout_s: float = 20.0  # [s] for the capture process to stream (the SDK can take seconds)
    stall_timeout_s: float = 1.0  # [s] without a frame: the child restarts the pipeline
    restart_backoff_s: float = 0.5  # [s] between tries to start again (pipeline or process)
    stop_timeout_s: float = 3.0  # [s] for the capture process to end on disconnect
    watchdog_frames: int = 30  # frame periods without a frame: stale; without any message: hung (module docstring)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name must be a non-empty stream name, got {self.name!r}")
        if self.serial is not None and (not isinstance(self.serial, str) or not self.serial.strip()):
            raise ConfigError(
                f"serial must be the device's serial number (a non-empty string) or None, got {self.serial!r}"
            )
        for field_name in ("width", "height"):
            v = getattr(self, field_name)
            if not isinstance(v, int) or isinstance(v, bool) or not 16 <= v <= 4096:
                raise ConfigError(f"{field_name} must be an int in [16, 4096] px, got {v!r}")
        if not isinstance(self.fps, int) or isinstance(self.fps, bool) or not 1 <= self.fps <= 300:
            raise ConfigError(f"fps must be an int SDK rate in [1, 300] Hz (e.g. 15, 30, 60), got {self.fps!r}")
        q = self.jpeg_quality
        if not isinstance(q, int) or isinstance(q, bool) or not 1 <= q <= 100:
            raise ConfigError(f"jpeg_quality must be an int in [1, 100], got {q!r}")
        for field_name, lo, hi in (
            ("connect_timeout_s", 0.5, 300.0),
            ("stall_timeout_s", 0.1, 60.0),
            ("restart_backoff_s", 0.01, 60.0),
            ("stop_timeout_s", 0.1, 60.0),
        ):
            v = getattr(self, field_name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{field_name} must be in [{lo}, {hi}] s, got {v!r}")
        w = self.watchdog_frames
        if not isinstance(w, int) or isinstance(w, bool) or not 3 <= w <= 10_000:
            raise ConfigError(f"watchdog_frames must be an int in [3, 10000] frame periods, got {w!r}")

    @property
    def watchdog_s(self) -> float:
        """[s] the watchdog's time: `watchdog_frames` frame periods, at least 0.25 s."""
        return max(self.watchdog_frames / self.fps, 0.25)


@dataclass
class RealSenseStats(CameraStats):
    """`CameraStats` plus the stream's recoveries: `restarts` (the child restarted a stalled pipeline),
    `worker_exits` (the capture process ended unasked and was started again), and the watchdog's findings:
    `stale` (times no frame came for `watchdog_s`), `hangs` (times the capture process sent nothing for it, and
    was killed and started again), `stale_since` (`time.monotonic()` of the last frame while the stream is
    stale; None while frames arrive)."""

    restarts: int = 0
    worker_exits: int = 0
    stale: int = 0
    hangs: int = 0
    stale_since: float | None = None


class RealSenseCamera(Camera):
    """A RealSense color stream as a `Camera` (module docstring)."""

    def __init__(self, config: RealSenseConfig | None = None, sdk: str | EmulatedRealSense = "pyrealsense2") -> None:
        super().__init__()
        self.config = config if config is not None else RealSenseConfig()
        self.name = self.config.name
        if isinstance(sdk, EmulatedRealSense):
            self._sdk = "emulated:" + sdk.to_json()
        elif sdk == "pyrealsense2":
            self._sdk = sdk
        else:
            raise ConfigError(f"sdk must be 'pyrealsense2' or an EmulatedRealSense, got {sdk!r}")
        c = self.config
        self._worker_config = WorkerConfig(
            serial=c.serial, width=c.width, height=c.height, fps=c.fps, jpeg_quality=c.jpeg_quality,
            stall_timeout_s=c.stall_timeout_s, restart_backoff_s=c.restart_backoff_s,
            heartbeat_s=c.watchdog_s / 4, poll_ms=max(1, min(100, int(c.watchdog_s / 4 * 1e3))),
        ).to_json()  # fmt: skip
        self._lock = threading.Lock()
        self._frame: CameraFrame | None = None
        self._stats = RealSenseStats()
        self._last_number: int | None = None
        self._info: dict[str, Any] = {}
        self._proc: subprocess.Popen[bytes] | None = None  # the capture process the reader reads
        self._messages: _Messages | None = None  # ... its stdout
        self._children: list[subprocess.Popen[bytes]] = []  # every one started and not yet ended
        self._children_lock = threading.Lock()  # (a start and a disconnect's sweep, one at a time)
        self._reader: threading.Thread | None = None
        self._closing = threading.Event()

    @property
    def info(self) -> dict[str, Any]:
        """What the capture process reported when it started: serial, name, firmware, width, height, fps."""
        return dict(self._info)

    # --- Device -----------------------------------------------------------------------------------

    def _connect(self) -> None:
        self._closing.clear()
        with self._lock:
            self._frame, self._stats, self._last_number = None, RealSenseStats(), None
        self._spawn_and_wait(self.config.connect_timeout_s)  # raises; nothing left running then
        self._reader = threading.Thread(target=self._read_loop, name=f"realsense-{self.name}", daemon=True)
        self._reader.start()

    def _disconnect(self) -> None:
        # Every capture process started is ended, also one the reader is starting right now (a restart): a start
        # takes `_children_lock` and refuses once `_closing` is set, so after this sweep none can begin.
        self._closing.set()
        with self._children_lock:
            children = list(self._children)
        for proc in children:
            self._end_worker(proc)
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.join(self.config.stop_timeout_s)
            if reader.is_alive():
                raise DeviceTimeoutError(
                    f"camera {self.name!r}: the reader did not stop within {self.config.stop_timeout_s} s "
                    "(its capture processes were ended)"
                )
        for proc in children:  # (the reader has ended: nothing reads these pipes now)
            if proc.stdout is not None:
                proc.stdout.close()

    def _spawn_and_wait(self, timeout_s: float) -> None:
        """Start the capture process and wait for its first message: ready, or an error (raised)."""
        cmd = [sys.executable, "-m", "teleop.realsense_worker", self._worker_config, self._sdk]
        with self._children_lock:
            if self._closing.is_set():
                raise DeviceConnectionError(f"camera {self.name!r}: disconnecting, no capture process started")
            # (unbuffered: `_Messages` selects on the pipe itself, so no byte may wait in a Python buffer)
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, bufsize=0)
            self._children.append(proc)
        assert proc.stdout is not None
        messages = _Messages(proc.stdout)
        self._proc, self._messages = proc, messages
        try:
            try:
                msg = messages.next(time.monotonic() + timeout_s)
            except (EOFError, OSError):
                raise DeviceConnectionError(
                    f"camera {self.name!r}: the RealSense capture process ended at start (exit code {proc.wait(5)})"
                ) from None
            if msg is None:
                raise DeviceTimeoutError(
                    f"camera {self.name!r}: the RealSense capture process did not stream within {timeout_s} s; "
                    + _HINTS["not_found"]
                )
            if msg[:1] == MSG_ERROR:
                err = json.loads(msg[1:])
                kind = err.get("kind", "sdk")
                raise DeviceConnectionError(
                    f"camera {self.name!r}: {err.get('message')}; {_HINTS.get(kind, _HINTS['sdk'])}"
                )
            if msg[:1] != MSG_READY:
                raise DeviceConnectionError(f"camera {self.name!r}: the capture process sent {msg[:1]!r} before ready")
            self._info = json.loads(msg[1:])
        except BaseException:
            self._end_worker(proc)
            proc.stdout.close()
            raise

    def _end_worker(self, proc: subprocess.Popen[bytes], kill: bool = False) -> None:
        """Close the capture process's stdin (its signal to end) and kill it if it does not (`kill`: at once)."""
        if proc.stdin is not None and not proc.stdin.closed:
            try:
                proc.stdin.close()
            except OSError:
                pass
        if not kill:
            try:
                proc.wait(self.config.stop_timeout_s)
            except subprocess.TimeoutExpired:
                kill = True
        if kill:
            proc.kill()
            try:
                proc.wait(self.config.stop_timeout_s)
            except subprocess.TimeoutExpired as exc:  # (in the kernel: a USB call that does not return)
                raise DeviceTimeoutError(
                    f"camera {self.name!r}: capture process {proc.pid} did not end within "
                    f"{self.config.stop_timeout_s} s of SIGKILL"
                ) from exc
        with self._children_lock:
            if proc in self._children:
                self._children.remove(proc)

    # --- reader thread ----------------------------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            proc, messages = self._proc, self._messages
            assert proc is not None and proc.stdout is not None and messages is not None
            hung = self._follow(messages)
            if self._closing.is_set():
                break
            if hung:
                with self._lock:
                    self._stats.hangs += 1
                self._end_worker(proc, kill=True)
                _log.warning(
                    "camera %r: the capture process sent nothing for %.2f s (hung); killed it, starting it again",
                    self.name, hung,
                )  # fmt: skip
            else:
                with self._lock:
                    self._stats.worker_exits += 1
                self._end_worker(proc)
                _log.warning(
                    "camera %r: the capture process ended (exit code %s); starting it again", self.name, proc.returncode
                )
            proc.stdout.close()
            while not self._closing.wait(self.config.restart_backoff_s):
                try:
                    self._spawn_and_wait(self.config.connect_timeout_s)
                    break
                except (DeviceConnectionError, DeviceTimeoutError) as exc:
                    if not self._closing.is_set():
                        _log.warning("camera %r: not streaming yet: %s", self.name, exc)
        proc = self._proc
        if proc is not None and proc.stdout is not None:
            proc.stdout.close()

    def _follow(self, messages: _Messages) -> float:
        """Handle the capture process's messages until its stdout ends (-> 0.0) or the watchdog finds it hung
        (-> the seconds it was silent). Marks the stream stale when no frame came for `watchdog_s`."""
        window = self.config.watchdog_s
        first = max(window, self.config.connect_timeout_s)  # (a start's first frame: the SDK may take seconds)
        heard = frame_at = time.monotonic()  # (its ready message)
        framed = False  # a frame came from this process
        recovering = False  # between its "stall" and "restart": an SDK restart may take up to connect_timeout_s
        while True:
            hang_at = heard + (self.config.connect_timeout_s if recovering else window)
            with self._lock:
                stale_at = frame_at + (window if framed else first) if self._stats.stale_since is None else math.inf
            try:
                msg = messages.next(min(hang_at, stale_at))
            except (EOFError, OSError):
                return 0.0
            now = time.monotonic()
            if msg is None:
                if now >= stale_at:  # (a hung child's stream is stale too)
                    with self._lock:
                        self._stats.stale += 1
                        self._stats.stale_since = frame_at
                    _log.warning("camera %r: no frame for %.2f s (stale)", self.name, now - frame_at)
                if now >= hang_at:
                    return now - heard
                continue
            heard = now
            event = self._handle(msg)
            if event == "frame":
                frame_at, framed = now, True
            elif event in ("stall", "restart"):
                recovering = event == "stall"

    def _handle(self, msg: bytes) -> str | None:
        """Count and keep one message; -> "frame", or a status's event, or None (a ready or a dropped one)."""
        kind = msg[:1]
        if kind == MSG_FRAME and len(msg) > 1 + FRAME_HEADER.size:
            t, number, width, height = FRAME_HEADER.unpack_from(msg, 1)
            if not (math.isfinite(t) and width > 0 and height > 0):
                with self._lock:
                    self._stats.drop("bad_message")
                return None
            frame = CameraFrame(
                t=t, name=self.name, width=width, height=height, format="jpeg", data=msg[1 + FRAME_HEADER.size :],
                seq=number,
            )  # fmt: skip
            with self._lock:
                s = self._stats
                s.received += 1
                s.captured += 1
                s.encoded += 1
                last = self._last_number
                if last is not None and number > last + 1:
                    s.dropped["sdk"] = s.dropped.get("sdk", 0) + (number - last - 1)
                self._last_number = number
                if self._frame is not None:
                    s.drop("unread")
                self._frame = frame
                s.stale_since = None
            return "frame"
        try:
            body = json.loads(msg[1:]) if kind in (MSG_STATUS, MSG_READY) else None
        except ValueError:
            body = None
        if isinstance(body, dict) and kind == MSG_STATUS:
            event = body.get("event")
            with self._lock:
                if event == "restart":
                    self._stats.restarts += 1
                    self._last_number = None  # (frame numbers may start again)
            return event if isinstance(event, str) else None
        if isinstance(body, dict) and kind == MSG_READY:
            self._info = body
            return None
        with self._lock:
            self._stats.drop("bad_message")
        return None

    # --- Camera -----------------------------------------------------------------------------------

    def read(self) -> CameraFrame | None:
        self._require_connected()
        with self._lock:
            frame, self._frame = self._frame, None
            if frame is not None:
                self._stats.read += 1
        return frame

    @property
    def stats(self) -> RealSenseStats:
        with self._lock:
            return self._stats.copy()

    def wait_frame(self, timeout_s: float) -> CameraFrame | None:
        """Block until a frame is ready (tests, tools; not for the control loop)."""
        deadline = time.monotonic() + timeout_s
        while True:
            frame = self.read()
            if frame is not None or time.monotonic() >= deadline:
                return frame
            time.sleep(0.002)


class _Messages:
    """Length-prefixed messages from the capture process's stdout, waited for with a deadline (`select` on the
    unbuffered pipe: every byte not taken yet is here or in the pipe)."""

    def __init__(self, pipe: Any) -> None:
        self._fd = pipe.fileno()
        self._buf = bytearray()

    def next(self, deadline: float) -> bytes | None:
        """The next message; None when `deadline` (`time.monotonic()`) passed first; EOFError at the pipe's end."""
        while True:
            if len(self._buf) >= LENGTH.size:
                (n,) = LENGTH.unpack_from(self._buf)
                end = LENGTH.size + n
                if len(self._buf) >= end:
                    msg = bytes(self._buf[LENGTH.size : end])
                    del self._buf[:end]
                    return msg
            if not select.select([self._fd], [], [], max(deadline - time.monotonic(), 0.0))[0]:
                return None
            chunk = os.read(self._fd, 1 << 16)
            if not chunk:
                raise EOFError("the capture process's stdout ended")
            self._buf += chunk


def list_realsense(sdk: str | EmulatedRealSense = "pyrealsense2") -> list[dict[str, Any]]:
    """Connected devices with their RGB8 color profiles (in this process: for a command line, not the loop)."""
    from teleop.realsense_worker import SetupError, color_profiles, device_info, load_sdk

    try:
        rs = sdk if isinstance(sdk, EmulatedRealSense) else load_sdk(sdk)
    except SetupError as exc:
        raise DeviceConnectionError(f"{exc}; {_HINTS[exc.kind]}") from exc
    return [
        device_info(rs, dev) | {"color_profiles": [f"{w}x{h}@{f}" for w, h, f in color_profiles(rs, dev)]}
        for dev in rs.context().query_devices()
    ]


__all__ = ["RealSenseCamera", "RealSenseConfig", "RealSenseStats", "list_realsense"]
