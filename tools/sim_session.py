"""Simulated sessions through the whole teleop path, faster than real time: `whirl demos`, and the HIL
training and autonomous evaluation runs of `whirl experiment`.

One session = the simulator (the task's scene), the lock-step stand-in devices on a `SimulatedClock`, the
real drivers, the mux with its safety layer, the task monitor, the episode reset, a simulated operator
(`teleop.sim.operator`) and optionally the MCAP recorder, run by the same `TeleopLoop` as a live session.
It stops at an episode's end once `episodes` episodes (or `successes` successes, or `steps` transitions)
are reached.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.errors import ConfigError
from teleop.action import ACTION_DIM, ARM_POS, ARM_ROT, HAND
from teleop.clock import SimulatedClock
from teleop.devices import DevicesConfig, open_devices
from teleop.episode import Outcome
from teleop.loop import LoopConfig, TeleopLoop
from teleop.mux import Policy, PolicyOutput, Transition
from teleop.observation import FLANGE_POS, FLANGE_ROT, HAND_Q, ROBOT_OBS_DIM
from teleop.record.recorder import SessionMetadata, SessionRecorder, session_path
from teleop.sim.fault import FaultGuard
from teleop.sim.operator import OperatorConfig, Role, SimulatedOperator
from teleop.sim.registry import SIMULATED_TASKS, EpisodeReset, operator_hooks, sim_expert, sim_task, task_phase
from teleop.sim.rig import SimRig
from teleop.sim.shift import ObjectShift
from teleop.sim.stage import StageProbe
from teleop.sink import LoopSink, TeeSink
from teleop.workspace import task_spec


class HoldPolicy:
    """Holds the observed flange pose and hand posture (what runs in the instants before a demonstrator's
    pedal press registers)."""

    def __call__(self, obs: NDArray[np.float64]) -> PolicyOutput:
        a = np.empty(ACTION_DIM)
        a[ARM_POS] = obs[FLANGE_POS]
        a[ARM_ROT] = obs[FLANGE_ROT]
        a[HAND] = obs[HAND_Q]
        return PolicyOutput(a, prior_action=None)


@dataclass(frozen=True)
class EpisodeRecord:
    index: int
    outcome: str
    steps: int  # T_i
    human_steps: int  # u_i
    takeovers: int
    # how far it got, from the simulator state (`teleop.sim.stage`): far | near | touched | held | lifted
    stage: str = ""
    stage_steps: dict[str, int] = field(default_factory=dict)  # the step each stage was first reached
    lost: bool = False  # held up at some step, no longer at the last (a drop)
    # the task's own stage at the episode's end, where it has stages (long_horizon: pull | place | close | done)
    phase: str = ""
    # the task state right after the reset that began the episode (`EpisodeReset.placement`): where the object
    # was put. The evaluation's placements depend on its seed and the episode's index only, so rollouts of two
    # policies on one seed are paired, and this checks it.
    placement: list[float] = field(default_factory=list)


class EpisodeLog(LoopSink):
    """Per-episode T_i, u_i, takeovers and outcome; asks the loop to stop when the session's goal is met."""

    def __init__(
        self, episodes: int, successes: int | None, steps: int | None,
        on_episode: Callable[[EpisodeLog], None] | None = None,
    ) -> None:  # fmt: skip
        self.goal_episodes, self.goal_successes, self.goal_steps = episodes, successes, steps
        self.on_episode = on_episode  # called after each episode's record is in
        self.records: list[EpisodeRecord] = []
        self.transitions = 0
        self._u = 0
        self._pressed_before = False
        self._takeovers = 0
        self.loop: TeleopLoop | None = None
        self.probe: StageProbe | None = None
        self.phase: Callable[[], str] | None = None  # the task's stage (read at the episode's end, before the reset)
        self.placement: Callable[[], NDArray[np.float64]] | None = None  # (read there too)

    def transition(self, tr: Transition) -> None:
        self.transitions += 1
        if self.probe is not None:
            self.probe.step()
        self._u += tr.label
        if tr.label and not self._pressed_before:
            self._takeovers += 1
        self._pressed_before = bool(tr.label)

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        st = self.probe.finish(outcome is Outcome.SUCCESS) if self.probe is not None else None
        stage = ("", {}, False) if st is None else (st.furthest, st.first_step, st.lost)
        phase = "" if self.phase is None else self.phase()
        placement = [] if self.placement is None else self.placement().tolist()
        self.records.append(
            EpisodeRecord(episode, outcome.value, steps, self._u, self._takeovers, *stage, phase, placement)
        )
        self._u, self._takeovers, self._pressed_before = 0, 0, False
        if self.on_episode is not None:
            self.on_episode(self)
        if self.loop is not None and self.done:
            self.loop.stop()

    @property
    def successes(self) -> int:
        return sum(r.outcome == Outcome.SUCCESS.value for r in self.records)

    @property
    def done(self) -> bool:
        if self.goal_successes is not None and self.successes >= self.goal_successes:
            return True
        if self.goal_steps is not None and self.transitions >= self.goal_steps:
            return True
        return len(self.records) >= self.goal_episodes


@dataclass(frozen=True)
class SimSessionConfig:
    task: str = "pick_cube"
    episodes: int = 10  # stop after this many episodes (a cap when `successes` or `steps` is set)
    successes: int | None = None  # stop after this many successful episodes
    steps: int | None = None  # stop at the first episode end after this many 20 Hz transitions
    role: Role = "intervene"
    operator: bool = True  # False: nobody at the pedal, the pedal is not read (autonomous evaluation)
    seed: int = 0
    record: str | None = None  # a directory: the session's MCAP file goes there
    method: str = "sim"  # the learning method driving the session (metadata note)
    kind: str = "training"  # metadata: demonstration | training | evaluation
    operator_config: OperatorConfig = field(default_factory=OperatorConfig)
    expert_noise: bool = True  # demonstrations vary (approach offset, speed, grasp posture)
    shift: ObjectShift = field(default_factory=ObjectShift)  # the object as deployed (`teleop/sim/shift.py`)
    cameras: tuple[str, ...] = ()  # simulator cameras to render and record (lockstep with the simulated clock)
    # False: the observations hold the robot's 36 entries alone, no task state (as on a rig without an object
    # pose: a policy must then find the object in the camera images); the operator still sees the simulator
    task_state: bool = True
    horizon: int | None = None  # episode length in 20 Hz steps (None: the task's, `tab:workspace`)

    def __post_init__(self) -> None:
        if self.task not in SIMULATED_TASKS:
            raise ConfigError(f"task {self.task!r} has no simulated counterpart yet; simulated: {SIMULATED_TASKS}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.role == "demonstrate" and not self.operator:
            raise ConfigError("a demonstration needs the operator (operator=True)")
        self.shift.check(self.task)


@dataclass(frozen=True)
class SimSessionReport:
    episodes: list[EpisodeRecord]
    transitions: int
    wall_s: float
    sim_s: float
    operator_takeovers: dict[str, int]
    operator_gave_up: int
    counters: dict[str, int]
    recording: str | None
    faults: int = 0  # episodes whose physics diverged, ended as `fault` (teleop.sim.fault)

    @property
    def successes(self) -> int:
        return sum(r.outcome == Outcome.SUCCESS.value for r in self.episodes)

    def summary(self) -> dict[str, Any]:
        n = len(self.episodes)
        return {
            "episodes": n,
            "successes": self.successes,
            "success_rate": self.successes / n if n else float("nan"),
            "transitions": self.transitions,
            "human_transitions": sum(r.human_steps for r in self.episodes),
            "wall_s": self.wall_s,
            "sim_s": self.sim_s,
            "realtime_factor": self.sim_s / self.wall_s if self.wall_s > 0 else float("nan"),
            "operator_takeovers": self.operator_takeovers,
            "operator_gave_up": self.operator_gave_up,
            "physics_faults": self.faults,
            "recording": self.recording,
        }


def run_sim_session(
    config: SimSessionConfig, policy: Policy | None = None, sinks: tuple[LoopSink, ...] = (),
    on_episode: Callable[[EpisodeLog], None] | None = None,
) -> SimSessionReport:  # fmt: skip
    """One simulated session; `on_episode(log)` after each episode (the records so far in `log.records`)."""
    spec = task_spec(config.task)
    clock = SimulatedClock()
    cal = Calibration.nominal()
    log = EpisodeLog(config.episodes, config.successes, config.steps, on_episode)
    with ExitStack() as stack:
        devices = DevicesConfig(glove_seed=config.seed, cameras=config.cameras)
        d = open_devices(devices, stack, clock=clock, task=config.task)
        rig = d.robot
        assert isinstance(rig, SimRig)
        mass_kg = config.shift.apply(rig.model, config.task)  # [kg] the object as deployed
        shifted = "" if config.shift.nominal else f", object mass {1000 * mass_kg:.0f} g (x{config.shift.mass_scale:g})"
        task = sim_task(rig, spec, seed=config.seed)
        assert task is not None
        reset = EpisodeReset(rig, spec, task)
        reset()
        trained = getattr(policy, "obs_dim", None)  # (a trained run's observation size)
        given = ROBOT_OBS_DIM + (len(task.state()) if config.task_state else 0)
        if trained is not None and trained != given:
            raise ConfigError(
                f"the policy was trained on {trained}-entry observations; {config.task} "
                f"{'with' if config.task_state else 'without'} its task state gives {given}: evaluate it on the task "
                "it was trained on"
            )
        expert = sim_expert(spec, seed=config.seed + 1000, noisy=config.expert_noise)
        hooks = operator_hooks(rig, spec, task)
        guard = FaultGuard(rig, task)
        log.probe = StageProbe(hooks.watch, hooks.lifted, config.operator_config)
        log.phase = task_phase(task)
        log.placement = lambda: reset.placement
        operator = SimulatedOperator(
            d, rig, spec, task.state, expert, hooks.watch, role=config.role, config=config.operator_config,
            seed=config.seed + 2000, mirror_postures=hooks.mirror_postures,
            object_graspable=hooks.graspable, object_lifted=hooks.lifted, watch_misses=hooks.watch_misses,
        )  # fmt: skip
        operator.enabled = config.operator
        if isinstance(policy, LoopSink):  # a policy that follows what was executed (learning.online.AgentPolicy)
            sinks = (*sinks, policy)
        sink: LoopSink = TeeSink(log, *sinks) if sinks else log
        recording = None
        if config.record is not None:
            meta = SessionMetadata(
                task=config.task,
                robot="sim",
                devices={"glove": "standin", "spacemouse": "standin", "pedal": "standin", "operator": config.role},
                calibration=cal.to_json(),
                notes=f"simulated session, policy {config.method}{shifted}"
                + ("" if config.task_state else ", observations without the task state"),
                kind=config.kind,
            )
            rec = stack.enter_context(SessionRecorder(session_path(config.record, config.task), meta))
            sink = TeeSink(sink, rec)
            recording = str(rec.path)
        loop = TeleopLoop(
            rig, d.glove, d.spacemouse, d.pedal, make_retargeter("hybrid", cal), spec,
            policy=policy or HoldPolicy(),
            config=LoopConfig(
                pedal_enabled=config.operator, freeze_gc=False, gil_switch_interval_s=None, horizon=config.horizon
            ),
            sink=sink, on_tick=operator.on_tick, task_state=task.state if config.task_state else None,
            task_monitor=guard,
            on_episode_end=operator.on_episode_end, reset_robot=reset, clock=clock, cameras=d.cameras,
        )  # fmt: skip
        log.loop = loop
        t0 = time.perf_counter()
        report = loop.run()
        wall = time.perf_counter() - t0
    if report.stopped_by.startswith("error"):
        raise RuntimeError(f"simulated session stopped: {report.stopped_by}")
    if report.counters.get("policy_error"):  # (a teleop loop holds the arm and goes on; an experiment's result is void)
        raise RuntimeError(
            f"the policy raised on {report.counters['policy_error']} steps: {loop.mux.last_policy_error}"
        )
    if report.stopped_by == "interrupt":  # (the loop ends a teleop session on Ctrl-C; an experiment's is aborted:
        raise KeyboardInterrupt  # its part-run result must not be stored as the whole; the recording is closed)
    return SimSessionReport(
        episodes=log.records,
        transitions=log.transitions,
        wall_s=wall,
        sim_s=clock.now(),
        operator_takeovers=dict(operator.takeovers),
        operator_gave_up=operator.gave_up,
        counters=dict(report.counters),
        recording=recording,
        faults=guard.faults,
    )


def record_demos(
    task: str,
    n: int,
    output: str | Path,
    seed: int = 0,
    max_episodes: int | None = None,
    cameras: tuple[str, ...] = (),
    task_state: bool = True,
) -> SimSessionReport:
    """`whirl demos`: a scripted expert teleoperates through the stand-ins until `n` episodes succeeded
    (at most `max_episodes`, default 2n); every episode is recorded, failures included (their outcome says so).
    `cameras`: the simulator's cameras rendered and recorded too (at 30 Hz of simulated time); `task_state` False:
    observations without the task state (`SimSessionConfig.task_state`)."""
    if n < 1:
        raise ConfigError(f"--n (successful demonstrations) must be >= 1, got {n}")
    if max_episodes is not None and max_episodes < n:
        raise ConfigError(f"--max-episodes must be >= --n ({n}) or not given (2n), got {max_episodes}")
    episodes = 2 * n if max_episodes is None else max_episodes
    cfg = SimSessionConfig(
        task=task, episodes=episodes, successes=n, role="demonstrate", seed=seed, record=str(output),
        method="scripted expert", kind="demonstration", cameras=tuple(cameras), task_state=task_state,
    )  # fmt: skip
    return run_sim_session(cfg)
