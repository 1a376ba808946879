from __future__ import annotations

import numpy as np
import pytest

from retarget.errors import GloveFileError, InvalidInputError
from retarget.glove import GloveSample, GloveTrajectory
from retarget.synthetic_glove import HumanHand, SyntheticGlove, posture


def test_sample_validates() -> None:
    s = GloveSample(1.0, np.zeros(20), np.zeros((5, 3)))
    assert s.ergonomics.shape == (20,) and not s.ergonomics.flags.writeable
    with pytest.raises(InvalidInputError, match=r"ergonomics must have shape \(20,\)"):
        GloveSample(0.0, np.zeros(19), np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match=r"tips must have shape \(5, 3\)"):
        GloveSample(0.0, np.zeros(20), np.zeros((4, 3)))
    bad = np.zeros(20)
    bad[7] = np.nan
    with pytest.raises(InvalidInputError, match=r"finite.*\[7\]"):
        GloveSample(0.0, bad, np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match="t must be finite"):
        GloveSample(float("inf"), np.zeros(20), np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match="numeric"):
        GloveSample(0.0, ["a"] * 20, np.zeros((5, 3)))  # type: ignore[arg-type]


def test_trajectory_round_trip(tmp_path) -> None:
    traj = SyntheticGlove(seed=1).demo(2.0)
    path = traj.save(tmp_path / "g.npz")
    back = GloveTrajectory.load(path)
    np.testing.assert_array_equal(back.t, traj.t)
    np.testing.assert_array_equal(back.ergonomics, traj.ergonomics)
    np.testing.assert_array_equal(back.tips, traj.tips)
    assert len(back) == 240


def test_trajectory_file_errors(tmp_path) -> None:
    with pytest.raises(GloveFileError, match="not found"):
        GloveTrajectory.load(tmp_path / "none.npz")
    np.savez(tmp_path / "missing.npz", t=np.arange(3.0), ergonomics=np.zeros((3, 20)))
    with pytest.raises(GloveFileError, match=r"missing array\(s\) \['tips'\]"):
        GloveTrajectory.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "shape.npz", t=np.arange(3.0), ergonomics=np.zeros((3, 21)), tips=np.zeros((3, 5, 3)))
    with pytest.raises(GloveFileError, match=r"ergonomics must have shape \(3, 20\)"):
        GloveTrajectory.load(tmp_path / "shape.npz")
    np.savez(
        tmp_path / "order.npz", t=np.array([0.0, 1.0, 1.0]), ergonomics=np.zeros((3, 20)), tips=np.zeros((3, 5, 3))
    )
    with pytest.raises(GloveFileError, match="strictly increasing; frame 2"):
        GloveTrajectory.load(tmp_path / "order.npz")
    tips = np.zeros((3, 5, 3))
    tips[1, 2, 0] = np.inf
    np.savez(tmp_path / "nan.npz", t=np.arange(3.0), ergonomics=np.zeros((3, 20)), tips=tips)
    with pytest.raises(GloveFileError, match="non-finite value at frame 1"):
        GloveTrajectory.load(tmp_path / "nan.npz")
    good = SyntheticGlove().demo(1.0).save(tmp_path / "good.npz")
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(GloveFileError, match="not a readable"):
        GloveTrajectory.load(tmp_path / "trunc.npz")
    with pytest.raises(InvalidInputError, match=".npz"):
        SyntheticGlove().demo(1.0).save(tmp_path / "x.csv")


def test_synthetic_glove_is_reproducible_and_consistent() -> None:
    a = SyntheticGlove(seed=5).demo(3.0)
    b = SyntheticGlove(seed=5).demo(3.0)
    c = SyntheticGlove(seed=6).demo(3.0)
    np.testing.assert_array_equal(a.tips, b.tips)
    assert not np.array_equal(a.ergonomics, c.ergonomics)
    np.testing.assert_allclose(np.diff(a.t), 1 / 120)
    # Fingertips follow from the ergonomics through the hand model (up to 0.2 mm sensor noise).
    model_tips = HumanHand().fingertips(a.ergonomics)
    assert np.abs(a.tips - model_tips).max() < 0.0015
    assert len(SyntheticGlove().demo()) >= 2000


def test_postures_are_plausible() -> None:
    hand = HumanHand()
    tips_open = hand.fingertips(posture("open"))
    tips_closed = hand.fingertips(posture("closed"))
    # Closing pulls the fingertips toward the wrist and to the palm side.
    assert (tips_closed[1:, 0] < tips_open[1:, 0] - 0.05).all()
    assert (tips_closed[1:, 2] < -0.01).all()
    pinch = hand.fingertips(posture("pinch"))
    assert np.linalg.norm(pinch[0] - pinch[1]) < 0.025
    with pytest.raises(InvalidInputError, match="valid"):
        posture("wave hello")


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R if axis != 1 else R.T  # (about y: x turns toward -z)


def test_chains_compose_each_joint_as_the_module_states() -> None:
    """The batched chains against a joint-by-joint composition written from the module docstring's conventions,
    for a scaled hand and batched ergonomics; every segment is a rotation, as long as its link, along its x."""
    hand = HumanHand().scaled(0.85)
    ergo = np.random.default_rng(3).uniform(-60.0, 90.0, (4, 3, 20))
    points, frames = hand.chains(ergo)
    assert points.shape == (4, 3, 5, 4, 3) and frames.shape == (4, 3, 5, 3, 3, 3)
    for idx in np.ndindex(4, 3):
        g = np.deg2rad(ergo[idx])
        thumb = (
            _rot(0, -g[1]) @ _rot(2, np.deg2rad(hand.thumb_heading_deg) + g[0])
            @ _rot(0, np.deg2rad(hand.thumb_pronation_deg))
        )  # fmt: skip
        bases = [(hand.thumb_cmc, hand.thumb_lengths, thumb, (0.0, g[2], g[3]))]
        for f, (mcp, lengths, splay) in enumerate(hand.fingers, start=1):
            a = g[4 * f : 4 * f + 4]
            bases.append((mcp, lengths, _rot(2, np.deg2rad(splay) + a[0]), tuple(a[1:])))
        for c, (base, lengths, R, flexions) in enumerate(bases):
            p = np.asarray(base)
            np.testing.assert_allclose(points[idx][c, 0], p, atol=1e-15)
            for s, (L, flex) in enumerate(zip(lengths, flexions, strict=True)):
                R = R @ _rot(1, flex)
                p = p + L * R[:, 0]
                np.testing.assert_allclose(frames[idx][c, s], R, atol=1e-12)
                np.testing.assert_allclose(points[idx][c, s + 1], p, atol=1e-12)
    np.testing.assert_allclose(
        frames @ np.swapaxes(frames, -1, -2), np.broadcast_to(np.eye(3), frames.shape), atol=1e-12
    )
    np.testing.assert_allclose(hand.fingertips(ergo), points[..., 3, :])
    with pytest.raises(InvalidInputError, match="20 values"):
        hand.chains(np.zeros(16))
