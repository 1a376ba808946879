"""The RealSense capture process: the SDK's pipeline, JPEG encoding, and the byte protocol to the driver.

Why a process: pyrealsense2 holds the GIL inside some calls (measured: `pipeline.start()` with no device
connected blocks every Python thread of the process for its 15 s; a control loop beside it would stall),
so `teleop.realsense.RealSenseCamera` runs the SDK here, in a child process
(``python -m teleop.realsense_worker CONFIG_JSON SDK``), and reads what it writes to its stdout. The child
also does the JPEG encoding, off the loop's interpreter. It ends when its stdin closes (the driver's
disconnect, or the driver's process dying).

Wire protocol (child -> parent on stdout; each message is a 4-byte little-endian length, then that many
bytes; no pickle: the parent parses these bytes itself and nothing else):

- ``b"R" + JSON``: ready: ``{"serial", "name", "firmware", "width", "height", "fps"}`` (once per start).
- ``b"F" + <dqII> + JPEG``: a frame: capture time [s] on `time.monotonic()` (CLOCK_MONOTONIC is one clock
  for every process on Linux), the SDK's frame number, width, height [px]; then the JPEG bytes.
- ``b"S" + JSON``: a status event while streaming: ``{"event": "stall" | "restart" | "alive", "message"}``
  (``alive``: the heartbeat, sent when nothing else was sent for `heartbeat_s`: no frame, or waiting for the
  device; the driver takes a child that sends nothing at all for its watchdog time as hung).
- ``b"E" + JSON``: a fatal error before streaming: ``{"kind": "sdk_missing" | "not_found" | "profile" |
  "sdk", "message"}``; the child exits after it.

Capture times: the SDK stamps a frame in one of three domains. ``global_time`` (the D400 default) and
``system_time`` are host milliseconds since the epoch: mapped with ``time.time() - time.monotonic()`` at
arrival. ``hardware_clock`` is the camera's own clock: mapped by the smallest arrival-minus-stamp offset seen
(the transport latency at its best), leaking 100 us/s so a drifting device clock does not pin it.

Stalls: when no frame arrives for `stall_timeout_s`, the child reports ``stall``, stops the pipeline and
starts it again (the device may have been re-plugged; it waits until it is listed again), then reports
``restart``. It never gives up while the parent wants frames.

The SDK is named by `sdk`: ``"pyrealsense2"`` (the real one) or ``"emulated:" + JSON`` (the stand-in in
`teleop.realsense_emulator`, same API subset, built in the child from that JSON).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

LENGTH = struct.Struct("<I")  # each message's length prefix
FRAME_HEADER = struct.Struct("<dqII")  # t [s monotonic], frame number, width, height [px]
MSG_READY, MSG_FRAME, MSG_STATUS, MSG_ERROR = b"R", b"F", b"S", b"E"
_HW_LEAK_S_PER_S = 1e-4  # a hardware-clock offset may grow this fast (100 ppm drift between the clocks)


@dataclass(frozen=True)
class WorkerConfig:
    """What the child opens: plain values only (it crosses the process boundary as JSON)."""

    serial: str | None
    width: int
    height: int
    fps: int
    jpeg_quality: int
    stall_timeout_s: float
    restart_backoff_s: float
    heartbeat_s: float = 0.25  # [s] the longest the child stays silent (the driver's watchdog time / 4)
    poll_ms: int = 100  # [ms] the longest one wait for frames blocks (how fast a stop is seen; <= heartbeat_s)

    def to_json(self) -> str:
        return json.dumps(self.__dict__)

    @classmethod
    def from_json(cls, text: str) -> WorkerConfig:
        return cls(**json.loads(text))


class SetupError(Exception):
    """The child cannot start streaming; `kind` says why (see the module docstring)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def load_sdk(spec: str) -> Any:
    """The pyrealsense2 module, or the emulator for ``"emulated:" + JSON``."""
    if spec.startswith("emulated:"):
        from teleop.realsense_emulator import EmulatedRealSense

        return EmulatedRealSense.from_json(spec[len("emulated:") :])
    if spec != "pyrealsense2":
        raise SetupError("sdk", f"unknown SDK {spec!r}; valid: 'pyrealsense2' or 'emulated:<json>'")
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise SetupError(
            "sdk_missing", f"the RealSense SDK's Python binding is not installed ({exc}): pip install pyrealsense2"
        ) from exc
    return rs


def device_info(rs: Any, dev: Any) -> dict[str, str]:
    """A device's serial, name and firmware."""
    return {
        "serial": str(dev.get_info(rs.camera_info.serial_number)),
        "name": str(dev.get_info(rs.camera_info.name)),
        "firmware": str(dev.get_info(rs.camera_info.firmware_version)),
    }


def color_profiles(rs: Any, dev: Any) -> list[tuple[int, int, int]]:
    """The device's RGB8 color stream profiles as (width, height, fps), sorted."""
    found = set()
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.stream_type() == rs.stream.color and p.format() == rs.format.rgb8:
                v = p.as_video_stream_profile()
                found.add((int(v.width()), int(v.height()), int(p.fps())))
    return sorted(found)


def _find_device(rs: Any, ctx: Any, serial: str | None) -> Any:
    devices = list(ctx.query_devices())  # (once: a device plugged in meanwhile must not shift the two lists)
    listed = [device_info(rs, dev) for dev in devices]
    if not devices:
        raise SetupError("not_found", "no RealSense connected")  # (the driver adds what to check)
    if serial is None:
        if len(devices) > 1:
            raise SetupError("not_found", f"{len(devices)} RealSense connected, name one by serial: {listed}")
        return devices[0]
    for dev, info in zip(devices, listed, strict=True):
        if info["serial"] == serial:
            return dev
    raise SetupError("not_found", f"no RealSense with serial {serial!r}; connected: {listed}")


def _start(rs: Any, ctx: Any, cfg: WorkerConfig) -> tuple[Any, dict[str, Any]]:
    dev = _find_device(rs, ctx, cfg.serial)
    info: dict[str, Any] = device_info(rs, dev)
    serial = info["serial"]
    profiles = color_profiles(rs, dev)
    if (cfg.width, cfg.height, cfg.fps) not in profiles:
        shown = ", ".join(f"{w}x{h}@{f}" for w, h, f in profiles)
        raise SetupError(
            "profile",
            f"RealSense {serial} has no RGB8 color stream {cfg.width}x{cfg.height}@{cfg.fps}; it has: {shown}",
        )
    pipe = rs.pipeline(ctx)
    rs_cfg = rs.config()
    rs_cfg.enable_device(serial)
    rs_cfg.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
    try:
        pipe.start(rs_cfg)
    except RuntimeError as exc:
        raise SetupError("sdk", f"RealSense {serial}: the pipeline did not start: {exc}") from exc
    return pipe, info | {"width": cfg.width, "height": cfg.height, "fps": cfg.fps}


class CaptureClock:
    """Maps an SDK timestamp [ms] in its domain to `time.monotonic()` seconds (module docstring)."""

    def __init__(self, rs: Any) -> None:
        self._global = {rs.timestamp_domain.global_time, rs.timestamp_domain.system_time}
        self._hw = rs.timestamp_domain.hardware_clock
        self._hw_offset: float | None = None  # [s] monotonic - device clock, at its smallest
        self._hw_last = (0.0, 0.0)  # (device stamp [s], arrival [s]) of the previous hardware-clock frame

    def to_monotonic(self, stamp_ms: float, domain: Any, arrival: float) -> float:
        stamp = stamp_ms * 1e-3
        if domain in self._global:
            t = stamp - (time.time() - time.monotonic())
        elif domain == self._hw:
            prev_stamp, prev_arrival = self._hw_last
            if self._hw_offset is None or stamp < prev_stamp:  # first frame, or the device clock restarted
                self._hw_offset = arrival - stamp
            else:
                self._hw_offset = min(self._hw_offset + _HW_LEAK_S_PER_S * (arrival - prev_arrival), arrival - stamp)
            self._hw_last = (stamp, arrival)
            t = stamp + self._hw_offset
        else:
            t = arrival
        return min(t, arrival)  # (a frame cannot be taken after it arrived)

    def reset(self) -> None:
        self._hw_offset = None


def send_message(out: BinaryIO, msg: bytes) -> None:
    out.write(LENGTH.pack(len(msg)) + msg)
    out.flush()


def serve(out: BinaryIO, stop: threading.Event, config_json: str, sdk: str) -> None:
    """Set up, then stream to `out` until `stop` is set."""
    try:
        _serve(lambda msg: send_message(out, msg), stop, WorkerConfig.from_json(config_json), sdk)
    except (BrokenPipeError, OSError):
        pass  # the parent went away


class _Sender:
    """`send` that remembers when it last sent, and the heartbeat that fills a silence of `heartbeat_s`."""

    def __init__(self, send: Callable[[bytes], None], heartbeat_s: float) -> None:
        self._send, self._heartbeat_s = send, heartbeat_s
        self._sent_at = time.monotonic()

    def __call__(self, msg: bytes) -> None:
        self._send(msg)
        self._sent_at = time.monotonic()

    def beat(self, why: str) -> None:
        if time.monotonic() - self._sent_at >= self._heartbeat_s:
            self(MSG_STATUS + json.dumps({"event": "alive", "message": why}).encode())


def _serve(send_raw: Callable[[bytes], None], stop: threading.Event, cfg: WorkerConfig, sdk: str) -> None:
    send = _Sender(send_raw, cfg.heartbeat_s)
    try:
        import simplejpeg

        rs = load_sdk(sdk)
        ctx = rs.context()
        pipe, info = _start(rs, ctx, cfg)
    except SetupError as exc:
        send(MSG_ERROR + json.dumps({"kind": exc.kind, "message": str(exc)}).encode())
        return
    except Exception as exc:  # the SDK's own errors (RuntimeError and others)
        send(MSG_ERROR + json.dumps({"kind": "sdk", "message": f"{type(exc).__name__}: {exc}"}).encode())
        return
    send(MSG_READY + json.dumps(info).encode())
    clock = CaptureClock(rs)
    last_frame_at = time.monotonic()
    try:
        while not stop.is_set():
            ok, frames = pipe.try_wait_for_frames(cfg.poll_ms)
            now = time.monotonic()
            color = frames.get_color_frame() if ok else None
            if not color:
                if now - last_frame_at > cfg.stall_timeout_s:
                    pipe = _restart(send, stop, rs, ctx, cfg, pipe, now - last_frame_at)
                    clock.reset()
                    last_frame_at = time.monotonic()
                else:
                    send.beat(f"no frame for {now - last_frame_at:.2f} s")
                continue
            last_frame_at = now
            t = clock.to_monotonic(color.get_timestamp(), color.get_frame_timestamp_domain(), now)
            image = np.asanyarray(color.get_data()).reshape(cfg.height, cfg.width, 3)
            jpeg = simplejpeg.encode_jpeg(image, quality=cfg.jpeg_quality, colorspace="RGB")
            send(MSG_FRAME + FRAME_HEADER.pack(t, int(color.get_frame_number()), cfg.width, cfg.height) + jpeg)
    finally:
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass


def _restart(
    send: _Sender,
    stop: threading.Event,
    rs: Any,
    ctx: Any,
    cfg: WorkerConfig,
    pipe: Any,
    silent_s: float,
) -> Any:
    """Report the stall, stop the pipeline, start it again once the device is back (until `stop`)."""
    send(MSG_STATUS + json.dumps({"event": "stall", "message": f"no frame for {silent_s:.2f} s"}).encode())
    try:
        pipe.stop()
    except RuntimeError:
        pass
    while not stop.is_set():
        try:
            pipe, _ = _start(rs, ctx, cfg)
        except (SetupError, RuntimeError):  # not listed again yet, or not ready to stream
            retry_at = time.monotonic() + cfg.restart_backoff_s
            while not stop.is_set() and (wait := retry_at - time.monotonic()) > 0:
                send.beat("waiting for the device")
                stop.wait(min(wait, cfg.heartbeat_s))
            continue
        send(MSG_STATUS + json.dumps({"event": "restart", "message": "streaming again"}).encode())
        return pipe
    return None


def main(argv: list[str]) -> int:
    """``python -m teleop.realsense_worker CONFIG_JSON SDK``: stream to stdout until stdin closes."""
    config_json, sdk = argv
    # Ctrl-C in the terminal reaches this process too: the driver that started it stops it (stdin's EOF), so it
    # must not end on its own first (the driver would take that for a crash and start it again)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # stray prints (the SDK's, a library's) go to stderr, never into the protocol
    stop = threading.Event()

    def watch_stdin() -> None:
        # until EOF (the driver closed it, or its process ended); os.read, not sys.stdin's buffer: a daemon thread
        # blocked holding the buffer's lock makes an interpreter that ends first abort ("Fatal Python error")
        with contextlib.suppress(OSError):
            while os.read(0, 4096):
                pass
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    serve(out, stop, config_json, sdk)
    return 0


__all__ = [
    "FRAME_HEADER",
    "CaptureClock",
    "SetupError",
    "WorkerConfig",
    "color_profiles",
    "device_info",
    "main",
    "send_message",
    "serve",
]

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
