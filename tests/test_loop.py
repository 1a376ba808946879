"""The real-time loop with in-memory devices: pacing, takeover through the pedal, device failure."""

from __future__ import annotations

import time

import numpy as np
import pytest

from retarget.hybrid import HybridRetargeter
from retarget.synthetic_glove import SyntheticGlove
from teleop.errors import DeviceConnectionError
from teleop.interfaces import (
    Arm,
    ArmState,
    Glove,
    Hand,
    HandState,
    Pedal,
    PedalState,
    Robot,
    SpaceMouse,
    SpaceMouseState,
    StreamStats,
)
from teleop.loop import LoopConfig, TeleopLoop
from teleop.mux import Mode
from teleop.scripted_policy import LissajousPolicy
from teleop.sink import ListSink
from teleop.workspace import task_spec

TASK = task_spec("pick_cube")


class Stamped:
    """Stamps readings with `now()`: the wall clock, or a test's simulated clock set on the instance."""

    now = staticmethod(time.monotonic)


class MemArm(Stamped, Arm):
    def __init__(self):
        super().__init__()
        self.T = TASK.T_reset.copy()
        self.commands = 0

    def _connect(self):
        pass

    def _disconnect(self):
        pass

    def command_pose(self, T_base_ee):
        self.T = T_base_ee.copy()
        self.commands += 1

    def read(self):
        return ArmState(self.now(), np.zeros(7), np.zeros(7), self.T.copy())


class MemHand(Stamped, Hand):
    def __init__(self, fail_after: int | None = None):
        super().__init__()
        self.q = np.full(16, 0.2)
        self.n = 0
        self.fail_after = fail_after

    def _connect(self):
        pass

    def _disconnect(self):
        pass

    def command(self, q_leap):
        self.q = q_leap.copy()

    def read(self):
        self.n += 1
        if self.fail_after is not None and self.n > self.fail_after:
            raise DeviceConnectionError("hand unplugged")
        return HandState(self.now(), self.q.copy(), np.zeros(16), np.zeros(16))


class MemRobot(Robot):
    def __init__(self, hand):
        super().__init__()
        self.arm, self.hand = MemArm(), hand

    def _connect(self):
        pass

    def _disconnect(self):
        pass


class MemGlove(Stamped, Glove):
    """Serves the synthetic stream re-stamped with the receipt time."""

    def __init__(self):
        super().__init__()
        self._traj = SyntheticGlove(seed=1).demo(5.0)
        self._i = 0
        self._stats = StreamStats()
        self._last = None

    def _connect(self):
        pass

    def _disconnect(self):
        pass

    def poll(self):
        from retarget.glove import GloveSample

        s = self._traj.sample(self._i % len(self._traj))
        self._i += 1
        self._last = self.now()
        self._stats.received += 1
        return GloveSample.trusted(self._last, s.ergonomics, s.tips)

    @property
    def stats(self):
        return self._stats

    @property
    def last_receive_time(self):
        return self._last


class MemSpaceMouse(Stamped, SpaceMouse):
    def _connect(self):
        pass

    def _disconnect(self):
        pass

    def read(self):
        return SpaceMouseState(self.now(), np.array([0.02, 0, 0, 0, 0, 0]), (False, False))

    @property
    def last_receive_time(self):
        return self.now()


class MemPedal(Stamped, Pedal):
    def __init__(self):
        super().__init__()
        self.engaged = False

    def _connect(self):
        pass

    def _disconnect(self):
        pass

    def read(self):
        return PedalState(self.now(), self.engaged, self.engaged, 0)


def make_loop(hand=None, duration=0.6, clock=None):
    robot = MemRobot(hand or MemHand())
    pedal, glove, spacemouse = MemPedal(), MemGlove(), MemSpaceMouse()
    if clock is not None:
        for dev in (robot.arm, robot.hand, pedal, glove, spacemouse):
            dev.now = clock
    sink = ListSink()
    loop = TeleopLoop(
        robot,
        glove,
        spacemouse,
        pedal,
        HybridRetargeter(),
        TASK,
        policy=LissajousPolicy(TASK),
        config=LoopConfig(duration_s=duration),
        sink=sink,
        clock=clock,
    )
    return loop, robot, pedal, sink


def test_paced_run_with_a_takeover() -> None:
    loop, robot, pedal, sink = make_loop(duration=0.6)
    t_first: list[float] = []

    def script(now: float) -> None:
        t_first[:] = t_first or [now]  # the loop's t0 (after the retargeter's warm-up)
        pedal.engaged = 0.2 <= now - t_first[0] < 0.4

    loop.on_tick = script
    report = loop.run()
    assert report.stopped_by == "duration"
    t = report.timing
    deadlines = t["ticks"] + t["skipped_deadlines"]  # a loaded machine skips some, each counted
    assert 70 <= deadlines <= 73  # 0.6 s at 120 Hz
    assert report.transitions + t["skipped_control_deadlines"] == pytest.approx(deadlines / 6, abs=1)
    assert report.takeovers == 1
    labels = [tr.label for tr in sink.transitions]
    assert 3 - t["skipped_control_deadlines"] <= sum(labels) <= 5 and labels[0] == 0 and labels[-1] == 0
    kinds = [e.kind for e in sink.events]
    assert kinds[:3] == ["takeover", "rebase", "release"]
    # The first hand command after the takeover is the robot's pose.
    t_take = sink.events[0].t
    q_first = next(q for t, q in sink.hand_commands if t >= t_take)
    np.testing.assert_allclose(q_first, sink.events[0].q_hand)
    assert report.timing["glove_samples_commanded"] == report.timing["ticks"]


def test_robot_failure_stops_with_an_estop() -> None:
    loop, robot, pedal, sink = make_loop(hand=MemHand(fail_after=30), duration=2.0)
    report = loop.run()
    assert report.stopped_by.startswith("error: DeviceConnectionError")
    assert loop.mux.mode is Mode.ESTOP or report.timing["ticks"] < 40


def test_keyboard_interrupt_still_reports() -> None:
    loop, robot, pedal, sink = make_loop(duration=5.0)

    n = [0]

    def interrupt(now: float) -> None:
        n[0] += 1
        if n[0] == 20:
            raise KeyboardInterrupt

    loop.on_tick = interrupt
    report = loop.run()
    assert report.stopped_by == "interrupt" and report.timing["ticks"] == 20


def test_an_overrun_serves_a_skipped_20hz_deadline_late_and_counts_the_lost_ones() -> None:
    """Overruns on a simulated clock (a tick's work is whatever the clock is moved by): a 2.5-period tick
    skips deadline 6, a 20 Hz one, which the next tick serves late; a 9.5-period stall skips 11..18, losing 12
    (counted) and serving 18 late. Every 20 Hz deadline is served or counted as lost."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(duration=0.5, clock=clock)  # deadlines 0..59
    p = loop.period_s
    n = [0]

    def work(now: float) -> None:
        stall = {5: 2.5, 9: 9.5}.get(n[0], 0.0)  # the 6th and 10th ticks (deadlines 5 and 10)
        clock.t += stall * p
        n[0] += 1

    loop.on_tick = work
    report = loop.run()
    t = report.timing
    assert t["overruns"] == 2 and t["skipped_deadlines"] == 1 + 8 and t["ticks"] == 60 - 9
    assert t["skipped_control_deadlines"] == 1
    served = [0.0, 7.5, 19.5, 24, 30, 36, 42, 48, 54]  # deadline 6 at 7.5 periods, 12 lost, 18 at 19.5
    np.testing.assert_allclose([tr.t / p for tr in sink.transitions], served, atol=1e-6)
    assert report.transitions + t["skipped_control_deadlines"] == 60 // 6


def test_a_20hz_deadline_skipped_in_the_last_period_is_counted_lost() -> None:
    """A 9.5-period stall in the tick of deadline 53 carries the loop past the end (deadline 60 of 0.5 s):
    54..59 were skipped (60 and 61 never were due), and 20 Hz deadline 54 has no tick left to serve it."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(duration=0.5, clock=clock)  # deadlines 0..59
    p = loop.period_s
    n = [0]

    def work(now: float) -> None:
        clock.t += (9.5 if n[0] == 53 else 0.0) * p
        n[0] += 1

    loop.on_tick = work
    report = loop.run()
    t = report.timing
    assert t["ticks"] == 54 and t["overruns"] == 1 and t["skipped_deadlines"] == 6
    assert t["ticks"] + t["skipped_deadlines"] == 60
    assert report.transitions == 9 and t["skipped_control_deadlines"] == 1
    assert report.transitions + t["skipped_control_deadlines"] == 60 // 6


def test_loop_config_refuses_cpus_the_process_cannot_use() -> None:
    import os

    from retarget.errors import ConfigError
    from teleop.loop import LoopConfig

    allowed = sorted(os.sched_getaffinity(0))
    assert LoopConfig(cpu_affinity=(allowed[0],)).cpu_affinity == (allowed[0],)
    with pytest.raises(ConfigError, match=rf"cpu_affinity \(4096,\): this process may run on CPUs \{allowed}"):
        LoopConfig(cpu_affinity=(4096,))
    with pytest.raises(ConfigError, match=r"cpu_affinity \(\)"):
        LoopConfig(cpu_affinity=())


def test_a_glove_that_never_sends_holds_the_hand_and_says_so() -> None:
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(duration=0.25, clock=clock)
    loop.glove.poll = lambda: None  # type: ignore[method-assign]  # (a real glove whose publisher is not running)
    pedal.engaged = True  # the operator holds the pedal: the hand follows the glove, which sends nothing
    report = loop.run()
    assert report.timing["glove_samples_commanded"] == 0 and report.timing["ticks"] == 30
    text = report.format()
    assert "glove: no sample arrived (the hand held its pose" in text and "nan" not in text
    q = np.array([q for _, q in sink.hand_commands])
    assert len(q) == 30
    np.testing.assert_array_equal(q, np.repeat(q[:1], len(q), axis=0))  # held, every tick


class GlitchArm(MemArm):
    """Reads NaN in the flange pose (and inf in a joint speed) on its reads numbered in `bad`."""

    def __init__(self, bad: set[int]):
        super().__init__()
        self.bad, self.n = bad, 0
        self.sent: list[np.ndarray] = []

    def command_pose(self, T_base_ee):
        self.sent.append(T_base_ee.copy())
        super().command_pose(T_base_ee)

    def read(self):
        self.n += 1
        s = super().read()
        if self.n in self.bad:
            s.T_base_ee[0, 3] = np.nan
            s.dq[2] = np.inf
        return s


class GlitchHand(MemHand):
    def __init__(self, bad: set[int]):
        super().__init__()
        self.bad = bad

    def read(self):
        s = super().read()
        if self.n in self.bad:
            s.q[4] = np.nan
        return s


def test_a_non_finite_robot_reading_is_dropped_counted_and_the_last_good_one_held() -> None:
    """A robot reading with a NaN or inf (a driver's bad sample) never reaches a target, the policy, a
    command or the recorded observation: the last good reading stands in, each bad one is counted. Glitches
    land on a takeover tick too (whose targets restart from the measured state)."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    hand = GlitchHand(bad={30, 31, 60})
    loop, robot, pedal, sink = make_loop(hand=hand, duration=1.0, clock=clock)
    arm = GlitchArm(bad={7, 24, 25, 26, 42, 43, 90})
    arm.now = clock
    robot.arm = arm

    def script(now: float) -> None:
        pedal.engaged = 0.2 <= now < 0.5  # engaged at tick 24 (a bad arm read) ...

    loop.on_tick = script
    report = loop.run()
    assert report.stopped_by == "duration" and report.takeovers == 1
    # read 1 is the start's; tick k reads number k + 2 (an episode reset would add reads: none in 1 s)
    assert report.counters["bad_arm_state"] == 7 and report.counters["bad_hand_state"] == 3
    assert arm.sent and all(np.isfinite(T).all() for T in arm.sent)
    assert all(np.isfinite(tr.obs).all() and np.isfinite(tr.action).all() for tr in sink.transitions)
    assert all(np.isfinite(q).all() for _, q in sink.hand_commands)
    # each bad reading is recorded as an event naming what was not finite
    bad = [e for e in sink.events if e.kind == "bad_reading"]
    assert len(bad) == 10 and {e.detail for e in bad} == {"arm: dq, T_base_ee", "hand: q"}


def test_a_robot_that_reads_non_finite_at_the_start_is_waited_for() -> None:
    """No good reading to stand in for the first ones: nothing is commanded or recorded until one arrives (the
    third, tick 1's), and the targets start from it."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(hand=GlitchHand(bad={1, 2}), duration=0.5, clock=clock)
    report = loop.run()
    assert report.stopped_by == "duration" and report.counters["bad_hand_state"] == 2
    assert len(sink.hand_commands) == report.timing["ticks"] - 1  # tick 0 commanded nothing
    assert sink.transitions[0].t == pytest.approx(loop.period_s)  # 20 Hz deadline 0 served by tick 1, late
    assert all(np.isfinite(tr.obs).all() for tr in sink.transitions)
    assert report.transitions + report.timing["skipped_control_deadlines"] == 60 // 6


def test_a_robot_that_never_reads_finite_stops_the_loop_with_a_device_error() -> None:
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(hand=GlitchHand(bad=set(range(1000))), duration=0.5, clock=clock)
    holds = []
    robot.arm.hold = lambda: holds.append(clock.now())  # type: ignore[method-assign]
    report = loop.run()
    assert report.stopped_by == (
        "error: DeviceError: the robot read non-finite 13 times in a row (no good reading since the start or the "
        "episode's reset): {'bad_hand_state': 13}"
    )
    assert report.timing["ticks"] == 12 and not sink.hand_commands and not sink.transitions
    assert loop.mux.mode is Mode.ESTOP and len(holds) == 1  # the arm held; the hand had no good pose to go to


class ResetArm(MemArm):
    """Reads NaN (flange pose) the next `glitches` times; the test's reset moves it and sets those."""

    def __init__(self):
        super().__init__()
        self.glitches = 0

    def read(self):
        s = super().read()
        if self.glitches:
            self.glitches -= 1
            s.T_base_ee[1, 3] = np.nan
        return s


def test_after_a_reset_the_targets_start_from_the_first_good_reading_of_the_new_state() -> None:
    """The robot is put back (5 cm away) at an episode's end and its next two readings are NaN: the reading from
    before the reset does not stand in for them (the targets would pull the arm back there); the loop holds
    until a good one and starts the targets from it."""
    from teleop.clock import SimulatedClock
    from teleop.episode import EpisodeTracker

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(duration=0.3, clock=clock)
    arm = ResetArm()
    arm.now = clock
    robot.arm = arm
    loop.episodes = EpisodeTracker(4)  # 4 steps (0.2 s), then the reset
    T_new = TASK.T_reset.copy()
    T_new[0, 3] += 0.05

    def reset() -> None:
        arm.T, arm.glitches = T_new.copy(), 2

    loop.reset_robot = reset
    starts: list[np.ndarray] = []
    initialise = loop.mux.initialise
    loop.mux.initialise = lambda a, h: (starts.append(a.T_base_ee.copy()), initialise(a, h))  # type: ignore
    report = loop.run()
    assert report.stopped_by == "duration" and report.counters["bad_arm_state"] == 2 and len(starts) == 2
    np.testing.assert_array_equal(starts[0], TASK.T_reset)
    np.testing.assert_array_equal(starts[1], T_new)  # not the pre-reset flange pose
    second = [tr for tr in sink.transitions if tr.episode == 1]
    assert second and np.isfinite(second[0].obs).all()
    assert report.outcomes == {"timeout": 1, "aborted": 1}
    # the reset's read (at the 4th step's tick, 0.15 s) and the next tick's were bad; the next 20 Hz step is on time
    bad = [e.t for e in sink.events if e.kind == "bad_reading"]
    np.testing.assert_allclose(bad, [0.15, 0.15 + loop.period_s])
    assert second[0].t == pytest.approx(0.2) and report.timing["skipped_control_deadlines"] == 0


def test_a_robot_that_keeps_reading_non_finite_is_emergency_stopped_on_its_last_good_state() -> None:
    """12 bad readings in a row are held through (0.1 s); the 13th stops the loop with an emergency stop, the
    arm held and the hand commanded to its last good pose."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    hand = GlitchHand(bad=set(range(40, 1000)))
    loop, robot, pedal, sink = make_loop(hand=hand, duration=2.0, clock=clock)
    holds = []
    robot.arm.hold = lambda: holds.append(clock.now())  # type: ignore[method-assign]
    report = loop.run()
    assert (
        report.stopped_by == "error: DeviceError: the robot read non-finite 13 times in a row: {'bad_hand_state': 13}"
    )
    assert loop.mux.mode is Mode.ESTOP and len(holds) == 1
    # tick k reads number k + 2 (read 1 is the start's): bad from tick 38, the 13th bad is tick 50's, the last
    assert np.isfinite(hand.q).all() and report.timing["ticks"] == 51
    from retarget.errors import ConfigError

    with pytest.raises(ConfigError, match="max_bad_readings must be >= 0"):
        LoopConfig(max_bad_readings=-1)


def test_an_unexpected_error_in_a_tick_holds_the_robot_before_it_is_raised() -> None:
    """Not a device error (a bug): the loop does not swallow it, but the arm is held and the mux e-stopped first."""
    from teleop.clock import SimulatedClock

    clock = SimulatedClock()
    loop, robot, pedal, sink = make_loop(duration=1.0, clock=clock)
    holds = []
    robot.arm.hold = lambda: holds.append(clock.now())  # type: ignore[method-assign]
    command = robot.hand.command
    n = [0]

    def buggy(q):  # type: ignore[no-untyped-def]
        n[0] += 1
        if n[0] == 10:
            raise ValueError("a bug in a driver")
        command(q)

    robot.hand.command = buggy  # type: ignore[method-assign]
    with pytest.raises(ValueError, match="a bug in a driver"):
        loop.run()
    assert len(holds) == 1 and loop.mux.mode is Mode.ESTOP
    assert loop.mux.events[-1].kind == "estop" and "ValueError" in loop.mux.events[-1].detail


def test_timing_series_hold_fixed_memory_and_keep_their_percentiles_over_a_long_run() -> None:
    """Per-tick samples of an 8 h session (3.5 M at 120 Hz) were all kept; now a ring of the latest and a histogram."""
    from retarget.errors import ConfigError
    from teleop.timing import TimingStats, _Series

    s = _Series(recent=1000)
    ring, hist = s._ring, s._hist
    rng = np.random.default_rng(0)
    x = rng.lognormal(np.log(1e-3), 0.5, 200_000)  # tick work around 1 ms
    x[::5000] = 0.0  # (a simulated clock's)
    for v in x[:1000]:
        s.append(float(v))
    assert s.percentile(99) == np.percentile(x[:1000], 99)  # exact while the ring holds the whole run
    for v in x[1000:]:
        s.append(float(v))
    assert s._ring is ring and s._hist is hist and ring.nbytes == 8000 and hist.nbytes < 20_000  # no growth
    assert s.n == len(x) and s.max == x.max() and s.min == 0.0
    for q in (50, 99, 99.9):
        assert abs(s.percentile(q) / np.percentile(x, q) - 1) <= s.REL_PRECISION + 1e-3
    assert s.percentile(0) == 0.0 and s.percentile(100) == x.max()
    np.testing.assert_array_equal(s.last(240), x[-240:])
    np.testing.assert_array_equal(s.since(len(x) - 1000), x[-1000:])
    with pytest.raises(ConfigError, match="no longer kept"):
        s.since(len(x) - 1001)
    stats = TimingStats(1 / 120)
    sizes = [a.nbytes for a in (stats.work._ring, stats.work._hist)]
    for _ in range(70_000):
        stats.work.append(0.002)
    assert [a.nbytes for a in (stats.work._ring, stats.work._hist)] == sizes
    assert abs(stats.summary()["tick_work_ms_p99"] / 2.0 - 1) <= stats.work.REL_PRECISION


def test_the_mux_keeps_its_latest_events_and_the_sink_gets_every_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """A policy that returns a bad action at every 20 Hz step (a diverged learner's) makes an event per step: the
    mux kept each for the rest of the session (20 a second); now its latest EVENTS_KEPT, the sink has them all."""
    import teleop.mux
    from teleop.clock import SimulatedClock

    monkeypatch.setattr(teleop.mux, "EVENTS_KEPT", 10)
    loop, robot, pedal, sink = make_loop(duration=2.0, clock=SimulatedClock())
    loop.policy = lambda obs: np.full(22, np.nan)
    report = loop.run()
    bad = [e for e in sink.events if e.kind == "bad_policy_action"]
    assert report.counters["bad_policy_action"] == len(bad) == report.transitions == 40
    assert loop.mux.n_events == len(sink.events) > 10 and len(loop.mux.events) == 10
    assert list(loop.mux.events) == sink.events[-10:]
