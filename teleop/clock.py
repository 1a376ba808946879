"""The loop's clock: wall time on the rig, simulated time for experiments that run faster than real time.

`WallClock` is `time.monotonic` with the loop's sleep-then-spin pacing (`timing.wait_until`).
`SimulatedClock` is a number the loop itself moves: waiting for a deadline jumps to it, so a tick's work
takes no simulated time and the loop runs as fast as the host computes. Every device that stamps or
debounces samples takes the same clock (`ManusZmqGlove(clock=...)`, `EvdevPedal(clock=...)`,
`SpaceMouseDriver(clock=...)`, the stand-ins' `clock=`), and the simulator catches up to the loop's `now`,
so the whole path (drivers, mux, safety, watchdogs, episodes, recorder) runs unchanged on either clock.
"""

from __future__ import annotations

import time
from typing import Protocol

from teleop.timing import wait_until


class Clock(Protocol):
    simulated: bool

    def now(self) -> float: ...

    def wait_until(self, deadline: float, spin_s: float) -> None: ...


class WallClock:
    simulated = False

    def now(self) -> float:
        return time.monotonic()

    def wait_until(self, deadline: float, spin_s: float) -> None:
        wait_until(deadline, spin_s)


class SimulatedClock:
    """Simulated seconds; `now()` only changes when the loop waits for its next deadline."""

    simulated = True

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def __call__(self) -> float:  # usable where a driver takes a `clock: Callable[[], float]`
        return self.t

    def wait_until(self, deadline: float, spin_s: float = 0.0) -> None:
        if deadline > self.t:
            self.t = deadline
