"""The calibration wizard as a viser page: glove hand beside the LEAP Hand, three guided captures, the
fit, save/load of named operator calibrations and a live test.

Threads. viser runs the web server and calls the GUI callbacks on its own threads; the callbacks
only record a request or a value in `CalibrationState` (a lock held for O(1) work) and never block.
One worker thread owns everything else: it polls the glove at `poll_rate_hz`, feeds the capture
window, retargets through the live calibration, executes the requests (capture, fit, save, load,
live test) and pushes scene and GUI updates at most `scene_rate_hz`, each push batched in one
`server.atomic()` block. The scene and GUI are the server's (not per-client), so any number of
browser tabs see the same wizard and receive the same broadcast updates.

Scene (world frame: z up, metres). Both hands are drawn in their own frames (x distal, y radial,
z dorsal) turned so the fingers point up and the palm faces +x (toward the default camera): the
glove hand on the left (a skeleton of the `HumanHand` model driven by the live ergonomics, plus the
sample's measured fingertips), the LEAP Hand on the right (capsules between successive link origins
of `LeapHandModel.link_placements` and the fingertips, on a static palm plate). During the wizard
the target posture (`REFERENCE_Q`) is drawn as a translucent ghost over the LEAP hand, and the
glove fingertips mapped through the live calibration's palm transform are drawn as small markers
on it (what the hybrid retargeter aims at).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.calibration import Calibration
from calibration.fit import FitReport, fit_calibration
from calibration.reference import CALIBRATION_POSTURES, REFERENCE_Q
from calibration.ui import UIUnavailableError
from calibration.ui.capture import CaptureConfig, CapturePhase, CaptureResult, CaptureWindow
from retarget import METHODS, make_retargeter
from retarget.base import Retargeter
from retarget.convention import GLOVE_FINGERS, GLOVE_TIP_OF_LEAP_FINGER, LEAP_FINGERS, N_ERGONOMICS
from retarget.errors import ConfigError, InvalidInputError, WhirlError
from retarget.glove import GloveSample
from retarget.leap_model import LeapHandModel
from retarget.synthetic_glove import HumanHand, posture
from teleop.glove.manus_zmq import ManusZmqConfig, ManusZmqGlove
from teleop.interfaces import Glove

log = logging.getLogger(__name__)

DEFAULT_OUTPUT_DIR = Path("~/.whirl/calibrations")
GloveKind = Literal["standin", "real"]
GLOVE_KINDS: tuple[str, ...] = ("standin", "real")
#: A calibration name becomes `<name>.json` in the output folder.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")

POSTURE_TITLES: dict[str, str] = {"open": "fully open", "half": "half-closed", "closed": "fully closed"}
POSTURE_HINTS: dict[str, str] = {
    "open": "Straighten every finger, fingers together, thumb relaxed beside the index.",
    "half": "Bend every finger about halfway, as if holding a large ball; thumb half across.",
    "closed": "Make a loose fist, thumb resting over the middle of the fingers.",
}


# ------------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class CalibrationAppConfig:
    """Everything `CalibrationApp` needs; validated on construction."""

    glove: GloveKind = "standin"  # "standin": UI-driven stand-in over ZeroMQ; "real": a Manus bridge
    glove_address: str = "tcp://127.0.0.1:8000"  # the real glove's endpoint (ignored for the stand-in)
    glove_config: ManusZmqConfig | None = None  # full driver config for the real glove (overrides the address)
    host: str = "127.0.0.1"
    port: int = 8080  # 0: any free port (see `CalibrationApp.url`)
    output_dir: Path = DEFAULT_OUTPUT_DIR  # named calibrations live here as <name>.json
    load: Path | None = None  # a calibration to load (and drive the LEAP model) at start
    method: str = "hybrid"  # retargeting method of the live mirror
    operator: str = "operator"  # initial name in the Save field
    poll_rate_hz: float = 120.0  # [Hz] glove poll + retarget rate of the worker
    scene_rate_hz: float = 30.0  # [Hz] upper bound on scene/GUI pushes
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    standin_seed: int = 0
    environment_map: bool = False  # image-based lighting: nicer, but slow to start on software WebGL

    def __post_init__(self) -> None:
        if self.glove not in GLOVE_KINDS:
            raise ConfigError(f"glove must be one of {list(GLOVE_KINDS)}, got {self.glove!r}")
        if not isinstance(self.glove_address, str) or "://" not in self.glove_address:
            raise ConfigError(
                f"glove_address must be a ZeroMQ endpoint like 'tcp://127.0.0.1:8000', got {self.glove_address!r}"
            )
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"host must be a non-empty host name or address, got {self.host!r}")
        if not (isinstance(self.port, int) and not isinstance(self.port, bool) and 0 <= self.port <= 65535):
            raise ConfigError(f"port must be an integer in [0, 65535] (0: any free port), got {self.port!r}")
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {list(METHODS)}, got {self.method!r}")
        if not NAME_PATTERN.match(self.operator):
            raise ConfigError(
                f"operator must match {NAME_PATTERN.pattern} (it becomes a file name), got {self.operator!r}"
            )
        for name in ("poll_rate_hz", "scene_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= 1000):
                raise ConfigError(f"{name} must be in (0, 1000] Hz, got {v!r}")
        if self.scene_rate_hz > self.poll_rate_hz:
            raise ConfigError(
                f"scene_rate_hz ({self.scene_rate_hz}) must not exceed poll_rate_hz ({self.poll_rate_hz})"
            )
        if not isinstance(self.capture, CaptureConfig):
            raise ConfigError(f"capture must be a CaptureConfig, got {type(self.capture).__name__}")
        object.__setattr__(self, "output_dir", Path(self.output_dir).expanduser())
        if self.load is not None:
            object.__setattr__(self, "load", Path(self.load).expanduser())


# ------------------------------------------------------------------------------------------------ geometry


def glove_joint_points(hand: HumanHand, ergonomics_deg: ArrayLike) -> NDArray[np.float64]:
    """Joint chain of every glove finger `(5, 4, 3) [m]` (glove wrist frame, thumb first):
    [base (CMC/MCP), next joint, next joint, fingertip], the same kinematics as `HumanHand.fingertips`
    (its last point equals that fingertip)."""
    g = np.asarray(ergonomics_deg, dtype=np.float64)
    if g.shape != (N_ERGONOMICS,):
        raise InvalidInputError(f"ergonomics must have shape ({N_ERGONOMICS},) [deg], got {g.shape}")
    return hand.chains(g)[0]


def glove_skeleton(hand: HumanHand, ergonomics_deg: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Segments `(21, 2, 3) [m]` and joint points `(21, 3) [m]` of the glove hand (wrist frame):
    the five finger chains, the wrist to the thumb CMC, index and pinky MCPs, and the MCP row."""
    J = glove_joint_points(hand, ergonomics_deg)
    wrist = np.zeros(3)
    segs = [(J[f, k], J[f, k + 1]) for f in range(5) for k in range(3)]
    segs += [(wrist, J[0, 0]), (wrist, J[1, 0]), (wrist, J[4, 0])]
    segs += [(J[f, 0], J[f + 1, 0]) for f in range(1, 4)]
    return np.array(segs), np.concatenate([J.reshape(20, 3), wrist[None]])


#: LEAP link chains drawn as capsules: successive link origins, then the fingertip.
LEAP_CHAINS: tuple[tuple[str, ...], ...] = (
    ("if_bs", "if_px", "if_md", "if_ds", "index_tip"),
    ("mf_bs", "mf_px", "mf_md", "mf_ds", "middle_tip"),
    ("rf_bs", "rf_px", "rf_md", "rf_ds", "ring_tip"),
    ("th_mp", "th_bs", "th_px", "th_ds", "thumb_tip"),
)


def leap_skeleton(model: LeapHandModel, q_leap: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Segments `(16, 2, 3) [m]` and joint points `(20, 3) [m]` of the LEAP Hand (palm frame) at `q_leap`."""
    frames = model.link_placements(q_leap)
    tips = model.fingertips(q_leap)
    pts: dict[str, NDArray[np.float64]] = {k: v[:3, 3] for k, v in frames.items()}
    pts.update({f"{f}_tip": tips[i] for i, f in enumerate(LEAP_FINGERS)})
    chains = np.array([[pts[n] for n in chain] for chain in LEAP_CHAINS])  # (4, 5, 3)
    segs = np.stack([chains[:, :-1], chains[:, 1:]], axis=2).reshape(-1, 2, 3)
    return segs, chains.reshape(-1, 3)


def _cylinder_mesh(n: int = 12) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A closed unit cylinder (radius 1, height 1 along z, centred on the origin)."""
    a = 2 * np.pi * np.arange(n) / n
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    V = np.concatenate([np.c_[ring, np.full(n, -0.5)], np.c_[ring, np.full(n, 0.5)], [[0, 0, -0.5], [0, 0, 0.5]]])
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [(i, j, n + j), (i, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    return V.astype(np.float32), np.array(F, dtype=np.uint32)


def _sphere_mesh() -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A unit icosphere (one subdivision: 42 vertices, 80 faces)."""
    p = (1 + 5**0.5) / 2
    V = [(-1, p, 0), (1, p, 0), (-1, -p, 0), (1, -p, 0), (0, -1, p), (0, 1, p),
         (0, -1, -p), (0, 1, -p), (p, 0, -1), (p, 0, 1), (-p, 0, -1), (-p, 0, 1)]  # fmt: skip
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]  # fmt: skip
    verts = [np.array(v, dtype=np.float64) / np.linalg.norm(v) for v in V]
    mid: dict[tuple[int, int], int] = {}

    def midpoint(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in mid:
            m = verts[i] + verts[j]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    faces = []
    for a, b, c in F:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return np.array(verts, dtype=np.float32), np.array(faces, dtype=np.uint32)


def segment_instances(
    segments: NDArray[np.float64], radius_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-segment cylinder instances: positions `(N, 3)`, orientations `wxyz (N, 4)` turning +z onto
    the segment, per-axis scales `(N, 3)` (radius, radius, length)."""
    a, b = segments[:, 0], segments[:, 1]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-9)[:, None]
    # Quaternion from +z to u: (1 + z.u, z x u), normalised; the antiparallel case turns about x.
    w = 1.0 + u[:, 2]
    q = np.stack([w, -u[:, 1], u[:, 0], np.zeros_like(w)], axis=1)
    flip = w < 1e-9
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    scales = np.stack(
        [np.full_like(length, radius_m), np.full_like(length, radius_m), np.maximum(length, 1e-6)], axis=1
    )
    return (a + b) / 2, q, scales


class CapsuleSkeleton:
    """A skeleton drawn as capsules: one batched cylinder mesh (bones) and one batched sphere mesh
    (joints), updated in place (a few small arrays per update)."""

    _CYL = _cylinder_mesh()
    _SPH = _sphere_mesh()

    def __init__(
        self,
        scene: Any,
        name: str,
        segments: NDArray[np.float64],
        points: NDArray[np.float64],
        radius_m: float,
        color: tuple[int, int, int],
        opacity: float | None = None,
        joint_color: tuple[int, int, int] | None = None,
        visible: bool = True,
    ) -> None:
        self.radius_m = radius_m
        pos, wxyz, scale = segment_instances(segments, radius_m)
        common: dict[str, Any] = {"opacity": opacity, "cast_shadow": False, "receive_shadow": False, "lod": "off"}
        self.bones = scene.add_batched_meshes_simple(
            f"{name}/bones", *self._CYL, batched_wxyzs=wxyz, batched_positions=pos, batched_scales=scale,
            batched_colors=color, visible=visible, **common,
        )  # fmt: skip
        self.joints = scene.add_batched_meshes_simple(
            f"{name}/joints", *self._SPH, batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(points), 1)),
            batched_positions=points, batched_scales=np.full(len(points), radius_m * 1.15),
            batched_colors=joint_color or color, visible=visible, **common,
        )  # fmt: skip

    def update(self, segments: NDArray[np.float64], points: NDArray[np.float64]) -> None:
        pos, wxyz, scale = segment_instances(segments, self.radius_m)
        self.bones.batched_positions = pos.astype(np.float32)
        self.bones.batched_wxyzs = wxyz.astype(np.float32)
        self.bones.batched_scales = scale.astype(np.float32)
        self.joints.batched_positions = points.astype(np.float32)

    @property
    def visible(self) -> bool:
        return bool(self.bones.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        if bool(self.bones.visible) != value:
            self.bones.visible = value
            self.joints.visible = value


# ------------------------------------------------------------------------------------------------ stand-in


def curl_ergonomics(curls: Sequence[float], hand: HumanHand | None = None) -> NDArray[np.float64]:
    """Stand-in ergonomics `(20,) [deg]` from one curl per glove finger (thumb first), each in [0, 1]:
    piecewise linear through the synthetic postures open (0), half (0.5) and closed (1), so the
    presets 0 / 0.5 / 1 reproduce those postures exactly."""
    c = np.asarray(curls, dtype=np.float64)
    if c.shape != (5,) or not np.isfinite(c).all():
        raise InvalidInputError(f"curls must be 5 finite values (thumb, index, middle, ring, pinky), got {c.shape}")
    c = np.clip(c, 0.0, 1.0)
    g_open, g_half, g_closed = (posture(p, hand) for p in CALIBRATION_POSTURES)
    out = np.zeros(N_ERGONOMICS)
    for f in range(5):
        sl = slice(4 * f, 4 * f + 4)
        s = float(c[f])
        out[sl] = (
            g_open[sl] + 2 * s * (g_half[sl] - g_open[sl])
            if s <= 0.5
            else g_half[sl] + (2 * s - 1) * (g_closed[sl] - g_half[sl])
        )
    return out


PRESET_CURL: dict[str, float] = {"open": 0.0, "half": 0.5, "closed": 1.0}


# ------------------------------------------------------------------------------------------------ state


@dataclass(frozen=True)
class StateSnapshot:
    """A consistent copy of `CalibrationState` (for rendering and tests)."""

    step: str  # the wizard posture whose target is shown
    show_ghost: bool
    accepted: tuple[str, ...]  # postures with an accepted capture
    capture_phase: CapturePhase
    capture_posture: str
    capture_progress: float  # [0, 1]
    last_capture: CaptureResult | None
    fitted: Calibration | None
    fit_report: FitReport | None
    live_name: str  # which calibration drives the LEAP model
    message: str  # the latest status line
    saved: tuple[str, ...]  # names of the calibrations in the output folder
    saved_path: Path | None  # the file most recently written
    curls: tuple[float, ...]  # stand-in finger curls (thumb first)
    samples: int  # glove samples received so far
    glove_rate_hz: float  # [Hz] over the last second
    scene_pushes: int


class CalibrationState:
    """The shared state: GUI callbacks write requests and values here (O(1), under a lock), the
    worker executes the requests and publishes progress here. Every method is thread-safe."""

    def __init__(self, curls: Sequence[float] = (0.0,) * 5) -> None:
        self._lock = threading.Lock()
        self._requests: deque[tuple[str, Any]] = deque(maxlen=64)
        self.step = CALIBRATION_POSTURES[0]
        self.show_ghost = True
        self.accepted: dict[str, CaptureResult] = {}
        self.capture_phase: CapturePhase = "idle"
        self.capture_posture = ""
        self.capture_progress = 0.0
        self.last_capture: CaptureResult | None = None
        self.fitted: Calibration | None = None
        self.fit_report: FitReport | None = None
        self.live_name = "nominal"
        self.message = "ready"
        self.saved: tuple[str, ...] = ()
        self.saved_path: Path | None = None
        self.curls = [float(c) for c in curls]
        self.curls_version = 0
        self.sliders_dirty = False
        self.samples = 0
        self.glove_rate_hz = 0.0
        self.scene_pushes = 0

    # ---- written by GUI callbacks (never block)

    def request(self, kind: str, payload: Any = None) -> None:
        """Queue a request for the worker: capture, fit, save, load, live, refresh."""
        with self._lock:
            self._requests.append((kind, payload))

    def set_step(self, step: str) -> None:
        if step in CALIBRATION_POSTURES:
            with self._lock:
                self.step = step

    def set_show_ghost(self, show: bool) -> None:
        with self._lock:
            self.show_ghost = bool(show)

    def set_curl(self, finger: int, value: float) -> None:
        if 0 <= finger < 5 and math.isfinite(value):
            with self._lock:
                if self.curls[finger] != value:
                    self.curls[finger] = float(value)
                    self.curls_version += 1

    def set_preset(self, name: str) -> None:
        """All five fingers to a calibration posture (open, half, closed); the sliders follow."""
        c = PRESET_CURL[name]
        with self._lock:
            self.curls = [c] * 5
            self.curls_version += 1
            self.sliders_dirty = True

    # ---- used by the worker

    def take_requests(self) -> list[tuple[str, Any]]:
        with self._lock:
            out = list(self._requests)
            self._requests.clear()
            return out

    def update(self, **fields: Any) -> None:
        with self._lock:
            for k, v in fields.items():
                if not hasattr(self, k) or k.startswith("_"):
                    raise AttributeError(f"CalibrationState has no field {k!r}")
                setattr(self, k, v)

    def take_curls(self, seen_version: int) -> tuple[int, list[float], bool] | None:
        """(version, curls, sliders_dirty) when the curls changed since `seen_version`, else None."""
        with self._lock:
            if self.curls_version == seen_version and not self.sliders_dirty:
                return None
            dirty, self.sliders_dirty = self.sliders_dirty, False
            return self.curls_version, list(self.curls), dirty

    def snapshot(self) -> StateSnapshot:
        with self._lock:
            return StateSnapshot(
                self.step, self.show_ghost, tuple(p for p in CALIBRATION_POSTURES if p in self.accepted),
                self.capture_phase, self.capture_posture, self.capture_progress, self.last_capture,
                self.fitted, self.fit_report, self.live_name, self.message, self.saved, self.saved_path,
                tuple(self.curls), self.samples, self.glove_rate_hz, self.scene_pushes,
            )  # fmt: skip

    def accepted_captures(self) -> dict[str, CaptureResult]:
        with self._lock:
            return dict(self.accepted)


# ------------------------------------------------------------------------------------------------ the app

#: World placement of the two hands: hand x (distal) -> world z, hand y -> world y, hand z -> world -x
#: (a -90 deg turn about y), so the palms face +x.
_HAND_WXYZ = (math.sqrt(0.5), 0.0, -math.sqrt(0.5), 0.0)
GLOVE_ORIGIN_M = (0.0, -0.17, -0.02)
LEAP_ORIGIN_M = (0.0, 0.09, 0.07)
#: Default camera: in front of the palms, the hands left of the screen centre (the GUI panel is on the right).
CAMERA_POSITION_M = (0.38, 0.10, 0.17)
CAMERA_LOOK_AT_M = (0.0, 0.10, 0.075)
_GLOVE_COLOR = (222, 170, 130)
_TIP_COLOR = (200, 40, 40)
_LEAP_COLOR = (60, 60, 70)
_LEAP_JOINT_COLOR = (230, 230, 235)
_GHOST_COLOR = (40, 200, 90)
_TARGET_COLOR = (255, 200, 0)


class CalibrationApp:
    """The wizard's server. `start()` serves the page and starts the worker; `stop()` ends both;
    `url` is where the page is (with the real port after `port=0`)."""

    def __init__(self, config: CalibrationAppConfig | None = None) -> None:
        self.config = config or CalibrationAppConfig()
        self.state = CalibrationState()
        self._hand_model = LeapHandModel()
        self._human = HumanHand()
        self._server: Any = None
        self._glove: Glove | None = None
        self._standin: Any = None  # GlovePostureState
        self._publisher: Any = None  # LiveGlovePublisher
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = threading.Event()
        self._gui: dict[str, Any] = {}
        self._gui_last: dict[tuple[str, str], Any] = {}
        self._live_cal = Calibration.nominal()
        self._retargeter: Retargeter | None = None
        self._capture = CaptureWindow(self.config.capture)
        self._q_live = np.zeros(16)
        self._latest: GloveSample | None = None
        self._drawn_sample: GloveSample | None = None
        self._ghost_key: tuple[str, bool] | None = None
        self._rate_window: deque[float] = deque(maxlen=2000)
        self._seen_curls = -1
        self.worker_error: str | None = None

    # ---------------------------------------------------------------------------- lifecycle

    @property
    def url(self) -> str:
        if self._server is None:
            raise UIUnavailableError("the calibration app is not started; call start() first")
        return f"http://{self.config.host}:{self._server.get_port()}"

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> CalibrationApp:
        """Open the glove, compile the retargeter, serve the page and start the worker (returns once the
        page is served)."""
        if self._server is not None:
            return self
        try:
            import viser
        except ImportError as exc:
            raise UIUnavailableError("the calibration UI needs viser: pip install 'viser>=1.1'") from exc
        try:
            self._open_glove()
            if self.config.load is not None:
                self._live_cal = Calibration.load(self.config.load)
                self.state.update(live_name=f"{self.config.load.stem} (loaded)", message=f"loaded {self.config.load}")
            self._retargeter = make_retargeter(self.config.method, self._live_cal, self._hand_model)
            # JIT-compile the retargeter's kernels here, not in the worker's first tick: on a fresh install
            # (no numba cache yet) that takes seconds, during which the page would show a frozen hand.
            self._retargeter.warm_up()
            from teleop.ui.host import check_host

            check_host(self.config.host)  # (viser would retry a bad one for ever)
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner; the CLI prints the URL
                    self._server = viser.ViserServer(host=self.config.host, port=self.config.port, verbose=False)
            except OSError as exc:
                raise UIUnavailableError(f"cannot serve on {self.config.host}:{self.config.port}: {exc}") from exc
            self._server.gui.configure_theme(control_width="large")
            self._build_scene()
            self._build_gui()
            self._refresh_saved()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="whirl-calibrate", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the worker, the server and the glove (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._server is not None:
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
                    self._server.stop()
            finally:
                self._server = None
        if self._glove is not None:
            self._glove.disconnect()
            self._glove = None
        if self._publisher is not None:
            self._publisher.stop()
            self._publisher = None

    def __enter__(self) -> CalibrationApp:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_until_ticking(self, timeout_s: float = 10.0) -> bool:
        """Block until the worker completed its first tick (for tests and scripts)."""
        return self._started.wait(timeout_s)

    def _open_glove(self) -> None:
        cfg = self.config
        if cfg.glove == "standin":
            from teleop.glove.live_standin import GlovePostureState, LiveGlovePublisher

            self._standin = GlovePostureState("open", self._human)
            self._publisher = LiveGlovePublisher(self._standin, seed=cfg.standin_seed).start()
            zcfg = ManusZmqConfig(address=self._publisher.endpoint, format="msgpack")
        else:
            zcfg = cfg.glove_config or ManusZmqConfig(address=cfg.glove_address)
        self._glove = ManusZmqGlove(zcfg).connect()

    # ---------------------------------------------------------------------------- scene

    def _build_scene(self) -> None:
        scene = self._server.scene
        scene.set_up_direction("+z")
        scene.configure_default_lights(enabled=True, cast_shadow=False)  # no shadow pass: light on software WebGL
        if self.config.environment_map:
            scene.configure_environment_map("warehouse")
        else:  # image-based lighting costs seconds of start-up on software WebGL; a sky light instead
            scene.configure_environment_map(None)
            scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 120, 130),
                                       intensity=1.2)  # fmt: skip
        scene.add_grid("/grid", width=0.6, height=0.6, cell_size=0.05, position=(0.0, 0.0, -0.06))
        cam = self._server.initial_camera
        cam.position = CAMERA_POSITION_M
        cam.look_at = CAMERA_LOOK_AT_M
        cam.up = (0.0, 0.0, 1.0)
        scene.add_frame("/glove", show_axes=False, wxyz=_HAND_WXYZ, position=GLOVE_ORIGIN_M)
        scene.add_frame("/leap", show_axes=False, wxyz=_HAND_WXYZ, position=LEAP_ORIGIN_M)
        scene.add_label(
            "/labels/glove", "Glove (operator)", position=(0.0, GLOVE_ORIGIN_M[1], 0.23), anchor="bottom-center"
        )
        scene.add_label(
            "/labels/leap", "LEAP Hand", position=(0.0, LEAP_ORIGIN_M[1] + 0.02, 0.23), anchor="bottom-center"
        )
        g = posture("open", self._human)
        segs, pts = glove_skeleton(self._human, g)
        self._glove_skel = CapsuleSkeleton(scene, "/glove/skeleton", segs, pts, 0.006, _GLOVE_COLOR)
        tips = self._human.fingertips(g)
        self._glove_tips = self._spheres(scene, "/glove/measured_tips", tips, 0.0075, _TIP_COLOR)
        # LEAP palm plate, from the finger bases at q = 0 (fixed in the palm frame).
        bases = leap_skeleton(self._hand_model, np.zeros(16))[1].reshape(4, 5, 3)[:, 0]
        lo, hi = bases.min(0) - np.array([0.012, 0.012, 0.012]), bases.max(0) + np.array([0.0, 0.012, 0.0])
        lo[2], hi[2] = bases[:, 2].mean() - 0.014, bases[:, 2].mean() + 0.008
        scene.add_box("/leap/palm", color=_LEAP_COLOR, dimensions=tuple(hi - lo), position=tuple((hi + lo) / 2),
                      cast_shadow=False, receive_shadow=False)  # fmt: skip
        segs, pts = leap_skeleton(self._hand_model, np.zeros(16))
        self._leap_skel = CapsuleSkeleton(
            scene, "/leap/skeleton", segs, pts, 0.0085, _LEAP_COLOR, joint_color=_LEAP_JOINT_COLOR
        )
        segs, pts = leap_skeleton(self._hand_model, np.asarray(REFERENCE_Q["open"]))
        self._ghost = CapsuleSkeleton(scene, "/leap/ghost", segs, pts, 0.0105, _GHOST_COLOR, opacity=0.3)
        self._targets = self._spheres(scene, "/leap/targets", self._live_cal.palm.apply(tips[GLOVE_TIP_OF_LEAP_FINGER]),
                                      0.006, _TARGET_COLOR)  # fmt: skip

    @staticmethod
    def _spheres(
        scene: Any, name: str, points: NDArray[np.float64], radius_m: float, color: tuple[int, int, int]
    ) -> Any:
        V, F = CapsuleSkeleton._SPH
        return scene.add_batched_meshes_simple(
            name, V, F, batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(points), 1)), batched_positions=points,
            batched_scales=np.full(len(points), radius_m), batched_colors=color, cast_shadow=False,
            receive_shadow=False, lod="off",
        )  # fmt: skip

    def _push_scene(self, snap: StateSnapshot) -> None:
        sample = self._latest
        if sample is not None and sample is not self._drawn_sample:
            self._drawn_sample = sample
            self._glove_skel.update(*glove_skeleton(self._human, sample.ergonomics))
            self._glove_tips.batched_positions = np.asarray(sample.tips, dtype=np.float32)
            self._leap_skel.update(*leap_skeleton(self._hand_model, self._q_live))
            self._targets.batched_positions = self._live_cal.palm.apply(
                np.asarray(sample.tips)[GLOVE_TIP_OF_LEAP_FINGER]
            ).astype(np.float32)
        key = (snap.step, snap.show_ghost)
        if key != self._ghost_key:
            self._ghost_key = key
            if snap.show_ghost:
                self._ghost.update(*leap_skeleton(self._hand_model, np.asarray(REFERENCE_Q[snap.step])))
            self._ghost.visible = snap.show_ghost

    # ---------------------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        gui = self._server.gui
        st = self.state
        h = self._gui
        h["status"] = gui.add_markdown("starting ...")
        with gui.add_folder("Calibration wizard"):
            h["steps"] = gui.add_markdown("")
            h["target"] = gui.add_button_group("Target posture", list(CALIBRATION_POSTURES))
            h["target"].on_click(lambda e: st.set_step(str(e.target.value)))
            h["ghost"] = gui.add_checkbox("Show target on LEAP", initial_value=True)
            h["ghost"].on_update(lambda e: st.set_show_ghost(bool(e.target.value)))
            h["progress"] = gui.add_progress_bar(0.0, visible=False)
            for p in CALIBRATION_POSTURES:
                b = gui.add_button(f"Capture {p}", icon=None, hint=f"hold {POSTURE_TITLES[p]} still")
                b.on_click(lambda _e, p=p: st.request("capture", p))
                h[f"capture_{p}"] = b
            h["fit"] = gui.add_button("Fit calibration", disabled=True, color="green")
            h["fit"].on_click(lambda _e: st.request("fit"))
            h["report"] = gui.add_markdown("")
        with gui.add_folder("Save / load"):
            h["name"] = gui.add_text("Name", initial_value=self.config.operator)
            h["overwrite"] = gui.add_checkbox("Overwrite existing", initial_value=False)
            h["save"] = gui.add_button("Save calibration", disabled=True)
            h["save"].on_click(lambda _e: st.request("save", (str(h["name"].value), bool(h["overwrite"].value))))
            h["saved"] = gui.add_dropdown("Saved", ["(none)"], initial_value="(none)")
            h["load"] = gui.add_button("Load selected")
            h["load"].on_click(lambda _e: st.request("load", str(h["saved"].value)))
            h["refresh"] = gui.add_button("Refresh list")
            h["refresh"].on_click(lambda _e: st.request("refresh"))
        with gui.add_folder("Live test"):
            h["live"] = gui.add_markdown("")
            h["live_fitted"] = gui.add_button("Test fitted calibration live", disabled=True)
            h["live_fitted"].on_click(lambda _e: st.request("live", "fitted"))
            h["live_nominal"] = gui.add_button("Use nominal calibration")
            h["live_nominal"].on_click(lambda _e: st.request("live", "nominal"))
        if self._standin is not None:
            with gui.add_folder("Glove stand-in"):
                gui.add_markdown("No glove: these controls pose the stand-in operator hand.")
                for p, label in (("open", "Open hand"), ("half", "Half-closed hand"), ("closed", "Closed hand")):
                    b = gui.add_button(label)
                    b.on_click(lambda _e, p=p: st.set_preset(p))
                    h[f"preset_{p}"] = b
                for f, name in enumerate(GLOVE_FINGERS):
                    s = gui.add_slider(f"{name.capitalize()} curl", min=0.0, max=1.0, step=0.01, initial_value=0.0)
                    s.on_update(lambda e, f=f: st.set_curl(f, float(e.target.value)))
                    h[f"curl_{f}"] = s

    def _set(self, key: str, attr: str, value: Any) -> None:
        """Assign a GUI handle attribute only when it changed (no redundant messages)."""
        if self._gui_last.get((key, attr), object()) != value:
            self._gui_last[(key, attr)] = value
            setattr(self._gui[key], attr, value)

    def _push_gui(self, snap: StateSnapshot) -> None:
        glove = "stand-in" if self._standin is not None else self.config.glove_address
        rate = f"{round(snap.glove_rate_hz / 5) * 5:.0f} Hz" if snap.glove_rate_hz > 0 else "**no samples**"
        self._set("status", "content", f"**Status:** {snap.message}  \nGlove ({glove}): {rate}")
        rows = []
        for i, p in enumerate(CALIBRATION_POSTURES, start=1):
            res = snap.last_capture if snap.last_capture is not None and snap.last_capture.posture == p else None
            if snap.capture_phase in ("settling", "recording") and snap.capture_posture == p:
                mark = "get ready ..." if snap.capture_phase == "settling" else "recording: hold still"
            elif res is not None and not res.accepted:
                mark = "rejected: " + res.reason
                if p in snap.accepted:
                    mark += " (the earlier accepted capture is kept)"
            elif p in snap.accepted:
                acc = self.state.accepted_captures()[p].stillness
                mark = f"accepted ({acc.joint_range_deg:.1f} deg, {acc.tip_motion_mm:.1f} mm)"
            else:
                mark = "not captured"
            rows.append(f"{i}. **{POSTURE_TITLES[p]}**: {mark}")
        step = snap.step
        hold = self.config.capture.settle_s + self.config.capture.window_s
        self._set(
            "steps", "content",
            f"**Target: {POSTURE_TITLES[step]}** (green ghost on the LEAP Hand). {POSTURE_HINTS[step]} "
            f"Then click *Capture {step}* and hold still for {hold:.1f} s.\n\n" + "\n".join(rows),
        )  # fmt: skip
        self._set("ghost", "value", snap.show_ghost)
        active = snap.capture_phase in ("settling", "recording")
        self._set("progress", "visible", active)
        self._set("progress", "value", round(100 * snap.capture_progress))
        self._set("fit", "disabled", len(snap.accepted) < len(CALIBRATION_POSTURES))
        self._set("save", "disabled", snap.fitted is None)
        self._set("live_fitted", "disabled", snap.fitted is None)
        self._set("live", "content", f"The LEAP Hand follows the glove through: **{snap.live_name}**")
        self._set("report", "content", self._report_markdown(snap))
        self._sync_saved_dropdown(snap.saved)

    def _sync_saved_dropdown(self, saved: tuple[str, ...] | None = None, select: str | None = None) -> None:
        options = (self.state.snapshot().saved if saved is None else saved) or ("(none)",)
        if self._gui_last.get(("saved", "options")) != options:
            self._gui_last[("saved", "options")] = options
            self._gui["saved"].options = options
        if select is not None and select in options:
            self._gui["saved"].value = select

    def _report_markdown(self, snap: StateSnapshot) -> str:
        if snap.fit_report is None:
            rep = self._live_cal.report
            if snap.live_name.endswith("(loaded)") and rep:
                deg = ", ".join(rep.get("degenerate_joints", [])) or "none"
                rms = rep.get("palm_rms_mm")
                rms_s = f"{rms:.1f} mm" if isinstance(rms, int | float) else "n/a"
                return (
                    f"Loaded calibration of *{self._live_cal.operator}*: palm residual rms {rms_s}; degenerate: {deg}"
                )
            return ""
        return "```\n" + snap.fit_report.format() + "\n```"

    def _sync_sliders(self) -> None:
        if self._standin is None:
            return
        got = self.state.take_curls(self._seen_curls)
        if got is None:
            return
        version, curls, dirty = got
        self._seen_curls = version
        self._standin.set_ergonomics(curl_ergonomics(curls, self._human))
        if dirty:
            for f, c in enumerate(curls):
                self._gui[f"curl_{f}"].value = c  # fires the slider callback with the same value: no change

    # ---------------------------------------------------------------------------- worker

    def _run(self) -> None:
        period = 1.0 / self.config.poll_rate_hz
        scene_period = 1.0 / self.config.scene_rate_hz
        next_tick = time.monotonic()
        last_push = -math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._tick(now)
                if now - last_push >= scene_period:
                    last_push = now
                    snap = self.state.snapshot()
                    with self._server.atomic():
                        self._push_scene(snap)
                        self._push_gui(snap)
                    self.state.update(scene_pushes=snap.scene_pushes + 1)
                self._started.set()
            except Exception as exc:  # the page must stay up whatever one tick did
                log.exception("calibration worker tick failed")
                self.worker_error = f"{type(exc).__name__}: {exc}"
                self.state.update(message=f"internal error: {self.worker_error}")
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -5 * period:
                next_tick = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def _tick(self, now: float) -> None:
        self._sync_sliders()
        for kind, payload in self.state.take_requests():
            self._handle(kind, payload, now)
        assert self._glove is not None and self._retargeter is not None
        sample = self._glove.poll()
        if sample is not None:
            self._latest = sample
            self._rate_window.append(now)
            self._capture.add(sample)
            res = self._retargeter.retarget(sample)
            if res.ok:
                self._q_live = res.q
        while self._rate_window and now - self._rate_window[0] > 1.0:
            self._rate_window.popleft()
        phase = self._capture.tick(now)
        if phase == "done" and self._capture.result is not None:
            self._on_capture_done(self._capture.result)
            self._capture.cancel()
            phase = "idle"
        self.state.update(
            samples=self.state.samples + (sample is not None),
            glove_rate_hz=float(len(self._rate_window)),
            capture_phase=phase,
            capture_progress=self._capture.progress(now),
        )

    def _handle(self, kind: str, payload: Any, now: float) -> None:
        try:
            if kind == "capture":
                self._capture.start(str(payload), now)
                self.state.update(step=payload, capture_posture=payload, capture_phase="settling",
                                  message=f"capturing {POSTURE_TITLES[payload]}: get into the posture ...")  # fmt: skip
            elif kind == "fit":
                self._fit()
            elif kind == "save":
                name, overwrite = payload
                self._save(name, overwrite)
            elif kind == "load":
                self._load(str(payload))
            elif kind == "live":
                self._go_live(str(payload))
            elif kind == "refresh":
                self._refresh_saved()
            else:
                raise InvalidInputError(f"unknown request {kind!r}")
        except WhirlError as exc:
            self.state.update(message=f"{kind} failed: {exc}")

    def _on_capture_done(self, result: CaptureResult) -> None:
        p = result.posture
        if result.accepted:
            accepted = {**self.state.accepted_captures(), p: result}
            missing = [q for q in CALIBRATION_POSTURES if q not in accepted]
            nxt = missing[0] if missing else p
            msg = f"{POSTURE_TITLES[p]} accepted ({result.stillness.n_samples} samples)"
            msg += f"; next: {POSTURE_TITLES[nxt]}" if missing else "; all three captured: click Fit calibration"
            self.state.update(accepted=accepted, last_capture=result, step=nxt, message=msg)
        else:
            self.state.update(
                last_capture=result, message=f"{POSTURE_TITLES[p]} rejected: {result.reason}; capture again"
            )

    def _fit(self) -> None:
        caps = self.state.accepted_captures()
        missing = [p for p in CALIBRATION_POSTURES if p not in caps]
        if missing:
            self.state.update(message=f"fit: capture {', '.join(missing)} first")
            return
        trajs = {p: r.trajectory for p, r in caps.items() if r.trajectory is not None}
        cal, report = fit_calibration(trajs, operator=self.config.operator, hand=self._hand_model)
        self.state.update(
            fitted=cal, fit_report=report, saved_path=None,
            message=f"fitted: palm residual rms {report.palm_rms_mm:.1f} mm, "
            f"{len(report.degenerate_joints)} degenerate joint(s); save it or test it live",
        )  # fmt: skip

    def _save(self, name: str, overwrite: bool) -> None:
        cal = self.state.snapshot().fitted
        if cal is None:
            self.state.update(message="save: fit a calibration first")
            return
        if not NAME_PATTERN.match(name):
            self.state.update(
                message=f"save: the name must be letters, digits, '_', '-' or '.', 1-64 characters; got {name!r}"
            )
            return
        path = self.config.output_dir / f"{name}.json"
        if path.exists() and not overwrite:
            self.state.update(message=f"save: {path} exists; pick another name or tick Overwrite existing")
            return
        cal = replace(cal, operator=name)
        written = cal.save(path)  # (makes the folder; OutputPathError where it cannot)
        Calibration.load(written)  # what we wrote must read back
        self.state.update(fitted=cal, saved_path=written, message=f"saved {written}")
        if self.state.snapshot().live_name.startswith("fitted"):
            self.state.update(live_name=f"{name} (saved)")
        self._refresh_saved()
        self._sync_saved_dropdown(select=name)

    def _load(self, name: str) -> None:
        if name not in self.state.snapshot().saved:
            self.state.update(message=f"load: no saved calibration {name!r} in {self.config.output_dir}")
            return
        path = self.config.output_dir / f"{name}.json"
        cal = Calibration.load(path)
        self._set_live(cal, f"{name} (loaded)")
        self.state.update(fit_report=None, message=f"loaded {path}; the LEAP Hand now follows it")

    def _go_live(self, which: str) -> None:
        if which == "nominal":
            self._set_live(Calibration.nominal(), "nominal")
            self.state.update(message="live: nominal calibration")
            return
        cal = self.state.snapshot().fitted
        if cal is None:
            self.state.update(message="live: fit a calibration first")
            return
        self._set_live(
            cal,
            f"fitted ({cal.operator}, unsaved)"
            if self.state.snapshot().saved_path is None
            else f"{cal.operator} (saved)",
        )
        self.state.update(message="live: the LEAP Hand follows the glove through the new calibration")

    def _set_live(self, cal: Calibration, name: str) -> None:
        self._retargeter = make_retargeter(self.config.method, cal, self._hand_model)
        self._live_cal = cal
        self._drawn_sample = None
        self.state.update(live_name=name)

    def _refresh_saved(self) -> None:
        folder = self.config.output_dir
        names = (
            tuple(sorted(p.stem for p in folder.glob("*.json") if NAME_PATTERN.match(p.stem)))
            if folder.is_dir()
            else ()
        )
        self.state.update(saved=names)


__all__ = [
    "DEFAULT_OUTPUT_DIR",
    "CalibrationApp",
    "CalibrationAppConfig",
    "CalibrationState",
    "CapsuleSkeleton",
    "StateSnapshot",
    "curl_ergonomics",
    "glove_joint_points",
    "glove_skeleton",
    "leap_skeleton",
    "segment_instances",
]
