"""Fit an operator's calibration from three held postures (open, half-closed, closed).

- Each capture is a glove trajectory held still; its posture is the per-channel median of the
  middle 80 % of frames (robust to the start/end of the hold and to outliers).
- Each LEAP joint gets the closed-form two-parameter, three-point least squares
  gain = sum((g - g_mean)(q - q_mean)) / sum((g - g_mean)^2), offset = q_mean - gain * g_mean.
  A joint whose glove channel spans less than `degenerate_deg` across the postures (the spreads)
  keeps its nominal gain and fits the offset only; the report lists it.
- The palm-to-palm similarity (R, t, s) is Umeyama's closed form on the fingertip correspondences
  (thumb, index, middle, ring in each of the three postures) against the LEAP reference postures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration, PalmTransform
from calibration.reference import CALIBRATION_POSTURES, REFERENCE_Q
from retarget.convention import ERGO_INDEX_OF_JOINT, GLOVE_TIP_OF_LEAP_FINGER, JOINT_NAMES
from retarget.errors import CalibrationError
from retarget.glove import GloveTrajectory
from retarget.leap_model import LeapHandModel

DEG = math.pi / 180.0
#: Nominal gains [rad/deg]: Manus spread is positive toward the thumb, the LEAP side joint toward
#: the little finger, hence the sign.
NOMINAL_GAIN: NDArray[np.float64] = np.array([-DEG, DEG, DEG, DEG] * 3 + [DEG] * 4)
DEGENERATE_DEG = 5.0
MAX_MOTION_DEG = 6.0
MIN_FRAMES = 10  # per capture (~0.1 s at 120 Hz; the wizard holds each posture 1.5 s)
#: Fingertip fit limits: the LEAP hand is ~1.6x a human hand (nominal fit: scale 1.6, rms 12 mm); a scale far
#: outside (0.5, 4) is tips in other units, an rms above 50 mm postures that are not the ones asked for.
PALM_SCALE_RANGE = (0.5, 4.0)
MAX_PALM_RMS_MM = 50.0


_FINGER_FLEX = frozenset(n for n in JOINT_NAMES if not n.startswith("thumb") and not n.endswith("side"))


@dataclass(frozen=True)
class HeldPosture:
    ergonomics: NDArray[np.float64]  # (20,) [deg]
    tips: NDArray[np.float64]  # (5, 3) [m]
    motion_deg: float  # robust spread (1.4826 * MAD) of the most-moving channel


def held_posture(traj: GloveTrajectory) -> HeldPosture:
    n = len(traj)
    lo, hi = int(0.1 * n), max(int(0.1 * n) + 1, int(np.ceil(0.9 * n)))
    ergo, tips = traj.ergonomics[lo:hi], traj.tips[lo:hi]
    med = np.median(ergo, axis=0)
    mad = 1.4826 * np.median(np.abs(ergo - med), axis=0)
    return HeldPosture(med, np.median(tips, axis=0), float(mad.max()))


def umeyama(X: NDArray[np.float64], Y: NDArray[np.float64]) -> PalmTransform:
    """Least-squares similarity Y ~ s R X + t (Umeyama 1991). X, Y: (N, 3)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var_x = float((Xc**2).sum()) / len(X)
    if var_x < 1e-10:
        raise CalibrationError("the captured fingertips all coincide; the postures are not distinct")
    U, D, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    E = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    R = U @ E @ Vt
    s = float(np.trace(np.diag(D) @ E)) / var_x
    return PalmTransform(R, my - s * R @ mx, s)


@dataclass(frozen=True)
class FitReport:
    joint_residual_rad: NDArray[np.float64]  # (16, 3): q_ref - fitted map, per posture
    degenerate_joints: tuple[str, ...]
    palm_residual_mm: NDArray[np.float64]  # (3, 4): per posture, per LEAP finger (index, middle, ring, thumb)
    motion_deg: dict[str, float]
    scale: float

    @property
    def palm_rms_mm(self) -> float:
        return float(np.sqrt((self.palm_residual_mm**2).mean()))

    def to_json(self) -> dict[str, Any]:
        return {
            "joint_residual_max_rad": {
                n: float(np.abs(r).max()) for n, r in zip(JOINT_NAMES, self.joint_residual_rad, strict=False)
            },
            "degenerate_joints": list(self.degenerate_joints),
            "palm_residual_mm": {
                p: dict(zip(("index", "middle", "ring", "thumb"), map(float, r), strict=False))
                for p, r in zip(CALIBRATION_POSTURES, self.palm_residual_mm, strict=False)
            },
            "palm_rms_mm": self.palm_rms_mm,
            "palm_scale": self.scale,
            "motion_deg": self.motion_deg,
        }

    def format(self) -> str:
        lines = ["Calibration fit report", "", f"{'joint':<12} {'max |residual| [deg]':>22}  note"]
        for name, r in zip(JOINT_NAMES, self.joint_residual_rad, strict=False):
            note = "degenerate: nominal gain, offset fit" if name in self.degenerate_joints else ""
            lines.append(f"{name:<12} {math.degrees(float(np.abs(r).max())):>22.2f}  {note}")
        lines.append("")
        lines.append(
            f"palm transform: scale {self.scale:.3f}, residual rms {self.palm_rms_mm:.1f} mm, "
            f"max {float(self.palm_residual_mm.max()):.1f} mm"
        )
        for p, r in zip(CALIBRATION_POSTURES, self.palm_residual_mm, strict=False):
            lines.append(
                f"  {p:<7} "
                + "  ".join(f"{f} {v:5.1f}" for f, v in zip(("index", "middle", "ring", "thumb"), r, strict=False))
            )
        lines.append(
            "hold steadiness (worst channel, deg): " + ", ".join(f"{p} {m:.2f}" for p, m in self.motion_deg.items())
        )
        return "\n".join(lines)


#: Where the half capture's finger flexion must lie, from the open capture's (0) to the closed one's (1): the median
#: over the fingers' flexion channels (a person's half-bent hand: 0.2-0.8; the synthetic glove's: 0.47)
HALF_BETWEEN = (0.1, 0.9)


def _check_half_between(G: NDArray[np.float64], degenerate: NDArray[np.bool_]) -> None:
    """The half capture is a posture between the other two (an open hand captured as half is as flexed as the open
    one: the three points of each channel's fit are then two, and the capture asked for was not the one held)."""
    rows = [i for i, n in enumerate(JOINT_NAMES) if n in _FINGER_FLEX and not degenerate[i]]
    if not rows:
        return
    where = float(np.median((G[rows, 1] - G[rows, 0]) / (G[rows, 2] - G[rows, 0])))
    lo, hi = HALF_BETWEEN
    if not lo <= where <= hi:
        held = "the open hand" if where < lo else "the fist"
        raise CalibrationError(
            f"the half capture's finger flexion is {100 * where:.0f}% of the way from the open capture to the closed "
            f"one (expected {100 * lo:.0f}-{100 * hi:.0f}%): it looks like {held}; capture half with the fingers "
            "half bent"
        )


def fit_calibration(
    captures: dict[str, GloveTrajectory],
    operator: str = "operator",
    hand: LeapHandModel | None = None,
    degenerate_deg: float = DEGENERATE_DEG,
    max_motion_deg: float = MAX_MOTION_DEG,
    max_palm_rms_mm: float = MAX_PALM_RMS_MM,
) -> tuple[Calibration, FitReport]:
    missing = [p for p in CALIBRATION_POSTURES if p not in captures]
    if missing:
        raise CalibrationError(f"missing posture capture(s) {missing}; need {list(CALIBRATION_POSTURES)}")
    short = {p: len(captures[p]) for p in CALIBRATION_POSTURES if len(captures[p]) < MIN_FRAMES}
    if short:
        raise CalibrationError(
            f"capture(s) too short to tell a held posture: {', '.join(f'{p} {n} frames' for p, n in short.items())} "
            f"(need >= {MIN_FRAMES}; the wizard holds each posture 1.5 s)"
        )
    held = {p: held_posture(captures[p]) for p in CALIBRATION_POSTURES}
    moved = {p: h.motion_deg for p, h in held.items() if h.motion_deg > max_motion_deg}
    if moved:
        raise CalibrationError(
            f"posture(s) not held still: {', '.join(f'{p} moved {m:.1f} deg' for p, m in moved.items())} "
            f"(limit {max_motion_deg} deg); capture again"
        )
    G = np.stack([held[p].ergonomics[ERGO_INDEX_OF_JOINT] for p in CALIBRATION_POSTURES], axis=1)  # (16, 3)
    Q = np.stack([REFERENCE_Q[p] for p in CALIBRATION_POSTURES], axis=1)  # (16, 3)
    gm, qm = G.mean(1, keepdims=True), Q.mean(1, keepdims=True)
    var = ((G - gm) ** 2).sum(1)
    span = G.max(1) - G.min(1)
    degenerate = span < degenerate_deg
    flexing = np.array([not n.endswith("side") for n in JOINT_NAMES])
    if degenerate[flexing].all():
        raise CalibrationError(
            "the open, half and closed captures are indistinguishable (no flexion channel varies by "
            f">= {degenerate_deg} deg); hold the three postures distinctly"
        )
    gain = np.where(degenerate, NOMINAL_GAIN, ((G - gm) * (Q - qm)).sum(1) / np.where(degenerate, 1.0, var))
    reversed_ = [
        n for n, g, d in zip(JOINT_NAMES, gain, degenerate, strict=True) if n in _FINGER_FLEX and not d and g < 0
    ]
    if reversed_:  # (the thumb's channels may map either way; a finger's flexion only closes with the glove's)
        raise CalibrationError(
            f"{', '.join(reversed_)} flex less in the closed capture than in the open one: the captures are in the "
            "wrong order (open: flat hand, half: fingers half bent, closed: a fist) or the glove reads reversed"
        )
    _check_half_between(G, degenerate)
    offset = qm[:, 0] - gain * gm[:, 0]
    residual = Q - (gain[:, None] * G + offset[:, None])

    hand = hand or LeapHandModel()
    X = np.concatenate([held[p].tips[GLOVE_TIP_OF_LEAP_FINGER] for p in CALIBRATION_POSTURES])
    Y = np.concatenate([hand.fingertips(np.array(REFERENCE_Q[p])) for p in CALIBRATION_POSTURES])
    palm = umeyama(X, Y)
    palm_res = np.linalg.norm(palm.apply(X) - Y, axis=1).reshape(3, 4) * 1e3
    lo, hi = PALM_SCALE_RANGE
    if not lo < palm.scale < hi:
        raise CalibrationError(
            f"the glove's fingertips fit the LEAP hand's at scale {palm.scale:.3g}, outside ({lo}, {hi}) (a human "
            "hand is ~0.6x the LEAP hand): are the tips in metres, from the wrist?"
        )
    rms = float(np.sqrt((palm_res**2).mean()))
    if rms > max_palm_rms_mm:
        raise CalibrationError(
            f"the captured fingertips match the LEAP reference postures to {rms:.0f} mm rms (limit "
            f"{max_palm_rms_mm:g} mm): were the postures the ones asked for (open, half, closed), in that order?"
        )

    report = FitReport(
        residual,
        tuple(n for n, d in zip(JOINT_NAMES, degenerate, strict=False) if d),
        palm_res,
        {p: h.motion_deg for p, h in held.items()},
        palm.scale,
    )
    cal = Calibration(gain, offset, palm, operator=operator, report=report.to_json())
    return cal, report
