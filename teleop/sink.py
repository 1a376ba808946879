"""Where the loop sends everything it sees and does (the recorder implements this; the default drops it).

Methods are called from the loop thread and must not block: a recorder queues and returns."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from retarget.glove import GloveSample
from teleop.camera import CameraFrame
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState, PedalState, SpaceMouseState
from teleop.mux import MuxEvent, Transition


class LoopSink:
    def glove(self, sample: GloveSample) -> None:
        pass

    def spacemouse(self, state: SpaceMouseState) -> None:
        pass

    def pedal(self, state: PedalState) -> None:
        pass

    def hand_command(self, t: float, q_leap: NDArray[np.float64]) -> None:
        pass

    def hand_state(self, state: HandState) -> None:
        pass

    def arm_command(self, t: float, T_base_ee: NDArray[np.float64]) -> None:
        pass

    def arm_state(self, state: ArmState) -> None:
        pass

    def transition(self, tr: Transition) -> None:
        pass

    def event(self, ev: MuxEvent) -> None:
        pass

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        pass

    def camera(self, frame: CameraFrame) -> None:
        pass

    def end_tick(self) -> None:
        """The loop finished a tick's work and is about to sleep (a recorder writes now)."""

    def failure(self) -> str | None:
        """Why this sink can no longer keep what it is sent (a recorder whose writer failed), or None. The loop asks
        after each tick and stops at the first answer: what it would go on doing could not be recorded."""
        return None

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        pass


class ListSink(LoopSink):
    """Keeps transitions, events and hand commands in memory (tests, short runs)."""

    def __init__(self) -> None:
        self.transitions: list[Transition] = []
        self.events: list[MuxEvent] = []
        self.hand_commands: list[tuple[float, NDArray[np.float64]]] = []
        self.episodes: list[tuple[str, float, int, str]] = []

    def transition(self, tr: Transition) -> None:
        self.transitions.append(tr)

    def event(self, ev: MuxEvent) -> None:
        self.events.append(ev)

    def hand_command(self, t: float, q_leap: NDArray[np.float64]) -> None:
        self.hand_commands.append((t, q_leap))

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self.episodes.append(("begin", t, episode, task))

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        self.episodes.append(("end", t, episode, outcome.value))


class TeeSink(LoopSink):
    """Forwards every call to each of several sinks."""

    def __init__(self, *sinks: LoopSink) -> None:
        self.sinks = sinks
        for name in (
            "glove", "spacemouse", "pedal", "hand_command", "hand_state", "arm_command", "arm_state",
            "transition", "event", "episode_begin", "episode_end", "camera", "end_tick",
        ):  # fmt: skip
            bound = [getattr(s, name) for s in sinks]

            def fan(*args: object, _bound: list[Callable[..., None]] = bound) -> None:
                for f in _bound:
                    f(*args)

            setattr(self, name, fan)

    def failure(self) -> str | None:
        for s in self.sinks:
            why = s.failure()
            if why is not None:
                return why
        return None
