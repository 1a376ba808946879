"""`whirl bench retarget`: latency and accuracy of each retargeting method on one trajectory.

The built-in trajectory is the synthetic glove's demo motion (open/close, pinch, power grasp,
finger waves; 2400 frames at 120 Hz) made *reachable*: each frame's thumb target is projected onto
the LEAP thumb's workspace (an accurate position-only IK from the previous frame continued from the previous frame),
and the index, middle and ring tips are replaced by the LEAP fingertips of the affine command, so
that position and opposition targets can both be met exactly. The ergonomics stay the human's.
The JSON records how far the projection moved the targets.
"""

from __future__ import annotations

import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import METHODS, kernels, make_retargeter
from retarget.base import Retargeter
from retarget.convention import ERGO_INDEX_OF_JOINT, Q_MAX, Q_MIN
from retarget.errors import InvalidInputError, ModelError
from retarget.glove import GloveTrajectory
from retarget.hybrid import HybridRetargeter
from retarget.leap_model import LeapHandModel
from retarget.synthetic_glove import SyntheticGlove
from retarget.thumb_ik import ThumbIKConfig


@dataclass(frozen=True)
class BenchTrajectory:
    glove: GloveTrajectory
    projection_mm: NDArray[np.float64]  # (T,) how far the thumb target moved to become reachable


def reachable_trajectory(
    calibration: Calibration, hand: LeapHandModel, seed: int = 0, seconds: float = 20.0, regularization: float = 0.3
) -> BenchTrajectory:
    """Each frame's LEAP thumb pose q* = argmin |x_th(q) - T_GL x_th^G|^2 [cm^2] + reg |q - q_aff|^2,
    q_aff the calibration's affine thumb map of this frame's ergonomics: a smooth function of the
    glove stream (no branch switching between frames). The thumb target becomes x_th(q*)."""
    human = SyntheticGlove(seed=seed).demo(seconds)
    palm = calibration.palm
    thumb = hand.finger_chain("thumb")
    k = thumb.constants
    consts = (k.R_fixed, k.t_fixed, k.axes, k.tip_local, thumb.q_min, thumb.q_max)
    params = np.array([0.0, regularization, regularization + 1e-6, 0.5, 1e-7, 1e-10, 400.0, 100.0])
    scratch = (kernels.workspace(), np.zeros(3), np.zeros((3, 4)), np.zeros((4, 4)), np.zeros(4), np.zeros(4))
    q_out, stats = np.zeros(4), np.zeros(3)
    unused = np.array([1.0, 0.0, 0.0])  # opposition weight is 0
    tips = human.tips.copy()
    moved = np.zeros(len(human))
    q_aff_all = np.clip(
        human.ergonomics[:, ERGO_INDEX_OF_JOINT] * calibration.gain_rad_per_deg + calibration.offset_rad, Q_MIN, Q_MAX
    )
    for i in range(len(human)):
        target = palm.apply(human.tips[i, 0])
        kernels.thumb_gn(*consts, params, target, unused, unused, q_aff_all[i, 12:].copy(), *scratch, q_out, stats)
        reach = thumb.tip(q_out)
        moved[i] = np.linalg.norm(reach - target) * 1e3
        tips[i, 0] = palm.inverse_apply(reach)
        tips[i, 1:4] = palm.inverse_apply(hand.fingertips(q_aff_all[i])[0:3])
    return BenchTrajectory(GloveTrajectory(human.t, human.ergonomics, tips), moved)


def evaluate(retargeter: Retargeter, traj: GloveTrajectory, hand: LeapHandModel) -> dict[str, float]:
    palm = retargeter.calibration.palm
    n = len(traj)
    lat_ns = np.zeros(n)
    Q = np.zeros((n, 16))
    samples = list(traj.samples())
    retargeter.reset()
    for i, s in enumerate(samples):
        t0 = time.perf_counter_ns()
        res = retargeter.retarget(s)
        lat_ns[i] = time.perf_counter_ns() - t0
        if not res.ok:
            raise RuntimeError(f"{retargeter.name} refused frame {i}: {res.reason}")
        Q[i] = res.q
    thumb_err = np.zeros(n)
    opp_err = np.zeros(n)
    for i in range(n):
        tips_L = hand.fingertips(Q[i])
        target = palm.apply(traj.tips[i, 0])
        thumb_err[i] = np.linalg.norm(tips_L[3] - target)
        m = palm.rotation @ (traj.tips[i, 1] - traj.tips[i, 0])
        v = tips_L[0] - tips_L[3]
        c = float(m @ v) / (np.linalg.norm(m) * np.linalg.norm(v))
        opp_err[i] = math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))
    lat_us = lat_ns[10:] / 1e3  # the first frames include one-off warm-up
    return {
        "p50_us": float(np.percentile(lat_us, 50)),
        "p99_us": float(np.percentile(lat_us, 99)),
        "thumb_err_mm_median": float(np.median(thumb_err) * 1e3),
        "thumb_err_mm_p95": float(np.percentile(thumb_err, 95) * 1e3),
        "opposition_err_deg_median": float(np.median(opp_err)),
        "max_step_rad": float(np.abs(np.diff(Q, axis=0)).max()),
    }


def run(
    input_path: str | None = None,
    methods: tuple[str, ...] = METHODS,
    seed: int = 0,
    peer: bool = True,
    dex_urdf: str | Path | None = None,
    unit_ablation: bool = False,
) -> dict[str, Any]:
    """Evaluate `methods` (and, with `peer`, dex-retargeting where installed) on one trajectory.

    `unit_ablation` adds `hybrid_m`: the hybrid with its thumb residual in metres instead of centimetres
    (the same paper weights read in the other unit), to show what the unit choice does."""
    if peer and dex_urdf is not None:  # (a peer asked for by name is not skipped quietly: checked before the run)
        from tools import dex_peer

        if (reason := dex_peer.unavailable_reason(Path(dex_urdf))) is not None:
            raise ModelError(f"--dex-urdf {dex_urdf}: {reason}")
    hand = LeapHandModel()
    calibration = Calibration.nominal()
    out: dict[str, Any] = {}
    if input_path is None:
        bt = reachable_trajectory(calibration, hand, seed=seed)
        traj = bt.glove
        out["trajectory"] = {
            "source": f"built-in synthetic demo, seed {seed}, targets made LEAP-reachable",
            "projection_mm_median": float(np.median(bt.projection_mm)),
            "projection_mm_max": float(bt.projection_mm.max()),
        }
    else:
        traj = GloveTrajectory.load(input_path)
        out["trajectory"] = {"source": str(input_path)}
    if len(traj) < 20:
        raise InvalidInputError(f"the benchmark needs at least 20 frames, {input_path} has {len(traj)}")
    out["frames"] = len(traj)
    out["methods"] = {}
    for name in methods:
        out["methods"][name] = evaluate(make_retargeter(name, calibration, hand), traj, hand)
    if unit_ablation:
        metres = HybridRetargeter(calibration, hand, thumb=ThumbIKConfig(length_unit_m=1.0))
        out["methods"]["hybrid_m"] = evaluate(metres, traj, hand)
    out["peers_skipped"] = {}
    if peer:
        from tools import dex_peer

        urdf = Path(dex_urdf) if dex_urdf is not None else dex_peer.default_urdf()
        reason = dex_peer.unavailable_reason(urdf)
        if reason is None:
            dex = dex_peer.DexVectorRetargeter(urdf, calibration, hand)
            out["methods"][dex_peer.NAME] = evaluate(dex, traj, hand)
        else:
            out["peers_skipped"][dex_peer.NAME] = reason
    if "hybrid" in out["methods"]:
        base = out["methods"]["hybrid"]["p50_us"]
        out["p50_ratio_to_hybrid"] = {k: m["p50_us"] / base for k, m in out["methods"].items() if k != "hybrid"}
    out["machine"] = {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}
    return out


def format_table(result: dict[str, Any]) -> str:
    keys = ["p50_us", "p99_us", "thumb_err_mm_median", "thumb_err_mm_p95", "opposition_err_deg_median", "max_step_rad"]
    lines = [
        f"frames: {result['frames']}  ({result['trajectory']['source']})",
        f"{'method':<16}" + "".join(f"{k:>27}" for k in keys),
    ]
    for name, m in result["methods"].items():
        lines.append(f"{name:<16}" + "".join(f"{m[k]:>27.3f}" for k in keys))
    for name, ratio in result.get("p50_ratio_to_hybrid", {}).items():
        lines.append(f"p50 {name} / hybrid: {ratio:.1f}x")
    for name, reason in result.get("peers_skipped", {}).items():
        lines.append(f"peer {name} skipped: {reason}")
    return "\n".join(lines)


def legacy_settings(result: dict[str, Any]) -> dict[str, Any]:
    """The settings a `run` result from before they were recorded tells of: its trajectory."""
    source = str(result["trajectory"]["source"])
    return {"input": None if source.startswith("built-in synthetic demo") else str(Path(source).resolve())}


def compare(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    from tools.baseline import ratios, table

    lines = ["comparison with baseline (current / baseline):"]
    for name, m in current["methods"].items():
        b = table(table(baseline, "methods"), name)
        if not b:
            lines.append(f"  {name}: not in baseline")
            continue
        lines.append(f"  {name}: " + ratios(m, b, m))
    return "\n".join(lines)
