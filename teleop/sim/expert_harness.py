"""What a scripted expert outputs, and a fast stand-in for the teleop path to develop experts against.

`ExpertCommand` is what the operator commands through the devices each 20 Hz step: a flange target
position (what the SpaceMouse twist, integrated at 20 Hz, makes of the operator's push) and the glove's
ergonomics posture. The real path is `tools.sim_session` (`whirl demos`): stand-in devices, drivers, mux,
recorder. `ExpertHarness` emulates that path without the devices, about twice as fast, for the experts'
own tests and tuning: at 20 Hz the SpaceMouse-rate clip of the flange target (0.1 m/s per axis) and
``rig.arm.command_pose`` at the task's reset orientation; at 120 Hz the glove (first-order lag of a human
hand, as the live glove stand-in), the hybrid retargeter (nominal calibration) and the hand's 8 rad/s
rate limiter, then ``rig.hand.command`` and the physics for 1/120 s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.glove import GloveSample
from retarget.synthetic_glove import HumanHand
from teleop.safety import HandRateLimiter
from teleop.sim.registry import SimTask, solve_reset_posture
from teleop.sim.rig import SimRig
from teleop.workspace import TaskSpec

if TYPE_CHECKING:
    from teleop.episode import TaskFeedback
    from teleop.interfaces import ArmState, HandState

#: SpaceMouse full deflection: 0.1 m/s per axis (teleop/spacemouse.py), integrated at 20 Hz.
MAX_STEP_M = 0.1 * 0.05
CONTROL_HZ = 20.0
HAND_HZ = 120.0
HAND_SUBSTEPS = 6  # 120 Hz hand ticks per 20 Hz step


@dataclass(frozen=True)
class ExpertCommand:
    p_target: NDArray[np.float64]  # (3,) [m] flange target position, base frame (inside the workspace box)
    ergonomics: NDArray[np.float64]  # (20,) [deg] the glove posture the operator's hand makes
    phase: str


def step_toward(
    p_cmd: NDArray[np.float64], goal: NDArray[np.float64], step_m: float,
    lo: NDArray[np.float64], hi: NDArray[np.float64],
) -> NDArray[np.float64]:  # fmt: skip
    """An expert's flange target one 20 Hz step on: toward `goal` (kept in [lo, hi]) by at most `step_m` per axis,
    as the operator's SpaceMouse push moves it; -> the new target (3,) [m], inside [lo, hi]."""
    goal = np.clip(goal, lo, hi)
    return np.clip(p_cmd + np.clip(goal - p_cmd, -step_m, step_m), lo, hi)


def box_margin(p: NDArray[np.float64], task: TaskSpec) -> float:
    """Signed distance of `p` to the workspace box's faces [m] (> 0 inside)."""
    lo, hi = np.asarray(task.workspace.lo), np.asarray(task.workspace.hi)
    return float(min((p - lo).min(), (hi - p).min()))


class HarnessExpert(Protocol):
    """A scripted expert as the harness drives it (`teleop.sim.operator.Expert`, returning `ExpertCommand`)."""

    def reset(self) -> None: ...

    def __call__(self, task_state: NDArray[np.float64], arm: ArmState, hand: HandState, /) -> ExpertCommand: ...


@dataclass(frozen=True)
class Rollout:
    """One expert episode in the harness (`ExpertHarness.rollout`)."""

    steps: int  # 20 Hz steps taken
    feedback: TaskFeedback | None  # the task's terminal feedback; None when the horizon ran out
    margin_m: float  # least workspace-box margin of the expert's target, the command and the flange [m]
    phases: dict[str, int]  # the step each expert phase began
    wall_s: float


class ExpertHarness:
    """The teleop command path around a `SimRig` and its task (see the module docstring)."""

    def __init__(
        self, task: TaskSpec, rig: SimRig, sim_task: SimTask, open_ergonomics: NDArray[np.float64],
        glove_tau_s: float = 0.12,
    ) -> None:  # fmt: skip
        self.task, self.rig, self.sim_task = task, rig, sim_task
        rig.connect()
        self.q_reset = solve_reset_posture(rig, task.T_reset)
        self.open_ergonomics = np.asarray(open_ergonomics, dtype=np.float64)
        self.retargeter = make_retargeter("hybrid", Calibration.nominal())
        self.human = HumanHand()
        self.limiter = HandRateLimiter(8.0, 1.0 / HAND_HZ)
        self._alpha = 1.0 - math.exp(-1.0 / (HAND_HZ * glove_tau_s)) if glove_tau_s > 0 else 1.0
        n = round(1.0 / (CONTROL_HZ * rig.dt))
        base, extra = divmod(n, HAND_SUBSTEPS)
        self._substeps = [base + (1 if k >= HAND_SUBSTEPS - extra else 0) for k in range(HAND_SUBSTEPS)]
        self._T = np.eye(4)
        self._T[:3, :3] = task.R_reset
        self._ergo = self.open_ergonomics.copy()
        self._p_cmd = np.zeros(3)
        self.t = 0.0

    def reset(self, q_hand: NDArray[np.float64] | None = None) -> None:
        """Arm at the task's reset pose, hand at `q_hand` (default: the rig's home), the object re-randomised."""
        rig = self.rig
        rig.reset(self.q_reset, q_hand)
        self.sim_task.reset()
        self._ergo = self.open_ergonomics.copy()
        self.retargeter.reset()
        q0 = rig.hand.state().q
        self.limiter.reset(q0)
        self.retargeter.seed(q0)
        self._p_cmd = rig.arm.state().T_base_ee[:3, 3].copy()

    def step(self, cmd: ExpertCommand) -> None:
        """One 20 Hz step: SpaceMouse-rate arm target, six 120 Hz glove -> retarget -> rate-limit ticks."""
        rig = self.rig
        self._p_cmd += np.clip(cmd.p_target - self._p_cmd, -MAX_STEP_M, MAX_STEP_M)
        self._T[:3, 3] = self._p_cmd
        rig.arm.command_pose(self._T)
        for n in self._substeps:
            self._ergo += self._alpha * (cmd.ergonomics - self._ergo)
            self.t += 1.0 / HAND_HZ
            res = self.retargeter.retarget(GloveSample(self.t, self._ergo, self.human.fingertips(self._ergo)))
            rig.hand.command(self.limiter(res.q))
            rig.step(n)

    @property
    def p_cmd(self) -> NDArray[np.float64]:
        return self._p_cmd.copy()

    def rollout(
        self, expert: HarnessExpert, horizon: int | None = None, on_step: Callable[[ExpertCommand], None] | None = None
    ) -> Rollout:
        """One episode from a fresh reset, until the task is done (success or failure) or `horizon` steps
        (default the task's); `on_step(cmd)` runs after each step, before the task is judged."""
        task = self.task
        horizon = task.horizon if horizon is None else horizon
        t0 = time.perf_counter()
        self.reset()
        expert.reset()
        margin = math.inf
        phases: dict[str, int] = {}
        for k in range(1, horizon + 1):
            arm, hand = self.rig.arm.state(), self.rig.hand.state()
            cmd = expert(self.sim_task.state(), arm, hand)
            phases.setdefault(cmd.phase, k)
            margin = min(margin, box_margin(cmd.p_target, task), box_margin(self._p_cmd, task))
            self.step(cmd)
            margin = min(margin, box_margin(self.rig.arm.state().T_base_ee[:3, 3], task))
            if on_step is not None:
                on_step(cmd)
            fb = self.sim_task(self.rig.arm.state(), self.rig.hand.state())
            if fb.done:
                return Rollout(k, fb, margin, phases, time.perf_counter() - t0)
        return Rollout(horizon, None, margin, phases, time.perf_counter() - t0)
