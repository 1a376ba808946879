"""Episodes: where they begin and end, and the task feedback (reward, termination) per 20 Hz step.

Step record k of an episode carries o_k, the reward r_k and termination d_k of *arriving* at o_k
(r_0 = 0), and the action a_k executed from o_k. An episode ends at the step where the task reports
success or failure (d_k = 1), where the operator marks an outcome, or at the horizon (k = H - 1, the H-th
transition: a time-out, a truncation with d_k = 0; so is a simulator's physics fault, `Outcome.FAULT`).
The reader turns this into (o_k, a_k, r_{k+1}, d_{k+1}, ...).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

from teleop.interfaces import ArmState, HandState


class Outcome(enum.Enum):
    SUCCESS = "success"
    FAILURE = "failure"
    TIMEOUT = "timeout"
    ABORTED = "aborted"  # the session stopped mid-episode
    FAULT = "fault"  # the simulator's physics diverged: a truncation, no verdict on the policy (teleop.sim.fault)


@dataclass(frozen=True)
class TaskFeedback:
    reward: float = 0.0
    done: bool = False  # terminal: success or failure
    outcome: Outcome | None = None  # set when done


#: Evaluates the task from the robot (and, in the simulator, the object) state after a step.
TaskMonitor = Callable[[ArmState, HandState], TaskFeedback]

NO_FEEDBACK = TaskFeedback()


class EpisodeTracker:
    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.index = -1
        self.step = 0
        self.active = False
        self._marked: Outcome | None = None

    def begin(self) -> int:
        self.index += 1
        self.step = 0
        self.active = True
        self._marked = None
        return self.index

    def mark(self, outcome: Outcome) -> None:
        """The operator's verdict; the episode ends at the next step."""
        self._marked = outcome

    def outcome(self, feedback: TaskFeedback) -> Outcome | None:
        """Whether the episode ends at the current step, and how."""
        if feedback.outcome is Outcome.FAULT:
            return Outcome.FAULT
        if feedback.done:
            return feedback.outcome or Outcome.FAILURE
        if self._marked is not None:
            return self._marked
        if self.step >= self.horizon - 1:  # steps 0 .. horizon-1: `horizon` transitions
            return Outcome.TIMEOUT
        return None

    def advance(self) -> None:
        self.step += 1

    def end(self) -> None:
        self.active = False
