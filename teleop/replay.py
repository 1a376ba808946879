"""Replay a recorded session's operator streams (glove, SpaceMouse, pedal) through the loop, with their
original timing: re-run a session against another calibration or retargeter (`whirl teleop --replay`).

Each replay device implements the live interface; message times are moved onto the loop's clock
(`t_new = t_recorded - t_first + t_start`, one offset shared by the three devices), and a device
serves, at each read, the next message whose time has come (in order; skipping ahead only when 50 ms behind).
`t_start` is the first read of any of them, i.e. the loop's first tick, not their connection: whatever runs
between the two (loading the simulator, warming up the retargeter: a second or more on a loaded machine) would
otherwise shift the operator's timeline against the loop's and cut the start of the session.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from retarget.glove import GloveSample
from teleop.interfaces import Glove, Pedal, PedalState, SpaceMouse, SpaceMouseState, StreamStats
from teleop.record import schema as S
from teleop.record.reader import Session, read_session
from teleop.record.scan import SessionFileError

#: How far behind its recorded time a replayed message may be served (`_Stream.next_due`) [s]
MAX_LAG_S = 0.05


class ReplayClock:
    """The shared offset: set at the first read of any replay device."""

    def __init__(self, t_first: float) -> None:
        self.t_first = t_first
        self.offset: float | None = None

    def start(self) -> None:
        if self.offset is None:
            self.offset = time.monotonic() - self.t_first

    def recorded_now(self) -> float:
        assert self.offset is not None
        return time.monotonic() - self.offset


class _Stream:
    def __init__(self, messages: list[dict[str, Any]], clock: ReplayClock) -> None:
        self.messages = messages
        self.times = np.array([m["t"] for m in messages]) if messages else np.zeros(0)
        self.clock = clock
        self.i = 0  # next message not yet served

    def next_due(self) -> dict[str, Any] | None:
        """The oldest message not yet served whose time has come, if any: one per read, in order, as the recording
        loop read them (a tick that finds two due, after a late one, serves the older and the next tick the other:
        taking the newest lost a tenth of the glove's samples on a loaded machine, and could lose a pedal press).
        Where the oldest is more than `MAX_LAG_S` behind, the newest due (a stalled replay catches up)."""
        self.clock.start()
        t = self.clock.recorded_now()
        j = int(np.searchsorted(self.times, t, side="right"))
        if j <= self.i:
            return None
        self.i = self.i + 1 if t - self.times[self.i] <= MAX_LAG_S else j
        return self.messages[self.i - 1]

    @property
    def finished(self) -> bool:
        return self.i >= len(self.messages)


class ReplayGlove(Glove):
    name = "replay glove"

    def __init__(self, session: Session, clock: ReplayClock) -> None:
        super().__init__()
        self._s = _Stream(session.messages.get(S.GLOVE.topic, []), clock)
        self._stats = StreamStats()
        self._last: float | None = None

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def poll(self) -> GloveSample | None:
        self._require_connected()
        m = self._s.next_due()
        if m is None:
            return None
        assert self._s.clock.offset is not None
        t = m["t"] + self._s.clock.offset
        try:
            sample = GloveSample(t, m["ergonomics"], np.asarray(m["tips"]).reshape(5, 3))
        except Exception:
            self._stats.drop("invalid_recorded_sample")
            return None
        self._stats.received += 1
        self._last = t
        return sample

    @property
    def stats(self) -> StreamStats:
        return self._stats

    @property
    def last_receive_time(self) -> float | None:
        return self._last


class ReplaySpaceMouse(SpaceMouse):
    name = "replay spacemouse"

    def __init__(self, session: Session, clock: ReplayClock) -> None:
        super().__init__()
        self._s = _Stream(session.messages.get(S.SPACEMOUSE.topic, []), clock)
        self._state = SpaceMouseState(0.0, np.zeros(6), ())
        self._last: float | None = None

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def read(self) -> SpaceMouseState:
        self._require_connected()
        m = self._s.next_due()
        if m is not None:
            assert self._s.clock.offset is not None
            self._last = m["t"] + self._s.clock.offset
            self._state = SpaceMouseState(self._last, np.asarray(m["twist"], dtype=np.float64), tuple(m["buttons"]))
        return self._state

    @property
    def last_receive_time(self) -> float | None:
        return self._last


class ReplayPedal(Pedal):
    name = "replay pedal"

    def __init__(self, session: Session, clock: ReplayClock) -> None:
        super().__init__()
        self._s = _Stream(session.messages.get(S.PEDAL.topic, []), clock)
        self._state = PedalState(0.0, False, False, 0)

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def read(self) -> PedalState:
        self._require_connected()
        m = self._s.next_due()
        if m is not None:
            assert self._s.clock.offset is not None
            self._state = PedalState(m["t"] + self._s.clock.offset, m["pressed"], m["engaged"], m["presses"])
        return self._state


def open_replay(path: str | Path) -> tuple[ReplayGlove, ReplaySpaceMouse, ReplayPedal, float]:
    """The three replay devices of a session file and its duration [s]."""
    topics = (S.GLOVE.topic, S.SPACEMOUSE.topic, S.PEDAL.topic)
    s = read_session(path, topics=topics)
    firsts = [s.messages[t][0]["t"] for t in topics if s.messages.get(t)]
    lasts = [s.messages[t][-1]["t"] for t in topics if s.messages.get(t)]
    if not firsts:
        raise SessionFileError(f"{path} has no glove, SpaceMouse or pedal messages to replay")
    clock = ReplayClock(min(firsts))
    return ReplayGlove(s, clock), ReplaySpaceMouse(s, clock), ReplayPedal(s, clock), max(lasts) - min(firsts)
