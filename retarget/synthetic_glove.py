"""A synthetic Manus glove: a kinematic model of a human right hand that turns scripted
ergonomics (degrees) into mutually consistent fingertip positions, at 120 Hz, seeded.

Frame (the glove wrist frame, see `glove`): x distal, y radial, z dorsal; metres.
Angle conventions of the model (so that the fingertips follow from the angles):
- finger MCPSpread > 0 turns the finger toward the thumb (about +z); Stretch angles > 0 flex
  toward the palm (about the finger's +y, which curls x toward -z);
- thumb CMC flex swings the metacarpal out of the palm plane toward the palm side (about -x),
  CMC spread turns it away from the index in the palm plane, MCP and IP flex curl the thumb
  toward the middle of the palm (the metacarpal is pronated by `thumb_pronation_deg`).
Link lengths are adult averages (index proximal/middle/distal 40/24/20 mm, thumb metacarpal/
proximal/distal 46/32/26 mm); `HumanHand.scaled` makes smaller or larger operators.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from retarget.errors import InvalidInputError
from retarget.glove import GloveTrajectory

GLOVE_RATE_HZ = 120.0


def _rot_x(a: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def _rot_y(a: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 1, 1] = 1.0
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2] = c, s, -s, c
    return R


def _rot_z(a: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


Vec3 = tuple[float, float, float]
Finger = tuple[Vec3, Vec3, float]


def _scale3(s: float, v: Vec3) -> Vec3:
    return (s * v[0], s * v[1], s * v[2])


@dataclass(frozen=True)
class HumanHand:
    """Geometry of one operator's right hand."""

    # index, middle, ring, pinky: (MCP position (3,) [m], link lengths (3,) [m], natural splay [deg])
    fingers: tuple[Finger, Finger, Finger, Finger] = (
        ((0.092, 0.026, 0.0), (0.040, 0.024, 0.020), 4.0),
        ((0.095, 0.005, 0.0), (0.045, 0.028, 0.021), 0.0),
        ((0.090, -0.014, 0.0), (0.042, 0.027, 0.021), -4.0),
        ((0.080, -0.031, 0.0), (0.032, 0.019, 0.019), -9.0),
    )
    thumb_cmc: tuple[float, float, float] = (0.030, 0.024, -0.012)
    thumb_lengths: tuple[float, float, float] = (0.046, 0.032, 0.026)
    thumb_heading_deg: float = 42.0
    thumb_pronation_deg: float = -50.0

    def scaled(self, s: float) -> HumanHand:
        if not 0.5 < s < 2.0:
            raise InvalidInputError(f"hand scale must be in (0.5, 2.0), got {s}")
        f0, f1, f2, f3 = ((_scale3(s, p), _scale3(s, L), sp) for p, L, sp in self.fingers)
        return replace(
            self,
            fingers=(f0, f1, f2, f3),
            thumb_cmc=_scale3(s, self.thumb_cmc),
            thumb_lengths=_scale3(s, self.thumb_lengths),
        )

    def chains(self, ergonomics: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The five finger chains from ergonomics `(..., 20) [deg]` (thumb first), glove wrist frame:
        joint points `(..., 5, 4, 3) [m]` [base (CMC / MCP), next joint, next joint, fingertip] and the
        three segment orientations `(..., 5, 3, 3, 3)` (each segment lies along its frame's x)."""
        g = np.deg2rad(np.asarray(ergonomics, dtype=np.float64))
        if g.shape[-1] != 20:
            raise InvalidInputError(f"ergonomics must have 20 values in the last axis, got {g.shape}")
        lead = g.shape[:-1]
        a = g.reshape(*lead, 5, 4)  # per chain: (spread / CMC spread, flex / CMC flex, flex, flex)
        # Each chain's segments are its base rotation followed by flexions about the same y axis, so segment j's
        # frame is R_base @ R_y(the sum of the first j flexions): one batched product for all five chains.
        R_base = np.empty((*lead, 5, 3, 3))
        R_base[..., 0, :, :] = _rot_x(-a[..., 0, 1]) @ _rot_z(self._thumb_heading + a[..., 0, 0]) @ self._R_pronation
        R_base[..., 1:, :, :] = _rot_z(self._splay + a[..., 1:, 0])
        flex = np.zeros((*lead, 5, 3))
        flex[..., 0, 1:] = np.cumsum(a[..., 0, 2:], axis=-1)  # the thumb's metacarpal is its base frame itself
        flex[..., 1:, :] = np.cumsum(a[..., 1:, 1:], axis=-1)
        frames = R_base[..., None, :, :] @ _rot_y(flex)  # (..., 5, 3, 3, 3)
        points = np.empty((*lead, 5, 4, 3))
        points[..., 0, :] = self._bases
        points[..., 1:, :] = self._bases[:, None, :] + np.cumsum(frames[..., :, 0] * self._lengths[..., None], axis=-2)
        return points, frames

    @functools.cached_property
    def _bases(self) -> NDArray[np.float64]:
        return np.array([self.thumb_cmc, *(base for base, _, _ in self.fingers)])  # (5, 3) [m]

    @functools.cached_property
    def _lengths(self) -> NDArray[np.float64]:
        return np.array([self.thumb_lengths, *(lengths for _, lengths, _ in self.fingers)])  # (5, 3) [m]

    @functools.cached_property
    def _splay(self) -> NDArray[np.float64]:
        return np.deg2rad([splay for _, _, splay in self.fingers])  # (4,) [rad]

    @functools.cached_property
    def _thumb_heading(self) -> float:
        return float(np.deg2rad(self.thumb_heading_deg))

    @functools.cached_property
    def _R_pronation(self) -> NDArray[np.float64]:
        return _rot_x(np.asarray(np.deg2rad(self.thumb_pronation_deg)))

    def fingertips(self, ergonomics: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fingertips `(..., 5, 3) [m]` from ergonomics `(..., 20) [deg]` (thumb first)."""
        return self.chains(ergonomics)[0][..., 3, :]


def _posture(
    thumb: tuple[float, float, float, float],
    finger: tuple[float, float, float, float],
    spread: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
) -> NDArray[np.float64]:
    """Ergonomics (20,) [deg]: the thumb's four angles, then one flexion triple for all fingers."""
    g = np.zeros(20)
    g[0:4] = thumb
    for i in range(4):
        g[4 * (i + 1)] = spread[i]
        g[4 * (i + 1) + 1 : 4 * (i + 1) + 4] = finger[1:]
    return g


#: Named postures [deg]. The three calibration postures come first.
POSTURES: dict[str, NDArray[np.float64]] = {
    "open": _posture((0.0, 5.0, 5.0, 5.0), (0.0, 0.0, 0.0, 0.0), (2.0, 0.0, -2.0, -4.0)),
    "half": _posture((10.0, 30.0, 20.0, 20.0), (0.0, 40.0, 45.0, 25.0), (1.0, 0.0, -1.0, -2.0)),
    "closed": _posture((15.0, 55.0, 35.0, 45.0), (0.0, 80.0, 95.0, 55.0), (0.0, 0.0, 0.0, 0.0)),
    "power": _posture((10.0, 45.0, 25.0, 30.0), (0.0, 60.0, 70.0, 40.0), (0.0, 0.0, 0.0, 0.0)),
}


@functools.cache
def _pinch_posture(hand: HumanHand) -> NDArray[np.float64]:
    """A tip pinch: index half-flexed, thumb angles solved so the pads meet (15 mm apart, the
    finger thickness). Solved once per hand geometry."""
    from scipy.optimize import least_squares

    g = _posture((0.0, 30.0, 20.0, 20.0), (0.0, 10.0, 10.0, 5.0), (1.0, 0.0, -1.0, -2.0))
    g[4:8] = (0.0, 35.0, 40.0, 20.0)
    index_tip = hand.fingertips(g)[1]

    def residual(th: NDArray[np.float64]) -> NDArray[np.float64]:
        gg = g.copy()
        gg[0:4] = th
        d = hand.fingertips(gg)[0] - index_tip
        return np.array([np.linalg.norm(d) - 0.015, *(1e-4 * (th - g[0:4]))])

    sol = least_squares(residual, g[0:4], bounds=([-20, 0, 0, 0], [40, 80, 70, 80]))
    g[0:4] = sol.x
    return g


def posture(name: str, hand: HumanHand | None = None) -> NDArray[np.float64]:
    """Ergonomics (20,) [deg] of a named posture: open, half, closed, power, pinch."""
    if name == "pinch":
        return _pinch_posture(hand or HumanHand()).copy()
    if name not in POSTURES:
        raise InvalidInputError(f"unknown posture {name!r}; valid: {[*POSTURES, 'pinch']}")
    return POSTURES[name].copy()


def _min_jerk(s: NDArray[np.float64]) -> NDArray[np.float64]:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class SyntheticGlove:
    """Scripted glove motions for one operator. Reproducible for a given seed."""

    def __init__(
        self,
        hand: HumanHand | None = None,
        seed: int = 0,
        rate_hz: float = GLOVE_RATE_HZ,
        tremor_deg: float = 0.3,
        noise_deg: float = 0.15,
        tip_noise_m: float = 0.0002,
    ) -> None:
        if rate_hz <= 0:
            raise InvalidInputError(f"rate_hz must be > 0, got {rate_hz}")
        self.hand = hand or HumanHand()
        self.rate_hz = rate_hz
        self.seed = seed
        self.tremor_deg = tremor_deg
        self.noise_deg = noise_deg
        self.tip_noise_m = tip_noise_m

    def _finish(self, ergo: NDArray[np.float64], rng: np.random.Generator, t0: float) -> GloveTrajectory:
        n = ergo.shape[0]
        t = t0 + np.arange(n) / self.rate_hz
        # Physiological tremor (8-12 Hz, per-joint phase) plus sensor noise, both in the angles, so the
        # fingertips stay consistent with the ergonomics; a little independent noise on the tips.
        f = rng.uniform(8.0, 12.0, size=20)
        ph = rng.uniform(0, 2 * np.pi, size=20)
        ergo = (
            ergo + self.tremor_deg * np.sin(2 * np.pi * f * t[:, None] + ph) + rng.normal(0, self.noise_deg, ergo.shape)
        )
        tips = self.hand.fingertips(ergo) + rng.normal(0, self.tip_noise_m, (n, 5, 3))
        return GloveTrajectory(t, ergo, tips)

    def hold(self, name: str, seconds: float = 1.5, t0: float = 0.0) -> GloveTrajectory:
        """Hold a named posture still (a calibration capture)."""
        n = max(1, round(seconds * self.rate_hz))
        rng = np.random.default_rng([self.seed, zlib.crc32(name.encode()), n])
        ergo = np.repeat(posture(name, self.hand)[None], n, axis=0)
        return self._finish(ergo, rng, t0)

    def script(self, keyframes: list[tuple[str, float, float]], t0: float = 0.0) -> GloveTrajectory:
        """Move through named postures: each keyframe is (posture, move seconds, hold seconds).
        The posture "wave" moves each finger in turn (one second per finger)."""
        rng = np.random.default_rng([self.seed, len(keyframes)])
        dt = 1.0 / self.rate_hz
        current = posture("open", self.hand)
        chunks = [current[None]]
        for name, move_s, hold_s in keyframes:
            if name == "wave":
                chunks.append(self._wave(current))
                continue
            target = posture(name, self.hand)
            n_move = max(1, round(move_s / dt))
            s = _min_jerk(np.arange(1, n_move + 1) / n_move)[:, None]
            chunks.append(current + s * (target - current))
            chunks.append(np.repeat(target[None], round(hold_s / dt), axis=0))
            current = target
        return self._finish(np.concatenate(chunks), rng, t0)

    def _wave(self, base: NDArray[np.float64]) -> NDArray[np.float64]:
        n = round(self.rate_hz)
        s = np.sin(np.pi * np.arange(1, n + 1) / n) ** 2
        out = []
        for finger in range(5):
            g = np.repeat(base[None], n, axis=0)
            amp = np.array([0.0, 50.0, 55.0, 35.0]) if finger else np.array([10.0, 25.0, 20.0, 25.0])
            g[:, 4 * finger : 4 * finger + 4] += s[:, None] * amp
            out.append(g)
        return np.concatenate(out)

    def demo(self, seconds: float = 20.0) -> GloveTrajectory:
        """The built-in trajectory: open/close, pinch, power grasp and finger waves, repeated
        until `seconds` are filled (20 s = 2400 frames at 120 Hz)."""
        cycle = [
            ("half", 0.6, 0.2),
            ("closed", 0.6, 0.3),
            ("open", 0.8, 0.2),
            ("pinch", 0.9, 0.4),
            ("open", 0.7, 0.2),
            ("power", 0.8, 0.4),
            ("open", 0.7, 0.1),
            ("wave", 0.0, 0.0),
        ]
        per_cycle = sum(m + h for _, m, h in cycle) + 5.0
        n_cycles = int(np.ceil(seconds / per_cycle))
        traj = self.script(cycle * n_cycles)
        n = round(seconds * self.rate_hz)
        return traj.slice(0, min(n, len(traj)))
