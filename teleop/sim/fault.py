"""A simulated episode whose physics diverged ends there, as a fault (`Outcome.FAULT`).

MuJoCo resets a diverged state to the model's qpos0 and goes on; the object may have been flung metres away
on the way (a "lift" the success check would believe) and the arm stands at its zero posture. Neither the
policy's success nor its failure: `FaultGuard` wraps a task monitor and, at the first control step after the
rig counted a fault (`SimRig.physics_faults`), ends the episode as a fault, a truncation (d = 0, reward 0).
The session's report counts them; a run that has any says so.
"""

from __future__ import annotations

from teleop.episode import Outcome, TaskFeedback, TaskMonitor
from teleop.interfaces import ArmState, HandState
from teleop.sim.rig import SimRig

FAULT_FEEDBACK = TaskFeedback(0.0, False, Outcome.FAULT)


class FaultGuard:
    """`monitor`, except where `rig`'s physics diverged since the last call: then `FAULT_FEEDBACK`."""

    def __init__(self, rig: SimRig, monitor: TaskMonitor) -> None:
        self.rig, self.monitor = rig, monitor
        self._seen = rig.physics_faults
        self.faults = 0  # episodes ended as faults

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback:
        if self.rig.physics_faults != self._seen:
            self._seen = self.rig.physics_faults
            self.faults += 1
            return FAULT_FEEDBACK
        return self.monitor(arm, hand)


def guarded(rig: object, task: TaskMonitor | None) -> TaskMonitor | None:
    """The loop's task monitor for `task` on `rig`: guarded where both are simulated, else `task` as it is."""
    return FaultGuard(rig, task) if task is not None and isinstance(rig, SimRig) else task
