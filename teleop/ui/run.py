"""`whirl teleop --ui`: the teleoperation loop with the browser mirror and its virtual devices.

`run_with_ui(run_config, ui_config)` assembles what `tools.teleop_run.run_teleop` does, with the
browser as the operator's devices wherever the config says "standin" (the embedded default when no
hardware is plugged in): the glove is the live stand-in (`LiveGlovePublisher` on a ZeroMQ loopback
socket, driven by the finger sliders and presets, read by the real `ManusZmqGlove`), the SpaceMouse is
the gizmo (`VirtualSpaceMouse`), the pedal is the UI's button (`VirtualPedal`). Devices set to "real"
are opened as in `teleop.devices`. With `run_config.record` the session is recorded through a
`RecordingGate`: whole episodes, from the "Start episode" button (or from the first episode with
`UIRunConfig.record_on_start`) to "Stop episode"; a run that recorded no episode keeps no file (the report's
`unrecorded` says why).
"""

from __future__ import annotations

import platform
import threading
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.errors import ConfigError, WhirlError
from teleop.camera import Camera
from teleop.glove.live_standin import GlovePostureState, LiveGlovePublisher
from teleop.glove.manus_zmq import ManusZmqConfig, ManusZmqGlove
from teleop.interfaces import Glove, Pedal, Robot, SpaceMouse
from teleop.loop import LoopConfig, TeleopLoop
from teleop.record.recorder import SessionMetadata, SessionRecorder, session_path
from teleop.scripted_policy import LissajousPolicy
from teleop.sim.scene import Scene, build_scene
from teleop.sink import LoopSink, TeeSink
from teleop.timing import LoopReport
from teleop.ui.mirror import MirrorApp, MirrorConfig
from teleop.ui.state import RecordingGate, UISink, UIState
from teleop.ui.virtual_devices import VirtualPedal, VirtualSpaceMouse, VirtualSpaceMouseConfig
from teleop.workspace import task_spec

if TYPE_CHECKING:
    from tools.teleop_run import TeleopRunConfig


@dataclass(frozen=True)
class UIRunConfig:
    mirror: MirrorConfig = field(default_factory=MirrorConfig)
    spacemouse: VirtualSpaceMouseConfig = field(default_factory=VirtualSpaceMouseConfig)
    glove_rate_hz: float = 120.0  # [Hz] the live glove stand-in's publishing rate
    glove_time_constant_s: float = 0.12  # [s] how fast the stand-in hand follows the sliders
    glove_initial: str = "open"  # posture preset at start
    record_on_start: bool = False  # with recording: record from the first episode, not from "Start"

    def __post_init__(self) -> None:
        if not (0 < self.glove_rate_hz <= 1000 and self.glove_time_constant_s > 0):
            raise ConfigError("glove_rate_hz must be in (0, 1000] Hz and glove_time_constant_s > 0")


@dataclass
class UISession:
    """What `on_ready` gets, before the loop starts: the app (its `url`), the loop and the shared state."""

    app: MirrorApp
    loop: TeleopLoop
    state: UIState
    glove: GlovePostureState | None
    recorder: SessionRecorder | None


def _check(config: TeleopRunConfig) -> None:
    if config.scripted:
        raise ConfigError("--ui drives the loop from the browser: it cannot be combined with --scripted")
    if config.devices.replay is not None:
        raise ConfigError("--ui drives the loop from the browser: it cannot be combined with --replay")
    if config.policy is not None or config.learn:  # (its autonomous mode is the scripted Lissajous motion)
        raise ConfigError("--ui drives a scripted autonomous motion: it cannot be combined with --policy or --learn")
    if config.devices.cameras and config.devices.camera_kind not in ("auto", "sim"):
        raise ConfigError(
            f"--ui shows the simulator's cameras: --camera-device {config.devices.camera_kind} is not supported with it"
        )


def _robot(config: TeleopRunConfig) -> tuple[Robot, Scene, bool]:
    """The robot, the scene the mirror draws, and whether the robot is the simulator of that scene."""
    dev = config.devices
    if dev.robot == "sim":
        from teleop.sim.registry import sim_scene
        from teleop.sim.rig import SimRig

        rig = SimRig(sim_scene(config.task, meshes=dev.sim_meshes))
        return rig, rig.scene, True
    from teleop.devices import _robot as open_real

    return open_real(dev, config.task), build_scene(meshes=dev.sim_meshes), False


def _cameras(config: TeleopRunConfig, robot: Robot, stack: ExitStack) -> list[Camera]:
    dev = config.devices
    if not dev.cameras:
        return []
    if dev.robot != "sim":
        raise ConfigError("--ui with cameras: only the simulator's (the real robot's RealSense cameras: without --ui)")
    from teleop.sim.camera import SimCamera, SimCameraConfig
    from teleop.sim.rig import SimRig

    assert isinstance(robot, SimRig)
    return [
        stack.enter_context(SimCamera(robot, SimCameraConfig(camera=name, fps=dev.camera_fps))) for name in dev.cameras
    ]


def _metadata(config: TeleopRunConfig, cal: Calibration, kinds: dict[str, str]) -> SessionMetadata:
    return SessionMetadata(
        task=config.task,
        robot=config.devices.robot,
        devices={**kinds, "scripted": "False", "ui": "True"},
        calibration=cal.to_json(),
        method=config.method,
        notes=f"whirl teleop --ui on {platform.node()}",
    )


def run_with_ui(
    run_config: TeleopRunConfig,
    ui_config: UIRunConfig | None = None,
    *,
    on_ready: Callable[[UISession], None] | None = None,
) -> LoopReport:
    """Run the loop with the browser mirror until `run_config.duration_s` (None: until Ctrl-C or
    `loop.stop()`, e.g. from `on_ready`'s session). Prints nothing; the URL is `session.app.url`."""
    _check(run_config)
    ui = ui_config or UIRunConfig()
    dev = run_config.devices
    task = task_spec(run_config.task)
    cal = Calibration.load(run_config.calibration) if run_config.calibration else Calibration.nominal()
    retargeter = make_retargeter(run_config.method, cal)
    loop_ref: list[TeleopLoop] = []

    def arm_target() -> NDArray[np.float64]:
        return loop_ref[0].mux.arm_target

    with ExitStack() as stack:
        robot, scene, is_sim = _robot(run_config)
        stack.enter_context(robot)
        cameras = _cameras(run_config, robot, stack)

        kinds = {"glove": "ui", "spacemouse": "ui", "pedal": "ui"}
        posture: GlovePostureState | None = None
        glove: Glove
        if dev.glove == "standin":
            posture = GlovePostureState(ui.glove_initial)
            pub = stack.enter_context(
                LiveGlovePublisher(posture, rate_hz=ui.glove_rate_hz, time_constant_s=ui.glove_time_constant_s)
            )
            glove = ManusZmqGlove(ManusZmqConfig(address=pub.endpoint, bind=False, hand="right"))
        else:
            kinds["glove"] = "real"
            glove = ManusZmqGlove(dev.glove_config)
        stack.enter_context(glove)

        state = UIState(UISink())
        spacemouse: SpaceMouse
        if dev.spacemouse == "standin":
            spacemouse = VirtualSpaceMouse(state, arm_target, ui.spacemouse)
        else:
            from teleop.spacemouse import SpaceMouseDriver

            kinds["spacemouse"] = "real"
            spacemouse = SpaceMouseDriver(dev.spacemouse_config)
        stack.enter_context(spacemouse)
        pedal: Pedal
        if dev.pedal == "standin":
            pedal = VirtualPedal(state)
        else:
            from teleop.pedal import EvdevPedal

            kinds["pedal"] = "real"
            pedal = EvdevPedal(dev.pedal_config)
        stack.enter_context(pedal)

        sink: LoopSink = state.sink
        recorder: SessionRecorder | None = None
        gate: RecordingGate | None = None
        if run_config.record is not None:
            recorder = SessionRecorder(
                session_path(run_config.record, run_config.task), _metadata(run_config, cal, kinds), run_config.recorder
            )
            gate = RecordingGate(recorder, open_=ui.record_on_start)
            stack.enter_context(_kept_if_recorded(recorder, gate))
            state.sink.gate = gate
            sink = TeeSink(state.sink, gate)

        app = MirrorApp(
            state,
            scene,
            workspace=task.workspace,
            hard_box=run_config.mux.safety.hard_box(task.workspace),
            glove=posture,
            sim_data=getattr(robot, "data", None) if is_sim else None,
            config=ui.mirror,
        )
        stack.callback(app.stop)
        app.start()

        from teleop.sim.fault import guarded
        from teleop.sim.registry import sim_task

        pick = sim_task(robot, task)
        loop = TeleopLoop(
            robot,
            glove,
            spacemouse,
            pedal,
            retargeter,
            task,
            policy=LissajousPolicy(task, control_rate_hz=run_config.mux.control_rate_hz),
            mux_config=run_config.mux,
            config=LoopConfig(
                duration_s=run_config.duration_s,
                horizon=run_config.horizon,
                realtime_priority=run_config.realtime_priority,
                cpu_affinity=run_config.cpu_affinity,
            ),
            sink=sink,
            on_tick=app.on_tick,
            cameras=cameras,
            task_state=None if pick is None else pick.state,
            task_monitor=guarded(robot, pick),
            on_episode_end=None if pick is None else pick.reset,
        )
        loop_ref.append(loop)
        state.attach_timing(loop.stats)
        app.bind(loop)
        if on_ready is not None:
            on_ready(UISession(app, loop, state, posture, recorder))
        report = loop.run()
    if recorder is not None and gate is not None and gate.episodes:
        report = replace(report, recording=str(recorder.path))
    elif recorder is not None:
        report = replace(report, unrecorded=NOTHING_RECORDED)
    return report


#: Why `whirl teleop --ui --record` kept no file: the gate never opened.
NOTHING_RECORDED = (
    "no episode was started (press Start episode in the UI, or run with --record-on-start); no session file kept"
)


@contextmanager
def _kept_if_recorded(recorder: SessionRecorder, gate: RecordingGate) -> Iterator[SessionRecorder]:
    """The recorder, open for the run; at its end (or a refused start) its file is removed when the gate forwarded
    no episode: it holds the metadata alone, which `whirl sessions verify` refuses."""
    recorder.start()
    try:
        yield recorder
    finally:
        recorder.stop()
        if not gate.episodes:
            recorder.path.unlink(missing_ok=True)


class BackgroundUI:
    """`run_with_ui` on a thread of its own, for tests and benchmarks: ``with BackgroundUI(cfg, ui) as s:`` gives
    the `UISession` once the mirror serves; leaving the block stops the loop and joins the thread, and `report`
    is then the loop's report. An error of the loop thread is raised (at the start or on leaving)."""

    def __init__(
        self, run_config: TeleopRunConfig, ui_config: UIRunConfig | None = None, ready_timeout_s: float = 60.0
    ) -> None:
        self.run_config, self.ui_config, self.ready_timeout_s = run_config, ui_config, ready_timeout_s
        self._ready = threading.Event()
        self._session: UISession | None = None
        self._error: BaseException | None = None
        self.report: LoopReport | None = None
        self._thread = threading.Thread(target=self._run, name="ui-loop", daemon=True)

    def _on_ready(self, s: UISession) -> None:
        self._session = s
        self._ready.set()

    def _run(self) -> None:
        try:
            self.report = run_with_ui(self.run_config, self.ui_config, on_ready=self._on_ready)
        except BaseException as exc:  # surfaced by __enter__ / __exit__
            self._error = exc
            self._ready.set()

    def __enter__(self) -> UISession:
        self._thread.start()
        if not self._ready.wait(self.ready_timeout_s):
            raise WhirlError(f"the UI did not come up within {self.ready_timeout_s} s")
        if self._error is not None or self._session is None:
            raise WhirlError(f"the UI did not come up: {self._error!r}") from self._error
        return self._session

    def __exit__(self, *exc: object) -> None:
        if self._session is not None:
            self._session.loop.stop()
        self._thread.join(30)
        if self._error is not None and exc[0] is None:
            raise WhirlError(f"the UI loop failed: {self._error!r}") from self._error


__all__ = ["BackgroundUI", "UIRunConfig", "UISession", "run_with_ui"]
