from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from calibration.calibration import Calibration
from calibration.fit import NOMINAL_GAIN, fit_calibration, umeyama
from calibration.reference import CALIBRATION_POSTURES, REFERENCE_Q
from retarget.convention import ERGO_INDEX_OF_JOINT
from retarget.errors import CalibrationError, CalibrationFileError
from retarget.glove import GloveTrajectory
from retarget.synthetic_glove import HumanHand, SyntheticGlove


@pytest.fixture(scope="module")
def fitted():
    glove = SyntheticGlove(HumanHand().scaled(0.93), seed=4)
    caps = {p: glove.hold(p) for p in CALIBRATION_POSTURES}
    cal, report = fit_calibration(caps, operator="alice")
    return caps, cal, report


def test_affine_fit_matches_lstsq(fitted) -> None:
    caps, cal, _report = fitted
    G = np.stack([np.median(caps[p].ergonomics[18:162], axis=0)[ERGO_INDEX_OF_JOINT] for p in CALIBRATION_POSTURES], 1)
    Q = np.stack([REFERENCE_Q[p] for p in CALIBRATION_POSTURES], 1)
    for k in range(16):
        if k in (0, 4, 8):
            continue  # degenerate spreads, checked below
        A = np.stack([G[k], np.ones(3)], 1)
        (gain, offset), *_ = np.linalg.lstsq(A, Q[k], rcond=None)
        assert cal.gain_rad_per_deg[k] == pytest.approx(gain, rel=1e-6, abs=1e-9)
        assert cal.offset_rad[k] == pytest.approx(offset, rel=1e-6, abs=1e-9)


def test_degenerate_spreads_keep_nominal_gain(fitted) -> None:
    _, cal, report = fitted
    assert set(report.degenerate_joints) == {"index_side", "middle_side", "ring_side"}
    np.testing.assert_allclose(cal.gain_rad_per_deg[[0, 4, 8]], NOMINAL_GAIN[[0, 4, 8]])
    assert "degenerate" in report.format()


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(12, 3))
    A = rng.normal(size=(3, 3))
    U, _, Vt = np.linalg.svd(A)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    Y = 1.7 * X @ R.T + np.array([0.1, -0.2, 0.3])
    T = umeyama(X, Y)
    np.testing.assert_allclose(T.rotation, R, atol=1e-10)
    assert T.scale == pytest.approx(1.7)
    np.testing.assert_allclose(T.inverse_apply(T.apply(X)), X, atol=1e-12)


def test_palm_fit_residual_is_reported(fitted) -> None:
    _, cal, report = fitted
    assert report.palm_residual_mm.shape == (3, 4)
    assert 1.0 < cal.palm.scale < 2.5
    assert report.palm_rms_mm < 25.0


def test_file_round_trip(fitted, tmp_path) -> None:
    _, cal, _ = fitted
    path = cal.save(tmp_path / "alice.json")
    back = Calibration.load(path)
    np.testing.assert_array_equal(back.gain_rad_per_deg, cal.gain_rad_per_deg)
    np.testing.assert_array_equal(back.palm.rotation, cal.palm.rotation)
    assert back.operator == "alice" and not list(tmp_path.glob(".*tmp"))


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.update(version=2), "version"),
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d["joints"].update(gain_rad_per_deg=[0.0] * 15), "joints.gain_rad_per_deg"),
        (lambda d: d["joints"].pop("offset_rad"), "joints.offset_rad"),
        (lambda d: d["palm"].update(scale=-1.0), "palm.scale"),
        (lambda d: d["palm"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "palm.rotation"),
        (lambda d: d["palm"].update(translation_m=[0, 0, "x"]), "palm.translation_m"),
        (lambda d: d["palm"].update(scale=10**400), "palm.scale"),
        (lambda d: d["joints"]["gain_rad_per_deg"].__setitem__(3, -(10**400)), "joints.gain_rad_per_deg"),
    ],
)
def test_edited_file_names_the_field(fitted, tmp_path, edit, field) -> None:
    _, cal, _ = fitted
    doc = cal.to_json()
    edit(doc)
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError) as info:
        Calibration.load(p)
    assert info.value.field == field and str(info.value).startswith(f"{p}: {field}: ")


def test_truncated_file(fitted, tmp_path) -> None:
    _, cal, _ = fitted
    p = cal.save(tmp_path / "c.json")
    p.write_text(p.read_text()[:200])
    with pytest.raises(CalibrationFileError, match="truncated"):
        Calibration.load(p)
    with pytest.raises(CalibrationFileError, match="not found"):
        Calibration.load(tmp_path / "none.json")


def test_bad_captures() -> None:
    glove = SyntheticGlove(seed=1)
    caps = {p: glove.hold(p) for p in CALIBRATION_POSTURES}
    with pytest.raises(CalibrationError, match="missing posture"):
        fit_calibration({"open": caps["open"]})
    same = {p: caps["open"] for p in CALIBRATION_POSTURES}
    with pytest.raises(CalibrationError, match="indistinguishable"):
        fit_calibration(same)
    moving = SyntheticGlove(seed=1).script([("closed", 0.6, 0.0), ("open", 0.6, 0.0)])
    with pytest.raises(CalibrationError, match="not held still"):
        fit_calibration({**caps, "half": moving})
    # open and closed swapped: every finger's flexion gain would come out negative (an open hand for a fist)
    with pytest.raises(
        CalibrationError, match=r"index_flex, .*ring_dip flex less in the closed capture .* wrong order"
    ):
        fit_calibration({**caps, "open": caps["closed"], "closed": caps["open"]})
    for held, like in (("open", "the open hand"), ("closed", "the fist")):  # a half capture of another posture
        with pytest.raises(CalibrationError, match=rf"half capture's finger flexion is \d+% .* looks like {like}"):
            fit_calibration({**caps, "half": caps[held]})
    with pytest.raises(CalibrationError, match="match the LEAP reference postures to 7[0-9] mm rms"):
        fit_calibration({**caps, "half": replace(caps["half"], tips=0.0 * caps["half"].tips)})
    with pytest.raises(CalibrationError, match=r"scale 0.0016[0-9], outside \(0.5, 4.0\).*metres"):
        fit_calibration({p: replace(c, tips=1e3 * c.tips) for p, c in caps.items()})
    one = {p: GloveTrajectory(c.t[:1], c.ergonomics[:1], c.tips[:1]) for p, c in caps.items()}
    with pytest.raises(CalibrationError, match="too short .* open 1 frames, half 1 frames, closed 1 frames"):
        fit_calibration(one)


def test_shipped_nominal_equals_a_fresh_fit() -> None:
    from tools.make_nominal_calibration import nominal_fit

    cal, _ = nominal_fit()
    shipped = Calibration.nominal()
    np.testing.assert_allclose(shipped.gain_rad_per_deg, cal.gain_rad_per_deg, rtol=1e-9)
    np.testing.assert_allclose(shipped.offset_rad, cal.offset_rad, atol=1e-12)
    np.testing.assert_allclose(shipped.palm.rotation, cal.palm.rotation, atol=1e-12)
    assert replace(shipped, report={}).operator == "nominal"


def test_a_calibration_is_checked_when_made_not_only_when_loaded() -> None:
    from calibration.calibration import PalmTransform

    nominal = Calibration.nominal()
    with pytest.raises(CalibrationError, match="gain_rad_per_deg must hold 16 finite numbers"):
        Calibration(np.full(16, np.nan), nominal.offset_rad, nominal.palm)
    with pytest.raises(CalibrationError, match="offset_rad must hold 16 finite numbers, got shape \\(5,\\)"):
        Calibration(nominal.gain_rad_per_deg, np.zeros(5), nominal.palm)
    with pytest.raises(CalibrationError, match="proper rotation"):
        PalmTransform(2 * np.eye(3), np.zeros(3), 1.0)
    with pytest.raises(CalibrationError, match="palm.scale must be a positive finite number"):
        PalmTransform(np.eye(3), np.zeros(3), -1.0)
