"""The browser mirror of a teleoperation session (`whirl teleop --ui`), served by viser.

What it shows: the robot's measured state in 3D, the commanded hand as a translucent ghost, the task's
workspace box (and the safety hard box), the target flange frame; mode, pedal, takeovers, the
step-weighted intervention fraction of the current episode, loop timing. What it drives (the virtual
devices of `teleop.ui.virtual_devices`): a transform gizmo (the SpaceMouse), a pedal button (toggle),
finger sliders and grasp presets (the glove stand-in), recording buttons and an e-stop.

The control loop is never waited for: GUI callbacks (viser's threads) only write `UIState`; one
background thread reads the loop's snapshot at `update_rate_hz` (30 Hz) and sends the scene's
changes batched in one `server.atomic()` block, the status text at `status_rate_hz`. The loop calls
`on_tick(now)` (O(1) when nothing is queued), which executes queued episode commands and the e-stop.
Every browser tab sees the same state (viser broadcasts); any tab can drive.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import mujoco
import numpy as np
import viser
from numpy.typing import NDArray

from retarget.convention import GLOVE_FINGERS
from retarget.errors import ConfigError
from teleop.glove.live_standin import GlovePostureState
from teleop.mux import Mode
from teleop.sim.scene import Scene
from teleop.ui.host import check_host
from teleop.ui.scene import MirrorScene, MirrorSceneConfig
from teleop.ui.state import ON_SCREEN_COMMANDS, EpisodeCommand, LoopControl, UISnapshot, UIState
from teleop.ui.virtual_devices import PRESETS, finger_curl_posture
from teleop.workspace import WorkspaceBox

#: Slider positions that a preset leaves the finger-curl sliders at (pinch: unchanged).
_PRESET_CURL = {"open": 0.0, "half": 0.5, "closed": 1.0, "power": 0.75}


@dataclass(frozen=True)
class MirrorConfig:
    host: str = "127.0.0.1"
    port: int = 8080  # 0: a free port (see `MirrorApp.url`)
    update_rate_hz: float = 30.0  # scene updates
    status_rate_hz: float = 5.0  # status text updates
    gizmo_scale_m: float = 0.15
    #: Scene updates start between `align_after_s` after a loop tick began and `align_before_s` before
    #: the next one (the loop's period `loop_period_s`), away from the loop's wake-up.
    loop_period_s: float = 1.0 / 120.0
    align_after_s: float = 0.0015
    align_before_s: float = 0.004
    title: str = "whirl teleop"
    scene: MirrorSceneConfig = field(default_factory=MirrorSceneConfig)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in [0, 65535], got {self.port}")
        if not (0 < self.update_rate_hz <= 60 and 0 < self.status_rate_hz <= self.update_rate_hz):
            raise ConfigError("need 0 < update_rate_hz <= 60 and 0 < status_rate_hz <= update_rate_hz")
        if not self.gizmo_scale_m > 0:
            raise ConfigError(f"gizmo_scale_m must be > 0, got {self.gizmo_scale_m}")


def _pose_matrix(position: NDArray[np.float64], wxyz: NDArray[np.float64]) -> NDArray[np.float64]:
    T = np.eye(4)
    R = np.zeros(9)
    q = np.asarray(wxyz, dtype=np.float64)
    mujoco.mju_quat2Mat(R, q / np.linalg.norm(q))
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = position
    return T


def _wxyz(R: NDArray[np.float64]) -> NDArray[np.float64]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _fmt(x: float, spec: str = ".2f") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


class MirrorApp:
    """The viser server, its GUI and the update thread. `start()`, then `url`; `stop()` when done."""

    def __init__(
        self,
        state: UIState,
        scene: Scene,
        *,
        workspace: WorkspaceBox | None = None,
        hard_box: WorkspaceBox | None = None,
        glove: GlovePostureState | None = None,
        sim_data: mujoco.MjData | None = None,
        config: MirrorConfig | None = None,
    ) -> None:
        self.state = state
        self.scene_model = scene
        self.workspace, self.hard_box = workspace, hard_box
        self.glove = glove
        self.sim_data = sim_data
        self.config = config or MirrorConfig()
        self.server: viser.ViserServer | None = None
        self.mirror: MirrorScene | None = None
        self._loop: LoopControl | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._gui: dict[str, Any] = {}
        self._last_seq = -1
        self._last_status = ""
        self._pedal_label = ""
        self.shown_episode: int | None = None  # the episode the status text shows (None: none began yet)
        self.update_errors = 0
        self.last_error: str = ""
        self.frames = 0

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> MirrorApp:
        if self.server is not None:
            return self
        c = self.config
        check_host(c.host)  # (viser would retry a bad one for ever)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner regardless of verbose
            server = viser.ViserServer(host=c.host, port=c.port, label=c.title, verbose=False)
        self.server = server
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (1.35, -0.95, 0.75)
        server.initial_camera.look_at = (0.4, 0.0, 0.15)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        self.mirror = MirrorScene(
            server, self.scene_model, self.workspace, self.hard_box, c.scene, sim_data=self.sim_data
        )
        self._build_gui(server)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ui-mirror", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):  # and "Server stopped"
                self.server.stop()
            self.server = None

    def __enter__(self) -> MirrorApp:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self.server is None:
            raise ConfigError("the mirror is not started")
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "") else "127.0.0.1"
        return f"http://{host}:{self.port}"

    @property
    def clients(self) -> int:
        return 0 if self.server is None else len(self.server.get_clients())

    # -- loop side ---------------------------------------------------------------------------------
    def bind(self, loop: LoopControl) -> None:
        """The loop the UI's commands go to (its `mark_episode` and `request_estop`)."""
        self._loop = loop

    def on_tick(self, now: float) -> None:
        """Call from the loop thread at each tick: runs the queued UI commands (none: one check)."""
        if self._loop is not None and self.state.pending:
            self.state.apply(self._loop)

    # -- GUI ---------------------------------------------------------------------------------------
    def _build_gui(self, server: viser.ViserServer) -> None:
        gui, st = server.gui, self.state
        g = self._gui
        g["status"] = gui.add_markdown("starting...")
        g["pedal"] = pedal = gui.add_button("Pedal: take over", color="teal", hint="Toggle HUMAN / AUTONOMOUS")
        self._pedal_label = pedal.label

        @pedal.on_click
        def _(_: Any) -> None:
            st.toggle_pedal()
            self._sync_pedal_label()

        with gui.add_folder("Episode"):
            for label, cmd, color in (
                ("Start episode", EpisodeCommand.START, "blue"),
                ("Stop episode", EpisodeCommand.STOP, "gray"),
                ("Mark success", EpisodeCommand.SUCCESS, "green"),
                ("Mark failure", EpisodeCommand.FAILURE, "orange"),
            ):
                b = gui.add_button(label, color=cast(Any, color))
                b.on_click(self._requester(cmd))
                g[cmd.value] = b
        g["estop"] = estop = gui.add_button("E-STOP", color="red", hint="Latched for this session")
        estop.on_click(lambda _: st.request(EpisodeCommand.ESTOP))

        if self.glove is not None:
            glove = self.glove
            with gui.add_folder("Glove (stand-in)"):
                presets = gui.add_button_group("Grasp", options=list(PRESETS))
                sliders = {f: gui.add_slider(f, min=0.0, max=1.0, step=0.01, initial_value=0.0) for f in GLOVE_FINGERS}

            @presets.on_click
            def _(event: Any) -> None:
                name = str(event.target.value)
                glove.set_posture(name)
                if name in _PRESET_CURL:
                    for s in sliders.values():
                        cast(Any, s).value = _PRESET_CURL[name]  # programmatic: callbacks see client None, skip

            def on_slider(event: Any) -> None:
                if event.client is None:
                    return
                glove.set_ergonomics(finger_curl_posture({f: float(s.value) for f, s in sliders.items()}, glove.hand))

            for s in sliders.values():
                s.on_update(on_slider)
            g["sliders"] = sliders
            g["presets"] = presets

        g["gizmo"] = gizmo = server.scene.add_transform_controls(
            "/mirror/gizmo", scale=self.config.gizmo_scale_m, disable_sliders=True, visible=False
        )

        @gizmo.on_update
        def _(_: Any) -> None:
            st.set_gizmo_target(_pose_matrix(gizmo.position, gizmo.wxyz))

    def _requester(self, cmd: EpisodeCommand) -> Callable[[Any], None]:
        def request(_: Any) -> None:
            self.state.request(cmd, self.shown_episode if cmd in ON_SCREEN_COMMANDS else None)

        return request

    def _sync_pedal_label(self) -> None:
        label = "Pedal: release" if self.state.pedal_engaged else "Pedal: take over"
        if label != self._pedal_label:
            self._pedal_label = label
            btn = self._gui["pedal"]
            btn.label = label
            btn.color = "yellow" if self.state.pedal_engaged else "teal"

    # -- update thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        c = self.config
        period = 1.0 / c.update_rate_hz
        status_every = max(1, round(c.update_rate_hz / c.status_rate_hz))
        k = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._align_to_loop()
            try:
                self.update(status=k % status_every == 0)
            except Exception as exc:  # a browser or a malformed state must not kill the mirror
                self.update_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            k += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()  # fell behind: no catch-up burst
                delay = 0.0
            self._stop.wait(delay)

    def _align_to_loop(self) -> None:
        """Start an update just after a loop tick's work, not when the loop wakes for the next one: the
        update holds the interpreter lock in pieces, and the loop's wake-up is what must not wait."""
        t_tick = self.state.sink.last_tick_time
        if t_tick <= 0.0:
            return
        period, lo, hi = self.config.loop_period_s, self.config.align_after_s, self.config.align_before_s
        phase = (time.monotonic() - t_tick) % period
        if phase < lo:
            self._stop.wait(lo - phase)
        elif phase > period - hi:
            self._stop.wait(period - phase + lo)

    def update(self, status: bool = True) -> None:
        """One refresh: scene (if the loop wrote since the last one), gizmo follow, and the status text."""
        snap = self.state.snapshot()
        if snap.seq != self._last_seq and self.mirror is not None:
            self._last_seq = snap.seq
            self.mirror.update(snap.q_arm, snap.q_hand, snap.q_hand_cmd, snap.T_base_target)
            self._follow_gizmo(snap)
            self.frames += 1
        self._sync_pedal_label()
        if status:
            text = self.status_markdown(snap)
            self.shown_episode = snap.episode if snap.episode >= 0 else None
            if text != self._last_status:
                self._last_status = text
                self._gui["status"].content = text

    def _follow_gizmo(self, snap: UISnapshot) -> None:
        """Outside HUMAN mode the gizmo sits on the arm target, so a takeover starts with zero twist."""
        gizmo = self._gui.get("gizmo")
        T = snap.T_base_target
        if gizmo is None or T is None:
            return
        if snap.mode is not Mode.HUMAN and not self.state.pedal_engaged:
            gizmo.position = T[:3, 3]
            gizmo.wxyz = _wxyz(T[:3, :3])
            self.state.set_gizmo_target(T)
        if not gizmo.visible:
            gizmo.visible = True

    def _stale_note(self) -> str:
        n = self.state.stale_commands
        return f"; clicks for an ended episode ignored {n}" if n else ""

    def status_markdown(self, snap: UISnapshot) -> str:
        tm = self.state.timing()
        mode = snap.mode.value.upper()
        lines = [
            f"**Mode: {mode}**" + (f" ({snap.estop_reason})" if snap.mode is Mode.ESTOP else ""),
            f"Pedal: {'engaged' if snap.pedal_engaged else 'released'}; takeovers {snap.takeovers} "
            f"(episode {snap.episode_takeovers})",
            f"Episode {snap.episode if snap.episode >= 0 else '-'}: step {snap.episode_steps}, "
            f"intervention {100 * snap.intervention_fraction:.1f} % of steps",
            f"Episodes done {snap.episodes_done}; last {snap.last_outcome or '-'}; "
            f"recording {'ON' if snap.recording else 'off'}" + self._stale_note(),
        ]
        if tm is not None:
            lines.append(
                f"Loop: {tm.ticks} ticks; period error p50 {_fmt(tm.period_error_ms_p50, '.3f')} / "
                f"p99 {_fmt(tm.period_error_ms_p99, '.3f')} / max {_fmt(tm.period_error_ms_max, '.2f')} ms "
                f"(last {tm.window}); work p99 {_fmt(tm.tick_work_ms_p99, '.2f')} ms; overruns {tm.overruns}, "
                f"20 Hz steps lost {tm.skipped_control_deadlines}"
            )
        lines.append(f"Browser tabs: {self.clients}")
        return "  \n".join(lines)


__all__ = ["MirrorApp", "MirrorConfig"]
