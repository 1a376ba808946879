"""The real-time loop: 120 Hz hand ticks, every sixth one also a 20 Hz arm/policy tick.

Pacing is by absolute deadlines `t_k = t_0 + k / 120` (no drift): sleep until shortly before the
deadline, then spin. A tick whose work runs past the next deadline is an overrun; deadlines already
missed are skipped (counted), never bunched. A skipped deadline that was also a 20 Hz one is served late by
the next tick, so the arm and policy keep their rate through short overruns; a 20 Hz deadline is lost (and
counted) only when an overrun skips past the next one as well. One thread does everything, in this order per tick:
robot.advance (a simulator catches up), read robot, poll glove and pedal, pedal -> mode, hand command,
and on control ticks the SpaceMouse, observation, policy and arm target.

Time comes from a `Clock` (teleop/clock.py): the wall clock on the rig, or a `SimulatedClock` with which
the same loop runs faster than real time (experiments); durations and timestamps are then simulated.

Device errors from the robot stop the loop with an emergency stop; a glove, SpaceMouse or policy that
misbehaves is dropped and counted by the mux and drivers while the last safe command is held. So is a robot
reading with a NaN or inf in it (`bad_arm_state`, `bad_hand_state` in the report's counters, and a `bad_reading`
event in the recording naming the fields): the last good reading stands in for it, so no target, policy input or
command is ever derived from it. At the start and after an episode's reset there is no good reading of the robot's
new state to stand in: the loop then commands and records nothing (the robot holds what it was last told) until one
arrives, and starts its targets from it. More than `LoopConfig.max_bad_readings` bad readings in a row are a
`DeviceError`: the loop stops with an emergency stop on the last good state. Ctrl-C stops the loop cleanly and the
report is still returned.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from retarget.base import Retargeter
from retarget.errors import ConfigError
from teleop.camera import Camera, camera_counts
from teleop.clock import Clock, WallClock
from teleop.episode import NO_FEEDBACK, EpisodeTracker, Outcome, TaskMonitor
from teleop.errors import DeviceError, SinkFailedError
from teleop.interfaces import ArmState, Glove, HandState, Pedal, PedalState, Robot, SpaceMouse
from teleop.mux import Mode, MuxConfig, MuxEvent, Policy, TakeoverMux, Transition
from teleop.observation import build_observation
from teleop.sink import LoopSink
from teleop.timing import LoopReport, TimingStats
from teleop.workspace import TaskSpec

_PEDAL_OFF = PedalState(0.0, False, False, 0)


@dataclass(frozen=True)
class LoopConfig:
    #: Busy-wait this long before each deadline instead of sleeping (sleep wakes late by ~0.1 ms).
    spin_s: float = 0.0004
    #: Stop after this many seconds (None: until Ctrl-C or `stop()`).
    duration_s: float | None = None
    #: Collect, then freeze everything allocated before t0 out of the garbage collector's reach: a full
    #: collection over the imported libraries took ~30 ms here, four missed ticks.
    freeze_gc: bool = True
    #: SCHED_FIFO priority (1-99) for the loop thread, None to leave the scheduler alone. Needs root or
    #: CAP_SYS_NICE; refused -> the loop runs normally and `realtime` in the report says so.
    realtime_priority: int | None = None
    #: CPUs the loop thread may run on (Linux), e.g. (0,) with the browser kept on the others; None: any.
    cpu_affinity: tuple[int, ...] | None = None
    #: Interpreter-lock switch interval while the loop runs (CPython's default is 5 ms: a busy recorder or
    #: stand-in thread could hold the lock that long when the loop wakes). None: leave it.
    gil_switch_interval_s: float | None = 0.0005
    #: False: the pedal is not read (autonomous runs); labels are 0 and marked unavailable.
    pedal_enabled: bool = True
    #: Episode length in 20 Hz steps (None: the task's horizon from tab:workspace).
    horizon: int | None = None
    #: Non-finite robot readings in a row (120 Hz ticks) held through on the last good one; one more stops the
    #: loop with an emergency stop, as a device error does (12: 0.1 s of a stale state).
    max_bad_readings: int = 12

    def __post_init__(self) -> None:
        if not 0 <= self.spin_s < 1:
            raise ConfigError(f"spin_s must be in [0, 1) s, got {self.spin_s}")
        if self.gil_switch_interval_s is not None and not 0 < self.gil_switch_interval_s < 1:
            raise ConfigError(f"gil_switch_interval_s must be in (0, 1) s or None, got {self.gil_switch_interval_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"duration_s must be > 0, got {self.duration_s}")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority must be in 1..99 (SCHED_FIFO) or None, got {self.realtime_priority}")
        if self.max_bad_readings < 0:
            raise ConfigError(f"max_bad_readings must be >= 0 (0: stop at the first), got {self.max_bad_readings}")
        if self.horizon is not None and self.horizon < 1:
            raise ConfigError(f"horizon must be >= 1 step (20 Hz) or None for the task's, got {self.horizon}")
        if self.cpu_affinity is not None:
            allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
            if not self.cpu_affinity or (allowed is not None and not set(self.cpu_affinity) <= set(allowed)):
                raise ConfigError(f"cpu_affinity {self.cpu_affinity}: this process may run on CPUs {allowed}")


_STATE_ARRAYS = {"hand": ("q", "dq", "current_ma"), "arm": ("q", "dq", "T_base_ee")}  # (what a bad reading names)


class TeleopLoop:
    def __init__(
        self,
        robot: Robot,
        glove: Glove,
        spacemouse: SpaceMouse,
        pedal: Pedal,
        retargeter: Retargeter,
        task: TaskSpec,
        policy: Policy | None = None,
        mux_config: MuxConfig | None = None,
        config: LoopConfig | None = None,
        sink: LoopSink | None = None,
        task_state: Callable[[], NDArray[np.float64]] | None = None,
        on_tick: Callable[[float], None] | None = None,
        task_monitor: TaskMonitor | None = None,
        on_episode_end: Callable[[Outcome], object] | None = None,
        cameras: Sequence[Camera] = (),
        clock: Clock | None = None,
        reset_robot: Callable[[], object] | None = None,
    ) -> None:
        self.robot, self.glove, self.spacemouse, self.pedal = robot, glove, spacemouse, pedal
        self.policy = policy
        self.config = config or LoopConfig()
        self.mux = TakeoverMux(retargeter, task, mux_config)
        mc = self.mux.config
        self.period_s = 1.0 / mc.hand_rate_hz
        self.control_every = round(mc.hand_rate_hz / mc.control_rate_hz)
        self._next_control_k = 0  # the first 20 Hz deadline (in 120 Hz ticks) not yet served
        self.sink = sink or LoopSink()
        self.task_state = task_state
        self.on_tick = on_tick  # e.g. a scripted operator driving the stand-ins; called at tick start
        self.stats = TimingStats(self.period_s)
        self._R_reset = task.R_reset
        self.task = task
        self.task_monitor = task_monitor
        self.on_episode_end = on_episode_end  # e.g. reset the simulator's objects
        #: After an episode's end: put the robot back at the task's reset pose (the simulator teleports it);
        #: the mux then restarts its targets from the measured state and the policy is reset.
        self.reset_robot = reset_robot
        self.episodes = EpisodeTracker(self.config.horizon or task.horizon)
        self.cameras = tuple(cameras)
        self.outcomes: list[Outcome] = []
        self._stop = False
        self._estop_request = ""
        self._n_events = 0
        self.transitions = 0
        self.human_transitions = 0
        self.realtime = "off"
        self.clock: Clock = clock or WallClock()
        self.bad_reads: dict[str, int] = {}  # robot readings dropped for a NaN or inf (`_read_robot`)
        #: the last good reading of the robot's present state (None at the start and after a reset, until one arrives)
        self._good: tuple[HandState, ArmState] | None = None
        self._bad_run = 0  # non-finite readings in a row (`LoopConfig.max_bad_readings`)
        self._awaiting_state = True  # no good reading since the start or the last reset: the mux is not initialised

    def stop(self) -> None:
        """Ask the loop to finish after the current tick (thread-safe: a flag)."""
        self._stop = True

    def request_estop(self, reason: str = "requested") -> None:
        self._estop_request = reason

    def mark_episode(self, outcome: Outcome) -> None:
        """The operator's verdict on the running episode (it ends at the next 20 Hz step)."""
        self.episodes.mark(outcome)

    def run(self) -> LoopReport:
        stopped_by = "stop"
        robot, mux = self.robot, self.mux
        old_switch = sys.getswitchinterval()
        try:
            self.mux.rebase.retargeter.warm_up()
            if self.config.freeze_gc:
                gc.collect()
                gc.freeze()
            self._enter_realtime()
            if self.config.gil_switch_interval_s is not None:
                sys.setswitchinterval(self.config.gil_switch_interval_s)
            clock = self.clock
            t0 = clock.now()
            robot.advance(t0)
            self._good, self._bad_run = None, 0
            self._restart_from(self._read_robot())
            end = None if self.config.duration_s is None else t0 + self.config.duration_s
            k = 0
            self._next_control_k = 0
            while not self._stop:
                deadline = t0 + k * self.period_s
                if end is not None and deadline >= end:
                    stopped_by = "duration"
                    due = self._deadlines_before(t0, k, end)
                    self.stats.skipped -= k - due  # (a skip past the end counted deadlines that never were due)
                    k = due
                    break
                clock.wait_until(deadline, self.config.spin_s)
                t_tick = clock.now()
                self.stats.period_err.append(t_tick - deadline)
                self._tick(k, t_tick)
                t_done = clock.now()
                self.sink.end_tick()
                self.stats.work.append(t_done - t_tick)
                why = self.sink.failure()
                if why is not None:
                    raise SinkFailedError(why)
                k += 1
                next_deadline = t0 + k * self.period_s
                if t_done > next_deadline:
                    self.stats.overruns += 1
                    behind = int((t_done - next_deadline) / self.period_s)
                    if behind:
                        self.stats.skipped += behind
                        k += behind
            # a 20 Hz deadline skipped in the last period has no next tick to serve it: lost
            self.stats.skipped_control += self._unserved_control(k)
        except KeyboardInterrupt:
            stopped_by = "interrupt"
        except (DeviceError, SinkFailedError) as exc:
            stopped_by = f"error: {type(exc).__name__}: {exc}"
            self._emergency_hold(str(exc))
        except BaseException as exc:  # (a bug anywhere in a tick: the robot is held before the error goes up)
            with contextlib.suppress(Exception):  # (the error raised is the first one)
                self._emergency_hold(f"{type(exc).__name__}: {exc}")
            raise
        finally:
            sys.setswitchinterval(old_switch)
            if self.config.freeze_gc:
                gc.unfreeze()
            self._leave_realtime()
            self._close_episode()
        return LoopReport(
            timing=self.stats.summary(),
            takeovers=mux.takeovers,
            transitions=self.transitions,
            human_transitions=self.human_transitions,
            counters=dict(mux.counters) | self.bad_reads,
            glove_dropped=dict(self.glove.stats.dropped),
            stopped_by=stopped_by,
            realtime=self.realtime,
            outcomes={o.value: self.outcomes.count(o) for o in set(self.outcomes)},
            cameras={cam.name: camera_counts(cam.stats) for cam in self.cameras},
        )

    def _deadlines_before(self, t0: float, k: int, end: float) -> int:
        """How many of the deadlines 0..k-1 fall before `end` (those a skip carried past it never were due)."""
        while k > 0 and t0 + (k - 1) * self.period_s >= end:
            k -= 1
        return k

    def _unserved_control(self, k: int) -> int:
        """The 20 Hz deadlines among 0..k-1 that no tick served (`_next_control_k` is the first one unserved)."""
        ce = self.control_every
        return max(0, -(-(k - self._next_control_k) // ce))

    def _tick(self, k: int, now: float) -> None:
        robot, mux, sink = self.robot, self.mux, self.sink
        if self.on_tick is not None:
            self.on_tick(now)
        robot.advance(now)
        for cam in self.cameras:
            cam.capture(now)  # a simulated camera snapshots the state here (cheap); rendering is elsewhere
            frame = cam.read()
            if frame is not None:
                sink.camera(frame)
        reading = self._read_robot()
        if self._bad_run > self.config.max_bad_readings:
            since = " (no good reading since the start or the episode's reset)" if reading is None else ""
            raise DeviceError(
                f"the robot read non-finite {self._bad_run} times in a row{since}: {dict(self.bad_reads)}"
            )
        if self._awaiting_state:
            self._restart_from(reading)
        if reading is None:  # nothing to derive a command or an observation from: hold, record nothing
            return
        hand, arm = reading
        sample = self.glove.poll()
        pedal = self.pedal.read() if self.config.pedal_enabled else _PEDAL_OFF
        if self._estop_request and mux.mode is not Mode.ESTOP:
            mux.estop(now, hand, arm, self._estop_request)
            robot.arm.hold()
        mux.set_pedal(now, pedal.engaged, arm, hand)
        q_cmd = mux.hand_tick(now, sample, hand)
        robot.hand.command(q_cmd)
        if sample is not None:
            self.stats.glove_to_cmd.append(self.clock.now() - sample.t)
            sink.glove(sample)
        sink.hand_command(now, q_cmd)
        sink.hand_state(hand)
        if self.config.pedal_enabled:
            sink.pedal(pedal)
        if k >= self._next_control_k:
            ce = self.control_every
            # every 20 Hz deadline since the last served one is due; this tick serves the latest of them
            self.stats.skipped_control += (k - self._next_control_k) // ce
            self._next_control_k = (k // ce + 1) * ce
            sm = self.spacemouse.read()
            sink.spacemouse(sm)
            task_state = None if self.task_state is None else self.task_state()
            obs = build_observation(arm, hand, self._R_reset, task_state)
            tr = mux.control_tick(now, obs, arm, sm, self.policy)
            if mux.mode is not Mode.ESTOP:
                robot.arm.command_pose(mux.arm_target)
            sink.arm_command(now, mux.arm_target)
            sink.arm_state(arm)
            self._record_step(now, tr, arm, hand)
        new = mux.n_events - self._n_events
        if new:  # (the last `new` the mux keeps; it keeps 1024, a tick adds a few)
            events = mux.events
            for i in range(max(len(events) - new, 0), len(events)):
                sink.event(events[i])
            self._n_events = mux.n_events

    def _record_step(self, now: float, tr: Transition, arm: ArmState, hand: HandState) -> None:
        ep = self.episodes
        if not ep.active:
            self.sink.episode_begin(now, ep.begin(), self.task.name)
        fb = NO_FEEDBACK if self.task_monitor is None else self.task_monitor(arm, hand)
        outcome = ep.outcome(fb)
        tr = replace(
            tr,
            reward=fb.reward,
            done=fb.done,
            truncated=outcome in (Outcome.TIMEOUT, Outcome.FAULT),
            episode=ep.index,
            step=ep.step,
            label_available=self.config.pedal_enabled,
            fault=outcome is Outcome.FAULT,
        )
        self.sink.transition(tr)
        self.transitions += 1
        self.human_transitions += tr.label
        if outcome is None:
            ep.advance()
            return
        ep.end()
        self.outcomes.append(outcome)
        self.sink.episode_end(now, ep.index, outcome, ep.step + 1)
        if self.on_episode_end is not None:
            self.on_episode_end(outcome)
        if self.reset_robot is not None:
            self.reset_robot()
            self.robot.advance(now)  # a simulator re-anchors its clock here
            self._good = None  # the reading before the reset is not the robot's state now
            self._restart_from(self._read_robot())
            reset = getattr(self.policy, "reset", None)
            if callable(reset):
                reset()

    def _restart_from(self, reading: tuple[HandState, ArmState] | None) -> None:
        """Start the mux's targets from the robot's measured state; without one, wait for it (`_awaiting_state`)."""
        self._awaiting_state = reading is None
        if reading is not None:
            self.mux.initialise(reading[1], reading[0])

    def _read_robot(self) -> tuple[HandState, ArmState] | None:
        """This tick's (hand, arm) state, a non-finite reading replaced by the last good one (counted, and an event
        naming the fields); None if a reading is not finite and there is no good one to stand in for it."""
        hand, arm = self.robot.hand.read(), self.robot.arm.read()
        hand_ok = math.isfinite(float(hand.q.sum() + hand.dq.sum() + hand.current_ma.sum()))  # (NaN/inf propagate)
        arm_ok = math.isfinite(float(arm.q.sum() + arm.dq.sum() + arm.T_base_ee.sum()))
        if hand_ok and arm_ok:
            self._good, self._bad_run = (hand, arm), 0
            return hand, arm
        self._bad_run += 1
        bad = []
        for ok, key, state in ((hand_ok, "hand", hand), (arm_ok, "arm", arm)):
            if not ok:
                self.bad_reads[f"bad_{key}_state"] = self.bad_reads.get(f"bad_{key}_state", 0) + 1
                names = [n for n in _STATE_ARRAYS[key] if not np.isfinite(getattr(state, n)).all()]
                bad.append(f"{key}: {', '.join(names)}")
        self.sink.event(MuxEvent(self.clock.now(), "bad_reading", detail="; ".join(bad)))
        good = self._good
        if good is None:
            return None
        hand, arm = hand if hand_ok else good[0], arm if arm_ok else good[1]
        self._good = hand, arm
        return hand, arm

    def _close_episode(self) -> None:
        if self.episodes.active:
            self.episodes.end()
            self.outcomes.append(Outcome.ABORTED)
            self.sink.episode_end(self.clock.now(), self.episodes.index, Outcome.ABORTED, self.episodes.step)

    def _enter_realtime(self) -> None:
        cpus = self.config.cpu_affinity
        self._old_affinity: set[int] | None = None
        if cpus is not None:
            try:
                self._old_affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, set(cpus))
            except (OSError, AttributeError, ValueError):
                self._old_affinity = None
        prio = self.config.realtime_priority
        self._old_sched: tuple[int, os.sched_param] | None = None
        if prio is None:
            self.realtime = "off"
            return
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError) as exc:
            self.realtime = f"refused ({exc})"
            return
        self._old_sched = old
        self.realtime = f"SCHED_FIFO {prio}"

    def _leave_realtime(self) -> None:
        old_cpus = getattr(self, "_old_affinity", None)
        if old_cpus is not None:
            os.sched_setaffinity(0, old_cpus)
            self._old_affinity = None
        old = getattr(self, "_old_sched", None)
        if old is not None:
            os.sched_setscheduler(0, old[0], old[1])
            self._old_sched = None

    def _emergency_hold(self, reason: str) -> None:
        """Hold the arm and the hand at its last good pose (with no good reading of the present state: the arm alone,
        the hand keeps its last command)."""
        with contextlib.suppress(DeviceError):  # (first, whatever else fails after it)
            self.robot.arm.hold()
        try:
            reading = self._read_robot()
            hand, arm = (None, None) if reading is None else reading
            self.mux.estop(self.clock.now(), hand, arm, reason)
            if reading is not None:
                self.robot.hand.command(reading[0].q)
        except DeviceError:
            pass  # the device is gone; the real robot's own safety takes over
