"""The default simulated workcell: an FR3 arm with a right LEAP Hand on its flange, a table and objects.

`build_scene()` composes it with `mujoco.MjSpec`: the arm model is the root spec, the hand spec is
attached to the arm's flange (prefix ``"hand/"``) through the adapter transform of `MountConfig`, and
the floor, table, lights, cameras and `SceneObject`s are added to the world body.

Frames and units: the world frame IS the arm base frame (x forward, y left, z up) [m]. The table top is
the plane z = 0 in front of (and under) the robot base; the floor is at z = -`TableConfig.height`.

Two variants, same kinematics, same element names (the RL-facing names are in `Scene`):

- ``meshes="primitive"`` (default): the project's own models in `teleop/sim/models/` with capsule and
  box collision geometry (fast, stable contacts, no mesh files).
- ``meshes="menagerie"``: MuJoCo Menagerie's FR3 and LEAP Hand (meshes, for visuals), loaded through
  `mujoco_menagerie` with ``MENAGERIE_ROOT`` pointing at a local copy. Its thumb axial/MCP joint
  ranges are Menagerie's (they differ from the LEAP URDF's, see `retarget/models/leap_hand_right.urdf`).

In both, robot geoms get ``contype=2, conaffinity=1``: the robot touches the table and objects
(MuJoCo's default ``contype=1, conaffinity=1``) but not itself; the arm's links get ``gravcomp=1``
(Franka's controller compensates the arm's gravity), the hand's do not (the LEAP servos don't).

Adding objects: pass instances of `SceneObject` subclasses in ``objects``; each adds its own bodies
to the world body under names prefixed by its ``name`` (see `Box`, the default cube). Later code (a
drawer with a slide joint, a brick) subclasses `SceneObject` and implements `add_to`.
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal, get_args

import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.convention import JOINT_NAMES, LEAP_FINGERS
from retarget.errors import ConfigError, ModelError

MeshSource = Literal["primitive", "menagerie"]
MESH_SOURCES: tuple[str, ...] = get_args(MeshSource)

HAND_PREFIX = "hand/"
#: Arm joint names (7,), base to flange; the actuators carry the same names.
ARM_JOINTS: tuple[str, ...] = tuple(f"fr3_joint{k}" for k in range(1, 8))
ARM_BASE_BODY = "base"
FLANGE_BODY = "fr3_link7"
#: The flange frame (Franka's link8): T_base_ee of `ArmState` is this site's pose.
FLANGE_SITE = "attachment_site"
#: For LEAP motor k (retarget.convention order), the hand body its joint moves (Menagerie body names;
#: every finger chain is flex (motor 1) then side (motor 0)).
HAND_BODY_OF_MOTOR: tuple[str, ...] = (
    "if_px", "if_bs", "if_md", "if_ds",
    "mf_px", "mf_bs", "mf_md", "mf_ds",
    "rf_px", "rf_bs", "rf_md", "rf_ds",
    "th_mp", "th_bs", "th_px", "th_ds",
)  # fmt: skip
#: Fingertip points in their distal bodies [m] (the tip frames of `retarget/models/leap_hand_right.urdf`).
TIP_POINTS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "index": ("if_ds", (0.0, -0.048, 0.015)),
    "middle": ("mf_ds", (0.0, -0.048, 0.015)),
    "ring": ("rf_ds", (0.0, -0.048, 0.015)),
    "thumb": ("th_ds", (0.0, -0.06, -0.015)),
}
#: Centre of the palm's palmar face in the palm frame [m] (site ``palm_center``).
PALM_CENTER = (-0.05, -0.035, -0.0347)
#: Centre of the palm's dorsal (back) face in the palm frame [m]: where the adapter plate sits.
PALM_DORSAL_CENTER = (-0.049, -0.0355, 0.012)

_MODELS = "models"
_ROBOT_CONTYPE = 2
_ROBOT_CONAFFINITY = 1


class HandContact:
    """Whether any LEAP hand link (a body named under `HAND_PREFIX`) touches body `body` now; the hand's body ids
    are looked up once."""

    def __init__(self, model: mujoco.MjModel, body: int) -> None:
        self.model, self.body = model, body
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]
        self.hand_bodies = frozenset(b for b, n in enumerate(names) if n.startswith(HAND_PREFIX))

    def __call__(self, data: mujoco.MjData) -> bool:
        m, body, hand = self.model, self.body, self.hand_bodies
        for c in data.contact[: data.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if (b1 == body and b2 in hand) or (b2 == body and b1 in hand):
                return True
        return False


def models_dir() -> Path:
    return Path(str(resources.files("teleop.sim") / _MODELS))


@dataclass(frozen=True)
class MountConfig:
    """The LEAP-to-FR3 adapter: a plate of `adapter_thickness` between the flange and the back of the palm.

    This is the common way the LEAP Hand is put on a Franka (a printed plate bolted to the flange and
    to the palm's dorsal mounting holes): the palm's dorsal face lies on the flange plane, centred on
    the flange axis, so the palm faces along the flange z axis (down when the arm points down) and
    the fingers point along the flange x axis rotated by `yaw` about the flange z axis. With the
    default yaw 0 and the FR3 at q7 = 0 (flange x = base x when pointing down), the fingers point
    forward, thumb to the left (+y): a top-down grasping posture.
    """

    adapter_thickness: float = 0.02  # [m] flange to the palm's dorsal face
    adapter_radius: float = 0.04  # [m] of the plate (collision + visual)
    yaw: float = 0.0  # [rad] hand rotation about the flange z axis

    def __post_init__(self) -> None:
        if not 0.0 <= self.adapter_thickness <= 0.2:
            raise ConfigError(f"adapter_thickness must be in [0, 0.2] m, got {self.adapter_thickness}")
        if not 0.0 < self.adapter_radius <= 0.1:
            raise ConfigError(f"adapter_radius must be in (0, 0.1] m, got {self.adapter_radius}")
        if not math.isfinite(self.yaw):
            raise ConfigError(f"yaw must be finite, got {self.yaw}")

    def T_flange_palm(self) -> NDArray[np.float64]:
        """Palm frame in the flange frame `(4, 4) [m]`: palm z (dorsal) = -flange z, palm x = Rz(yaw) flange x."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        Rx_pi = np.diag([1.0, -1.0, -1.0])
        R = Rz @ Rx_pi
        T = np.eye(4)
        T[:3, :3] = R
        # The dorsal centre goes to (0, 0, thickness) on the flange axis.
        T[:3, 3] = np.array([0.0, 0.0, self.adapter_thickness]) - R @ np.asarray(PALM_DORSAL_CENTER)
        return T


@dataclass(frozen=True)
class TableConfig:
    """A table whose top is the plane z = 0 of the base frame, under and in front of the robot."""

    center_xy: tuple[float, float] = (0.35, 0.0)  # [m] centre of the top
    size_xy: tuple[float, float] = (1.2, 1.2)  # [m] full extent of the top
    height: float = 0.75  # [m] top above the floor
    friction: float = 0.8

    def __post_init__(self) -> None:
        if min(self.size_xy) <= 0.0 or self.height <= 0.05:
            raise ConfigError(f"table size_xy must be > 0 and height > 0.05 m, got {self.size_xy}, {self.height}")
        if not 0.0 < self.friction <= 5.0:
            raise ConfigError(f"table friction must be in (0, 5], got {self.friction}")


class SceneObject(ABC):
    """Something placed in the scene. `add_to` adds bodies (with their joints, geoms, sites) to the
    world body; every element name starts with `name` so several objects can coexist."""

    name: str

    @abstractmethod
    def add_to(self, spec: mujoco.MjSpec) -> None: ...


@dataclass(frozen=True)
class Box(SceneObject):
    """A free-floating box (the default: the 5 cm, 75 g cube on the table).

    Elements: body `name`, free joint ``f"{name}_free"``, geom ``f"{name}_geom"``, site ``f"{name}_site"``
    at its centre.
    """

    name: str = "cube"
    size: tuple[float, float, float] = (0.05, 0.05, 0.05)  # [m] full edge lengths
    mass: float = 0.075  # [kg]
    pos: tuple[float, float, float] = (0.5, 0.0, 0.025)  # [m] centre in the base frame
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # (w, x, y, z)
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.85, 0.2, 0.15, 1.0)

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("object name must not be empty")
        if min(self.size) <= 0.0 or max(self.size) > 0.5:
            raise ConfigError(f"box size must be in (0, 0.5] m per edge, got {self.size}")
        if not 0.0 < self.mass <= 10.0:
            raise ConfigError(f"box mass must be in (0, 10] kg, got {self.mass}")
        if not 0.0 < self.friction <= 5.0:
            raise ConfigError(f"box friction must be in (0, 5], got {self.friction}")

    def add_to(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name=self.name, pos=list(self.pos), quat=list(self.quat))
        body.add_freejoint(name=f"{self.name}_free")
        body.add_geom(
            name=f"{self.name}_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[s / 2 for s in self.size],
            mass=self.mass,
            friction=[self.friction, 0.01, 0.0001],
            condim=4,
            rgba=list(self.rgba),
        )
        body.add_site(name=f"{self.name}_site", size=[0.003, 0.0, 0.0], group=4)


def default_objects() -> tuple[SceneObject, ...]:
    return (Box(),)


@dataclass(frozen=True)
class SceneConfig:
    """Everything `build_scene` needs. Physics at `timestep` [s] (500 Hz), implicitfast integrator,
    elliptic friction cones (`impratio` stiffens tangential contact for grasps); `noslip_iterations`
    > 0 adds the noslip post-solver (slower, for very slippery grasps)."""

    meshes: MeshSource = "primitive"
    objects: tuple[SceneObject, ...] = field(default_factory=default_objects)
    mount: MountConfig = field(default_factory=MountConfig)
    table: TableConfig = field(default_factory=TableConfig)
    timestep: float = 0.002  # [s]
    impratio: float = 10.0
    noslip_iterations: int = 0
    cameras: bool = True

    def __post_init__(self) -> None:
        if self.meshes not in MESH_SOURCES:
            raise ConfigError(f"meshes must be one of {list(MESH_SOURCES)}, got {self.meshes!r}")
        if not 1e-4 <= self.timestep <= 0.01:
            raise ConfigError(f"timestep must be in [1e-4, 0.01] s, got {self.timestep}")
        if not 1.0 <= self.impratio <= 1000.0:
            raise ConfigError(f"impratio must be in [1, 1000], got {self.impratio}")
        if not 0 <= self.noslip_iterations <= 100:
            raise ConfigError(f"noslip_iterations must be in [0, 100], got {self.noslip_iterations}")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ConfigError(f"object names must be unique, got {names}")
        bad = [o for o in self.objects if not isinstance(o, SceneObject)]
        if bad:
            raise ConfigError(f"objects must be SceneObject instances, got {bad}")


@dataclass(frozen=True)
class Scene:
    """A compiled scene and the names an arm/hand driver or an RL task addresses.

    Names (all in `model`): `flange_site` (the EE, T_base_ee), `tip_sites` (index, middle, ring, thumb),
    `palm_site`, `hand_joints` / `hand_actuators` (16,) in LEAP motor order, `arm_joints` /
    `arm_actuators` (7,), `object_bodies` (one per `SceneObject`, e.g. ``"cube"``).
    """

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    config: SceneConfig
    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    hand_joints: tuple[str, ...]
    hand_actuators: tuple[str, ...]
    flange_site: str
    tip_sites: tuple[str, ...]
    palm_site: str
    arm_base_body: str
    object_bodies: tuple[str, ...]


def _load_primitive() -> tuple[mujoco.MjSpec, mujoco.MjSpec]:
    root = models_dir()
    try:
        arm = mujoco.MjSpec.from_file(str(root / "fr3.xml"))
        hand = mujoco.MjSpec.from_file(str(root / "leap_hand_right.xml"))
    except Exception as exc:  # mujoco raises ValueError with the parser message
        raise ModelError(f"cannot load the simulator models in {root}: {exc}") from exc
    return arm, hand


def _load_menagerie() -> tuple[mujoco.MjSpec, mujoco.MjSpec]:
    hint = (
        "meshes='menagerie' needs the MuJoCo Menagerie models: install mujoco-menagerie and set "
        "MENAGERIE_ROOT to a directory holding franka_fr3/ and leap_hand/ (e.g. ../shared/menagerie)"
    )
    try:
        import mujoco_menagerie
    except ImportError as exc:
        raise ModelError(f"{hint} (mujoco_menagerie is not installed)") from exc
    if not os.environ.get("MENAGERIE_ROOT"):
        # Without a root, mujoco_menagerie would download; the simulator never does that implicitly.
        cache = mujoco_menagerie.Cache()
        robots = [mujoco_menagerie.get(n) for n in ("franka_fr3", "leap_hand")]
        if not all(cache.is_cached(r) for r in robots):
            raise ModelError(f"{hint} (MENAGERIE_ROOT is not set and the models are not cached)")
    try:
        arm = mujoco_menagerie.get("franka_fr3").spec("fr3")
        hand = mujoco_menagerie.get("leap_hand").spec("right_hand")
    except Exception as exc:  # MenagerieError, missing files, XML errors
        raise ModelError(f"{hint}: {exc}") from exc
    _prepare_menagerie_hand(hand)
    return arm, hand


def _prepare_menagerie_hand(hand: mujoco.MjSpec) -> None:
    """Give Menagerie's hand the sites our model has (same body frames, so the same points)."""
    for finger in LEAP_FINGERS:
        body_name, point = TIP_POINTS[finger]
        body = hand.body(body_name)
        if body is None:
            raise ModelError(f"the Menagerie LEAP hand has no body {body_name!r}")
        body.add_site(name=f"{finger}_tip", pos=list(point), size=[0.003, 0.0, 0.0], group=4)
    hand.body("palm").add_site(name="palm_center", pos=list(PALM_CENTER), size=[0.003, 0.0, 0.0], group=4)
    # Menagerie places its palm above its own world; attached under the adapter it must sit at the origin.
    palm = hand.body("palm")
    palm.pos = [0.0, 0.0, 0.0]
    palm.quat = [1.0, 0.0, 0.0, 0.0]


def _set_robot_contacts(spec: mujoco.MjSpec) -> None:
    for geom in spec.geoms:
        if geom.contype != 0 or geom.conaffinity != 0:
            geom.contype = _ROBOT_CONTYPE
            geom.conaffinity = _ROBOT_CONAFFINITY


def _drop_keys(spec: mujoco.MjSpec) -> None:
    for key in list(spec.keys):
        spec.delete(key)


def _quat_of(R: NDArray[np.float64]) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return [float(v) for v in q]


def _look_at(pos: Sequence[float], target: Sequence[float]) -> list[float]:
    """Quaternion of a camera at `pos` looking at `target` (MuJoCo cameras look along -z, y up)."""
    p, t = np.asarray(pos, dtype=float), np.asarray(target, dtype=float)
    back = (p - t) / np.linalg.norm(p - t)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return _quat_of(np.column_stack([right, up, back]))


def _add_environment(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    table = config.table
    world = spec.worldbody
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.2, 0.3, 0.4],
        rgb2=[0.1, 0.2, 0.3],
        width=300,
        height=300,
    )
    spec.add_material(name="floor", textures=["", "grid"], texrepeat=[5, 5], texuniform=True, reflectance=0.1)
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 0.05],
        pos=[0.0, 0.0, -table.height],
        material="floor",
    )
    cx, cy = table.center_xy
    hx, hy = table.size_xy[0] / 2, table.size_xy[1] / 2
    top_t = 0.025  # [m] half-thickness of the top
    body = world.add_body(name="table", pos=[cx, cy, 0.0])
    body.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, top_t],
        pos=[0.0, 0.0, -top_t],
        friction=[table.friction, 0.005, 0.0001],
        rgba=[0.55, 0.42, 0.3, 1.0],
    )
    leg_h = (table.height - 2 * top_t) / 2
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        body.add_geom(
            name=f"table_leg{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.025, 0.025, leg_h],
            pos=[sx * (hx - 0.05), sy * (hy - 0.05), -2 * top_t - leg_h],
            rgba=[0.35, 0.27, 0.2, 1.0],
        )
    world.add_light(name="key", pos=[0.5, -0.6, 1.5], dir=[-0.2, 0.4, -1.0], diffuse=[0.6, 0.6, 0.6], castshadow=True)
    world.add_light(name="fill", pos=[0.3, 0.8, 1.2], dir=[0.0, -0.5, -1.0], diffuse=[0.3, 0.3, 0.3], castshadow=False)
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    if config.cameras:
        world.add_camera(name="front", pos=[1.4, 0.0, 0.6], quat=_look_at([1.4, 0.0, 0.6], [0.45, 0.0, 0.1]), fovy=50)
        world.add_camera(name="side", pos=[0.5, -1.1, 0.5], quat=_look_at([0.5, -1.1, 0.5], [0.5, 0.0, 0.1]), fovy=50)
        world.add_camera(name="top", pos=[0.5, 0.0, 1.3], quat=_look_at([0.5, 0.001, 1.3], [0.5, 0.0, 0.0]), fovy=60)


def _set_options(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    opt = spec.option
    opt.timestep = config.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = config.impratio
    opt.noslip_iterations = config.noslip_iterations
    opt.iterations = 50
    opt.ls_iterations = 20
    spec.stat.center = [0.4, 0.0, 0.2]
    spec.stat.extent = 1.0


def build_scene(config: SceneConfig | None = None, /, **overrides: object) -> Scene:
    """Build and compile the workcell.

    `build_scene()` gives the default scene; fields of `SceneConfig` may be passed as keywords
    (``build_scene(meshes="menagerie")``, ``build_scene(objects=(Box(), MyDrawer()))``) or as a whole
    `config`. Raises `ConfigError` for invalid settings and `ModelError` when a model cannot be loaded
    (for ``meshes="menagerie"``: when ``MENAGERIE_ROOT`` is not set / wrong).
    """
    if config is None:
        try:
            config = SceneConfig(**overrides)  # type: ignore[arg-type]
        except TypeError as exc:
            valid = list(SceneConfig.__dataclass_fields__)
            raise ConfigError(f"unknown build_scene argument in {sorted(overrides)}; valid: {valid}") from exc
    elif overrides:
        raise ConfigError("pass either a SceneConfig or keyword overrides, not both")
    if config.meshes == "primitive":
        spec, hand = _load_primitive()
    else:
        spec, hand = _load_menagerie()
    _drop_keys(spec)
    _drop_keys(hand)
    _set_robot_contacts(spec)
    _set_robot_contacts(hand)
    # Franka's controller compensates the arm's own gravity; the LEAP servos do not compensate the fingers'.
    for body in spec.bodies:
        body.gravcomp = 1.0
    # Same options on both, so `attach` has no option conflict to report.
    _set_options(spec, config)
    _set_options(hand, config)

    flange = spec.body(FLANGE_BODY)
    if flange is None or spec.site(FLANGE_SITE) is None:
        raise ModelError(f"the arm model needs body {FLANGE_BODY!r} and site {FLANGE_SITE!r}")
    site = spec.site(FLANGE_SITE)
    T_link7_flange = np.eye(4)
    T_link7_flange[:3, 3] = site.pos
    R_site = np.zeros(9)
    mujoco.mju_quat2Mat(R_site, np.asarray(site.quat, dtype=float))
    T_link7_flange[:3, :3] = R_site.reshape(3, 3)
    T_link7_palm = T_link7_flange @ config.mount.T_flange_palm()
    mount = config.mount
    flange.add_geom(
        name="hand_adapter",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[mount.adapter_radius, max(mount.adapter_thickness / 2, 1e-4), 0.0],
        pos=list(T_link7_flange[:3, 3] + T_link7_flange[:3, 2] * mount.adapter_thickness / 2),
        quat=list(site.quat),
        contype=_ROBOT_CONTYPE,
        conaffinity=_ROBOT_CONAFFINITY,
        mass=0.1,
        rgba=[0.15, 0.15, 0.15, 1.0],
    )
    if config.cameras:
        # Wrist camera (the rig's D405): on a bracket 7 cm behind the flange axis, 9.5 cm out along it
        # (~3 cm past the palmar face), looking along the fingers, tilted 25 deg toward the palm side;
        # turns with the mount yaw. Image up = back of the hand.
        tilt = math.radians(25.0)
        c, s = math.cos(mount.yaw), math.sin(mount.yaw)
        R_link7_hand = T_link7_flange[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        # Columns: camera x (image right), y (image up), z (it looks along -z), in the yawed flange frame.
        R_hand_cam = np.array(
            [[0.0, math.sin(tilt), -math.cos(tilt)], [1.0, 0.0, 0.0], [0.0, -math.cos(tilt), -math.sin(tilt)]]
        )
        flange.add_camera(
            name="wrist",
            pos=list(T_link7_flange[:3, 3] + R_link7_hand @ np.array([-0.07, 0.0, 0.095])),
            quat=_quat_of(R_link7_hand @ R_hand_cam),
            fovy=58.0,  # D405 vertical field of view [deg]
        )
    frame = flange.add_frame(pos=list(T_link7_palm[:3, 3]), quat=_quat_of(T_link7_palm[:3, :3]))
    spec.attach(hand, prefix=HAND_PREFIX, frame=frame)

    _add_environment(spec, config)
    for obj in config.objects:
        obj.add_to(spec)
    try:
        model = spec.compile()
    except Exception as exc:
        raise ModelError(f"the scene does not compile: {exc}") from exc

    hand_joints = tuple(_joint_of_body(model, HAND_PREFIX + b) for b in HAND_BODY_OF_MOTOR)
    return Scene(
        spec=spec,
        model=model,
        config=config,
        arm_joints=ARM_JOINTS,
        arm_actuators=tuple(_actuator_of_joint(model, j) for j in ARM_JOINTS),
        hand_joints=hand_joints,
        hand_actuators=tuple(_actuator_of_joint(model, j) for j in hand_joints),
        flange_site=FLANGE_SITE,
        tip_sites=tuple(f"{HAND_PREFIX}{f}_tip" for f in LEAP_FINGERS),
        palm_site=f"{HAND_PREFIX}palm_center",
        arm_base_body=ARM_BASE_BODY,
        object_bodies=tuple(o.name for o in config.objects),
    )


def _joint_of_body(model: mujoco.MjModel, body: str) -> str:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0 or model.body_jntnum[bid] != 1:
        raise ModelError(f"hand body {body!r} must exist and carry exactly one joint")
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.body_jntadr[bid]))
    assert name is not None
    return name


def _actuator_of_joint(model: mujoco.MjModel, joint: str) -> str:
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == jid:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
            assert name is not None
            return name
    raise ModelError(f"no actuator drives joint {joint!r}")


__all__ = [
    "ARM_JOINTS",
    "FLANGE_SITE",
    "HAND_PREFIX",
    "JOINT_NAMES",
    "MESH_SOURCES",
    "Box",
    "MountConfig",
    "Scene",
    "SceneConfig",
    "SceneObject",
    "TableConfig",
    "build_scene",
]
