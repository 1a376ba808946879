"""Choose and open the rig's devices: each one real or its stand-in, the robot simulated or real.

`open_devices(config, stack)` connects everything into an `ExitStack` (closed in reverse order, also
on errors) and returns a `Devices` bundle. Stand-ins are the honest lowest level: the glove stand-in is
a ZeroMQ PUSH socket on loopback speaking the Manus bridge's format to the real `ManusZmqGlove`, the
SpaceMouse stand-in feeds raw HID reports to pyspacemouse under the real `SpaceMouseDriver`, the pedal
stand-in injects evdev events into the real `EvdevPedal`. Cameras: the simulator's (`teleop.sim.camera`), or
RealSense devices through `teleop.realsense`, whose stand-in is the SDK itself (`teleop.realsense_emulator`).

With a simulated clock (`open_devices(..., clock=SimulatedClock())`, faster-than-real-time experiments) every
driver stamps and debounces on that clock, and the glove stand-in is the in-process `LiveGlovePublisher` in
lock-step (`Devices.glove_live`, posture in `Devices.glove_posture`): whoever plays the operator calls
`Devices.publish_glove(now)` once per tick, which sends one frame and waits until the driver's socket has it.
Real devices cannot run on a simulated clock.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from typing import Literal, get_args

from retarget.errors import ConfigError
from teleop.camera import Camera
from teleop.clock import Clock
from teleop.errors import DeviceConnectionError, DeviceTimeoutError
from teleop.glove.live_standin import GlovePostureState, LiveGlovePublisher
from teleop.glove.manus_zmq import ManusZmqConfig, ManusZmqGlove
from teleop.glove.standin_process import GlovePublisherProcess
from teleop.interfaces import Glove, Pedal, Robot, SpaceMouse
from teleop.pedal import EvdevPedal, PedalConfig
from teleop.pedal_standin import InjectedInputDevice
from teleop.spacemouse import SpaceMouseConfig, SpaceMouseDriver
from teleop.spacemouse_standin import ScriptedSpaceMouse

RobotChoice = Literal["sim", "real"]
DeviceChoice = Literal["standin", "real"]
#: Cameras: "sim" renders the simulator's MJCF cameras; "realsense" opens RealSense devices (pyrealsense2);
#: "emulated" runs the same RealSense driver on the SDK stand-in (test-pattern images); "auto": sim with the
#: simulated robot, realsense with the real one.
CameraChoice = Literal["auto", "sim", "realsense", "emulated"]
ROBOTS: tuple[str, ...] = get_args(RobotChoice)
DEVICE_CHOICES: tuple[str, ...] = get_args(DeviceChoice)
CAMERA_CHOICES: tuple[str, ...] = get_args(CameraChoice)


@dataclass(frozen=True)
class DevicesConfig:
    robot: RobotChoice = "sim"
    glove: DeviceChoice = "standin"
    spacemouse: DeviceChoice = "standin"
    pedal: DeviceChoice = "standin"
    glove_config: ManusZmqConfig = field(default_factory=ManusZmqConfig)
    spacemouse_config: SpaceMouseConfig = field(default_factory=SpaceMouseConfig)
    pedal_config: PedalConfig = field(default_factory=PedalConfig)
    hand_port: str = "/dev/ttyUSB0"  # real robot: the LEAP Hand's U2D2
    franka_host: str = "172.16.0.2"  # real robot: the FR3's FCI address
    sim_meshes: Literal["primitive", "menagerie"] = "primitive"
    glove_seed: int = 0  # stand-in glove: the synthetic operator's hand
    replay: str | None = None  # a session file: its glove, SpaceMouse and pedal streams replace the devices
    cameras: tuple[str, ...] = ()  # stream names to record (simulator: its cameras "wrist", "front", "side", "top")
    camera_fps: float = 30.0
    cameras_optional: bool = False  # a camera that cannot open (no EGL, unplugged) is left out with a warning
    camera_device: CameraChoice = "auto"
    camera_serials: tuple[tuple[str, str], ...] = ()  # RealSense: (stream name, serial number) per camera
    camera_size: tuple[int, int] = (640, 480)  # RealSense: (width, height) [px] of the color stream

    def __post_init__(self) -> None:
        if self.robot not in ROBOTS:
            raise ConfigError(f"robot must be one of {ROBOTS}, got {self.robot!r}")
        for name in ("glove", "spacemouse", "pedal"):
            if getattr(self, name) not in DEVICE_CHOICES:
                raise ConfigError(f"{name} must be one of {DEVICE_CHOICES}, got {getattr(self, name)!r}")
        if self.camera_device not in CAMERA_CHOICES:
            raise ConfigError(f"camera_device must be one of {CAMERA_CHOICES}, got {self.camera_device!r}")
        if self.robot == "real" and self.camera_device == "sim":
            raise ConfigError("camera_device 'sim' renders the simulator: it needs robot 'sim' (real robot: realsense)")
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"cameras must be distinct (each is one stream), got {list(self.cameras)}")
        bad = [c for c in self.cameras if not c or not all(ch.isalnum() or ch in "_-" for ch in c)]
        if bad:
            raise ConfigError(f"camera names are letters, digits, '_' or '-' (a stream's topic), got {bad}")
        if not (math.isfinite(self.camera_fps) and 1 <= self.camera_fps <= 120):
            raise ConfigError(f"camera_fps must be 1 to 120 Hz, got {self.camera_fps}")
        named = [n for n, _ in self.camera_serials]
        unknown = sorted(set(named) - set(self.cameras))
        if unknown:
            raise ConfigError(f"camera_serials names {unknown}, which are not among the cameras {list(self.cameras)}")
        if len(set(named)) != len(named):
            raise ConfigError(f"camera_serials names a camera twice: {named}")
        if self.camera_kind == "realsense" and len(self.cameras) > 1 and set(named) != set(self.cameras):
            missing = [c for c in self.cameras if c not in named]
            raise ConfigError(
                f"{len(self.cameras)} RealSense cameras need a serial each (--camera-serial NAME=SERIAL); "
                f"missing: {missing} (`whirl cameras list` shows the connected ones)"
            )
        if self.camera_kind in ("realsense", "emulated") and float(self.camera_fps) != int(self.camera_fps):
            raise ConfigError(
                f"a RealSense streams at an integer rate (15, 30, 60 Hz), got camera_fps {self.camera_fps}"
            )

    @property
    def camera_kind(self) -> str:
        """The camera driver `camera_device` resolves to: "sim", "realsense" or "emulated"."""
        if self.camera_device != "auto":
            return self.camera_device
        return "sim" if self.robot == "sim" else "realsense"


@dataclass
class Devices:
    robot: Robot
    glove: Glove
    spacemouse: SpaceMouse
    pedal: Pedal
    # The stand-ins' scripting handles (None for real devices).
    glove_publisher: GlovePublisherProcess | None = None
    spacemouse_standin: ScriptedSpaceMouse | None = None
    pedal_standin: InjectedInputDevice | None = None
    cameras: list[Camera] = field(default_factory=list)
    # Lock-step glove stand-in (simulated clock only).
    glove_live: LiveGlovePublisher | None = None
    glove_posture: GlovePostureState | None = None

    def publish_glove(self, now: float, timeout_s: float = 0.05) -> bool:
        """Lock-step glove: send the posture's next frame stamped `now` and wait until the driver can read it."""
        if self.glove_live is None:
            raise ConfigError("publish_glove needs the lock-step glove stand-in (open_devices with a simulated clock)")
        self.glove_live.step(now)
        assert isinstance(self.glove, ManusZmqGlove)
        return self.glove.wait_readable(timeout_s)


def _robot(config: DevicesConfig, task: str | None) -> Robot:
    if config.robot == "sim":
        from teleop.sim.registry import sim_scene
        from teleop.sim.rig import SimRig

        return SimRig(sim_scene(task, meshes=config.sim_meshes))
    from teleop.dynamixel.leap_hand import LeapHandConfig, LeapHandDriver
    from teleop.franka import FrankaConfig, FrankyArm
    from teleop.real_robot import RealRobot

    hand = LeapHandDriver(LeapHandConfig(port=config.hand_port))
    return RealRobot(FrankyArm(FrankaConfig(host=config.franka_host)), hand)


def _cameras(config: DevicesConfig, robot: Robot, stack: ExitStack, lockstep: bool = False) -> list[Camera]:
    if not config.cameras:
        return []
    if config.camera_kind != "sim":
        if lockstep:
            raise ConfigError("a simulated clock renders the simulator's cameras only (camera_device sim)")
        return _realsense_cameras(config, stack)
    from teleop.sim.camera import SimCamera, SimCameraConfig
    from teleop.sim.rig import SimRig

    assert isinstance(robot, SimRig)
    return _open_cameras(
        config,
        stack,
        lambda name: SimCamera(robot, SimCameraConfig(camera=name, fps=config.camera_fps, lockstep=lockstep)),
        (DeviceConnectionError,),
    )


def _open_cameras(
    config: DevicesConfig,
    stack: ExitStack,
    make: Callable[[str], Camera],
    cannot_open: tuple[type[Exception], ...] = (DeviceConnectionError, DeviceTimeoutError),
) -> list[Camera]:
    """Each of `config.cameras` made and connected into `stack`; with `cameras_optional`, one whose connect raises
    one of `cannot_open` is left out with a warning."""
    cams: list[Camera] = []
    for name in config.cameras:
        try:
            cams.append(stack.enter_context(make(name)))
        except cannot_open as exc:
            if not config.cameras_optional:
                raise
            warnings.warn(f"recording without the {name} camera: {exc}", stacklevel=3)
    return cams


def _realsense_cameras(config: DevicesConfig, stack: ExitStack) -> list[Camera]:
    """RealSense cameras, on the real SDK or its stand-in (a virtual D405 for "wrist", D435s for the others)."""
    from teleop.realsense import RealSenseCamera, RealSenseConfig
    from teleop.realsense_emulator import EmulatedDevice, EmulatedRealSense

    serials = dict(config.camera_serials)
    sdk: str | EmulatedRealSense = "pyrealsense2"
    if config.camera_kind == "emulated":
        for i, name in enumerate(config.cameras):
            serials.setdefault(name, f"{900000000000 + i}")
        sdk = EmulatedRealSense(
            tuple(
                EmulatedDevice(serials[n], "Intel RealSense D405" if n == "wrist" else "Intel RealSense D435")
                for n in config.cameras
            )
        )
    width, height = config.camera_size

    def make(name: str) -> Camera:
        cfg = RealSenseConfig(
            name=name, serial=serials.get(name), width=width, height=height, fps=int(config.camera_fps)
        )
        return RealSenseCamera(cfg, sdk=sdk)

    return _open_cameras(config, stack, make)


def open_devices(
    config: DevicesConfig, stack: ExitStack, clock: Clock | None = None, task: str | None = None
) -> Devices:
    """Open everything `config` asks for; `task` picks the simulator's scene (its objects), `clock` the
    drivers' time base (None: wall clock)."""
    if clock is not None and clock.simulated:
        return _open_lockstep(config, stack, clock, task)
    robot = stack.enter_context(_robot(config, task))
    cameras = _cameras(config, robot, stack)
    if config.replay is not None:
        from teleop.replay import open_replay

        g, sm, pd, _ = open_replay(config.replay)
        devs = Devices(robot, stack.enter_context(g), stack.enter_context(sm), stack.enter_context(pd))
        devs.cameras = cameras
        return devs
    publisher = None
    glove_config = config.glove_config
    if config.glove == "standin":
        publisher = stack.enter_context(GlovePublisherProcess(seed=config.glove_seed, fmt="bridge"))
        glove_config = ManusZmqConfig(address=publisher.endpoint, bind=False, hand="right")
    glove = stack.enter_context(ManusZmqGlove(glove_config))
    sm_standin = ScriptedSpaceMouse() if config.spacemouse == "standin" else None
    if sm_standin is not None:
        spacemouse: SpaceMouse = SpaceMouseDriver(config.spacemouse_config, opener=sm_standin)
    else:
        spacemouse = SpaceMouseDriver(config.spacemouse_config)
    stack.enter_context(spacemouse)
    pedal_standin = InjectedInputDevice(key=config.pedal_config.key) if config.pedal == "standin" else None
    pedal = stack.enter_context(EvdevPedal(config.pedal_config, device=pedal_standin))
    return Devices(robot, glove, spacemouse, pedal, publisher, sm_standin, pedal_standin, cameras)


def _open_lockstep(config: DevicesConfig, stack: ExitStack, clock: Clock, task: str | None) -> Devices:
    if config.robot != "sim" or "real" in (config.glove, config.spacemouse, config.pedal):
        raise ConfigError("a simulated clock runs the simulator and stand-in devices only (robot sim, all stand-ins)")
    if config.replay is not None:
        raise ConfigError("a simulated clock does not support --replay")
    t = clock.now
    robot = stack.enter_context(_robot(config, task))
    cameras = _cameras(replace(config, cameras_optional=False), robot, stack, lockstep=True)
    posture = GlovePostureState("open")
    live = stack.enter_context(_Opened(LiveGlovePublisher(posture, seed=config.glove_seed)))
    glove_config = ManusZmqConfig(address=live.endpoint, bind=False, hand="right", format="msgpack")
    glove = stack.enter_context(ManusZmqGlove(glove_config, clock=t))
    sm_standin = ScriptedSpaceMouse(clock=t)
    spacemouse = stack.enter_context(SpaceMouseDriver(config.spacemouse_config, opener=sm_standin, clock=t))
    pedal_standin = InjectedInputDevice(key=config.pedal_config.key, clock=t)
    pedal = stack.enter_context(EvdevPedal(config.pedal_config, device=pedal_standin, clock=t))
    return Devices(robot, glove, spacemouse, pedal, None, sm_standin, pedal_standin, cameras, live, posture)


class _Opened:
    """Context manager that opens a `LiveGlovePublisher` without starting its thread, and stops it on exit."""

    def __init__(self, pub: LiveGlovePublisher) -> None:
        self.pub = pub

    def __enter__(self) -> LiveGlovePublisher:
        return self.pub.open()

    def __exit__(self, *exc: object) -> None:
        self.pub.stop()
