"""A stand-in for pyrealsense2: the API subset `teleop.realsense_worker` uses, with virtual D405/D435 cameras.

The capture process runs the very code it runs on the real SDK against this (`sdk="emulated:" + JSON`), so the
driver's device lookup, profile checks, timestamp mapping, stall recovery and byte protocol are all exercised
without a camera. What is emulated, per device (`EmulatedDevice`):

- enumeration (`context().query_devices()`, `get_info` for serial, name, firmware, product line) and the RGB8
  color profiles the device offers (`query_sensors()[i].get_stream_profiles()`);
- a pipeline that, once started, exposes frame k at ``t0 + k / fps`` and delivers it `latency_s` later; a
  reader that falls behind gets the newest frame only (the skipped frame numbers are the gaps a real queue
  leaves); `try_wait_for_frames(timeout_ms)` blocks until a frame or the timeout;
- timestamps in ``global_time`` (host ms since the epoch, the D400 default) or ``hardware_clock`` (the
  device's own ms since power-up, running `drift_ppm` fast);
- faults: `drop_every` (every n-th frame never arrives), `stall_after_s` (the first start delivers nothing
  after that long, until the pipeline is stopped and started again: a wedged USB stream),
  `unplug_at_s` / `replug_after_s` (the device leaves the bus: not listed, no frames, `start` raises).

Images are a test pattern (`pattern`): the frame number as 16 black/white blocks across the top eighth, over
colour gradients, so a test can read back which frame a decoded JPEG is (`pattern_number`). The emulator
does not pretend to see the scene; the simulator's own cameras (`teleop.sim.camera`) do that.

The profile lists are plausible subsets of the D405's and D435's color modes, not Intel's tables.
"""

from __future__ import annotations

import enum
import json
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray

D405_PROFILES: tuple[tuple[int, int, int], ...] = tuple(
    (w, h, f) for w, h in ((1280, 720), (848, 480), (640, 480), (640, 360), (480, 270), (424, 240)) for f in (5, 15, 30)
) + tuple((w, h, 60) for w, h in ((848, 480), (640, 480), (640, 360), (480, 270), (424, 240)))
D435_PROFILES: tuple[tuple[int, int, int], ...] = tuple(
    (w, h, f)
    for w, h in ((1920, 1080), (1280, 720), (960, 540), (848, 480), (640, 480), (640, 360), (424, 240))
    for f in (6, 15, 30)
) + tuple((w, h, 60) for w, h in ((960, 540), (848, 480), (640, 480), (640, 360), (424, 240)))
_BITS = 16  # pattern: frame number bits across the top band


class stream(enum.Enum):  # noqa: N801 (pyrealsense2's names)
    color = "color"
    depth = "depth"


class format(enum.Enum):  # noqa: N801
    rgb8 = "rgb8"
    bgr8 = "bgr8"
    z16 = "z16"


class camera_info(enum.Enum):  # noqa: N801
    serial_number = "serial_number"
    name = "name"
    firmware_version = "firmware_version"
    product_line = "product_line"


class timestamp_domain(enum.Enum):  # noqa: N801
    hardware_clock = "hardware_clock"
    system_time = "system_time"
    global_time = "global_time"


@dataclass(frozen=True)
class EmulatedDevice:
    serial: str
    name: str = "Intel RealSense D435"
    firmware: str = "5.16.0.1"
    profiles: tuple[tuple[int, int, int], ...] = ()  # () -> the D405's or D435's list, by name
    domain: str = "global_time"  # "global_time" | "hardware_clock"
    latency_s: float = 0.015  # [s] exposure to delivery
    drift_ppm: float = 0.0  # hardware clock only: how much faster the device's clock runs
    drop_every: int = 0  # frame numbers divisible by it never arrive (0: none)
    stall_after_s: float | None = None  # the first start delivers nothing after this many seconds
    unplug_at_s: float | None = None  # [s] after the emulator was made, the device leaves the bus
    replug_after_s: float = 1.0  # [s] ... and comes back this much later

    def color_profiles(self) -> tuple[tuple[int, int, int], ...]:
        if self.profiles:
            return tuple(tuple(p) for p in self.profiles)  # type: ignore[misc]
        return D405_PROFILES if "D405" in self.name else D435_PROFILES


def pattern(frame_number: int, width: int, height: int) -> NDArray[np.uint8]:
    """(height, width, 3) RGB: `frame_number`'s low 16 bits as blocks across the top eighth (bit 15 leftmost,
    white = 1), colour gradients below."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[..., 0] = (np.arange(width, dtype=np.uint32) * 255 // max(width - 1, 1)).astype(np.uint8)[None, :]
    img[..., 1] = (np.arange(height, dtype=np.uint32) * 255 // max(height - 1, 1)).astype(np.uint8)[:, None]
    img[..., 2] = (frame_number * 8) % 256
    band, block = max(height // 8, 1), width // _BITS
    for b in range(_BITS):
        bit = (frame_number >> (_BITS - 1 - b)) & 1
        img[:band, b * block : (b + 1) * block] = 255 if bit else 0
    return img


def pattern_number(rgb: NDArray[np.uint8]) -> int:
    """The frame number `pattern` wrote into `rgb` (read back after a lossy JPEG round trip)."""
    height, width = rgb.shape[:2]
    band, block = max(height // 8, 1), width // _BITS
    n = 0
    for b in range(_BITS):
        patch = rgb[band // 4 : 3 * band // 4, b * block + block // 4 : (b + 1) * block - block // 4]
        n = (n << 1) | int(patch.mean() > 127)
    return n


class _Profile:
    def __init__(self, w: int, h: int, fps: int) -> None:
        self._w, self._h, self._fps = w, h, fps

    def stream_type(self) -> stream:
        return stream.color

    def format(self) -> format:
        return format.rgb8

    def fps(self) -> int:
        return self._fps

    def as_video_stream_profile(self) -> _Profile:
        return self

    def width(self) -> int:
        return self._w

    def height(self) -> int:
        return self._h


class _Sensor:
    def __init__(self, profiles: tuple[tuple[int, int, int], ...]) -> None:
        self._profiles = [_Profile(*p) for p in profiles]

    def get_stream_profiles(self) -> list[_Profile]:
        return list(self._profiles)


class _Device:
    def __init__(self, spec: EmulatedDevice) -> None:
        self.spec = spec

    def get_info(self, key: camera_info) -> str:
        return {
            camera_info.serial_number: self.spec.serial,
            camera_info.name: self.spec.name,
            camera_info.firmware_version: self.spec.firmware,
            camera_info.product_line: "D400",
        }[key]

    def query_sensors(self) -> list[_Sensor]:
        return [_Sensor(self.spec.color_profiles())]


class _Frame:
    def __init__(self, number: int, stamp_ms: float, domain: timestamp_domain, data: NDArray[np.uint8]) -> None:
        self._number, self._stamp_ms, self._domain, self._data = number, stamp_ms, domain, data

    def __bool__(self) -> bool:
        return True

    def get_frame_number(self) -> int:
        return self._number

    def get_timestamp(self) -> float:
        return self._stamp_ms

    def get_frame_timestamp_domain(self) -> timestamp_domain:
        return self._domain

    def get_data(self) -> NDArray[np.uint8]:
        return self._data

    def get_width(self) -> int:
        return int(self._data.shape[1])

    def get_height(self) -> int:
        return int(self._data.shape[0])


class _Frameset:
    def __init__(self, color: _Frame) -> None:
        self._color = color

    def get_color_frame(self) -> _Frame:
        return self._color


class _Config:
    def __init__(self) -> None:
        self.serial: str | None = None
        self.stream: tuple[int, int, int] | None = None

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, kind: stream, width: int, height: int, fmt: format, fps: int) -> None:
        if kind is not stream.color or fmt is not format.rgb8:
            raise RuntimeError(f"the emulator streams color rgb8 only, not {kind} {fmt}")
        self.stream = (width, height, fps)


class _Pipeline:
    def __init__(self, emu: EmulatedRealSense) -> None:
        self._emu = emu
        self._dev: EmulatedDevice | None = None
        self._t0 = 0.0
        self._last_k = -1
        self._stalled_at: float | None = None

    def start(self, config: _Config) -> None:
        if config.stream is None:
            raise RuntimeError("the emulator needs enable_stream(color, ...)")
        listed = [d for d in self._emu.plugged() if config.serial in (None, d.serial)]
        if not listed:
            raise RuntimeError("No device connected")
        dev = listed[0]
        if config.stream not in dev.color_profiles():
            raise RuntimeError("Couldn't resolve requests")
        self._dev = dev
        self._w, self._h, self._fps = config.stream
        self._t0 = time.monotonic()
        self._last_k = -1
        first = self._emu.starts.get(dev.serial, 0) == 0
        self._emu.starts[dev.serial] = self._emu.starts.get(dev.serial, 0) + 1
        self._stalled_at = self._t0 + dev.stall_after_s if first and dev.stall_after_s is not None else None

    def stop(self) -> None:
        if self._dev is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._dev = None

    def _newest_due(self, now: float) -> int:
        """The newest frame index delivered by `now` (-1: none yet), skipping dropped ones."""
        dev = self._dev
        assert dev is not None
        k = int(np.floor((now - dev.latency_s - self._t0) * self._fps))
        while k > self._last_k and dev.drop_every and (k + 1) % dev.drop_every == 0:  # (number k + 1)
            k -= 1
        return k

    def try_wait_for_frames(self, timeout_ms: int = 5000) -> tuple[bool, _Frameset | None]:
        if self._dev is None:
            raise RuntimeError("try_wait_for_frames cannot be called before start()")
        dev = self._dev
        deadline = time.monotonic() + timeout_ms * 1e-3
        while True:
            now = time.monotonic()
            silent = not self._emu.is_plugged(dev) or (self._stalled_at is not None and now >= self._stalled_at)
            k = -1 if silent else self._newest_due(now)
            if k > self._last_k:
                self._last_k = k
                return True, _Frameset(self._frame(k))
            if now >= deadline:
                return False, None
            wake = self._t0 + (self._last_k + 1) / self._fps + dev.latency_s
            time.sleep(min(max(wake - now, 0.0005), deadline - now))

    def _frame(self, k: int) -> _Frame:
        dev = self._dev
        assert dev is not None
        exposure = self._t0 + k / self._fps
        number = k + 1  # (frame numbers count from 1)
        if dev.domain == "hardware_clock":
            stamp_ms = (exposure - self._emu.power_up) * (1.0 + dev.drift_ppm * 1e-6) * 1e3
            domain = timestamp_domain.hardware_clock
        else:
            stamp_ms = (exposure + (time.time() - time.monotonic())) * 1e3
            domain = timestamp_domain.global_time
        return _Frame(number, stamp_ms, domain, pattern(number, self._w, self._h))


@dataclass
class EmulatedRealSense:
    """The module-like object: `rs.context()`, `rs.pipeline(ctx)`, `rs.config()` and the enums."""

    devices: tuple[EmulatedDevice, ...] = ()
    power_up: float = field(default_factory=time.monotonic)  # [s] hardware clocks count from here
    starts: dict[str, int] = field(default_factory=dict)  # pipeline starts per serial

    stream = stream
    format = format
    camera_info = camera_info
    timestamp_domain = timestamp_domain

    def __post_init__(self) -> None:
        self._lock = threading.Lock()

    @classmethod
    def from_json(cls, text: str) -> EmulatedRealSense:
        return cls(tuple(EmulatedDevice(**d) for d in json.loads(text)["devices"]))

    def to_json(self) -> str:
        return json.dumps({"devices": [asdict(d) for d in self.devices]})

    def is_plugged(self, dev: EmulatedDevice) -> bool:
        if dev.unplug_at_s is None:
            return True
        age = time.monotonic() - self.power_up
        return not dev.unplug_at_s <= age < dev.unplug_at_s + dev.replug_after_s

    def plugged(self) -> list[EmulatedDevice]:
        return [d for d in self.devices if self.is_plugged(d)]

    def context(self) -> _Context:
        return _Context(self)

    def pipeline(self, ctx: _Context | None = None) -> _Pipeline:
        return _Pipeline(self)

    def config(self) -> _Config:
        return _Config()


class _Context:
    def __init__(self, emu: EmulatedRealSense) -> None:
        self._emu = emu

    def query_devices(self) -> list[_Device]:
        return [_Device(d) for d in self._emu.plugged()]


__all__ = ["D405_PROFILES", "D435_PROFILES", "EmulatedDevice", "EmulatedRealSense", "pattern", "pattern_number"]
