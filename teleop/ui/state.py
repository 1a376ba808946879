"""The one object the loop and the browser UI share, and nothing else: the loop never calls the UI.

Loop -> UI: `UISink` is a `LoopSink`. Its methods run on the loop thread and only store references
to what the loop already made (frozen states, fresh arrays) plus a few integer counters: O(1) work,
no allocation beyond Python ints, no lock. A sequence counter makes the reader's view consistent
(a seqlock: the writer makes it odd while it writes, even after; `snapshot()` retries when it saw
it change), so the writer never waits for a reader.

UI -> loop: `UIState` holds the requests: the pedal button (a bool), the gizmo's target pose (an
atomic reference swap of a fresh (4, 4) array) and episode commands (a deque: `append` and
`popleft` are atomic). The virtual devices read the first two from the loop thread; `apply(loop)`,
called at the start of a tick on the loop thread, executes the commands (`mark_episode`,
`request_estop`, the recording gate). Nothing here blocks.

Intervention fraction: of the current episode, weighted by steps: the number of 20 Hz steps whose
pedal label is 1 divided by the number of steps so far (0 before the first step).
"""

from __future__ import annotations

import enum
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState, PedalState
from teleop.mux import Mode, MuxEvent, Transition
from teleop.sink import LoopSink
from teleop.timing import TimingStats, percentile


class EpisodeCommand(enum.Enum):
    """What the UI's recording buttons ask the loop for."""

    START = "start"  # end the running episode (aborted) and record from the next one
    STOP = "stop"  # end the running episode (aborted) and stop recording after it
    SUCCESS = "success"  # the operator's verdict; the episode ends at the next 20 Hz step
    FAILURE = "failure"
    ESTOP = "estop"  # latched emergency stop of the loop


#: The commands a button click means for the episode on the operator's screen (Stop and the e-stop: for any).
ON_SCREEN_COMMANDS = frozenset({EpisodeCommand.START, EpisodeCommand.SUCCESS, EpisodeCommand.FAILURE})


class LoopControl(Protocol):
    """The part of `TeleopLoop` the UI drives (thread-safe flag writes on the loop's side)."""

    def mark_episode(self, outcome: Outcome) -> None: ...

    def request_estop(self, reason: str = "requested") -> None: ...


def intervention_fraction(human_steps: int, steps: int) -> float:
    """Step-weighted intervention fraction: human steps / steps (0.0 when no step yet)."""
    if steps <= 0:
        return 0.0
    return human_steps / steps


@dataclass(frozen=True)
class UISnapshot:
    """What the loop last reported. Arrays are the loop's own (read only, never modified after)."""

    seq: int  # the sink's write counter (even); equal seq = same content
    t: float  # loop clock of the newest hand tick [s] (monotonic)
    q_arm: NDArray[np.float64] | None  # (7,) measured [rad]
    q_hand: NDArray[np.float64] | None  # (16,) measured [rad] LEAP motor order
    q_hand_cmd: NDArray[np.float64] | None  # (16,) commanded [rad]
    T_base_ee: NDArray[np.float64] | None  # (4, 4) measured flange pose in the base frame [m]
    T_base_target: NDArray[np.float64] | None  # (4, 4) commanded flange pose (the mux's arm target) [m]
    mode: Mode
    pedal_engaged: bool
    takeovers: int  # since the session began
    episode: int  # index of the current (or last) episode, -1 before the first
    episode_active: bool
    episode_steps: int  # 20 Hz steps of the current episode so far
    episode_human_steps: int  # of those, labelled 1 (the human drove)
    episode_takeovers: int
    last_outcome: str | None  # outcome of the last finished episode
    episodes_done: int
    recording: bool  # the recording gate is open (a recorder gets the streams)
    estop_reason: str

    @property
    def intervention_fraction(self) -> float:
        return intervention_fraction(self.episode_human_steps, self.episode_steps)


@dataclass(frozen=True)
class TimingFigures:
    """Loop timing over the last `window` ticks and the session's counters (from `TimingStats`)."""

    ticks: int
    window: int
    period_error_ms_p50: float
    period_error_ms_p99: float
    period_error_ms_max: float
    tick_work_ms_p99: float
    overruns: int
    skipped_deadlines: int
    skipped_control_deadlines: int  # 20 Hz steps lost to a stall (a skipped one is otherwise served late)


class RecordingGate(LoopSink):
    """Forwards everything to `inner` (a recorder) only while open. It opens and closes at episode
    boundaries, on the loop thread: `open_next()` opens it at the next `episode_begin`, `close_after()`
    closes it after the next `episode_end`. So a recording holds whole episodes, never a part of one."""

    def __init__(self, inner: LoopSink, open_: bool = False) -> None:
        self.inner = inner
        self.open = open_
        self.episodes = 0  # episodes forwarded to `inner` (begun while open)
        self._open_pending = False
        self._close_pending = False
        for name in (
            "glove", "spacemouse", "pedal", "hand_command", "hand_state", "arm_command", "arm_state",
            "transition", "event", "camera",
        ):  # fmt: skip
            target = getattr(inner, name)

            def fwd(*args: object, _f: object = target) -> None:
                if self.open:
                    _f(*args)  # type: ignore[operator]

            setattr(self, name, fwd)

    def open_next(self) -> None:
        self._open_pending, self._close_pending = True, False

    def close_after(self) -> None:
        if self.open:
            self._close_pending, self._open_pending = True, False
        else:
            self._open_pending = False

    def end_tick(self) -> None:
        self.inner.end_tick()  # always: a recorder's writer drains while the loop sleeps

    def failure(self) -> str | None:
        return self.inner.failure()  # (closed too: the recorder writes its counters between episodes)

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        if self._open_pending:
            self.open, self._open_pending = True, False
        if self.open:
            self.episodes += 1
            self.inner.episode_begin(t, episode, task)

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        if self.open:
            self.inner.episode_end(t, episode, outcome, steps)
        if self._close_pending:
            self.open, self._close_pending = False, False


class UISink(LoopSink):
    """Loop -> UI: stores references and counters (see the module docstring). Loop thread only."""

    def __init__(self, gate: RecordingGate | None = None) -> None:
        self.gate = gate
        self._seq = 0
        self._t = 0.0
        self._arm: ArmState | None = None
        self._hand: HandState | None = None
        self._q_cmd: NDArray[np.float64] | None = None
        self._T_target: NDArray[np.float64] | None = None
        self._mode = Mode.AUTONOMOUS
        self._pedal = False
        self._takeovers = 0
        self._episode = -1
        self._active = False
        self._steps = 0
        self._human = 0
        self._ep_takeovers = 0
        self._last_outcome: str | None = None
        self._episodes_done = 0
        self._estop = ""

    # -- writer (loop thread) ----------------------------------------------------------------------
    def hand_command(self, t: float, q_leap: NDArray[np.float64]) -> None:
        self._seq += 1
        self._t = t
        self._q_cmd = q_leap
        self._seq += 1

    def hand_state(self, state: HandState) -> None:
        self._seq += 1
        self._hand = state
        self._seq += 1

    def arm_state(self, state: ArmState) -> None:
        self._seq += 1
        self._arm = state
        self._seq += 1

    def arm_command(self, t: float, T_base_ee: NDArray[np.float64]) -> None:
        self._seq += 1
        self._T_target = T_base_ee
        self._seq += 1

    def pedal(self, state: PedalState) -> None:
        self._seq += 1
        self._pedal = state.engaged
        self._seq += 1

    def transition(self, tr: Transition) -> None:
        self._seq += 1
        self._mode = tr.mode
        self._steps += 1
        self._human += tr.label
        self._seq += 1

    def event(self, ev: MuxEvent) -> None:
        self._seq += 1
        if ev.kind == "takeover":
            self._takeovers += 1
            self._ep_takeovers += 1
            self._mode = Mode.HUMAN
        elif ev.kind == "release":
            self._mode = Mode.AUTONOMOUS
        elif ev.kind == "estop":
            self._mode = Mode.ESTOP
            self._estop = ev.detail or "estop"
        elif ev.kind == "estop_cleared":
            self._mode = Mode.AUTONOMOUS
            self._estop = ""
        self._seq += 1

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self._seq += 1
        self._episode = episode
        self._active = True
        self._steps = self._human = self._ep_takeovers = 0
        self._seq += 1

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        self._seq += 1
        self._active = False
        self._last_outcome = outcome.value
        self._episodes_done += 1
        self._seq += 1

    # -- reader (any thread) -----------------------------------------------------------------------
    @property
    def seq(self) -> int:
        return self._seq

    @property
    def last_tick_time(self) -> float:
        """Loop clock of the newest tick's start [s] (0.0 before the first)."""
        return self._t

    def snapshot(self, max_tries: int = 100) -> UISnapshot:
        """A consistent view (retries while the loop writes; after `max_tries` the last read is returned)."""
        for _ in range(max_tries):
            s0 = self._seq
            if s0 & 1:
                time.sleep(0)  # the writer is mid-update: let it finish
                continue
            snap = self._read(s0)
            if self._seq == s0:
                return snap
        return self._read(self._seq & ~1)

    def _read(self, seq: int) -> UISnapshot:
        arm, hand, gate = self._arm, self._hand, self.gate
        return UISnapshot(
            seq=seq,
            t=self._t,
            q_arm=None if arm is None else arm.q,
            q_hand=None if hand is None else hand.q,
            q_hand_cmd=self._q_cmd,
            T_base_ee=None if arm is None else arm.T_base_ee,
            T_base_target=self._T_target,
            mode=self._mode,
            pedal_engaged=self._pedal,
            takeovers=self._takeovers,
            episode=self._episode,
            episode_active=self._active,
            episode_steps=self._steps,
            episode_human_steps=self._human,
            episode_takeovers=self._ep_takeovers,
            last_outcome=self._last_outcome,
            episodes_done=self._episodes_done,
            recording=gate is not None and gate.open,
            estop_reason=self._estop,
        )


class UIState:
    """Everything the UI and the loop exchange: `sink` (loop -> UI) and the requests (UI -> loop)."""

    def __init__(self, sink: UISink | None = None) -> None:
        self.sink = sink or UISink()
        self._pedal_engaged = False
        self._pedal_presses = 0
        self._gizmo: NDArray[np.float64] | None = None
        self._commands: deque[tuple[EpisodeCommand, int | None]] = deque(maxlen=64)  # (command, episode meant)
        self._marked_episode = -2  # the episode an episode command has already ended (loop thread)
        self._estop = False  # the e-stop button (a flag: never behind a queued command that waits)
        self.stale_commands = 0  # commands whose episode had ended (or was ended by an earlier one): not applied
        self._stats: TimingStats | None = None
        self._lock = threading.Lock()  # UI threads only (several tabs may click at once)

    # -- pedal (UI writes, the virtual pedal reads on the loop thread) ------------------------------
    @property
    def pedal_engaged(self) -> bool:
        return self._pedal_engaged

    @property
    def pedal_presses(self) -> int:
        return self._pedal_presses

    def set_pedal(self, engaged: bool) -> None:
        with self._lock:
            if engaged and not self._pedal_engaged:
                self._pedal_presses += 1
            self._pedal_engaged = engaged

    def toggle_pedal(self) -> bool:
        """Flip the pedal; returns the new state."""
        with self._lock:
            engaged = not self._pedal_engaged
            if engaged:
                self._pedal_presses += 1
            self._pedal_engaged = engaged
        return engaged

    # -- gizmo target (UI writes, the virtual SpaceMouse reads) -------------------------------------
    @property
    def gizmo_target(self) -> NDArray[np.float64] | None:
        """The gizmo's pose (4, 4) in the base frame [m], None before the UI set one. Never mutated."""
        return self._gizmo

    def set_gizmo_target(self, T_base_gizmo: NDArray[np.float64]) -> None:
        T = np.array(T_base_gizmo, dtype=np.float64, copy=True)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return  # a malformed client message is ignored
        self._gizmo = T  # atomic reference swap

    # -- episode commands ---------------------------------------------------------------------------
    def request(self, command: EpisodeCommand, episode: int | None = None) -> None:
        """Queue `command` for `episode` (None: the first one running when it is applied that no earlier command
        has ended; see `apply`)."""
        if command is EpisodeCommand.ESTOP:
            self._estop = True
        else:
            self._commands.append((command, episode))

    @property
    def pending(self) -> int:
        return len(self._commands) + self._estop

    def apply(self, loop: LoopControl) -> None:
        """Run the queued commands against the loop. Call on the loop thread (e.g. from `on_tick`):
        with nothing queued this is one length check.

        The e-stop goes through at once, whatever waits in the queue. An episode command meant for no particular
        episode waits until an episode runs that no earlier command has ended yet. One meant for an episode ends
        that one only: once it is over, or ended by an earlier command (a double click), the command does not end
        the next episode too (it is counted in `stale_commands`; a Start still opens the recording gate)."""
        if self._estop:
            self._estop = False
            loop.request_estop("ui: e-stop button")
        sink = self.sink
        while self._commands:
            cmd, meant = self._commands[0]
            if meant is None and (not sink._active or sink._episode == self._marked_episode):
                return  # retried at the next tick
            self._commands.popleft()
            if meant is not None and (meant != sink._episode or not sink._active or meant == self._marked_episode):
                self.stale_commands += 1
                self._apply_gate(cmd)
                continue
            self._marked_episode = sink._episode
            if cmd is EpisodeCommand.SUCCESS:
                loop.mark_episode(Outcome.SUCCESS)
            elif cmd is EpisodeCommand.FAILURE:
                loop.mark_episode(Outcome.FAILURE)
            else:
                self._apply_gate(cmd)
                loop.mark_episode(Outcome.ABORTED)  # (START: a fresh episode begins at the next step)

    def _apply_gate(self, cmd: EpisodeCommand) -> None:
        """The recording gate's part of Start and Stop."""
        gate = self.sink.gate
        if gate is not None and cmd is EpisodeCommand.START:
            gate.open_next()
        elif gate is not None and cmd is EpisodeCommand.STOP:
            gate.close_after()

    # -- loop timing ------------------------------------------------------------------------------
    def attach_timing(self, stats: TimingStats) -> None:
        """Give the UI the loop's own timing series (read from the UI thread; the loop does nothing)."""
        self._stats = stats

    def timing(self, window: int = 240) -> TimingFigures | None:
        """Figures over the last `window` ticks (2 s at 120 Hz) plus the session's overrun counters."""
        s = self._stats
        if s is None:
            return None
        n = s.period_err.n
        err = s.period_err.last(window) * 1e3
        work = s.work.last(window) * 1e3
        return TimingFigures(
            ticks=n,
            window=len(err),
            period_error_ms_p50=percentile(err, 50),
            period_error_ms_p99=percentile(err, 99),
            period_error_ms_max=float(err.max()) if len(err) else float("nan"),
            tick_work_ms_p99=percentile(work, 99),
            overruns=s.overruns,
            skipped_deadlines=s.skipped,
            skipped_control_deadlines=s.skipped_control,
        )

    def snapshot(self) -> UISnapshot:
        return self.sink.snapshot()
