from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.convention import Q_MAX, Q_MIN
from retarget.errors import ConfigError, InvalidInputError
from retarget.glove import GloveSample, GloveTrajectory
from retarget.hybrid import HybridRetargeter
from retarget.rebase import DeltaRebase, RebaseNotEngagedError
from retarget.result import NON_FINITE, OUT_OF_ORDER, STALE
from retarget.synthetic_glove import SyntheticGlove, posture
from tools.bench_retarget import reachable_trajectory


@pytest.fixture(scope="module")
def cal() -> Calibration:
    return Calibration.nominal()


@pytest.fixture(scope="module")
def reachable(cal, hand) -> GloveTrajectory:
    return reachable_trajectory(cal, hand, seed=2, seconds=6.0).glove


def test_round_trip_fk_retarget_fk(cal, hand, reachable) -> None:
    """LEAP FK -> glove targets -> retarget -> LEAP FK gives the same fingertips back."""
    r = HybridRetargeter(cal, hand)
    errs = []
    for s in reachable.samples():
        res = r.retarget(s)
        assert res.ok
        tips = hand.fingertips(res.q)
        target_thumb = cal.palm.apply(s.tips[0])
        target_index = cal.palm.apply(s.tips[1])
        errs.append(np.linalg.norm(tips[3] - target_thumb))
        np.testing.assert_allclose(tips[0], target_index, atol=1e-9)  # affine fingers are exact by construction
        assert (res.q >= Q_MIN).all() and (res.q <= Q_MAX).all()
    errs = np.array(errs[5:])
    assert np.median(errs) < 1.5e-3 and np.percentile(errs, 95) < 5e-3


def test_bad_input_returns_last_good(cal, hand) -> None:
    r = HybridRetargeter(cal, hand)
    traj = SyntheticGlove().demo(0.5)
    good = r.retarget(traj.sample(0))
    bad_ergo = traj.ergonomics[1].copy()
    bad_ergo[3] = np.nan
    res = r.retarget(GloveSample.trusted(float(traj.t[1]), bad_ergo, traj.tips[1]))
    assert not res.ok and res.reason == NON_FINITE
    np.testing.assert_array_equal(res.q, good.q)
    res = r.retarget(GloveSample.trusted(-1.0, traj.ergonomics[1], traj.tips[1]))
    assert res.reason == OUT_OF_ORDER
    res = r.retarget(traj.sample(2), now=float(traj.t[2]) + 0.2)
    assert res.reason == STALE
    res = r.retarget(GloveSample.trusted(float(traj.t[3]), np.zeros(7), traj.tips[3]))
    assert not res.ok and res.reason.startswith("internal_error")
    assert r.dropped == 4
    assert r.retarget(traj.sample(4)).ok  # the stream continues


@pytest.mark.parametrize("where", ["thumb_on_index", "all_zero"])
def test_coincident_thumb_and_index_tips_give_a_finite_command_and_the_stream_recovers(where, cal, hand) -> None:
    """The opposition direction (index tip - thumb tip) is undefined when the two meet: the frame is solved without
    it, finite, and the next frames are as a fresh retargeter's would be near them (no NaN carried forward)."""
    traj = SyntheticGlove(seed=3).demo(0.5)
    tips = traj.tips.copy()
    if where == "thumb_on_index":
        tips[10, 0] = tips[10, 1]
    else:
        tips[10] = 0.0
    r = HybridRetargeter(cal, hand)
    out = [r.retarget(GloveSample.trusted(float(traj.t[i]), traj.ergonomics[i], tips[i])) for i in range(len(traj))]
    assert all(o.ok and np.isfinite(o.q).all() for o in out)
    assert np.isfinite(r.memoryless(GloveSample.trusted(0.0, traj.ergonomics[10], tips[10]))).all()
    ref = HybridRetargeter(cal, hand)
    ref_q = [ref.retarget(s).q for s in traj.samples()]
    np.testing.assert_allclose(out[-1].q, ref_q[-1], atol=2e-3)  # 50 frames on, the thumb is where it would be


def test_a_non_finite_solver_output_is_refused_and_the_warm_start_restarts(cal, hand, monkeypatch) -> None:
    from retarget.result import NON_FINITE_OUTPUT

    r = HybridRetargeter(cal, hand)
    traj = SyntheticGlove(seed=3).demo(0.5)
    good = r.retarget(traj.sample(0))
    solve = r.ik.solve_into

    def nan_solve(*args, **kw):
        solve(*args, **kw)
        r.ik.q[:] = np.nan

    monkeypatch.setattr(r.ik, "solve_into", nan_solve)
    res = r.retarget(traj.sample(1))
    assert not res.ok and res.reason == NON_FINITE_OUTPUT and r.dropped == 1
    np.testing.assert_array_equal(res.q, good.q)
    monkeypatch.setattr(r.ik, "solve_into", solve)
    nxt = r.retarget(traj.sample(2))
    assert nxt.ok and np.isfinite(nxt.q).all()


def test_a_rebase_on_a_sample_without_a_finite_anchor_is_refused_and_the_next_one_engages(cal, hand) -> None:
    from retarget.result import NON_FINITE_OUTPUT

    r = HybridRetargeter(cal, hand)
    rebase = DeltaRebase(r)
    traj = SyntheticGlove(seed=3).demo(0.5)
    q_robot = np.full(16, 0.3)
    bad = traj.ergonomics[5].copy()
    bad[2] = np.nan
    res = rebase.takeover(q_robot, GloveSample.trusted(float(traj.t[5]), bad, traj.tips[5]))
    assert not res.ok and res.reason == NON_FINITE and not rebase.engaged
    np.testing.assert_array_equal(res.q, q_robot)
    r.memoryless = lambda sample: np.full(16, np.nan)  # type: ignore[method-assign]  # (a solver gone wrong)
    res = rebase.takeover(q_robot, traj.sample(6))
    assert not res.ok and res.reason == NON_FINITE_OUTPUT and not rebase.engaged
    del r.memoryless
    assert rebase.takeover(q_robot, traj.sample(7)).ok and rebase.engaged
    assert np.isfinite(rebase.command(traj.sample(8)).q).all()


def test_cli_file_errors_are_named_before_anything_is_written(tmp_path, capsys) -> None:
    """Wrong kinds of input file and output paths that cannot be written: a typed error each (exit 2), and the
    inputs are never overwritten."""
    from tools.cli import main

    g = tmp_path / "g.npz"
    assert main(["glove", "synth", "--seconds", "0.2", "--output", str(g)]) == 0
    before = g.read_bytes()
    np.save(tmp_path / "a.npy", np.zeros((3, 20)))
    (tmp_path / "text.npz").write_text("hello")
    with np.load(g) as z:
        d = dict(z)
    np.savez(tmp_path / "strt.npz", **(d | {"t": np.array(["x"] * len(d["t"]))}))
    (tmp_path / "folder.npz").mkdir()
    cases = {
        ("retarget", "--input", str(tmp_path / "a.npy"), "--output", str(tmp_path / "q.npz")): "a single .npy array",
        ("retarget", "--input", str(tmp_path / "text.npz"), "--output", str(tmp_path / "q.npz")): "no zip header",
        ("retarget", "--input", str(tmp_path / "strt.npz"), "--output", str(tmp_path / "q.npz")): "real numbers",
        ("retarget", "--input", str(tmp_path), "--output", str(tmp_path / "q.npz")): "is a folder",
        ("retarget", "--input", str(g), "--output", str(g)): "is the input",
        ("retarget", "--input", str(g), "--output", str(tmp_path / "q")): "is an .npz file (e.g.",
        ("retarget", "--input", str(g), "--output", str(tmp_path / "folder.npz")): "is a folder: give a file",
        ("retarget", "--input", str(g), "--output", str(g / "q.npz")): "is a file, not a folder",
        ("glove", "synth", "--output", str(tmp_path / "folder.npz")): "is a folder: give a file",
        ("glove", "synth", "--seconds", "nan", "--output", str(tmp_path / "s.npz")): "--seconds must be from 1/120",
        ("calibrate", "fit", "--open", str(g), "--half", str(g), "--closed", str(g), "--output", str(g)): "captures",
        ("bench", "retarget", "--no-peer", "--json", str(tmp_path / "folder.npz")): "is a folder: give a file",
    }
    for argv, words in cases.items():
        assert main(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert words in err, (argv, err)
    with pytest.raises(SystemExit):  # (argparse: exit 2)
        main(["glove", "synth", "--seed", "-1", "--output", str(tmp_path / "s.npz")])
    assert "a seed is an integer >= 0, got -1" in capsys.readouterr().err
    assert g.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "folder.npz", "g.npz", "strt.npz", "text.npz"]


def test_rebase(cal, hand) -> None:
    r = HybridRetargeter(cal, hand)
    rebase = DeltaRebase(r)
    traj = SyntheticGlove(seed=3).demo(2.0)
    with pytest.raises(RebaseNotEngagedError):
        rebase.command(traj.sample(0))
    q_robot = np.clip(np.random.default_rng(0).uniform(Q_MIN, Q_MAX), Q_MIN, Q_MAX)
    first = rebase.takeover(q_robot, traj.sample(10))
    np.testing.assert_array_equal(first.q, q_robot)
    anchor = r.memoryless(traj.sample(10))
    np.testing.assert_array_equal(anchor, r.memoryless(traj.sample(10)))  # deterministic in g_t0
    fresh = HybridRetargeter(cal, hand)
    fresh.seed(anchor)
    fresh.retarget(traj.sample(10))
    for i in range(11, 60):
        cmd = rebase.command(traj.sample(i))
        ref = fresh.retarget(traj.sample(i))
        assert cmd.ok
        np.testing.assert_allclose(cmd.q, np.clip(q_robot + ref.q - anchor, Q_MIN, Q_MAX), atol=1e-12)
        assert (cmd.q >= Q_MIN).all() and (cmd.q <= Q_MAX).all()
    # A pose at a limit stays inside while the glove keeps moving.
    edge = Q_MAX.copy()
    rebase.takeover(edge, traj.sample(60))
    for i in range(61, 200):
        q = rebase.command(traj.sample(i)).q
        assert (q <= Q_MAX).all() and (q >= Q_MIN).all()
    with pytest.raises(InvalidInputError):
        rebase.takeover(np.zeros(15), traj.sample(200))


@pytest.mark.parametrize("method", ["hybrid", "direct", "fullik"])
def test_methods_share_the_interface(method, cal, hand) -> None:
    r = make_retargeter(method, cal, hand)
    traj = SyntheticGlove(seed=4).demo(0.3)
    for s in traj.samples():
        res = r.retarget(s)
        assert res.ok and res.q.shape == (16,)
    with pytest.raises(ConfigError, match="valid"):
        make_retargeter("magic")


def test_cli_end_to_end(tmp_path, capsys) -> None:
    from tools.cli import main

    for p in ("open", "half", "closed"):
        assert main(["glove", "synth", "--motion", p, "--seconds", "1.0", "--output", str(tmp_path / f"{p}.npz")]) == 0
    cal = tmp_path / "cal.json"
    assert (
        main(
            [
                "calibrate",
                "fit",
                "--open",
                str(tmp_path / "open.npz"),
                "--half",
                str(tmp_path / "half.npz"),
                "--closed",
                str(tmp_path / "closed.npz"),
                "--output",
                str(cal),
            ]
        )
        == 0
    )
    assert "palm transform" in capsys.readouterr().out
    Calibration.load(cal)
    assert main(["glove", "synth", "--seconds", "1.0", "--output", str(tmp_path / "g.npz")]) == 0
    assert (
        main(
            [
                "retarget",
                "--input",
                str(tmp_path / "g.npz"),
                "--calibration",
                str(cal),
                "--output",
                str(tmp_path / "q.npz"),
            ]
        )
        == 0
    )
    with np.load(tmp_path / "q.npz") as z:
        assert z["q"].shape == (120, 16) and z["ok"].all()
    out = tmp_path / "bench.json"
    assert (
        main(
            [
                "bench",
                "retarget",
                "--input",
                str(tmp_path / "g.npz"),
                "--methods",
                "hybrid",
                "direct",
                "--no-peer",
                "--json",
                str(out),
                "--save",
                str(tmp_path / "base.json"),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert set(result["methods"]) == {"hybrid", "direct"} and result["frames"] == 120
    assert set(result["methods"]["hybrid"]) == {
        "p50_us",
        "p99_us",
        "thumb_err_mm_median",
        "thumb_err_mm_p95",
        "opposition_err_deg_median",
        "max_step_rad",
    }
    assert (
        main(
            [
                "bench",
                "retarget",
                "--input",
                str(tmp_path / "g.npz"),
                "--methods",
                "direct",
                "--no-peer",
                "--compare",
                str(tmp_path / "base.json"),
            ]
        )
        == 0
    )
    assert "comparison" in capsys.readouterr().out
    (tmp_path / "broken.json").write_text("{")
    assert (
        main(
            [
                "retarget",
                "--input",
                str(tmp_path / "g.npz"),
                "--calibration",
                str(tmp_path / "broken.json"),
                "--output",
                str(tmp_path / "q2.npz"),
            ]
        )
        == 2
    )
    assert "not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["open", "half", "closed", "power", "pinch"])
def test_the_rebase_anchor_does_not_swing_with_tremor(name, cal, hand) -> None:
    """R(g_t0) is the anchor every takeover's thumb command is measured from: half a degree of tremor at the
    press must not move it by radians. (From one cold start, an open hand's out-of-reach thumb target left the
    solve wherever its iterations ran out: 3.2 rad apart over these draws, tips up to 123 mm off.)"""
    r = HybridRetargeter(cal, hand)
    human = SyntheticGlove(seed=0).hand
    base = posture(name, human)
    thumbs, errs = [], []
    for seed in range(12):
        ergo = base + np.random.default_rng(seed).normal(0.0, 0.55, 20)  # [deg] a hand held still
        thumbs.append(r.memoryless(GloveSample(0.0, ergo, human.fingertips(ergo)))[12:16])
        errs.append(r.ik.stats[1])
    assert np.ptp(np.array(thumbs), axis=0).max() < 0.3
    assert max(errs) < 0.012  # [m] the open hand's thumb tip is out of reach by about 9 mm


@pytest.mark.parametrize("name", ["open", "pinch", "closed", "power"])
def test_a_hand_held_still_after_a_press_holds_the_robot_still(name, cal, hand) -> None:
    """After a takeover the command is q_robot(t0) + R(g_t) - R(g_t0); a glove held still (tremor and sensor
    noise only) must leave it where it was. With an open hand or a pinch the thumb's target is out of reach,
    where plain Gauss-Newton steps cycled: 0.50 and 0.22 rad over 1 s before the step guard (now 0.02-0.04).
    ("half" is left out: its thumb is nearly singular, 0.45 cm/rad, and follows sub-mm tip noise by 0.2 rad.)"""
    rebase = DeltaRebase(HybridRetargeter(cal, hand))
    q_robot = np.full(16, 0.3)
    worst = 0.0
    for seed in range(4):
        traj = SyntheticGlove(seed=seed).hold(name, seconds=1.0)
        rebase.takeover(q_robot, traj.sample(0))
        for k in range(1, len(traj.t)):
            worst = max(worst, float(np.abs(rebase.command(traj.sample(k)).q - q_robot).max()))
    assert worst < 0.08


def test_the_thumb_does_not_chatter_on_the_raw_demo(cal, hand) -> None:
    """The synthetic glove's demo motion as recorded (its thumb often out of the LEAP thumb's reach): the thumb's
    largest step between 120 Hz frames. Before the step guard it was 0.93 rad and the thumb travelled 654 rad in
    20 s (89 rad now)."""
    r = HybridRetargeter(cal, hand)
    traj = SyntheticGlove(seed=0).demo(10.0)
    q_thumb = np.array([r.retarget(traj.sample(k)).q[12:16] for k in range(len(traj.t))])
    assert np.abs(np.diff(q_thumb, axis=0)).max() < 0.3


def test_warm_up_runs_the_anchors_fallback_kernel(cal, hand, monkeypatch) -> None:
    """A real-time loop warms the retargeter up before it starts; the anchor's fallback kernel must be among what
    it runs, or numba loads it at the first out-of-reach takeover (measured: a tick 8 ms late, 3 overruns in 30 s)."""
    from retarget import kernels

    calls = []
    real = kernels.thumb_gn_multistart

    def spy(*args):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(kernels, "thumb_gn_multistart", spy)
    r = HybridRetargeter(cal, hand)
    r.warm_up()
    assert calls and r.dropped == 0
    np.testing.assert_array_equal(r.ik.q, np.zeros(4))
