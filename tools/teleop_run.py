"""`whirl teleop` and `whirl bench loop`: assemble devices, retargeter, policy and operator, run the loop."""

from __future__ import annotations

import platform
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.errors import ConfigError
from teleop.camera import Camera
from teleop.devices import DevicesConfig, open_devices
from teleop.loop import LoopConfig, TeleopLoop
from teleop.mux import MuxConfig, Policy
from teleop.observation import ROBOT_OBS_DIM
from teleop.record.recorder import RecorderConfig, SessionMetadata, SessionRecorder, session_path
from teleop.scripted_operator import OperatorSchedule, ScriptedOperator
from teleop.scripted_policy import LissajousPolicy
from teleop.sink import LoopSink, TeeSink
from teleop.timing import LoopReport, bare_pacing
from teleop.workspace import TaskSpec, task_spec

if TYPE_CHECKING:
    from learning.online import OnlineLearner


@dataclass(frozen=True)
class TeleopRunConfig:
    devices: DevicesConfig = field(default_factory=DevicesConfig)
    task: str = "pick_cube"
    method: str = "hybrid"
    calibration: str | None = None  # path; None: the nominal calibration
    scripted: bool = False  # scripted operator on the stand-ins (needs every device a stand-in)
    schedule: OperatorSchedule = field(default_factory=OperatorSchedule)
    duration_s: float | None = None
    horizon: int | None = None  # episode length in 20 Hz steps (None: the task's, tab:workspace)
    realtime_priority: int | None = None
    cpu_affinity: tuple[int, ...] | None = None  # pin the loop thread, e.g. (0,)
    record: str | None = None  # directory: one MCAP session file per run
    policy: str | None = None  # a `whirl train` run folder: its policy drives AUTONOMOUS (default: scripted)
    learn: bool = False  # with `policy`: keep training online from the new transitions, save every 500 updates + at end
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    mux: MuxConfig = field(default_factory=MuxConfig)

    def __post_init__(self) -> None:
        task_spec(self.task)
        # (validates them, as the loop will, before anything is loaded)
        LoopConfig(horizon=self.horizon, cpu_affinity=self.cpu_affinity, realtime_priority=self.realtime_priority)
        if self.scripted and self.devices.replay is not None:
            raise ConfigError("--scripted and --replay both drive the loop: choose one")
        if self.scripted and "real" in (self.devices.glove, self.devices.spacemouse, self.devices.pedal):
            raise ConfigError("--scripted drives the stand-in devices: it cannot be combined with real ones")


def _metadata(config: TeleopRunConfig, cal: Calibration, cameras: Sequence[Camera] = ()) -> SessionMetadata:
    dev = config.devices
    return SessionMetadata(
        task=config.task,
        robot=dev.robot,
        devices={
            "glove": dev.glove if dev.replay is None else "replay",
            "spacemouse": dev.spacemouse if dev.replay is None else "replay",
            "pedal": dev.pedal if dev.replay is None else "replay",
            "replay": dev.replay or "",
            "horizon": str(config.horizon or ""),  # ("": the task's; a replay keeps the recording's)
            "scripted": str(config.scripted),
            "cameras": _camera_note(dev.camera_kind, cameras),
        },
        calibration=cal.to_json(),
        method=config.method,
    )


def _camera_note(kind: str, cameras: Sequence[Camera]) -> str:
    """e.g. "sim: wrist, front" or "realsense: wrist=230322270000 (Intel RealSense D405, firmware 5.16, 640x480@30)"."""
    if not cameras:
        return "none"
    parts = []
    for cam in cameras:
        info: dict[str, Any] = getattr(cam, "info", {})
        if "serial" in info:
            parts.append(
                f"{cam.name}={info['serial']} ({info['name']}, firmware {info['firmware']}, "
                f"{info['width']}x{info['height']}@{info['fps']})"
            )
        else:
            parts.append(cam.name)
    return f"{kind}: " + ", ".join(parts)


def _policy(config: TeleopRunConfig, task: TaskSpec) -> tuple[Policy, OnlineLearner | None]:
    if config.policy is None:
        if config.learn:
            raise ConfigError("--learn needs --policy RUN (a `whirl train` run folder)")
        return LissajousPolicy(task, control_rate_hz=config.mux.control_rate_hz), None
    from learning.online import OnlineLearner, RunPolicy

    policy = RunPolicy(config.policy)
    if not config.learn:
        return policy, None
    others: tuple[int, ...] | None = None
    if config.cpu_affinity is not None:
        import os

        others = tuple(c for c in sorted(os.sched_getaffinity(0)) if c not in config.cpu_affinity) or None
    return policy, OnlineLearner(policy, cpus=others)


def _check_policy_observations(policy: Policy, config: TeleopRunConfig, task_state_dim: int) -> None:
    """A trained run sees the observation layout it was trained on: the robot's and this task's state."""
    from teleop.observation import ROBOT_OBS_DIM

    expected = ROBOT_OBS_DIM + task_state_dim
    trained = getattr(policy, "obs_dim", expected)
    if trained != expected:
        raise ConfigError(
            f"{config.policy} was trained on {trained}-entry observations ({ROBOT_OBS_DIM} robot + "
            f"{trained - ROBOT_OBS_DIM} task state); --task {config.task} on this robot gives {expected} "
            f"({task_state_dim} task state): train on sessions of this task"
        )


def _policy_cameras(policy: Policy, devices: DevicesConfig) -> DevicesConfig:
    """`devices` with the cameras a trained run's encoder sees (`learning.images`) added: they must render (no
    longer optional), and the recorder then records them too."""
    need: tuple[str, ...] = getattr(policy, "cameras", ())
    if not need:
        return devices
    return replace(devices, cameras=tuple(dict.fromkeys(devices.cameras + need)), cameras_optional=False)


def run_teleop(config: TeleopRunConfig, sink: LoopSink | None = None) -> LoopReport:
    task = task_spec(config.task)
    policy, learner = _policy(config, task)
    config = replace(config, devices=_policy_cameras(policy, config.devices))
    if learner is not None:
        sink = learner if sink is None else TeeSink(sink, learner)
    if isinstance(policy, LoopSink):  # it follows what was executed (learning.online.RunPolicy)
        sink = policy if sink is None else TeeSink(sink, policy)
    cal = Calibration.load(config.calibration) if config.calibration else Calibration.nominal()
    retargeter = make_retargeter(config.method, cal)
    with ExitStack() as stack:
        d = open_devices(config.devices, stack, task=config.task)
        from teleop.sim.fault import guarded
        from teleop.sim.registry import sim_task

        pick = sim_task(d.robot, task)
        # a run trained on the robot's entries alone (sessions without a task state, as a rig without an object
        # pose records them) gets observations without it
        robot_only = getattr(policy, "obs_dim", None) == ROBOT_OBS_DIM
        task_state = None if pick is None or robot_only else pick.state
        _check_policy_observations(policy, config, 0 if task_state is None else len(task_state()))
        if config.record is not None:  # (after the checks: a refused run leaves no empty session file)
            rec = SessionRecorder(
                session_path(config.record, config.task), _metadata(config, cal, d.cameras), config.recorder
            )
            stack.enter_context(rec)
            sink = rec if sink is None else TeeSink(sink, rec)
            recorder_path = rec.path
        on_tick = None
        if config.scripted:
            assert d.pedal_standin is not None and d.spacemouse_standin is not None
            on_tick = ScriptedOperator(d.pedal_standin, d.spacemouse_standin, config.schedule).on_tick
        loop = TeleopLoop(
            d.robot,
            d.glove,
            d.spacemouse,
            d.pedal,
            retargeter,
            task,
            policy=policy,
            mux_config=config.mux,
            config=LoopConfig(
                duration_s=config.duration_s,
                horizon=config.horizon,
                realtime_priority=config.realtime_priority,
                cpu_affinity=config.cpu_affinity,
            ),
            sink=sink,
            on_tick=on_tick,
            cameras=d.cameras,
            task_state=task_state,
            task_monitor=guarded(d.robot, pick),
            on_episode_end=None if pick is None else pick.reset,
        )
        if learner is not None:
            learner.start()
        unsaved = ""
        try:
            report = loop.run()
        finally:
            if learner is not None:
                learner.stop()
                if learner.error is None:
                    unsaved = _save_learner(learner)
    if learner is not None:
        report = replace(
            report,
            counters=report.counters
            | {
                "learner_updates": learner.updates,
                "learner_rows": learner.rows,
                "learner_rows_kept_from_before": learner.kept_rows,
                "learner_dropped_non_finite": learner.replay.dropped_non_finite,
            },
            learner=learner.figures(),
        )
        failed = learner.failure_text() or unsaved  # (the loop ran on with the last weights handed over)
        if failed:
            report = replace(report, stopped_by=f"error: {failed} (the loop: {report.stopped_by})")
    if getattr(policy, "frames", None) is not None:  # a policy that sees cameras: the steps it had no frame
        report = replace(report, counters=report.counters | {"steps_without_image": policy.steps_without_image})  # type: ignore[attr-defined]
    if config.record is not None:
        report = replace(report, recording=str(recorder_path))
    return report


def _save_learner(learner: OnlineLearner) -> str:
    """Save the online learner's run at the end of the session; -> why it could not be ("" when saved)."""
    try:
        learner.save()
    except (OSError, RuntimeError) as exc:  # (a full disk: torch says so as a RuntimeError too)
        kept = f"update {learner.saved_at} of this session" if learner.saved_at else "none of this session's updates"
        return f"the run could not be saved at the end ({type(exc).__name__}: {exc}); the run folder keeps {kept}"
    return ""


def measured_run(config: TeleopRunConfig) -> LoopReport:
    """`run_teleop` for a benchmark: a run that did not go its whole duration is no measurement of it (Ctrl-C: a
    KeyboardInterrupt, nothing written; a device error: RuntimeError)."""
    report = run_teleop(config)
    if report.stopped_by == "interrupt":
        raise KeyboardInterrupt
    if report.stopped_by.startswith("error"):
        raise RuntimeError(f"the measured loop stopped: {report.stopped_by}")
    return report


def bench_loop(
    duration_s: float = 60.0,
    bare_s: float = 15.0,
    realtime_priority: int | None = None,
    cameras: tuple[str, ...] = (),
    camera_device: str = "sim",
) -> dict[str, Any]:
    """60 s at 120 Hz: simulated robot, stand-in devices, scripted operator (takeovers every 5 s); then,
    for comparison, `bare_s` seconds of the same pacing with no work (the machine's own jitter). `cameras`: these
    streams too, from `camera_device` (the simulator's, or the RealSense driver on its stand-in: "emulated")."""
    if not (bare_s == 0 or 1 <= bare_s <= 3600):
        raise ConfigError(f"bare_s (--bare) must be 0 (no bare pacing) or 1 to 3600 s, got {bare_s}")
    if not 0 < duration_s <= 24 * 3600:
        raise ConfigError(f"--duration must be > 0 s and at most 24 h for a measurement, got {duration_s}")
    devices = DevicesConfig(cameras=tuple(cameras), camera_device=camera_device)  # type: ignore[arg-type]
    report = measured_run(
        TeleopRunConfig(devices=devices, scripted=True, duration_s=duration_s, realtime_priority=realtime_priority)
    )
    bare = bare_pacing(bare_s) if bare_s > 0 else None
    return {
        "duration_s": duration_s,
        "setup": "sim robot (own models), stand-in glove (ZeroMQ loopback, bridge format), SpaceMouse (HID "
        "reports through pyspacemouse), pedal (injected evdev events); scripted operator and policy",
        "loop": report.timing,
        "bare_pacing": bare,
        "scheduler": report.realtime,
        "takeovers": report.takeovers,
        "transitions": report.transitions,
        "human_transitions": report.human_transitions,
        "counters": report.counters,
        "glove_dropped": report.glove_dropped,
        "cameras": {"device": camera_device, "streams": list(cameras), "counters": report.cameras},
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }


COMPARE_KEYS = (
    "period_error_ms_p50",
    "period_error_ms_p99",
    "overruns",
    "tick_work_ms_p50",
    "tick_work_ms_p99",
    "glove_to_command_ms_p50",
    "glove_to_command_ms_p99",
)


def legacy_loop_settings(result: dict[str, Any]) -> dict[str, Any]:
    """The settings a `bench_loop` result from before they were recorded tells of (no cameras before they were)."""
    cams = result.get("cameras", {"device": "sim", "streams": []})
    device = cams["device"] if cams["streams"] else "sim"  # (no camera: the device is no setting of the run)
    out = {"duration": float(result["duration_s"]), "cameras": list(cams["streams"]), "camera_device": device}
    if result.get("bare_pacing", 0) is None:
        out["bare"] = 0.0
    return out


def compare_loop(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    from tools.baseline import ratios, table

    note = ""
    mine, theirs = current.get("cameras", {}), baseline.get("cameras", {"device": "sim", "streams": []})
    theirs = theirs if isinstance(theirs, dict) else {}

    def seen(cams: dict[str, Any]) -> tuple[Any, Any]:  # (no stream: the device is no part of the run)
        return (cams.get("device") if cams.get("streams") else None), list(cams.get("streams") or [])

    if seen(mine) != seen(theirs):
        note = f" (not like for like: cameras {mine.get('streams')} against the baseline's {theirs.get('streams')})"
    figures = ratios(current["loop"], table(baseline, "loop"), COMPARE_KEYS)
    return "comparison with baseline (current / baseline): " + figures + note
