"""Cameras for the session recorder: the `Camera` interface and the `CameraFrame` it hands out.

The paper's rig records a wrist camera (RealSense D405) and a third-person camera (D435) at 30 Hz;
the simulator supplies the same streams (`teleop.sim.camera.SimCamera`). Frames are JPEG-encoded by
the driver, off the control-loop thread, so a recorder only stores bytes.

Conventions (as in `teleop.interfaces`): `CameraFrame.t` is `time.monotonic()` seconds at capture (for
a simulated camera: the loop time at which the simulated state was snapshotted, so it lines up with the
`ArmState`/`HandState` of the same tick); images are RGB, row 0 at the top.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Literal

from teleop.device import Device
from teleop.interfaces import StreamStats

ImageFormat = Literal["jpeg"]


@dataclass(frozen=True)
class CameraFrame:
    """One encoded image."""

    t: float  # [s] time.monotonic() at capture
    name: str  # the camera's stream name (e.g. "wrist", "front")
    width: int  # [px]
    height: int  # [px]
    format: ImageFormat  # encoding of `data`; "jpeg" (baseline JFIF, RGB) for now
    data: bytes  # the encoded image
    seq: int = 0  # capture index since connect (0, 1, ...): gaps are dropped frames


@dataclass
class CameraStats(StreamStats):
    """Counters a camera keeps. `captured`: images taken (for a simulated camera: state snapshots);
    `encoded`: frames that finished encoding; `read`: frames handed out by `read()`; `dropped` by reason
    (e.g. ``"busy"``: a capture replaced one the encoder had not started, ``"unread"``: a frame was
    replaced before `read()` took it)."""

    captured: int = 0
    encoded: int = 0
    read: int = 0


def camera_counts(stats: CameraStats) -> dict[str, int]:
    """A camera's counters as flat ints for a report: read, dropped by reason, and a driver's own extras
    (e.g. a RealSense's restarts)."""
    out = {"read": stats.read} | {f"dropped_{k}": v for k, v in sorted(stats.dropped.items())}
    for key, value in vars(stats).items():
        if isinstance(value, int) and key not in ("read", "received", "captured", "encoded"):
            out[key] = value
    return out


class Camera(Device):
    """A camera streaming encoded frames at a fixed rate. `name` is its stream name."""

    @abstractmethod
    def read(self) -> CameraFrame | None:
        """Non-blocking: the newest frame not yet returned, or None if no new frame is ready. Older
        frames that were never returned are dropped (counted in `stats` as ``"unread"``)."""

    @property
    @abstractmethod
    def stats(self) -> CameraStats:
        """A snapshot of the counters (a copy: safe to keep while the camera runs)."""

    def capture(self, now: float) -> None:
        """Called by the loop after the robot state was brought up to `now` (`time.monotonic()` [s]).
        A simulated camera takes its snapshot here (cheap: a copy of the state at most `fps` times a
        second); a real camera runs on its own and ignores it."""


__all__ = ["Camera", "CameraFrame", "CameraStats", "ImageFormat", "camera_counts"]
