"""A live glove stand-in: publishes, on a real ZeroMQ PUSH socket on loopback, whatever posture a UI
(or a script) sets, so the browser's finger controls drive the real `ManusZmqGlove` driver.

The published hand moves toward the set posture with a first-order lag (`time_constant_s`, like a
human hand, not a jump), carries a little tremor, and its fingertips come from the same human-hand
model as the synthetic glove. Messages are whirl's msgpack v1 (`teleop.glove.wire`).

`start()` publishes from a thread at `rate_hz` on the wall clock. Lock-step use (a simulated clock, see
teleop/clock.py): leave it unstarted and call `step(t)` once per loop tick; each call publishes one
frame stamped `t`, the lag and tremor advancing by one period.
"""

from __future__ import annotations

import math
import threading
import time
from types import TracebackType
from typing import Self

import numpy as np
import zmq
from numpy.typing import ArrayLike, NDArray

from retarget.convention import N_ERGONOMICS
from retarget.errors import ConfigError, InvalidInputError
from retarget.synthetic_glove import HumanHand, posture
from teleop.errors import DeviceConnectionError
from teleop.glove import wire


class GlovePostureState:
    """The posture the operator asks for (thread-safe: UI callbacks write, the publisher reads)."""

    def __init__(self, initial: str = "open", hand: HumanHand | None = None) -> None:
        self.hand = hand or HumanHand()
        self._lock = threading.Lock()
        self._target = posture(initial, self.hand)

    def set_posture(self, name: str) -> None:
        """A named posture: open, half, closed, power, pinch."""
        p = posture(name, self.hand)
        with self._lock:
            self._target = p

    def set_ergonomics(self, ergonomics_deg: ArrayLike) -> None:
        a = np.asarray(ergonomics_deg, dtype=np.float64)
        if a.shape != (N_ERGONOMICS,) or not np.isfinite(a).all():
            raise InvalidInputError(f"ergonomics must be a finite ({N_ERGONOMICS},) vector [deg], got {a.shape}")
        with self._lock:
            self._target = a.copy()

    def set_value(self, index: int, value_deg: float) -> None:
        if not 0 <= index < N_ERGONOMICS or not math.isfinite(value_deg):
            raise InvalidInputError(f"ergonomics index must be in [0, {N_ERGONOMICS}) and the value finite")
        with self._lock:
            self._target = self._target.copy()
            self._target[index] = value_deg

    def target(self) -> NDArray[np.float64]:
        with self._lock:
            return self._target.copy()


class LiveGlovePublisher:
    def __init__(
        self,
        state: GlovePostureState,
        *,
        address: str = "tcp://127.0.0.1:0",
        rate_hz: float = 120.0,
        time_constant_s: float = 0.12,
        tremor_deg: float = 0.2,
        seed: int = 0,
    ) -> None:
        if not (rate_hz > 0 and time_constant_s > 0 and tremor_deg >= 0):
            raise ConfigError("rate_hz and time_constant_s must be > 0, tremor_deg >= 0")
        self.state = state
        self.address, self.rate_hz, self.tau, self.tremor = address, rate_hz, time_constant_s, tremor_deg
        self._rng = np.random.default_rng(seed)
        self._ergo = state.target()
        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._sock: zmq.Socket[bytes] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._alpha = 1.0 - math.exp(-1.0 / (rate_hz * time_constant_s))  # first-order lag per frame
        self._seq = 0
        self.sent = 0

    @property
    def ergonomics(self) -> NDArray[np.float64]:
        """The hand as last published (20,) [deg]."""
        return self._ergo.copy()

    def open(self) -> Self:
        if self._sock is None:
            ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
            sock = ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDHWM, 100)
            try:
                sock.bind(self.address)
            except zmq.ZMQError as exc:
                sock.close(0)
                ctx.term()
                raise DeviceConnectionError(f"live glove stand-in: cannot bind {self.address!r}: {exc}") from exc
            self._ctx, self._sock = ctx, sock
        return self

    @property
    def endpoint(self) -> str:
        self.open()
        assert self._sock is not None
        return str(self._sock.getsockopt_string(zmq.LAST_ENDPOINT))

    def start(self) -> Self:
        self.open()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="live-glove", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close(0)
        if self._ctx is not None:
            self._ctx.term()
        self._sock = self._ctx = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def step(self, t: float) -> bool:
        """Publish one frame stamped `t` [s] (sender clock); -> whether the socket took it."""
        sock = self._sock
        if sock is None:
            raise DeviceConnectionError("live glove stand-in: open() it before step()")
        target = self.state.target()
        self._ergo = self._ergo + self._alpha * (target - self._ergo) + self._rng.normal(0.0, self.tremor, N_ERGONOMICS)
        tips = self.state.hand.fingertips(self._ergo)
        msg = wire.encode_msgpack(t, "right", self._ergo, tips, seq=self._seq)
        self._seq += 1
        try:
            sock.send(msg, zmq.NOBLOCK)
        except zmq.Again:
            return False  # nobody connected yet, or the reader is slow: the newest posture follows
        self.sent += 1
        return True

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            self.step(time.monotonic())
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
