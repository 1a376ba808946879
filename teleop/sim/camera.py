"""A simulated camera: any MJCF camera of the `SimRig` scene rendered offscreen and JPEG-encoded.

Threading (the control loop must not feel it): the loop thread calls `SimCamera.capture(now)` once per
tick, right after `rig.advance(now)`. At most `fps` times a second that copies the kinematic state
(``qpos``, ``mocap_pos``, ``mocap_quat``, ``time``: a few hundred bytes) into a preallocated buffer under
a lock and wakes the render thread; every other call is a float compare. The render thread owns its
own `MjData`, GL context and `MjrContext`: it copies the snapshot in, recomputes the kinematics
(`mj_kinematics` + `mj_camlight`; `mj_fwdPosition` when the model has tendons or flexes), renders
(`mjv_updateScene`, `mjr_render`, `mjr_readPixels`) and encodes with simplejpeg. Those MuJoCo calls
and the encoder release the GIL (measured: a pure-Python counter in another thread keeps its speed
while they run, and a loop with the renderer in a separate process keeps most of the jitter), so
the loop competes with the renderer for CPU cores, not for the interpreter. On a GPU that is nothing;
with Mesa's llvmpipe (CPU rendering, e.g. CI) the default one-rasterizer-thread-per-core oversubscribes
a small machine, so `SimCameraConfig.llvmpipe_threads` (default 1) sets ``LP_NUM_THREADS`` and the
render thread runs at a lower priority (`SimCameraConfig.nice`). Measured numbers: tests/test_camera.py.

On a simulated clock (`SimCameraConfig.lockstep`, set by `teleop.devices`) `capture` waits for its frame
instead, so the loop reads it on the same tick: the recording holds every frame, at exact simulated times.

Capture times follow absolute deadlines ``t_first + k / fps`` (a tick within 10 % of a period of the
deadline takes it), so the average rate is exactly `fps` on the loop's 120 Hz grid. If a capture
arrives while the render thread has not yet picked up the previous one, the older is replaced and
counted as dropped (``"busy"``); a frame that `read()` never took before the next one was encoded is
counted as ``"unread"``.

GL backend: MuJoCo picks its default context class from ``MUJOCO_GL`` when ``mujoco`` is first imported
(before this module can set anything), and the default on Linux is GLFW, which needs a display. So
`SimCamera` does not use `mujoco.Renderer`; it creates the context itself: ``MUJOCO_GL`` when that names
egl, osmesa or glfw, else EGL (headless; the GPU's driver or Mesa's llvmpipe on CPU). Callers set no
environment variables.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, get_args

import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.camera import Camera, CameraFrame, CameraStats
from teleop.errors import DeviceConnectionError, DeviceError, DeviceTimeoutError
from teleop.sim.rig import SimRig
from teleop.timing import renice_this_thread

GLBackend = Literal["auto", "egl", "osmesa", "glfw"]
GL_BACKENDS: tuple[str, ...] = get_args(GLBackend)

#: What to install when no GL context can be created (Debian/Ubuntu).
RENDER_HINT = (
    "headless rendering needs EGL: `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri` (Mesa, also "
    "works without a GPU) or the NVIDIA driver's libEGL_nvidia, plus PyOpenGL; SimCamera uses "
    "MUJOCO_GL=egl unless MUJOCO_GL names another backend (egl, osmesa, glfw)"
)

_TIMING_RING = 1024  # frames of render/encode timings kept for `frame_times()`
_MAX_GEOM = 10000  # visual geoms in the MjvScene (mujoco.Renderer's default)
_GL_INIT_LOCK = threading.Lock()  # EGL display initialisation is global state in mujoco.egl


@dataclass(frozen=True)
class SimCameraConfig:
    """A simulated camera. `camera` is the MJCF camera's name in the scene; `name` the stream name
    frames carry (default: `camera`; e.g. ``SimCameraConfig(camera="front", name="third_person")``)."""

    camera: str = "front"
    name: str | None = None
    width: int = 160  # [px] (4:3 like the RealSense streams; small enough for a 30 Hz recorder)
    height: int = 120  # [px]
    fps: float = 30.0  # [Hz] capture rate (the real rig's D405/D435 stream at 30 Hz)
    jpeg_quality: int = 80  # [1, 100]
    shadows: bool = False  # shadow maps: free on a GPU, ~90 ms a frame on Mesa's llvmpipe (CPU)
    reflections: bool = False  # reflective floor: a second scene pass
    #: Rasterizer threads of Mesa's software renderer (llvmpipe), set as LP_NUM_THREADS unless that is
    #: already set, before the first GL context of the process; None: Mesa's default (one per core),
    #: which starves the control loop on small machines (see the module docstring). No effect on a GPU.
    llvmpipe_threads: int | None = 1
    nice: int = 10  # added to the render thread's niceness (Linux; inherited by llvmpipe's threads); 0: leave
    backend: GLBackend = "auto"  # "auto": MUJOCO_GL if it names a backend, else "egl"
    #: A simulated clock's camera (`teleop.devices` sets it there): `capture` waits until its frame is encoded,
    #: so `read` hands it out on the same tick and none is dropped (the loop blocks; no simulated time passes).
    lockstep: bool = False
    connect_timeout_s: float = 10.0  # [s] for the render thread to create its GL context
    frame_timeout_s: float = 10.0  # [s] lockstep: for a capture's frame (a render thread that stalls raises)
    stop_timeout_s: float = 2.0  # [s] for the render thread to finish its frame on disconnect

    def __post_init__(self) -> None:
        if not isinstance(self.camera, str) or not self.camera:
            raise ConfigError(f"camera must be a non-empty MJCF camera name, got {self.camera!r}")
        if self.name is not None and (not isinstance(self.name, str) or not self.name):
            raise ConfigError(f"name must be a non-empty string or None, got {self.name!r}")
        for field_name in ("width", "height"):
            v = getattr(self, field_name)
            if not isinstance(v, int) or isinstance(v, bool) or not 16 <= v <= 4096:
                raise ConfigError(f"{field_name} must be an int in [16, 4096] px, got {v!r}")
        if not (isinstance(self.fps, int | float) and math.isfinite(self.fps) and 0.1 <= self.fps <= 120.0):
            raise ConfigError(f"fps must be in [0.1, 120] Hz, got {self.fps!r}")
        q = self.jpeg_quality
        if not isinstance(q, int) or isinstance(q, bool) or not 1 <= q <= 100:
            raise ConfigError(f"jpeg_quality must be an int in [1, 100], got {q!r}")
        if not all(isinstance(v, bool) for v in (self.shadows, self.reflections, self.lockstep)):
            raise ConfigError("shadows, reflections and lockstep must be bools")
        lp = self.llvmpipe_threads
        if lp is not None and (not isinstance(lp, int) or isinstance(lp, bool) or not 0 <= lp <= 64):
            raise ConfigError(f"llvmpipe_threads must be None or an int in [0, 64], got {lp!r}")
        if not isinstance(self.nice, int) or isinstance(self.nice, bool) or not 0 <= self.nice <= 19:
            raise ConfigError(f"nice must be an int in [0, 19], got {self.nice!r}")
        if self.backend not in GL_BACKENDS:
            raise ConfigError(f"backend must be one of {list(GL_BACKENDS)}, got {self.backend!r}")
        if not 0.1 <= self.connect_timeout_s <= 120.0:
            raise ConfigError(f"connect_timeout_s must be in [0.1, 120] s, got {self.connect_timeout_s}")
        if not 0.1 <= self.frame_timeout_s <= 120.0:
            raise ConfigError(f"frame_timeout_s must be in [0.1, 120] s, got {self.frame_timeout_s}")
        if not 0.1 <= self.stop_timeout_s <= 60.0:
            raise ConfigError(f"stop_timeout_s must be in [0.1, 60] s, got {self.stop_timeout_s}")

    @property
    def stream_name(self) -> str:
        return self.name if self.name is not None else self.camera

    @property
    def period_s(self) -> float:
        return 1.0 / self.fps


def camera_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The names of the model's cameras, in id order (unnamed cameras are skipped)."""
    names = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam))
    return tuple(n for n in names if n)


def resolve_backend(backend: GLBackend = "auto") -> str:
    """The GL backend `SimCamera` uses: `backend`, or for "auto" ``MUJOCO_GL`` if it names one, else "egl"."""
    if backend != "auto":
        return backend
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    return env if env in ("egl", "osmesa", "glfw") else "egl"


def _gl_context_class(backend: str) -> Any:
    """Import the backend's GLContext class (mujoco's own wrappers); raises DeviceConnectionError."""
    try:
        if backend == "egl":
            from mujoco.egl import GLContext as EglContext

            return EglContext
        if backend == "osmesa":
            from mujoco.osmesa import GLContext as OsmesaContext

            return OsmesaContext
        from mujoco.glfw import GLContext as GlfwContext

        return GlfwContext
    except Exception as exc:  # ImportError (no PyOpenGL / libEGL), OSError, AttributeError from ctypes
        raise DeviceConnectionError(f"cannot load the {backend} GL backend ({exc}); {RENDER_HINT}") from exc


class SimCamera(Camera):
    """One MJCF camera of `rig`'s scene as a `Camera` (see the module docstring for the threading).

    ``SimCamera(rig, SimCameraConfig(camera="front"))``; `connect()` starts the render thread (and raises
    `DeviceConnectionError` with an install hint when no GL context can be created); the loop calls
    `capture(now)` after each `rig.advance(now)`; the recorder calls `read()`. Raises `ConfigError` at
    construction for a camera the scene does not have (listing the ones it has) or a size larger than
    the model's offscreen buffer.
    """

    def __init__(self, rig: SimRig, config: SimCameraConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else SimCameraConfig()
        self.name = self.config.stream_name
        self._rig = rig
        model = rig.model
        self._model = model
        self._cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.config.camera)
        if self._cam_id < 0:
            raise ConfigError(
                f"the scene has no camera {self.config.camera!r}; its cameras: {list(camera_names(model))}"
            )
        off_w, off_h = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
        if self.config.width > off_w or self.config.height > off_h:
            raise ConfigError(
                f"camera size {self.config.width}x{self.config.height} px exceeds the model's offscreen buffer "
                f"{off_w}x{off_h} (raise spec.visual.global_.offwidth/offheight in the scene)"
            )
        self._full_forward = model.ntendon > 0 or model.nflex > 0
        # Snapshot buffers (loop thread writes, render thread reads; both under `_cond`).
        self._cond = threading.Condition(threading.Lock())
        self._snap_qpos = np.zeros(model.nq)
        self._snap_mocap_pos = np.zeros((model.nmocap, 3))
        self._snap_mocap_quat = np.zeros((model.nmocap, 4))
        self._snap_time = 0.0  # [s] sim time
        self._snap_t = 0.0  # [s] loop time of the capture
        self._snap_seq = 0
        self._pending = False
        self._stop = False
        # Output (render thread writes, read() takes; under `_cond` too: both sides hold it for microseconds).
        self._frame: CameraFrame | None = None
        self._stats = CameraStats()
        self._error: BaseException | None = None
        self._times = np.zeros((_TIMING_RING, 2))  # [s] render, encode per frame (ring)
        self._n_times = 0
        # Capture pacing (loop thread only).
        self._next_capture: float | None = None
        self._period = self.config.period_s
        self._slack = 0.1 * self._period
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._init_error: BaseException | None = None

    # --- Device -----------------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            import simplejpeg
        except ImportError as exc:
            raise DeviceConnectionError(f"camera {self.name!r} needs simplejpeg: pip install simplejpeg") from exc
        if self.config.llvmpipe_threads is not None:
            os.environ.setdefault("LP_NUM_THREADS", str(self.config.llvmpipe_threads))
        gl_cls = _gl_context_class(resolve_backend(self.config.backend))
        with self._cond:
            self._stop = False
            self._pending = False
            self._frame = None
            self._error = None
            self._stats = CameraStats()
            self._n_times = 0
        self._next_capture = None
        self._ready.clear()
        self._init_error = None
        thread = threading.Thread(
            target=self._run, args=(gl_cls, simplejpeg.encode_jpeg), name=f"sim-camera-{self.name}", daemon=True
        )
        thread.start()
        if not self._ready.wait(self.config.connect_timeout_s):
            self._stop_thread(thread)
            raise DeviceConnectionError(
                f"camera {self.name!r}: no GL context after {self.config.connect_timeout_s} s; {RENDER_HINT}"
            )
        if self._init_error is not None:
            thread.join(self.config.stop_timeout_s)
            exc = self._init_error
            raise DeviceConnectionError(f"camera {self.name!r} cannot render ({exc}); {RENDER_HINT}") from exc
        self._thread = thread

    def _disconnect(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop_thread(thread)

    def _stop_thread(self, thread: threading.Thread) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        thread.join(self.config.stop_timeout_s)
        if thread.is_alive():
            raise DeviceTimeoutError(
                f"camera {self.name!r}: the render thread did not stop within {self.config.stop_timeout_s} s"
            )

    # --- Camera -----------------------------------------------------------------------------------

    def capture(self, now: float) -> None:
        """Snapshot the rig's state for a frame if one is due at `now` (loop time [s]); see the module
        docstring. Call it from the thread that steps the rig, after `advance(now)`."""
        self._require_connected()
        nxt = self._next_capture
        if nxt is not None and now + self._slack < nxt:
            return
        # Absolute deadlines; after a stall, restart the grid at `now` instead of bunching captures.
        self._next_capture = now + self._period if nxt is None or now >= nxt + self._period else nxt + self._period
        data = self._rig.data
        with self._cond:
            if self._pending:
                self._stats.drop("busy")
            np.copyto(self._snap_qpos, data.qpos)
            if self._snap_mocap_pos.size:
                np.copyto(self._snap_mocap_pos, data.mocap_pos)
                np.copyto(self._snap_mocap_quat, data.mocap_quat)
            self._snap_time = float(data.time)
            self._snap_t = now
            self._snap_seq = self._stats.captured
            self._stats.captured += 1
            self._pending = True
            self._cond.notify_all()
            if self.config.lockstep:  # wait for this capture's frame (or the render thread's failure)
                target = self._stats.captured
                while self._stats.encoded < target and self._error is None and self._thread is not None:
                    if not self._cond.wait(self.config.frame_timeout_s):
                        raise DeviceTimeoutError(
                            f"camera {self.name!r}: no frame within {self.config.frame_timeout_s} s (lockstep)"
                        )

    def read(self) -> CameraFrame | None:
        self._require_connected()
        with self._cond:
            if self._error is not None:
                exc = self._error
                raise DeviceError(f"camera {self.name!r}: the render thread failed: {exc!r}") from exc
            frame, self._frame = self._frame, None
            if frame is not None:
                self._stats.read += 1
        return frame

    @property
    def stats(self) -> CameraStats:
        with self._cond:
            return self._stats.copy()

    def frame_times(self) -> NDArray[np.float64]:
        """Per-frame durations `(n, 2)` [s]: (render incl. kinematics and readback, JPEG encode), the
        last up to 1024 frames in order (for benchmarks)."""
        with self._cond:
            n = self._n_times
            if n <= _TIMING_RING:
                return self._times[:n].copy()
            k = n % _TIMING_RING
            return np.concatenate([self._times[k:], self._times[:k]])

    # --- render thread ----------------------------------------------------------------------------

    def _run(self, gl_cls: Any, encode_jpeg: Any) -> None:
        cfg, model = self.config, self._model
        w, h = cfg.width, cfg.height
        gl: Any = None
        con: mujoco.MjrContext | None = None
        try:
            if cfg.nice:
                renice_this_thread(cfg.nice)
            with _GL_INIT_LOCK:
                gl = gl_cls(w, h)
                gl.make_current()
                con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
            scn = mujoco.MjvScene(model, maxgeom=_MAX_GEOM)
            scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = cfg.shadows
            scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = cfg.reflections
            opt = mujoco.MjvOption()
            pert = mujoco.MjvPerturb()
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = self._cam_id
            rect = mujoco.MjrRect(0, 0, w, h)
            d = mujoco.MjData(model)
            raw = np.zeros((h, w, 3), dtype=np.uint8)  # bottom row first (OpenGL)
            rgb = np.zeros((h, w, 3), dtype=np.uint8)
        except BaseException as exc:
            self._init_error = exc
            self._ready.set()
            self._free(gl, con)
            return
        self._ready.set()
        try:
            while True:
                with self._cond:
                    while not self._pending and not self._stop:
                        self._cond.wait()
                    if self._stop:
                        return
                    np.copyto(d.qpos, self._snap_qpos)
                    if self._snap_mocap_pos.size:
                        np.copyto(d.mocap_pos, self._snap_mocap_pos)
                        np.copyto(d.mocap_quat, self._snap_mocap_quat)
                    d.time = self._snap_time
                    t, seq = self._snap_t, self._snap_seq
                    self._pending = False
                t0 = time.perf_counter()
                if self._full_forward:
                    mujoco.mj_fwdPosition(model, d)
                else:
                    mujoco.mj_kinematics(model, d)
                    mujoco.mj_camlight(model, d)
                mujoco.mjv_updateScene(model, d, opt, pert, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
                mujoco.mjr_render(rect, scn, con)
                mujoco.mjr_readPixels(raw, None, rect, con)
                np.copyto(rgb, raw[::-1])
                t1 = time.perf_counter()
                jpeg = encode_jpeg(rgb, quality=cfg.jpeg_quality, colorspace="RGB")
                t2 = time.perf_counter()
                frame = CameraFrame(t=t, name=self.name, width=w, height=h, format="jpeg", data=jpeg, seq=seq)
                with self._cond:
                    if self._frame is not None:
                        self._stats.drop("unread")
                    self._frame = frame
                    self._stats.encoded += 1
                    self._times[self._n_times % _TIMING_RING] = (t1 - t0, t2 - t1)
                    self._n_times += 1
                    self._cond.notify_all()  # (a lockstep `capture` waits for it)
        except BaseException as exc:
            with self._cond:
                self._error = exc
                self._cond.notify_all()
        finally:
            self._free(gl, con)

    @staticmethod
    def _free(gl: Any, con: mujoco.MjrContext | None) -> None:
        try:
            if con is not None:
                con.free()
        finally:
            if gl is not None:
                gl.free()


__all__ = ["GL_BACKENDS", "RENDER_HINT", "GLBackend", "SimCamera", "SimCameraConfig", "camera_names", "resolve_backend"]
