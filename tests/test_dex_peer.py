"""The dex-retargeting peer of `whirl bench retarget` (skips without the `bench` extra or ../shared)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.calibration import Calibration
from retarget.errors import ModelError
from tools import bench_retarget as B
from tools import dex_peer


@pytest.fixture(scope="module")
def urdf(shared):
    pytest.importorskip("dex_retargeting", reason="dex-retargeting not installed (the `bench` extra)")
    return shared / "urdf" / "leap_hand" / "leap_hand_right.urdf"


def test_peer_reaches_the_same_targets(urdf, hand) -> None:
    """Frames and joint order are mapped right: on reachable targets the peer's fingertips land on them."""
    cal = Calibration.nominal()
    traj = B.reachable_trajectory(cal, hand, seconds=2.0).glove
    dex = dex_peer.DexVectorRetargeter(urdf, cal, hand)
    errs = []
    for s in traj.samples():
        res = dex.retarget(s)
        assert res.ok, res.reason
        tips_L = hand.fingertips(res.q)  # index, middle, ring, thumb
        target = cal.palm.apply(s.tips[[1, 2, 3, 0]])
        errs.append(np.linalg.norm(tips_L - target, axis=1))
    assert np.median(errs) < 3e-3, f"median fingertip error {np.median(errs) * 1e3:.2f} mm"


def test_bench_json_has_the_peer(urdf) -> None:
    out = B.run(methods=("hybrid",), dex_urdf=urdf)
    assert set(out["methods"]) == {"hybrid", "dex_retargeting"}
    assert out["peers_skipped"] == {}
    assert out["p50_ratio_to_hybrid"]["dex_retargeting"] > 1.0


def test_missing_urdf_is_a_model_error(tmp_path) -> None:
    with pytest.raises(ModelError, match="no LEAP URDF|not installed"):
        dex_peer.DexVectorRetargeter(tmp_path / "missing.urdf")


def test_bench_reports_a_skipped_peer(tmp_path, monkeypatch) -> None:
    """Where the default URDF is absent the peer is skipped and says why; one asked for by name is an error."""
    monkeypatch.setattr(dex_peer, "default_urdf", lambda: tmp_path / "missing.urdf")
    out = B.run(methods=("direct",))
    assert "dex_retargeting" not in out["methods"]
    assert "dex_retargeting" in out["peers_skipped"]
    with pytest.raises(ModelError, match="--dex-urdf .*missing.urdf: (no LEAP URDF|dex-retargeting is not installed)"):
        B.run(methods=("direct",), dex_urdf=tmp_path / "missing.urdf")


def test_a_urdf_that_is_not_the_leap_hand_is_a_model_error(tmp_path) -> None:
    pytest.importorskip("dex_retargeting", reason="dex-retargeting not installed (the `bench` extra)")
    from pathlib import Path

    ours = Path(__file__).resolve().parents[1] / "retarget" / "models" / "leap_hand_right.urdf"  # (other link names)
    with pytest.raises(ModelError, match="cannot build the LEAP vector retargeter from it"):
        dex_peer.DexVectorRetargeter(ours)
    junk = tmp_path / "junk.urdf"
    junk.write_text("not xml")
    with pytest.raises(ModelError, match="cannot build"):
        dex_peer.DexVectorRetargeter(junk)
