"""The tri-channel takeover mux (paper Section 3.1): AUTONOMOUS, where a policy drives at 20 Hz, and
HUMAN, where the SpaceMouse drives the arm and the glove drives the hand; the pedal switches.

Pure logic, no devices: the loop feeds it measurements and device readings and sends what it returns.
- Takeover (pedal engaged): the arm target restarts from the *measured* flange pose and integrates
  the SpaceMouse twist from there; the hand is rebased on the measured hand pose
  (`q_cmd = q_robot(t0) + R(g_t) - R(g_t0)`), so the first command is the robot's own pose. If no fresh
  glove sample is there at t0, the hand holds its pose until one arrives and the rebase anchors then.
- Release: the policy drives again from the next 20 Hz tick; the hand holds until then.
- Every 20 Hz tick yields a `Transition` labelled with the pedal state i_t whose action is what was
  executed: the operator's command while HUMAN, the policy's (after safety filters) otherwise.
- Watchdogs: glove stale > `glove_stale_s` while HUMAN -> the hand holds; SpaceMouse stale -> zero twist.
- Emergency stop: latched; the hand holds its measured pose, the arm holds its measured pose.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from retarget.base import Retargeter
from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError, WhirlError
from retarget.glove import GloveSample
from retarget.rebase import DeltaRebase
from teleop.action import HAND, action_to_pose, check_action, pose_to_action, rotvec_to_matrix
from teleop.interfaces import ArmState, HandState, SpaceMouseState
from teleop.safety import HandRateLimiter, SafetyConfig, limit_lead
from teleop.workspace import TaskSpec


class Mode(enum.Enum):
    AUTONOMOUS = "autonomous"
    HUMAN = "human"
    ESTOP = "estop"


@dataclass(frozen=True)
class PolicyOutput:
    """What a policy may return instead of a bare action: the action and the behaviour-prior action
    it was composed from (`a = a_bc + residual`), so that a_bc is recorded with the transition."""

    action: NDArray[np.float64]  # (22,) see teleop.action
    prior_action: NDArray[np.float64] | None = None


#: A policy returns an action, or a `PolicyOutput`, or None: no action this step (e.g. a policy that sees cameras
#: has no frame yet); the mux then holds the last safe target and counts it (`policy_no_action`).
Policy = Callable[[NDArray[np.float64]], "NDArray[np.float64] | PolicyOutput | None"]


@dataclass(frozen=True)
class MuxConfig:
    hand_rate_hz: float = 120.0
    control_rate_hz: float = 20.0
    glove_stale_s: float = 0.05
    spacemouse_stale_s: float = 0.1
    #: Also query the policy while the human drives, to record the behaviour-prior action a_bc.
    query_policy_during_takeover: bool = True
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        rates = (self.hand_rate_hz, self.control_rate_hz)
        if not all(isinstance(r, int | float) and 0 < r < 10_000 for r in rates):
            raise ConfigError(f"MuxConfig rates must be numbers in (0, 10000) Hz, got {rates}")
        ratio = self.hand_rate_hz / self.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ConfigError(
                f"hand_rate_hz must be an integer multiple of control_rate_hz, got {self.hand_rate_hz} / "
                f"{self.control_rate_hz}"
            )
        if not (self.glove_stale_s > 0 and self.spacemouse_stale_s > 0):
            raise ConfigError("MuxConfig stale thresholds must be > 0")


@dataclass(frozen=True)
class Transition:
    """One 20 Hz step as executed. `label` is the pedal label i_t (1 while the human drives)."""

    t: float
    obs: NDArray[np.float64]
    action: NDArray[np.float64]  # (22,) executed: the operator's command while HUMAN
    prior_action: NDArray[np.float64] | None  # (22,) a_bc where a policy ran
    policy_action: NDArray[np.float64] | None  # (22,) what the policy asked for (before safety filters)
    label: int
    mode: Mode
    clamped: bool  # a safety filter changed the arm target
    # Filled by the loop (see teleop.episode): feedback for arriving at `obs`, and where the step is.
    reward: float = 0.0
    done: bool = False
    truncated: bool = False
    episode: int = 0
    step: int = 0
    label_available: bool = True  # False where no pedal was live (the label is not supervision)
    fault: bool = False  # the simulator's physics diverged arriving at `obs`: no state to learn from


@dataclass(frozen=True)
class MuxEvent:
    t: float
    kind: str  # takeover | rebase | release | estop | glove_stale | glove_fresh | bad_policy_action | policy_error
    #            | bad_reading (the loop's)
    q_hand: NDArray[np.float64] | None = None  # (16,) the measured hand pose at a takeover/rebase
    detail: str = ""


#: Events a mux keeps for a look afterwards (`TakeoverMux.events`); the loop hands each to its sink as it comes.
EVENTS_KEPT = 1024


class MuxNotInitialisedError(WhirlError):
    """A tick before `TakeoverMux.initialise`: the mux has no measured state to start its targets from."""


class TakeoverMux:
    def __init__(self, retargeter: Retargeter, task: TaskSpec, config: MuxConfig | None = None) -> None:
        self.config = c = config or MuxConfig()
        self.task = task
        self.rebase = DeltaRebase(retargeter)
        self.hard_box = c.safety.hard_box(task.workspace)
        self._R_reset = task.R_reset
        self._dt_control = 1.0 / c.control_rate_hz
        self._limiter = HandRateLimiter(c.safety.hand_max_speed_rad_s, 1.0 / c.hand_rate_hz)
        self.mode = Mode.AUTONOMOUS
        self.takeovers = 0
        #: The latest `EVENTS_KEPT` events (a look afterwards; a sink gets every one of them, from the loop);
        #: `n_events` counts all. (A list kept every event: a policy that returned a bad action at each 20 Hz step,
        #: a diverged online learner's, added 20 a second for the rest of the session.)
        self.events: deque[MuxEvent] = deque(maxlen=EVENTS_KEPT)
        self.n_events = 0
        self.counters: dict[str, int] = {}
        self._hand_target = np.zeros(16)  # what the hand tracks (through the rate limiter)
        self._T_target = task.T_reset.copy()
        self._rebase_pending = False
        self._policy_failing = False  # the last query raised (`policy_error`)
        self.last_policy_error = ""  # its exception, e.g. for an experiment that must not go on without a policy
        self._rebase_refused: GloveSample | None = None  # the sample a pending rebase was last refused on
        self._glove_stale = False
        self._last_sample: GloveSample | None = None
        self._initialised = False

    # -- state -----------------------------------------------------------------------------------
    def initialise(self, arm: ArmState, hand: HandState) -> None:
        """Start from the robot's measured state (call once before the first tick)."""
        self._T_target = arm.T_base_ee.copy()
        self._hand_target = hand.q.copy()
        self._limiter.reset(hand.q)
        self._initialised = True

    @property
    def arm_target(self) -> NDArray[np.float64]:
        return self._T_target

    @property
    def label(self) -> int:
        return 1 if self.mode is Mode.HUMAN else 0

    def _event(self, ev: MuxEvent) -> None:
        self.events.append(ev)
        self.n_events += 1

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    # -- 120 Hz ----------------------------------------------------------------------------------
    def set_pedal(self, now: float, engaged: bool, arm: ArmState, hand: HandState) -> None:
        if self.mode is Mode.ESTOP:
            return
        if engaged and self.mode is Mode.AUTONOMOUS:
            self.mode = Mode.HUMAN
            self.takeovers += 1
            self._T_target = arm.T_base_ee.copy()
            self._hand_target = hand.q.copy()
            self._limiter.reset(hand.q)
            self._rebase_pending = True
            self._event(MuxEvent(now, "takeover", hand.q.copy()))
        elif not engaged and self.mode is Mode.HUMAN:
            self.mode = Mode.AUTONOMOUS
            self.rebase.release()
            self._rebase_pending = False
            self._event(MuxEvent(now, "release"))

    def hand_tick(self, now: float, sample: GloveSample | None, hand: HandState) -> NDArray[np.float64]:
        """The hand command for this 120 Hz tick (16,) [rad]. `sample` is this tick's new glove sample,
        None when none arrived."""
        if not self._initialised:  # (its targets and the rate limiter would start from zeros, not the robot)
            raise MuxNotInitialisedError("call initialise(arm, hand) with the robot's measured state first")
        if sample is not None:
            self._last_sample = sample
        if self.mode is Mode.HUMAN:
            s = self._last_sample
            fresh = s is not None and now - s.t <= self.config.glove_stale_s
            if not fresh:
                if not self._glove_stale:
                    self._glove_stale = True
                    self._event(MuxEvent(now, "glove_stale"))
                self._count("glove_stale_ticks")
            else:
                assert s is not None
                if self._glove_stale:
                    self._glove_stale = False
                    self._event(MuxEvent(now, "glove_fresh"))
                if self._rebase_pending:
                    if s is self._rebase_refused:  # (tried: wait for the next sample)
                        pass
                    elif (res := self.rebase.takeover(hand.q, s)).ok:
                        self._rebase_pending = False
                        self._limiter.reset(hand.q)
                        self._event(MuxEvent(now, "rebase", hand.q.copy()))
                        self._hand_target = res.q
                    else:  # a sample the anchor cannot come from: the hand holds, the next sample tries again
                        self._rebase_refused = s
                        self._count(f"rebase_{res.reason}")
                elif sample is not None:
                    res = self.rebase.command(sample, now)
                    if res.ok:
                        self._hand_target = res.q
                    else:
                        self._count(f"retarget_{res.reason.split(':')[0]}")
        elif self.mode is Mode.ESTOP:
            return self._limiter.last.copy()
        return self._limiter(self._hand_target)

    # -- 20 Hz -----------------------------------------------------------------------------------
    def control_tick(
        self,
        now: float,
        obs: NDArray[np.float64],
        arm: ArmState,
        spacemouse: SpaceMouseState | None,
        policy: Policy | None,
    ) -> Transition:
        """Decide the arm target for this 20 Hz tick and return the transition record."""
        if not self._initialised:
            raise MuxNotInitialisedError("call initialise(arm, hand) with the robot's measured state first")
        c = self.config
        policy_action: NDArray[np.float64] | None = None
        prior: NDArray[np.float64] | None = None
        asked = policy is not None and (self.mode is Mode.AUTONOMOUS or c.query_policy_during_takeover)
        if asked and not math.isfinite(float(obs.sum())):
            self._count("non_finite_observation")  # (not asked: a policy's history would keep the NaN)
        elif policy is not None and asked:
            try:
                out = policy(obs)
            except Exception as exc:  # (a policy's bug or a bad input to it: the arm holds, the loop goes on)
                self._count("policy_error")
                self.last_policy_error = f"{type(exc).__name__}: {exc}"
                if not self._policy_failing:  # (one event per run of errors, not one per 20 Hz tick)
                    self._event(MuxEvent(now, "policy_error", detail=self.last_policy_error[:500]))
                self._policy_failing = True
            else:
                self._policy_failing = False
                raw = out.action if isinstance(out, PolicyOutput) else out
                checked = "no action" if raw is None else check_action(raw)
                if raw is None:
                    self._count("policy_no_action")
                elif isinstance(checked, str):
                    self._count("bad_policy_action")
                    self._event(MuxEvent(now, "bad_policy_action", detail=checked))
                else:
                    policy_action = checked
                    if isinstance(out, PolicyOutput) and out.prior_action is not None:
                        prior = np.asarray(out.prior_action, dtype=np.float64).copy()
                    else:
                        prior = checked.copy()
        if self.mode is Mode.HUMAN:
            twist = np.zeros(6)
            if spacemouse is not None and now - spacemouse.t <= c.spacemouse_stale_s:
                if math.isfinite(float(spacemouse.twist.sum())):
                    twist = spacemouse.twist
                else:  # (a device's or a virtual gizmo's bad sample: no motion this tick)
                    self._count("non_finite_spacemouse")
            else:
                self._count("spacemouse_stale_ticks")
            T = self._T_target.copy()
            T[:3, 3] += twist[:3] * self._dt_control
            T[:3, :3] = rotvec_to_matrix(twist[3:] * self._dt_control) @ T[:3, :3]
        elif self.mode is Mode.AUTONOMOUS and policy_action is not None:
            T = action_to_pose(policy_action, self._R_reset)
            self._hand_target = np.clip(policy_action[HAND], Q_MIN, Q_MAX)
        else:  # ESTOP, no policy, or a bad action: hold the last safe target
            T = self._T_target.copy()
        p, clamped_box = self.hard_box.clamp(T[:3, 3])
        p, clamped_lead = limit_lead(p, arm.T_base_ee[:3, 3], c.safety.max_target_lead_m)
        T[:3, 3] = p
        if self.mode is Mode.ESTOP:
            T = arm.T_base_ee.copy()
        if not math.isfinite(float(T.sum())):  # (the filters above pass a NaN through: hold the last target)
            self._count("non_finite_target")
            T = self._T_target.copy()
        self._T_target = T
        if clamped_box or clamped_lead:
            self._count("arm_target_clamped")
        hand_cmd = self._limiter.last if self.mode is Mode.HUMAN else self._hand_target
        executed = pose_to_action(T, hand_cmd, self._R_reset)
        return Transition(
            t=now,
            obs=obs,
            action=executed,
            prior_action=prior,
            policy_action=policy_action,
            label=self.label,
            mode=self.mode,
            clamped=clamped_box or clamped_lead,
        )

    # -- emergency stop --------------------------------------------------------------------------
    def estop(self, now: float, hand: HandState | None, arm: ArmState | None, reason: str = "") -> None:
        """Stop: the targets become the measured state (a state not given, None: its target stays as it was)."""
        self.mode = Mode.ESTOP
        self.rebase.release()
        if hand is not None:
            self._limiter.reset(hand.q)
            self._hand_target = hand.q.copy()
        if arm is not None:
            self._T_target = arm.T_base_ee.copy()
        self._event(MuxEvent(now, "estop", None if hand is None else hand.q.copy(), reason))

    def clear_estop(self, now: float) -> None:
        if self.mode is Mode.ESTOP:
            self.mode = Mode.AUTONOMOUS
            self._event(MuxEvent(now, "estop_cleared"))
