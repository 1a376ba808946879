"""The calibration wizard: capture logic (pure), scene geometry, the app driven through its state, the
CLI, and an end-to-end headless-browser run of the whole wizard with two tabs open."""

from __future__ import annotations

import importlib.util
import io
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from calibration.calibration import Calibration
from calibration.fit import fit_calibration
from calibration.reference import CALIBRATION_POSTURES
from calibration.ui.capture import CaptureConfig, CaptureWindow, check_stillness, judge_trajectory
from retarget.errors import ConfigError, InvalidInputError
from retarget.glove import GloveSample, GloveTrajectory
from retarget.synthetic_glove import HumanHand, SyntheticGlove, posture

HAVE_VISER = importlib.util.find_spec("viser") is not None
CHROMIUM = Path("/usr/bin/chromium")
HAVE_PLAYWRIGHT = importlib.util.find_spec("playwright") is not None
needs_viser = pytest.mark.skipif(not HAVE_VISER, reason="viser is not installed (pip install 'viser>=1.1')")

# ------------------------------------------------------------------------------------------- capture logic


def _feed(window: CaptureWindow, traj: GloveTrajectory) -> None:
    for s in traj.samples():
        window.add(s)
    window.tick(float(traj.t[-1]) + 1.0)


def test_still_window_accepted_and_fits() -> None:
    glove = SyntheticGlove(seed=3)
    results = {p: judge_trajectory(p, glove.hold(p, 1.5)) for p in CALIBRATION_POSTURES}
    for r in results.values():
        assert r.accepted, r.reason
        assert r.reason == ""
        assert r.stillness.joint_range_deg < 5.0 and r.stillness.tip_motion_mm < 8.0
    captures = {p: r.trajectory for p, r in results.items() if r.trajectory is not None}
    cal, report = fit_calibration(captures, operator="t")
    assert cal.palm.scale > 0 and report.palm_rms_mm < 50


def test_moving_window_rejected_with_reason() -> None:
    moving = SyntheticGlove().script([("closed", 1.2, 0.0)])
    r = judge_trajectory("half", moving)
    assert not r.accepted
    assert "moved too much" in r.reason and "deg" in r.reason and "limit" in r.reason
    assert r.stillness.joint_range_deg > 30


def test_one_outlier_frame_does_not_reject() -> None:
    traj = SyntheticGlove(seed=1).hold("half", 1.5)
    ergo, tips = np.array(traj.ergonomics), np.array(traj.tips)
    ergo[90, 6] += 60.0  # one glitched frame: 60 deg on index PIP, 5 cm on every tip
    tips[90] += 0.05
    glitched = GloveTrajectory(traj.t, ergo.copy(), tips.copy())
    r = judge_trajectory("half", glitched)
    assert r.accepted, r.reason
    # ... but a sustained shift of a fifth of the window is motion.
    ergo[60:96, 6] += 30.0
    assert not judge_trajectory("half", GloveTrajectory(traj.t, ergo, tips)).accepted


def test_fingertip_motion_alone_rejects() -> None:
    traj = SyntheticGlove().hold("open", 1.5)
    tips = np.array(traj.tips)
    tips[:, 1, 0] += np.linspace(0.0, 0.03, len(traj))  # the index tip slides 30 mm, the angles do not
    r = judge_trajectory("open", GloveTrajectory(traj.t, traj.ergonomics, tips))
    assert not r.accepted and "index tip" in r.reason and "mm" in r.reason


def test_capture_window_settles_records_and_judges() -> None:
    cfg = CaptureConfig(settle_s=0.5, window_s=1.0)
    w = CaptureWindow(cfg)
    traj = SyntheticGlove().hold("closed", 2.0, t0=100.0)
    w.start("closed", 100.0)
    assert w.phase == "settling"
    _feed(w, traj)
    assert w.phase == "done" and w.result is not None and w.result.accepted
    out = w.result.trajectory
    assert out is not None
    assert out.t[0] >= 100.5 and out.t[-1] <= 101.5  # only the window, after the settle time
    assert 110 <= len(out) <= 121
    assert w.progress(200.0) == 1.0


def test_capture_window_dead_glove_and_gaps() -> None:
    w = CaptureWindow(CaptureConfig(settle_s=0.1, window_s=0.5))
    w.start("open", 0.0)
    assert w.tick(0.3) == "recording"
    assert w.tick(1.0) == "done"
    assert w.result is not None and not w.result.accepted and w.result.trajectory is None
    assert "no glove samples" in w.result.reason
    # a stream with a 0.4 s hole
    t = np.r_[np.arange(0, 0.5, 1 / 120), np.arange(0.9, 1.5, 1 / 120)]
    g = np.repeat(posture("open")[None], len(t), axis=0)
    r = check_stillness(t, g, HumanHand().fingertips(g))
    assert not r.accepted and "paused" in r.reason


def test_capture_window_ignores_repeats_and_validates() -> None:
    w = CaptureWindow(CaptureConfig(settle_s=0.0, window_s=0.2, min_samples=3))
    w.start("open", 0.0)
    s = GloveSample(0.05, posture("open"), HumanHand().fingertips(posture("open")))
    w.add(s)
    w.add(s)  # the same sample twice (a poll without news)
    assert len(w._t) == 1
    with pytest.raises(InvalidInputError):
        w.start("fist", 0.0)
    for bad in ({"window_s": 0}, {"max_joint_range_deg": -1}, {"trim_fraction": 0.5}, {"min_samples": 2}):
        with pytest.raises(ConfigError):
            CaptureConfig(**bad)
    with pytest.raises(InvalidInputError):
        check_stillness(np.zeros(3), np.zeros((3, 19)), np.zeros((3, 5, 3)))


# ------------------------------------------------------------------------------------------- geometry


@needs_viser
def test_glove_skeleton_matches_the_hand_model_and_curls() -> None:
    from calibration.ui.app import curl_ergonomics, glove_joint_points, glove_skeleton

    hand = HumanHand().scaled(0.9)
    for p in ("open", "half", "closed", "pinch"):
        g = posture(p, hand)
        np.testing.assert_allclose(glove_joint_points(hand, g)[:, -1], hand.fingertips(g), atol=1e-12)
    segs, pts = glove_skeleton(hand, posture("half", hand))
    assert segs.shape == (21, 2, 3) and pts.shape == (21, 3)
    for c, p in ((0.0, "open"), (0.5, "half"), (1.0, "closed")):
        np.testing.assert_allclose(curl_ergonomics([c] * 5), posture(p), atol=1e-12)
    mixed = curl_ergonomics([0.0, 1.0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(mixed[4:8], posture("closed")[4:8])
    np.testing.assert_allclose(mixed[8:12], (posture("open")[8:12] + posture("half")[8:12]) / 2)


@needs_viser
def test_segment_instances_point_cylinders_along_segments(hand) -> None:
    from calibration.reference import REFERENCE_Q
    from calibration.ui.app import leap_skeleton, segment_instances

    segs, pts = leap_skeleton(hand, np.asarray(REFERENCE_Q["half"]))
    assert segs.shape == (16, 2, 3) and pts.shape == (20, 3)
    np.testing.assert_allclose(pts.reshape(4, 5, 3)[:, -1], hand.fingertips(np.asarray(REFERENCE_Q["half"])))
    segs = np.concatenate([segs, [[[0, 0, 0], [0, 0, -0.02]]]])  # the antiparallel case
    pos, wxyz, scale = segment_instances(segs, 0.01)
    for (_a, b), p, q, s in zip(segs, pos, wxyz, scale, strict=True):
        w, x, y, z = q
        R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        np.testing.assert_allclose(p + R @ [0, 0, s[2] / 2], b, atol=1e-9)
        np.testing.assert_allclose(s[:2], 0.01)


@needs_viser
def test_app_config_validation(tmp_path: Path) -> None:
    from calibration.ui.app import CalibrationAppConfig

    assert CalibrationAppConfig(output_dir=Path("~/x")).output_dir == Path.home() / "x"
    for bad in (
        {"glove": "wired"},
        {"port": 70000},
        {"port": True},
        {"method": "magic"},
        {"operator": "a/b"},
        {"scene_rate_hz": 200.0},
        {"glove_address": "localhost:8000"},
    ):
        with pytest.raises(ConfigError):
            CalibrationAppConfig(**bad)


# ------------------------------------------------------------------------------------------- app, no browser


def _wait(pred, timeout_s: float = 10.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


# Short captures; lenient coverage limits because a loaded CI machine (or a software-WebGL browser
# sharing two cores) can starve the in-process stand-in of CPU for a few hundred ms.
FAST = CaptureConfig(settle_s=0.4, window_s=0.8, min_samples=10, max_gap_s=0.6)


@needs_viser
def test_app_wizard_through_state(tmp_path: Path) -> None:
    """The whole wizard without a browser: requests go through the state object, as the GUI does."""
    from calibration.ui.app import CalibrationApp, CalibrationAppConfig

    with CalibrationApp(CalibrationAppConfig(port=0, output_dir=tmp_path, capture=FAST)) as app:
        # start() compiled the retargeter, so the worker ticks at once even on a fresh clone (no numba cache)
        assert app.wait_until_ticking(), f"no tick within 10 s; worker error: {app.worker_error}"
        st = app.state
        st.request("fit")  # too early: says what is missing, does not raise
        _wait(lambda: "capture open" in st.snapshot().message, what="fit refusal")
        for p in CALIBRATION_POSTURES:
            st.set_preset(p)
            time.sleep(0.1)
            # a capture can be refused on a starved machine (the stream paused longer than max_gap_s): the wizard
            # says why and the operator captures again, as here (at most three tries)
            for _ in range(3):
                before = st.snapshot().last_capture
                st.request("capture", p)
                _wait(lambda before=before: st.snapshot().last_capture is not before, what=f"{p} capture")
                if p in st.snapshot().accepted:
                    break
            assert p in st.snapshot().accepted, st.snapshot().message
        st.request("fit")
        _wait(lambda: st.snapshot().fitted is not None, what="fit")
        st.request("save", ("bad/name", False))
        _wait(lambda: "name must be" in st.snapshot().message, what="name refusal")
        st.request("save", ("bob", False))
        _wait(lambda: st.snapshot().saved == ("bob",), what="save")
        st.request("save", ("bob", False))
        _wait(lambda: "exists" in st.snapshot().message, what="overwrite refusal")
        st.request("live", "fitted")
        _wait(lambda: st.snapshot().live_name.startswith("bob"), what="live test")
        st.request("load", "nobody")
        _wait(lambda: "no saved calibration" in st.snapshot().message, what="load refusal")
        assert app.worker_error is None
        assert st.snapshot().scene_pushes > 10
    assert Calibration.load(tmp_path / "bob.json").operator == "bob"


@needs_viser
def test_app_save_into_an_unwritable_folder_says_why(tmp_path: Path) -> None:
    """An output folder through a file: the save is refused with the reason, the worker carries on."""
    from calibration.ui.app import CalibrationApp, CalibrationAppConfig

    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    with CalibrationApp(CalibrationAppConfig(port=0, output_dir=blocker / "cals")) as app:
        assert app.wait_until_ticking()
        st = app.state
        st.update(fitted=Calibration.nominal(), message="")
        st.request("save", ("bob", False))
        _wait(lambda: st.snapshot().message != "", what="the save's outcome")
        message = st.snapshot().message
        assert message.startswith("save failed: ") and "is a file, not a folder" in message, message
        st.request("live", "nominal")
        _wait(lambda: st.snapshot().message.startswith("live:"), what="the next request")
        assert app.worker_error is None


@needs_viser
def test_app_compiles_the_retargeter_before_its_worker_starts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """On a fresh install the first retarget call JIT-compiles for seconds: start() pays it, not the first tick."""
    import threading

    from calibration.ui.app import CalibrationApp, CalibrationAppConfig
    from retarget.base import Retargeter

    calls: list[bool] = []  # per warm_up call: was the worker thread already running?
    real = Retargeter.warm_up

    def spy(self: Retargeter) -> None:
        calls.append(any(t.name == "whirl-calibrate" for t in threading.enumerate()))
        real(self)

    monkeypatch.setattr(Retargeter, "warm_up", spy)
    with CalibrationApp(CalibrationAppConfig(port=0, output_dir=tmp_path)) as app:
        assert calls == [False]
        assert app.wait_until_ticking()


@needs_viser
def test_app_reads_a_real_glove_endpoint(tmp_path: Path) -> None:
    """`glove="real"` is the ManusZmqGlove driver at an address (here a publisher standing in for the bridge)."""
    from calibration.ui.app import CalibrationApp, CalibrationAppConfig
    from teleop.glove.live_standin import GlovePostureState, LiveGlovePublisher

    with LiveGlovePublisher(GlovePostureState("half")) as pub:
        cfg = CalibrationAppConfig(glove="real", glove_address=pub.endpoint, port=0, output_dir=tmp_path)
        with CalibrationApp(cfg) as app:
            _wait(lambda: app.state.snapshot().samples > 20, what="glove samples")
            assert "curl_0" not in app._gui  # no stand-in controls with a real glove
            assert app.worker_error is None


@needs_viser
def test_cli_headless_duration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from calibration.ui.cli import main

    nominal = tmp_path / "nominal.json"
    Calibration.nominal().save(nominal)
    t0 = time.monotonic()
    assert main(["--port", "0", "--duration", "1.0", "--output-dir", str(tmp_path), "--load", str(nominal)]) == 0
    assert time.monotonic() - t0 < 10
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and re.search(r"http://127\.0\.0\.1:\d+", out[0]), out


# ------------------------------------------------------------------------------------------- browser e2e

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.mark.skipif(not HAVE_VISER, reason="viser is not installed")
@pytest.mark.skipif(not HAVE_PLAYWRIGHT, reason="the playwright python package is not installed")
@pytest.mark.skipif(
    not (CHROMIUM.is_file() or shutil.which("chromium")), reason="no system Chromium at /usr/bin/chromium"
)
def test_browser_walks_the_wizard_with_two_tabs(tmp_path: Path) -> None:
    Image = pytest.importorskip("PIL.Image", reason="pillow is needed to check the screenshot")
    from playwright.sync_api import expect, sync_playwright

    from calibration.ui.app import CalibrationApp, CalibrationAppConfig

    t_test = time.monotonic()
    app = CalibrationApp(CalibrationAppConfig(port=0, output_dir=tmp_path, capture=FAST)).start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            ctx = browser.new_context(viewport={"width": 1100, "height": 700})
            ctx.set_default_timeout(15_000)
            page = ctx.new_page()
            t0 = time.monotonic()
            page.goto(app.url)
            page.locator("canvas >> visible=true").first.wait_for()
            button = page.get_by_role("button", name="Capture open", exact=True)
            button.wait_for()
            load_s = time.monotonic() - t0
            print(f"page load (navigation to GUI ready): {load_s:.2f} s")  # a figure of `whirl bench ui`

            # the 3D view renders: not blank, and the dark LEAP model is drawn
            end = time.monotonic() + 15.0
            while True:
                shot = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(np.float64)
                view = shot[150:, :680]  # left of the GUI panel, below the notification
                dark = int((view.max(axis=2) < 110).sum())
                if (view.var() > 100 and dark > 2000) or time.monotonic() > end:
                    break
                time.sleep(0.2)
            render_s = time.monotonic() - t0
            print(f"first rendered frame with both hands: {render_s:.2f} s")
            assert view.var() > 100, f"blank canvas (pixel variance {view.var():.1f})"
            assert dark > 2000, f"the LEAP model is not drawn ({dark} dark pixels)"

            # a second tab at the same time
            tab2 = ctx.new_page()
            tab2.goto(app.url)
            tab2.get_by_role("button", name="Capture open", exact=True).wait_for()

            def click(label: str, on=page) -> None:
                """A button found by its label; the click is dispatched to it directly: playwright's
                actionability waits cost several frames of software WebGL each (seconds on a loaded
                machine) and would blur the capture timing. `Fit calibration` gets a real mouse click."""
                on.get_by_role("button", name=label, exact=True).dispatch_event("click")

            press = click
            # a capture during which the hand moves is rejected, with the reason on the page
            click("Open hand")
            rejected = page.get_by_text(re.compile(r"fully open: rejected: moved too much"))
            for _ in range(3):
                press("Capture open")
                time.sleep(FAST.settle_s + 0.15)
                press("Closed hand")
                time.sleep(0.2)
                press("Open hand")
                try:
                    expect(rejected).to_be_visible(timeout=5_000)
                    break
                except AssertionError:
                    continue
            expect(rejected).to_be_visible()

            for preset, p, title in (
                ("Open hand", "open", "fully open"),
                ("Half-closed hand", "half", "half-closed"),
                ("Closed hand", "closed", "fully closed"),
            ):
                click(preset)
                time.sleep(0.3)
                click(f"Capture {p}")
                expect(page.get_by_text(re.compile(rf"{title}: accepted"))).to_be_visible()
            # the other tab saw it all
            expect(tab2.get_by_text(re.compile(r"fully closed: accepted"))).to_be_visible()

            fit = page.get_by_role("button", name="Fit calibration", exact=True)
            expect(fit).to_be_enabled()
            fit.click()
            expect(page.get_by_text(re.compile(r"palm transform: scale"))).to_be_visible()
            assert "index_flex" in page.content()

            name = page.locator("input[value='operator']").element_handle()
            assert name is not None
            name.fill("e2e_operator")
            name.press("Enter")
            time.sleep(0.3)
            click("Save calibration")
            path = tmp_path / "e2e_operator.json"
            _wait(path.is_file, what="the calibration file")
            cal = Calibration.load(path)
            assert cal.operator == "e2e_operator" and cal.report["palm_rms_mm"] > 0

            # test live from the second tab; the first tab shows it
            click("Test fitted calibration live", on=tab2)
            expect(page.get_by_text(re.compile(r"follows the glove through: e2e_operator"))).to_be_visible()
            assert app.worker_error is None
            browser.close()
    finally:
        app.stop()
    total = time.monotonic() - t_test
    # Only printed: how fast software WebGL walks the wizard is the machine's figure (78.6 s on a loaded CI
    # host, 27.8 s idle); each step above is bounded by its own 15 s wait, and page load is `whirl bench ui`'s.
    print(f"browser e2e: {total:.1f} s")


@pytest.mark.parametrize("saved", [False, True])
def test_quitting_with_a_fit_never_saved_warns(saved: bool, tmp_path: Path, monkeypatch, capsys) -> None:
    import types

    import calibration.ui.app as app_mod
    from calibration.ui.cli import build_parser, run

    class Wizard:  # (the app after a fit, with or without a save)
        url = "http://127.0.0.1:0"

        def __init__(self, config: object) -> None:
            where = tmp_path / "x.json" if saved else None
            snap = types.SimpleNamespace(fitted=Calibration.nominal(), saved_path=where)
            self.state = types.SimpleNamespace(snapshot=lambda: snap)

        def start(self) -> Wizard:
            return self

        def stop(self) -> None:
            pass

    monkeypatch.setattr(app_mod, "CalibrationApp", Wizard)
    assert run(build_parser().parse_args(["--port", "0", "--duration", "0.01", "--output-dir", str(tmp_path)])) == 0
    assert ("the last fitted calibration was not saved" in capsys.readouterr().err) is not saved
