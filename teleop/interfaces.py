"""One small interface per device kind. Real drivers and stand-ins implement the same one, so the loop
cannot tell them apart.

Conventions: every timestamp is `time.monotonic()` seconds at the moment the host received or sent the
data; joint vectors follow `retarget.convention` (LEAP motor order, radians, 0 = flat hand); poses are
4x4 homogeneous matrices in metres, named `T_<to>_<from>`.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass, field, replace
from typing import Self

import numpy as np
from numpy.typing import NDArray

from retarget.glove import GloveSample
from teleop.device import Device


@dataclass
class StreamStats:
    """Counters a streaming driver keeps: what arrived, what was dropped and why."""

    received: int = 0
    dropped: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def copy(self) -> Self:
        """A snapshot (its own `dropped` dict), safe to keep while the driver goes on counting."""
        return replace(self, dropped=dict(self.dropped))


class Glove(Device):
    """A data glove streaming one hand's samples (ergonomics + fingertips, see `GloveSample`)."""

    @abstractmethod
    def poll(self) -> GloveSample | None:
        """Non-blocking: the newest valid sample received since the last call, or None if none arrived.
        Invalid messages are dropped and counted in `stats`, never raised."""

    @property
    @abstractmethod
    def stats(self) -> StreamStats: ...

    @property
    @abstractmethod
    def last_receive_time(self) -> float | None:
        """`time.monotonic()` of the newest valid sample, None before the first one (for stale checks)."""


@dataclass(frozen=True)
class SpaceMouseState:
    t: float
    twist: NDArray[np.float64]  # (6,) [vx, vy, vz [m/s], wx, wy, wz [rad/s]] in the robot base frame
    buttons: tuple[bool, ...]


class SpaceMouse(Device):
    @abstractmethod
    def read(self) -> SpaceMouseState:
        """Non-blocking: the newest state (twist after deadzone and scale; zero while no report arrived)."""

    @property
    @abstractmethod
    def last_receive_time(self) -> float | None: ...


@dataclass(frozen=True)
class PedalState:
    t: float
    pressed: bool  # the switch itself, debounced
    engaged: bool  # what the pedal asks for: HUMAN when True (equals `pressed` in momentary mode)
    presses: int  # debounced presses since connect


class Pedal(Device):
    @abstractmethod
    def read(self) -> PedalState:
        """Non-blocking: consume pending input events and return the debounced state."""


@dataclass(frozen=True)
class HandState:
    t: float
    q: NDArray[np.float64]  # (16,) [rad] sim convention, motor order
    dq: NDArray[np.float64]  # (16,) [rad/s]
    current_ma: NDArray[np.float64]  # (16,) [mA]


class Hand(Device):
    """A 16-DoF LEAP hand (real Dynamixel bus or simulator)."""

    @abstractmethod
    def command(self, q_leap: NDArray[np.float64]) -> None:
        """Send a goal position (16,) [rad], sim convention; values are clipped to the joint limits."""

    @abstractmethod
    def read(self) -> HandState: ...


@dataclass(frozen=True)
class ArmState:
    t: float
    q: NDArray[np.float64]  # (7,) [rad]
    dq: NDArray[np.float64]  # (7,) [rad/s]
    T_base_ee: NDArray[np.float64]  # (4, 4) flange pose in the arm base frame [m]


class Arm(Device):
    """A 7-DoF arm taking Cartesian end-effector targets (Franka Cartesian impedance, or the simulator)."""

    @abstractmethod
    def command_pose(self, T_base_ee: NDArray[np.float64]) -> None:
        """Set the end-effector target pose (4, 4) in the base frame [m]."""

    @abstractmethod
    def read(self) -> ArmState: ...

    def hold(self) -> None:
        """Stop moving: hold the current pose (emergency stop path). Default: re-command the measured pose."""
        self.command_pose(self.read().T_base_ee)


class Robot(Device):
    """An arm with a hand on its flange. `advance(now)` lets a simulator catch up with the loop's clock;
    a real robot runs on its own and ignores it."""

    arm: Arm
    hand: Hand

    def advance(self, now: float) -> None:
        """Bring the robot's state up to `now` (seconds on the loop's clock)."""
