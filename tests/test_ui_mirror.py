"""The browser mirror (`teleop.ui`): virtual devices, the loop -> UI state, the scene, and an end-to-end
run in headless Chromium (skipped where playwright or /usr/bin/chromium is missing).

The e2e test writes its timing figures to the JSON file named by ``WHIRL_UI_TIMING_JSON`` when set."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from retarget.errors import ConfigError
from retarget.synthetic_glove import posture
from teleop.action import rotvec_to_matrix
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState, PedalState
from teleop.mux import Mode, MuxEvent, Transition
from teleop.sink import LoopSink, TeeSink
from teleop.timing import TimingStats
from teleop.ui.state import EpisodeCommand, RecordingGate, UISink, UIState, intervention_fraction
from teleop.ui.virtual_devices import (
    VirtualPedal,
    VirtualSpaceMouse,
    VirtualSpaceMouseConfig,
    finger_curl_posture,
    gizmo_twist,
)
from teleop.workspace import WorkspaceBox
from tools.bench_ui import CHROMIUM, CHROMIUM_ARGS  # the same browser set-up as the benchmark


def _pose(p: tuple[float, float, float], R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    if R is not None:
        T[:3, :3] = R
    return T


# -- virtual devices -------------------------------------------------------------------------------
def test_gizmo_twist_points_at_the_gizmo_and_is_clipped() -> None:
    c = VirtualSpaceMouseConfig(gain_per_s=4.0, max_linear_m_s=0.15, max_angular_rad_s=0.8)
    cur = _pose((0.4, 0.0, 0.3))
    tw = gizmo_twist(_pose((0.41, 0.0, 0.3)), cur, c)
    np.testing.assert_allclose(tw, [0.04, 0, 0, 0, 0, 0], atol=1e-12)  # gain * 1 cm
    far = gizmo_twist(_pose((0.4, 3.0, -3.7)), cur, c)  # 5 m away: clipped, direction kept
    assert np.linalg.norm(far[:3]) == pytest.approx(0.15)
    np.testing.assert_allclose(far[:3] / 0.15, np.array([0.0, 3.0, -4.0]) / 5.0, atol=1e-12)
    rot = gizmo_twist(_pose((0.4, 0.0, 0.3), rotvec_to_matrix(np.array([0.0, 0.0, 0.1]))), cur, c)
    np.testing.assert_allclose(rot, [0, 0, 0, 0, 0, 0.4], atol=1e-9)
    big = gizmo_twist(_pose((0.4, 0.0, 0.3), rotvec_to_matrix(np.array([1.5, 0.0, 0.0]))), cur, c)
    assert np.linalg.norm(big[3:]) == pytest.approx(0.8) and big[3] > 0
    assert not gizmo_twist(_pose((0.4, 0.0001, 0.3)), cur, c).any()  # inside the deadband


def test_virtual_spacemouse_makes_the_mux_integration_follow_the_gizmo() -> None:
    state = UIState()
    T = _pose((0.4, 0.0, 0.3))
    goal = _pose((0.45, -0.03, 0.25), rotvec_to_matrix(np.array([0.0, 0.3, 0.2])))
    sm = VirtualSpaceMouse(state, lambda: T).connect()
    assert not sm.read().twist.any()  # no gizmo yet: zero twist
    state.set_gizmo_target(goal)
    dt = 1.0 / 20.0
    for _ in range(100):  # 5 s of the mux's 20 Hz integration (teleop.mux.TakeoverMux.control_tick)
        tw = sm.read().twist
        assert np.linalg.norm(tw[:3]) <= 0.15 + 1e-12 and np.linalg.norm(tw[3:]) <= 0.8 + 1e-12
        T = T.copy()
        T[:3, 3] += tw[:3] * dt
        T[:3, :3] = rotvec_to_matrix(tw[3:] * dt) @ T[:3, :3]
    assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) < 1e-3
    assert np.abs(T[:3, :3] - goal[:3, :3]).max() < 5e-3
    assert sm.last_receive_time is not None


def test_virtual_pedal_toggles() -> None:
    state = UIState()
    pedal = VirtualPedal(state).connect()
    assert pedal.read().engaged is False
    assert state.toggle_pedal() is True
    s = pedal.read()
    assert s.engaged and s.pressed and s.presses == 1
    state.toggle_pedal()
    assert not pedal.read().engaged and pedal.read().presses == 1


def test_finger_curl_posture_interpolates_open_to_closed() -> None:
    np.testing.assert_allclose(finger_curl_posture({}), posture("open"))
    full = finger_curl_posture(dict.fromkeys(("thumb", "index", "middle", "ring", "pinky"), 1.0))
    np.testing.assert_allclose(full, posture("closed"))
    half_index = finger_curl_posture({"index": 0.5})
    np.testing.assert_allclose(half_index[4:8], (posture("open")[4:8] + posture("closed")[4:8]) / 2)
    np.testing.assert_allclose(half_index[8:], posture("open")[8:])


# -- loop -> UI state -------------------------------------------------------------------------------
def _transition(label: int, episode: int = 0, step: int = 0) -> Transition:
    z = np.zeros(22)
    mode = Mode.HUMAN if label else Mode.AUTONOMOUS
    return Transition(0.0, z, z, None, None, label, mode, False, episode=episode, step=step)


def test_uisink_stores_references_in_constant_time() -> None:
    sink = UISink()
    q = np.arange(16.0)
    hand = HandState(1.0, q, q, q)
    arm = ArmState(1.0, np.zeros(7), np.zeros(7), np.eye(4))
    sink.hand_command(1.0, q)
    sink.hand_state(hand)
    sink.arm_state(arm)
    sink.arm_command(1.0, arm.T_base_ee)
    sink.pedal(PedalState(1.0, True, True, 1))
    snap = sink.snapshot()
    assert snap.q_hand_cmd is q and snap.q_hand is q and snap.T_base_target is arm.T_base_ee  # no copies
    assert snap.pedal_engaged and snap.seq % 2 == 0

    # Cost per call does not grow with history (no lists, no copies): 20k calls vs 200k calls.
    def per_call(n: int) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            sink.hand_command(1.0, q)
        return (time.perf_counter() - t0) / n

    per_call(2000)
    small, large = min(per_call(20_000) for _ in range(3)), min(per_call(200_000) for _ in range(3))
    assert small < 5e-6 and large < 2.0 * small + 1e-6
    assert sink.snapshot().seq == snap.seq + 2 * (2000 + 3 * 220_000)


def test_intervention_fraction_is_step_weighted_per_episode() -> None:
    assert intervention_fraction(0, 0) == 0.0
    sink = UISink()
    sink.episode_begin(0.0, 0, "pick_cube")
    for label in (0, 0, 1, 1, 1, 0, 0, 0):
        sink.transition(_transition(label))
    sink.event(MuxEvent(0.1, "takeover"))
    s = sink.snapshot()
    assert (s.episode_steps, s.episode_human_steps, s.episode_takeovers) == (8, 3, 1)
    assert s.intervention_fraction == pytest.approx(3 / 8)
    sink.episode_end(1.0, 0, Outcome.SUCCESS, 8)
    sink.episode_begin(1.0, 1, "pick_cube")
    sink.transition(_transition(1, episode=1))
    s = sink.snapshot()
    assert s.episode == 1 and s.intervention_fraction == 1.0 and s.last_outcome == "success"
    assert s.takeovers == 1 and s.episode_takeovers == 0


class _FakeLoop:
    def __init__(self) -> None:
        self.calls: list[object] = []

    def mark_episode(self, outcome: Outcome) -> None:
        self.calls.append(outcome)

    def request_estop(self, reason: str = "requested") -> None:
        self.calls.append(("estop", reason))


class _Recorder(LoopSink):
    def __init__(self) -> None:
        self.log: list[tuple[str, int]] = []

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self.log.append(("begin", episode))

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        self.log.append(("end", episode))

    def transition(self, tr: Transition) -> None:
        self.log.append(("step", tr.episode))


def test_recording_gate_keeps_whole_episodes_and_commands_reach_the_loop() -> None:
    rec = _Recorder()
    gate = RecordingGate(rec)
    state = UIState(UISink(gate))
    sink = TeeSink(state.sink, gate)  # what the loop gets
    loop = _FakeLoop()
    state.request(EpisodeCommand.SUCCESS)
    state.apply(loop)
    assert loop.calls == [] and state.pending == 1  # no episode yet: the verdict waits
    state._commands.clear()
    sink.episode_begin(0.0, 0, "t")
    sink.transition(_transition(0, 0))
    state.request(EpisodeCommand.START)
    state.request(EpisodeCommand.SUCCESS)
    state.apply(loop)
    assert loop.calls == [Outcome.ABORTED] and state.pending == 1  # one mark per episode
    sink.transition(_transition(0, 0))
    sink.episode_end(0.1, 0, Outcome.ABORTED, 2)
    state.apply(loop)
    assert state.pending == 1  # between episodes: still waiting
    sink.episode_begin(0.2, 1, "t")  # the gate opens here
    state.apply(loop)
    assert loop.calls == [Outcome.ABORTED, Outcome.SUCCESS]
    sink.transition(_transition(1, 1))
    state.request(EpisodeCommand.ESTOP)
    state.request(EpisodeCommand.STOP)
    state.apply(loop)
    assert loop.calls[2:] == [("estop", "ui: e-stop button")] and state.pending == 1
    assert state.snapshot().recording
    sink.episode_end(0.3, 1, Outcome.SUCCESS, 1)
    sink.episode_begin(0.35, 2, "t")
    state.apply(loop)
    assert loop.calls[3:] == [Outcome.ABORTED]
    sink.transition(_transition(0, 2))
    sink.episode_end(0.4, 2, Outcome.ABORTED, 1)  # ... and closes after this
    sink.episode_begin(0.45, 3, "t")
    sink.transition(_transition(0, 3))
    assert rec.log == [("begin", 1), ("step", 1), ("end", 1), ("begin", 2), ("step", 2), ("end", 2)]
    assert not state.snapshot().recording


def _wait_for(cond, timeout_s: float = 30.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def test_ui_recording_never_started_keeps_no_session_file(tmp_path: Path) -> None:
    """--ui --record DIR stopped without Start episode: no metadata-only file (which `sessions verify` refuses)."""
    from teleop.ui.mirror import MirrorConfig
    from teleop.ui.run import BackgroundUI, UIRunConfig
    from tools.teleop_run import TeleopRunConfig

    run_config = TeleopRunConfig(duration_s=None, record=str(tmp_path / "rec"), horizon=100_000)
    ui = BackgroundUI(run_config, UIRunConfig(mirror=MirrorConfig(port=0)))
    with ui as s:
        assert s.recorder is not None and s.recorder.path.is_file()  # opened before the loop starts
        assert _wait_for(lambda: s.loop.stats.period_err.n > 60)
    report = ui.report
    assert report is not None and report.recording is None
    assert list((tmp_path / "rec").glob("*.mcap")) == []
    assert "recorded nothing: no episode was started" in report.format()


def test_ui_refused_start_keeps_no_session_file(tmp_path: Path) -> None:
    from teleop.ui.mirror import MirrorConfig
    from teleop.ui.run import UIRunConfig, run_with_ui
    from tools.teleop_run import TeleopRunConfig

    run_config = TeleopRunConfig(duration_s=1.0, record=str(tmp_path / "rec"))
    with pytest.raises(ConfigError, match="cannot serve the UI"):  # (TEST-NET-3: no machine's address)
        run_with_ui(run_config, UIRunConfig(mirror=MirrorConfig(host="203.0.113.7", port=0)))
    assert list((tmp_path / "rec").glob("*.mcap")) == []


def test_recording_gate_counts_the_episodes_it_forwards() -> None:
    gate = RecordingGate(_Recorder())
    gate.episode_begin(0.0, 0, "t")
    gate.episode_end(0.1, 0, Outcome.ABORTED, 1)
    assert gate.episodes == 0
    gate.open_next()
    gate.episode_begin(0.2, 1, "t")
    gate.close_after()
    gate.episode_end(0.3, 1, Outcome.SUCCESS, 1)
    gate.episode_begin(0.4, 2, "t")
    assert gate.episodes == 1


def test_a_verdict_ends_the_episode_it_was_given_for_only() -> None:
    """A double click on Mark success (or Start): the second click, applied once the next episode runs, is stale."""
    gate = RecordingGate(_Recorder())
    state = UIState(UISink(gate))
    sink = TeeSink(state.sink, gate)
    loop = _FakeLoop()
    sink.episode_begin(0.0, 0, "t")
    state.request(EpisodeCommand.START, 0)
    state.apply(loop)
    state.request(EpisodeCommand.START, 0)
    sink.episode_end(0.1, 0, Outcome.ABORTED, 1)
    sink.episode_begin(0.2, 1, "t")
    state.apply(loop)
    assert loop.calls == [Outcome.ABORTED] and state.snapshot().recording
    state.request(EpisodeCommand.SUCCESS, 1)
    state.request(EpisodeCommand.SUCCESS, 1)
    state.apply(loop)
    state.request(EpisodeCommand.FAILURE, 1)
    sink.episode_end(0.3, 1, Outcome.SUCCESS, 1)
    sink.episode_begin(0.4, 2, "t")
    state.apply(loop)
    assert loop.calls == [Outcome.ABORTED, Outcome.SUCCESS] and state.pending == 0
    assert state.stale_commands == 3 and state.snapshot().recording
    state.request(EpisodeCommand.SUCCESS)  # meant for no episode: the running one
    state.apply(loop)
    assert loop.calls[-1] is Outcome.SUCCESS and len(loop.calls) == 3


def test_mirror_buttons_mean_the_episode_on_screen() -> None:
    import viser

    from teleop.sim.scene import build_scene
    from teleop.ui.mirror import MirrorApp

    state = UIState()
    app = MirrorApp(state, build_scene())
    loop = _FakeLoop()
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        app._build_gui(server)
        state.sink.episode_begin(0.0, 0, "t")
        app.update(status=True)
        assert app.shown_episode == 0
        click = app._requester(EpisodeCommand.SUCCESS)
        click(None)
        state.apply(loop)
        state.sink.episode_end(0.1, 0, Outcome.SUCCESS, 1)
        state.sink.episode_begin(0.2, 1, "t")
        click(None)  # the second click of a double click: the screen still shows episode 0
        state.apply(loop)
        assert loop.calls == [Outcome.SUCCESS] and state.stale_commands == 1
        app.update(status=True)
        assert "ignored 1" in app.status_markdown(state.snapshot())
        click(None)  # episode 1 on screen now
        state.apply(loop)
        assert loop.calls == [Outcome.SUCCESS, Outcome.SUCCESS]
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def test_the_estop_is_not_held_behind_a_waiting_command() -> None:
    state = UIState()
    loop = _FakeLoop()
    state.request(EpisodeCommand.START)  # clicked before the first episode: waits for it
    state.request(EpisodeCommand.ESTOP)
    state.apply(loop)
    assert loop.calls == [("estop", "ui: e-stop button")] and state.pending == 1


def test_timing_figures_come_from_the_loops_own_series() -> None:
    state = UIState()
    assert state.timing() is None
    stats = TimingStats(1 / 120)
    for k in range(1000):
        stats.period_err.append(0.0001 if k % 100 else 0.004)
        stats.work.append(0.001)
    stats.overruns = 2
    state.attach_timing(stats)
    tm = state.timing(window=240)
    assert tm is not None and tm.ticks == 1000 and tm.window == 240 and tm.overruns == 2
    assert tm.period_error_ms_max == pytest.approx(4.0) and tm.period_error_ms_p50 == pytest.approx(0.1)


# -- scene ------------------------------------------------------------------------------------------
def test_decimate_and_capsule_mesh() -> None:
    from teleop.ui.scene import box_edges, capsule_mesh, decimate

    v, f = capsule_mesh(0.02, 0.05, n_lon=64, n_lat=48)

    # Outward faces: positive signed volume, close to the capsule's.
    def volume(v: np.ndarray, f: np.ndarray) -> float:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    exact = math.pi * 0.02**2 * 0.1 + 4 / 3 * math.pi * 0.02**3
    assert volume(v, f) == pytest.approx(exact, rel=0.02)
    dv, df = decimate(v, f, 400)
    assert 4 <= len(df) <= 400 and df.max() < len(dv)
    assert np.all(dv.min(axis=0) >= v.min(axis=0) - 1e-12) and np.all(dv.max(axis=0) <= v.max(axis=0) + 1e-12)
    assert volume(dv, df) == pytest.approx(exact, rel=0.25)
    edges = box_edges(WorkspaceBox((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)))
    assert edges.shape == (12, 2, 3)
    assert sorted(np.round(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1), 6)) == [1.0] * 4 + [2.0] * 4 + [3.0] * 4


def test_mirror_scene_follows_the_state() -> None:
    import mujoco
    import viser

    from teleop.sim.rig import ARM_HOME
    from teleop.sim.scene import build_scene
    from teleop.ui.scene import MirrorScene, visual_geoms

    scene = build_scene()
    geoms = visual_geoms(scene.model)
    assert {g.kind for g in geoms} >= {"box", "capsule", "cylinder"}
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        ms = MirrorScene(server, scene, WorkspaceBox((0.3, -0.1, 0.2), (0.6, 0.2, 0.5)))
        q_arm = np.asarray(ARM_HOME) + 0.1
        q_cmd = np.full(16, 0.4)
        T = _pose((0.45, 0.0, 0.3))
        ms.update(q_arm, np.zeros(16), q_cmd, T)
        d = mujoco.MjData(scene.model)
        d.qpos[ms._arm_qadr] = q_arm
        mujoco.mj_kinematics(scene.model, d)
        for b, h in zip(ms.bodies, ms._body_handles, strict=True):
            np.testing.assert_allclose(h.position, d.xpos[b], atol=1e-9)
        d.qpos[ms._hand_qadr] = q_cmd
        mujoco.mj_kinematics(scene.model, d)
        for b, h in zip(ms.ghost_bodies, ms._ghost_handles, strict=True):
            np.testing.assert_allclose(h.position, d.xpos[b], atol=1e-9)
        np.testing.assert_allclose(ms.target.position, T[:3, 3])
        sent = ms.nodes_sent
        ms.update(q_arm, np.zeros(16), q_cmd, T)  # nothing moved: nothing re-sent
        assert ms.nodes_sent == sent
        assert len(ms.ghost_bodies) == 16
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def test_menagerie_meshes_are_decimated() -> None:
    root = os.environ.get("MENAGERIE_ROOT") or str(Path(__file__).resolve().parents[2] / "shared" / "menagerie")
    if not Path(root, "franka_fr3").is_dir():
        pytest.skip(f"no Menagerie models at {root}")
    os.environ.setdefault("MENAGERIE_ROOT", root)
    from teleop.sim.scene import build_scene
    from teleop.ui.scene import visual_geoms

    model = build_scene(meshes="menagerie").model
    t0 = time.perf_counter()
    geoms = visual_geoms(model, max_faces_per_mesh=1500)
    assert time.perf_counter() - t0 < 10.0
    faces = sum(len(g.faces) for g in geoms if g.faces is not None)
    assert model.nmeshface > 300_000 and faces < 80_000


# -- end to end in a headless browser ------------------------------------------------------------------
def _variance(png: bytes) -> float:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    return float(img.var())


def _screenshot(page) -> bytes:
    """A PNG of the page. CDP's capture directly: Playwright's own screenshot waits for fonts and a
    stable frame, which takes seconds with software WebGL on a loaded machine."""
    import base64

    try:
        cdp = page.context.new_cdp_session(page)
        return base64.b64decode(cdp.send("Page.captureScreenshot", {"format": "png"})["data"])
    except Exception:
        return bytes(page.screenshot(timeout=30_000))


def test_browser_end_to_end(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
        pytest.skip(f"no Chromium at {CHROMIUM}")
    pytest.importorskip("PIL", reason="Pillow decodes the screenshot")
    from teleop.ui.mirror import MirrorConfig
    from teleop.ui.run import BackgroundUI, UIRunConfig
    from tools.bench_ui import timing_window
    from tools.teleop_run import TeleopRunConfig

    # An episode horizon longer than the test: on a loaded machine a click can take seconds to reach the
    # server, and an episode timing out in between would add an episode to the recording.
    run_config = TeleopRunConfig(duration_s=None, record=str(tmp_path), horizon=100_000)
    ui = BackgroundUI(run_config, UIRunConfig(mirror=MirrorConfig(port=0)))
    running = contextlib.ExitStack()  # (closed in the finally below, around the whole browser session)
    s = running.enter_context(ui)
    loop, app, state = s.loop, s.app, s.state
    figures: dict[str, object] = {"url": app.url}
    stages: dict[str, float] = {}
    t_start = time.monotonic()

    def stage(name: str) -> None:
        stages[name] = round(time.monotonic() - t_start, 2)

    def wait_for(cond, timeout: float = 3.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if cond():
                return True
            time.sleep(0.02)
        return bool(cond())

    try:
        # The loop alone (UI server up, no browser) for comparison.
        assert wait_for(lambda: loop.stats.period_err.n > 0, 10)
        time.sleep(0.5)
        n0, o0 = loop.stats.period_err.n, loop.stats.overruns
        time.sleep(2.0)
        figures["no_browser"] = timing_window(loop.stats, n0, o0)

        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            stage("browser_launch")
            page = browser.new_page(viewport={"width": 720, "height": 480})
            t0 = time.monotonic()
            page.goto(app.url)
            page.locator("canvas >> visible=true").first.wait_for(timeout=20_000)
            pedal = page.get_by_role("button", name="Pedal: take over")
            pedal.wait_for(timeout=60_000)
            figures["page_load_s"] = time.monotonic() - t0
            assert wait_for(lambda: app.clients == 1, 5)
            page.wait_for_timeout(500)  # a few scene updates
            t_shot = time.monotonic()
            png = _screenshot(page)
            figures["screenshot_s"] = time.monotonic() - t_shot
            (tmp_path / "mirror.png").write_bytes(png)
            figures["screenshot_variance"] = _variance(png)
            assert figures["screenshot_variance"] > 50.0, "blank page"  # type: ignore[operator]

            # A second tab, at the same time.
            stage("screenshot")
            page2 = browser.new_page(viewport={"width": 480, "height": 360})
            page2.goto(app.url)
            # Its panel arrives over its own websocket once the server has sent it the scene, which takes
            # seconds on a loaded machine (viser counts the client only after that): wait on both.
            page2.locator("canvas >> visible=true").first.wait_for(timeout=30_000)
            preset2 = page2.get_by_role("button", name="closed", exact=True)
            preset2.wait_for(timeout=60_000)
            assert wait_for(lambda: app.clients == 2, 30), f"second tab not counted ({app.clients} clients)"

            stage("second_tab")
            # The pedal button takes over and releases.
            n1, o1 = loop.stats.period_err.n, loop.stats.overruns
            pedal.dispatch_event("click")  # straight to the button: a pointer click can miss a re-rendering panel
            assert wait_for(lambda: loop.mux.mode is Mode.HUMAN, 10), "pedal click did not take over"
            assert loop.mux.takeovers == 1
            # The gizmo (set as a drag would) moves the arm target toward it.
            p_before = loop.mux.arm_target[:3, 3].copy()
            goal = loop.mux.arm_target.copy()
            goal[:3, 3] += (0.03, 0.0, 0.0)
            state.set_gizmo_target(goal)
            assert wait_for(lambda: loop.mux.arm_target[0, 3] - p_before[0] > 0.015, 10), "gizmo did not drive"
            # A grasp preset reaches the glove stand-in (from the second tab).
            preset2.dispatch_event("click")  # straight to the button: a pointer click can miss a re-rendering panel
            assert s.glove is not None
            glove = s.glove
            assert wait_for(lambda: np.allclose(glove.target(), posture("closed")), 10)
            stage("pedal_gizmo_preset")
            release = page.get_by_role("button", name="Pedal: release")
            release.dispatch_event("click")  # straight to the button: a pointer click can miss a re-rendering panel
            assert wait_for(lambda: loop.mux.mode is Mode.AUTONOMOUS, 10), "second click did not release"
            # Record one episode and mark it a success (liveness bounds of 30 s: seen to need more than 10 on a
            # loaded machine).
            page.get_by_role("button", name="Start episode").dispatch_event(
                "click"
            )  # straight to the button: a pointer click can miss a re-rendering panel
            assert wait_for(lambda: state.snapshot().recording, 30)
            assert wait_for(lambda: app.shown_episode == state.snapshot().episode, 30)  # a verdict means the shown one
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Mark success").dispatch_event(
                "click"
            )  # straight to the button: a pointer click can miss a re-rendering panel
            assert wait_for(lambda: Outcome.SUCCESS in loop.outcomes, 30)
            page.get_by_role("button", name="Stop episode").dispatch_event(
                "click"
            )  # straight to the button: a pointer click can miss a re-rendering panel
            assert wait_for(lambda: not state.snapshot().recording, 30)
            stage("record")
            status = page.get_by_text("Mode:").first.inner_text()
            figures["status_seen"] = status
            page.wait_for_timeout(1500)  # both tabs open, idle operator: the timing window
            figures["two_tabs"] = timing_window(loop.stats, n1, o1)
            browser.close()
            stage("closed")
    finally:
        running.close()
    report = ui.report
    assert report is not None
    figures["session"] = {k: report.timing[k] for k in ("ticks", "period_error_ms_p99", "overruns")}  # type: ignore[attr-defined]
    figures["stages_s"] = stages
    figures["mirror_frames"] = app.frames
    figures["mirror_update_errors"] = app.update_errors
    out = os.environ.get("WHIRL_UI_TIMING_JSON")
    if out:
        Path(out).write_text(json.dumps(figures, indent=2, default=str) + "\n")
    assert app.update_errors == 0, app.last_error
    assert app.frames > 30
    # The recording holds the one recorded episode, a success, and nothing of the unrecorded ones.
    from teleop.record.reader import read_session

    sess = read_session(report.recording)  # type: ignore[attr-defined]
    outcomes = [e.outcome for e in sess.episodes]
    assert outcomes == ["success"] or outcomes == ["success", "aborted"], outcomes
    assert sess.metadata["devices"] and json.loads(sess.metadata["devices"])["pedal"] == "ui"


def test_bench_ui_measures_the_loop_with_tabs_open() -> None:
    """`whirl bench ui` runs (its figures are a benchmark, not asserted here)."""
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM}")
    from tools.bench_ui import run

    r = run(seconds=1.0, tabs=1, pinned=False)
    # The loop ran and was measured with the tab open; how many of its 120 ticks it kept is the benchmark's
    # figure (61 here once, an unpinned loop beside software WebGL on a loaded CI machine), not asserted.
    w = r["loop_with_tabs"]
    assert w["ticks"] >= 1 and w["overruns"] >= 0
    assert all(math.isfinite(w[k]) for k in ("period_error_ms_p50", "period_error_ms_p99", "period_error_ms_max"))
    assert r["tabs"] == 1 and r["page_load_s"] > 0
