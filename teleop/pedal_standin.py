"""A foot-pedal stand-in below evdev's `InputDevice` surface: `InjectedInputDevice` yields real `evdev.InputEvent`
objects, with kernel-style timestamps and the same framing a USB keyboard produces (EV_MSC/MSC_SCAN, EV_KEY,
EV_SYN/SYN_REPORT), so `EvdevPedal`'s own event processing (key filter, repeat, debounce, SYN_DROPPED resync,
unplug) runs unchanged: `EvdevPedal(config, device=InjectedInputDevice(clock=clock))`.

Why not `evdev.UInput`: a real virtual device needs a writable /dev/uinput (and /dev/input nodes to read it
back); neither exists in containers/CI, so the stand-in must not depend on it.

Events are scheduled at times on `clock` and become readable once `clock()` reaches them, as if the switch had
moved then; their timestamps are `t + event_clock_offset_s` (use ~1.7e9 to mimic CLOCK_REALTIME timestamps).
"""

from __future__ import annotations

import errno
import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterator, Sequence

from evdev import InputEvent, ecodes

from retarget.errors import InvalidInputError
from teleop.pedal import key_code

_MSC_SCAN_BASE = 0x70000  # HID usage page 7 (keyboard), as USB keyboards report it


class InjectedInputDevice:
    """Implements `teleop.pedal.InputDeviceLike` from a schedule of injected switch events.

    `press`/`release`/`tap`/`repeat` schedule events (default: now); `bounces=n` adds n chatter cycles
    `bounce_interval_s` apart before the contact settles (press: down, up, down, ...; release: up, down, up, ...)
    and the methods return the time the contact settles. An edge asked for before the key's previous edge has
    settled (while it bounces, or stamped a moment before it began) starts once that one has settled (a foot
    cannot lift off a switch that is still closing: otherwise a release asked for in the same instant as a
    press would settle first and leave the key down).
    `overflow()` drops everything pending and queues SYN_DROPPED (as a kernel buffer overrun does);
    `active_keys()` then tells the truth. `unplug()` makes reads (and grab/ungrab) fail with ENODEV from its
    time on.
    """

    def __init__(
        self,
        *,
        key: str = "KEY_B",
        extra_keys: Sequence[str] = ("KEY_A", "KEY_C"),
        name: str = "PCsensor FootSwitch (injected)",
        clock: Callable[[], float] = time.monotonic,
        event_clock_offset_s: float = 0.0,
    ) -> None:
        self.name = name
        self.path = "/dev/input/by-id/injected-FootSwitch-event-kbd"
        self.key = key_code(key)
        self._keys = sorted({self.key, *(key_code(k) for k in extra_keys)})
        self._clock = clock
        self._offset_s = float(event_clock_offset_s)
        self._queue: list[tuple[float, int, int, int, int]] = []  # (t, seq, type, code, value)
        self._seq = itertools.count()
        self._level: dict[int, bool] = {}  # key state as of the events already due (what EVIOCGKEY reports)
        self._edge: dict[int, tuple[float, float]] = {}  # per key, the (start, settle) times of the last edge
        self._unplug_t: float | None = None
        self.grabbed = False
        self.closed = False

    # -- scripting ------------------------------------------------------------------------------------------
    def _now(self, t: float | None) -> float:
        if t is None:
            return self._clock()
        if not math.isfinite(t):  # (a NaN time never comes due: the event would sit in the queue for ever)
            raise InvalidInputError(f"a scripted event time must be a finite time [s] on the stand-in's clock, got {t}")
        return float(t)

    def _push(self, t: float, type_: int, code: int, value: int) -> None:
        heapq.heappush(self._queue, (t, next(self._seq), type_, code, value))

    def _code(self, key: str | None) -> int:
        return self.key if key is None else key_code(key)

    def key_event(self, value: int, t: float | None = None, *, key: str | None = None) -> None:
        """One key event frame (MSC_SCAN, EV_KEY value, SYN_REPORT) at time `t`."""
        t = self._now(t)
        code = self._code(key)
        self._push(t, ecodes.EV_MSC, ecodes.MSC_SCAN, _MSC_SCAN_BASE + code)
        self._push(t, ecodes.EV_KEY, code, value)
        self._push(t, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)

    def _edge_with_bounce(
        self, level: int, t: float | None, key: str | None, bounces: int, bounce_interval_s: float
    ) -> float:
        if bounces < 0 or not (bounce_interval_s > 0 and math.isfinite(bounce_interval_s)):
            raise InvalidInputError(
                f"bounces must be >= 0 and bounce_interval_s a finite time > 0 [s], "
                f"got {bounces} and {bounce_interval_s}"
            )
        t = self._now(t)
        code = self._code(key)
        # An edge asked for before the key's previous edge has settled starts once it has: also one asked for a
        # moment *before* that edge began (a release stamped with the simulator's clock, up to one physics step
        # behind the loop's, in the tick of a press): its events would otherwise precede the press's and leave
        # the key down with nobody on it.
        _, settled = self._edge.get(code, (math.inf, -math.inf))
        t = max(t, settled)
        for i in range(bounces):
            self.key_event(level, t + 2 * i * bounce_interval_s, key=key)
            self.key_event(1 - level, t + (2 * i + 1) * bounce_interval_s, key=key)
        settle = t + 2 * bounces * bounce_interval_s
        self.key_event(level, settle, key=key)
        self._edge[code] = (t, settle)
        return settle

    def press(
        self, t: float | None = None, *, key: str | None = None, bounces: int = 0, bounce_interval_s: float = 0.002
    ) -> float:
        return self._edge_with_bounce(1, t, key, bounces, bounce_interval_s)

    def release(
        self, t: float | None = None, *, key: str | None = None, bounces: int = 0, bounce_interval_s: float = 0.002
    ) -> float:
        return self._edge_with_bounce(0, t, key, bounces, bounce_interval_s)

    def tap(
        self,
        duration_s: float,
        t: float | None = None,
        *,
        key: str | None = None,
        bounces: int = 0,
        bounce_interval_s: float = 0.002,
    ) -> float:
        """Press at `t`, release `duration_s` after the press settled; returns the release's settle time."""
        if not (duration_s >= 0 and math.isfinite(duration_s)):
            raise InvalidInputError(f"a tap's duration must be a finite time >= 0 [s], got {duration_s}")
        settled = self.press(t, key=key, bounces=bounces, bounce_interval_s=bounce_interval_s)
        return self.release(settled + duration_s, key=key, bounces=bounces, bounce_interval_s=bounce_interval_s)

    def repeat(self, t: float | None = None, *, key: str | None = None) -> None:
        """An autorepeat event (value 2), as the kernel sends while a key is held."""
        self.key_event(2, t, key=key)

    def overflow(self, t: float | None = None) -> None:
        """Kernel buffer overrun at `t`: every event not yet read is lost, SYN_DROPPED is queued."""
        t = self._now(t)
        for item in sorted(self._queue):
            if item[0] <= t:
                self._apply_level(item)
        self._queue = [item for item in self._queue if item[0] > t]
        heapq.heapify(self._queue)
        self._push(t, ecodes.EV_SYN, ecodes.SYN_DROPPED, 0)
        self._push(t, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)

    def unplug(self, t: float | None = None) -> None:
        self._unplug_t = self._now(t)

    @property
    def pending(self) -> int:
        return len(self._queue)

    # -- InputDeviceLike ------------------------------------------------------------------------------------
    def _check(self) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        if self._unplug_t is not None and self._clock() >= self._unplug_t:
            raise OSError(errno.ENODEV, "No such device")

    def _apply_level(self, item: tuple[float, int, int, int, int]) -> None:
        _, _, type_, code, value = item
        if type_ == ecodes.EV_KEY and value in (0, 1):
            self._level[code] = value == 1

    def fileno(self) -> int:
        return -1  # no OS file descriptor: not selectable

    def read(self) -> Iterator[InputEvent]:
        """Like evdev's: a generator that raises BlockingIOError on first iteration when nothing is due."""
        self._check()
        now = self._clock()
        if not self._queue or self._queue[0][0] > now:
            raise BlockingIOError(errno.EAGAIN, "Resource temporarily unavailable")
        batch: list[tuple[float, int, int, int, int]] = []
        while self._queue and self._queue[0][0] <= now and len(batch) < 64:
            item = heapq.heappop(self._queue)
            self._apply_level(item)
            batch.append(item)
        for t, _, type_, code, value in batch:
            us = round((t + self._offset_s) * 1_000_000)
            yield InputEvent(us // 1_000_000, us % 1_000_000, type_, code, value)

    def grab(self) -> None:
        self._check()
        if self.grabbed:
            raise OSError(errno.EBUSY, "Device or resource busy")
        self.grabbed = True

    def ungrab(self) -> None:
        self._check()
        if not self.grabbed:
            raise OSError(errno.EINVAL, "Invalid argument")
        self.grabbed = False

    def close(self) -> None:
        self.closed = True
        self.grabbed = False

    def capabilities(self) -> dict[int, list[int]]:
        return {
            ecodes.EV_SYN: [ecodes.SYN_REPORT, ecodes.EV_KEY, ecodes.EV_MSC],
            ecodes.EV_KEY: list(self._keys),
            ecodes.EV_MSC: [ecodes.MSC_SCAN],
        }

    def active_keys(self) -> list[int]:
        self._check()
        now = self._clock()
        for item in sorted(self._queue):  # the switch state now, including events not read yet
            if item[0] <= now:
                self._apply_level(item)
        return sorted(code for code, down in self._level.items() if down)
