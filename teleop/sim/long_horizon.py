"""The paper's `long_horizon` task in simulation ("Pull Drawer + Place + Close"): pull the drawer open, put
the cube inside it, push the drawer shut, all in one episode (2100 steps at 20 Hz, 105 s).

`long_horizon_scene` is the workcell with three objects: a narrower copy of the `pull_drawer` cabinet
(`LONG_HORIZON_DRAWER`), a static riser (`Riser`) on the table to the cabinet's right and the pick family's
5 cm cube standing on it. `LongHorizon` is the task monitor (same interface as `PullDrawer` and
`PickCube`): it observes the handle, the opening and the cube, tracks the stages from the simulator state
and judges the end-to-end outcome.

Frames and units [m, kg, s] as in `teleop.sim.drawer`: the world frame is the arm base frame (x forward,
y left, z up; table top z = 0); the cabinet frame has its origin on the table at the centre of the
carcass's front plane, x into the cabinet, yawed 19 deg (the drawer family's reset yaw); the drawer
frame is the cabinet frame moved by the opening along the cabinet's -x axis.

Design (measured in the scene; the task's workspace box is x 0.35..0.58, y -0.12..0.26, z 0.21..0.64 m
for the flange, orientation fixed at RPY (-179, 3, 19) deg):

- The grasp is the pick family's top-down tripod (`teleop.sim.pick_expert`) at the drawer family's
  orientation: the cube's centre is then (0.010, 0.034, -0.182) m from the flange in the base frame
  (`CUBE_GRASP_OFFSET_M`: the pick family's offset, turned into the flange frame and back out with this
  task's orientation), with the cube yawed like the hand (19 deg, so the pads meet its faces squarely).
- The workspace floor is z = 0.21 m (0.19 m for the pick tasks): a cube on the table would need the
  flange at 0.205 m to close the pads on its mid-height. So the cube stands on a 2 cm riser: its centre
  at 0.045 m, the flange at 0.225 m at the grasp (4 mm above the expert's 1.1 cm margin to the floor).
  A cube that falls off the riser onto the table is out of reach (`LongHorizon` fails the episode).
- At the grasp the hand reaches 0.095 m from the cube's centre toward the cabinet's -y side (its
  palm and ring/little side) but only 0.03 m toward +y; below z = 0.19 m it would pass under the opened
  drawer. So the cube stands to the cabinet's *right* (-y), where the hand's bulk points away from the
  drawer, and the cabinet is narrower than `pull_drawer`'s (0.27 m carcass, 0.24 m front, its box 0.20 m
  inside) and further left (+y), so a cube randomised +-5 cm per axis stays >= 0.04 m right of the opened
  drawer's side and its grasp inside the box (`RISER_CENTER_XY`).
- Placing: the fingers hang ~0.05 m on the cabinet side of the cube and the thumb ~0.05 m on the robot
  side; the fingers cross the height of the carcass's front rail (0.29-0.31 m) so they must stay in
  front of the carcass's front plane. The cube goes 0.08 m in front of that plane (`place_in_front_m`),
  which needs the drawer open by >= 0.13 m (`open_m`; the expert pulls to 0.165 m and carries the cube
  over only with >= 0.145 m, its `place_open_m`, for the thumb's margin). The cabinet stands so
  the hook grasp (closed) and the pulled flange stay inside the box: its randomisation is clipped to
  +-8 mm along world x (as for `pull_drawer`) and +-15 mm along world y.
- The runners are stiffer than `pull_drawer`'s (dry friction 5 N, damping 8 N s/m, against 2 N and 5
  N s/m): through the devices the operator's pull ends with a jerk, and a freer drawer coasted 2-3 cm
  past the hooked hand, so the front met the hanging fingers, which then pushed it half shut again as
  they straightened (measured: 5/8 episodes through `whirl demos` with the freer runners, 24/24 with
  these, seeds 0-2). The hook still opens it at the first pull in most episodes.
- Closing: the hand pushes the drawer front (the fingers in the gap between bar and front, as for the
  hook) back to within `closed_m` of shut.

`LongHorizon` stages (`stage`): ``"pull"`` (the drawer has not yet been opened by `open_m`), ``"place"``
(opened, the cube not in the drawer), ``"close"`` (the cube rests inside the drawer's box), ``"done"``.
Success (reward 1, terminal): the drawer was opened past `open_m` in this episode, the cube rests inside
the drawer's box (its centre inside the box walls, at its rest height on the drawer floor), the drawer
is closed to within `closed_m` and no hand link touches the cube. Failure (terminal): the cube fell off
the table, or it rests on the table top outside the drawer (off the riser: out of reach). Reward 0
otherwise (sparse).

Elements: those of `Drawer` (``drawer``, ``drawer_drawer``, ``drawer_slide``, ``drawer_handle_site``, ...),
body/geom ``riser``/``riser_geom``, and the `Box` ``cube`` (free joint ``cube_free``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.episode import Outcome, TaskFeedback
from teleop.interfaces import ArmState, HandState
from teleop.sim.drawer import CABINET_CLEARANCE_M, Drawer, PullDrawer, PullDrawerConfig
from teleop.sim.rig import SimRig
from teleop.sim.scene import Box, HandContact, Scene, SceneObject, build_scene
from teleop.workspace import TaskSpec

#: Task state the policy observes: handle bar centre [m] (3,), drawer opening [m] (1,), cube position [m] (3,)
#: and orientation quaternion (w, x, y, z) (4,), all in the base frame.
TASK_STATE_DIM = 11
#: The cabinet for `long_horizon` (see the module docstring): narrower than `pull_drawer`'s and further left.
LONG_HORIZON_DRAWER = Drawer(
    pos=(0.62, 0.27), cabinet_size=(0.30, 0.27, 0.31), front_size=(0.24, 0.10, 0.018), handle_length=0.16,
    damping=8.0, frictionloss=5.0,
)  # fmt: skip
#: Cube centre minus flange (3,) [m], base frame, at the tripod grasp with the drawer family's orientation.
CUBE_GRASP_OFFSET_M: tuple[float, float, float] = (0.0102, 0.0340, -0.1820)
#: Centre (x, y) [m] of the riser and of the cube's placement square, base frame.
RISER_CENTER_XY: tuple[float, float] = (0.515, -0.022)
#: The cube's yaw [deg]: the hand's (the drawer family's reset yaw), so the pads meet its faces squarely.
CUBE_YAW_DEG = 19.0


@dataclass(frozen=True)
class Riser(SceneObject):
    """A static block on the table the cube stands on (body `name`, geom ``f"{name}_geom"``): `size` (x, y, z)
    [m] full edges, axis-aligned with the base frame, its bottom on the table at `center_xy`."""

    name: str = "riser"
    center_xy: tuple[float, float] = RISER_CENTER_XY
    size: tuple[float, float, float] = (0.20, 0.20, 0.02)
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.35, 0.37, 0.42, 1.0)

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("object name must not be empty")
        if not (0.05 <= min(self.size[:2]) and max(self.size[:2]) <= 0.6 and 0.005 <= self.size[2] <= 0.15):
            raise ConfigError(f"riser size must be in [0.05, 0.6] x [0.05, 0.6] x [0.005, 0.15] m, got {self.size}")
        if not 0.0 < self.friction <= 5.0:
            raise ConfigError(f"riser friction must be in (0, 5], got {self.friction}")

    @property
    def top_z(self) -> float:
        """Height of its top face above the table [m]."""
        return self.size[2]

    def add_to(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name=self.name, pos=[*self.center_xy, self.size[2] / 2])
        body.add_geom(
            name=f"{self.name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[s / 2 for s in self.size],
            friction=[self.friction, 0.005, 0.0001], rgba=list(self.rgba),
        )  # fmt: skip


def cube_on_riser(riser: Riser | None = None, yaw_deg: float = CUBE_YAW_DEG) -> Box:
    """The pick family's cube (5 cm, 75 g) standing on the riser's centre, yawed by `yaw_deg` [deg]."""
    r = riser or Riser()
    h = math.radians(yaw_deg) / 2
    return Box(pos=(*r.center_xy, r.top_z + 0.025), quat=(math.cos(h), 0.0, 0.0, math.sin(h)))


def long_horizon_scene(drawer: Drawer | None = None, riser: Riser | None = None, **overrides: object) -> Scene:
    """The workcell of `long_horizon`: cabinet, riser and cube (``build_scene(objects=...)``); keyword overrides
    are `SceneConfig` fields (e.g. ``meshes="menagerie"``, ``cameras=False``)."""
    r = riser or Riser()
    return build_scene(objects=(drawer or LONG_HORIZON_DRAWER, r, cube_on_riser(r)), **overrides)


@dataclass(frozen=True)
class LongHorizonConfig:
    """Stages, success and where things go at reset (see the module docstring for the reasoning)."""

    drawer: str = "drawer"
    cube: str = "cube"
    riser: str = "riser"
    open_m: float = 0.13  # [m] opening that counts as opened (room for the hand to put the cube in)
    closed_m: float = 0.01  # [m] success: the drawer this close to shut
    place_in_front_m: float = 0.08  # [m] where the cube goes: its centre this far in front of the carcass
    rest_tol_m: float = 0.006  # [m] the cube counts as resting within this of its rest height
    fell_below_m: float = -0.02  # [m] failure: the cube's centre below the table top (it fell off)
    depth_randomization_m: float = 0.008  # [m] most the cabinet moves along world x at reset
    lateral_randomization_m: float = 0.015  # [m] most the cabinet moves along world y at reset

    def __post_init__(self) -> None:
        if not 0.02 <= self.open_m <= 0.2:
            raise ConfigError(f"open_m must be in [0.02, 0.2] m, got {self.open_m}")
        if not 0.0 < self.closed_m < self.open_m:
            raise ConfigError(f"closed_m must be in (0, open_m = {self.open_m}) m, got {self.closed_m}")
        if not 0.03 <= self.place_in_front_m <= self.open_m:
            raise ConfigError(
                f"place_in_front_m must be in [0.03, open_m = {self.open_m}] m, got {self.place_in_front_m}"
            )
        if not 0.0 < self.rest_tol_m <= 0.02:
            raise ConfigError(f"rest_tol_m must be in (0, 0.02] m, got {self.rest_tol_m}")
        if not -0.5 <= self.fell_below_m <= 0.0:
            raise ConfigError(f"fell_below_m must be in [-0.5, 0] m, got {self.fell_below_m}")
        for name in ("depth_randomization_m", "lateral_randomization_m"):
            if not 0.0 <= getattr(self, name) <= 0.05:
                raise ConfigError(f"{name} must be in [0, 0.05] m, got {getattr(self, name)}")


class LongHorizon:
    """Task feedback for `long_horizon` on a `SimRig` whose scene is `long_horizon_scene` (module docstring).

    `state()` -> (TASK_STATE_DIM,) = handle bar centre (3,) [m], opening (1,) [m], cube position (3,) [m] and
    quaternion (4,), base frame. `__call__` -> success / failure / nothing (see the module docstring).
    `reset` closes the drawer, moves the cabinet and puts the cube back on the riser (seeded by `seed`).
    """

    def __init__(self, rig: SimRig, task: TaskSpec, config: LongHorizonConfig | None = None, seed: int = 0) -> None:
        self.rig, self.task = rig, task
        self.config = c = config or LongHorizonConfig()
        self._rng = np.random.default_rng(seed)
        drawer_config = PullDrawerConfig(
            object=c.drawer, success_m=c.open_m, depth_randomization_m=c.depth_randomization_m,
            lateral_randomization_m=c.lateral_randomization_m,
        )  # fmt: skip
        self.pull = PullDrawer(rig, task, drawer_config, seed=int(self._rng.integers(2**31)))
        self.drawer: Drawer = self.pull.drawer
        risers = [o for o in rig.scene.config.objects if isinstance(o, Riser) and o.name == c.riser]
        if not risers:
            raise ConfigError(f"the scene has no Riser {c.riser!r}; objects: {list(rig.scene.object_bodies)}")
        self.riser: Riser = risers[0]
        m = rig.model
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c.cube)
        jid = int(m.body_jntadr[bid]) if bid >= 0 else -1
        if jid < 0 or m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_FREE:
            raise ConfigError(f"the scene needs a free body {c.cube!r}; objects: {list(rig.scene.object_bodies)}")
        self._cube_bid = bid
        self._qadr, self._dadr = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
        self._drawer_bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{c.drawer}_drawer")
        self._hand_on_cube = HandContact(m, bid)
        self.cube_half_m = float(m.geom_size[int(m.body_geomadr[bid])][2])
        self.riser_rest_z = self.riser.top_z + self.cube_half_m  # the cube's centre on the riser [m]
        d = self.drawer
        floor = d.handle_height + d.handle_from_top - d.front_size[1] + 0.01 + 0.008  # the drawer box's floor
        self.drawer_rest_z = CABINET_CLEARANCE_M + floor + self.cube_half_m  # the cube's centre on it [m]
        wall = 0.008  # the drawer box's wall thickness (`Drawer.add_to`)
        # the box's inside (drawer frame): a centre in it, at the floor's rest height, is a cube in the drawer
        # (the walls keep the rest of the cube inside; turned, it may rest against one)
        self._inside_x = (wall, d.drawer_depth - wall)
        self._inside_y = (d.front_size[0] - 0.02) / 2 - wall
        h = math.radians(CUBE_YAW_DEG) / 2
        self._quat0 = (math.cos(h), 0.0, 0.0, math.sin(h))
        self._opened = False
        self._state = np.zeros(TASK_STATE_DIM)

    # --- simulator state ------------------------------------------------------------------------------

    @property
    def opening(self) -> float:
        """How far the drawer is open [m] (0 = closed)."""
        return self.pull.opening

    @property
    def cube_pos(self) -> NDArray[np.float64]:
        """The cube's centre (3,) [m], base frame (a copy)."""
        return self.rig.data.qpos[self._qadr : self._qadr + 3].copy()

    def state(self) -> NDArray[np.float64]:
        """Handle (3,) [m], opening (1,) [m], cube position (3,) [m] and quaternion (4,) from the simulator (a copy)."""
        self._state[:4] = self.pull.state()
        self._state[4:] = self.rig.data.qpos[self._qadr : self._qadr + 7]
        return self._state.copy()

    def cube_in_drawer_frame(self) -> NDArray[np.float64]:
        """The cube's centre (3,) [m] in the drawer frame (the cabinet frame moved by the opening)."""
        d = self.rig.data
        R = d.xmat[self._drawer_bid].reshape(3, 3)
        return R.T @ (d.qpos[self._qadr : self._qadr + 3] - d.xpos[self._drawer_bid])

    def cube_in_drawer(self) -> bool:
        """The cube's centre is inside the drawer box's walls and it rests on the drawer's floor."""
        p = self.cube_in_drawer_frame()
        inside = self._inside_x[0] <= p[0] <= self._inside_x[1] and abs(p[1]) <= self._inside_y
        z = float(self.rig.data.qpos[self._qadr + 2])
        return bool(inside and abs(z - self.drawer_rest_z) <= self.config.rest_tol_m)

    def cube_on_riser(self) -> bool:
        """The cube rests on the riser's top (where the hand can grasp it)."""
        p = self.rig.data.qpos[self._qadr : self._qadr + 3]
        half = np.asarray(self.riser.size[:2]) / 2
        on_top = bool(np.all(np.abs(p[:2] - np.asarray(self.riser.center_xy)) <= half))
        return on_top and abs(float(p[2]) - self.riser_rest_z) <= self.config.rest_tol_m

    def hand_touching_cube(self) -> bool:
        return self._hand_on_cube(self.rig.data)

    @property
    def opened(self) -> bool:
        """The drawer has been opened by `open_m` in this episode (latched until `reset`)."""
        self._opened |= self.opening >= self.config.open_m
        return self._opened

    @property
    def stage(self) -> str:
        """``"pull"``, ``"place"``, ``"close"`` or ``"done"`` (see the module docstring)."""
        opened = self.opened
        if self.cube_in_drawer():
            if opened and self.opening <= self.config.closed_m and not self.hand_touching_cube():
                return "done"
            return "close"
        return "place" if opened else "pull"

    # --- task feedback --------------------------------------------------------------------------------

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback:
        z = float(self.rig.data.qpos[self._qadr + 2])
        if z < self.config.fell_below_m:
            return TaskFeedback(0.0, True, Outcome.FAILURE)  # fell off the table
        if self.stage == "done":
            return TaskFeedback(1.0, True, Outcome.SUCCESS)
        resting_on_table = z < self.riser.top_z + self.cube_half_m - 0.01 and abs(z - self.cube_half_m) < 0.01
        if resting_on_table:
            return TaskFeedback(0.0, True, Outcome.FAILURE)  # off the riser, on the table: out of reach
        return TaskFeedback()

    def randomization_limits(self) -> NDArray[np.float64]:
        """Half-widths (2,) [m] of the cabinet placement along world x and y."""
        return self.pull.randomization_limits()

    def placement_region(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lo, hi) (x, y) [m] of the cube's centre at reset: +-object_randomization_m around the riser's centre."""
        r = self.task.object_randomization_m
        centre = np.asarray(self.riser.center_xy)
        return centre - r, centre + r

    def reset(self, outcome: Outcome | None = None) -> NDArray[np.float64]:
        """Close the drawer, move the cabinet (`PullDrawer.reset`: uniform +-object_randomization_m per axis,
        clipped to `randomization_limits`) and put the cube at rest on the riser, uniform over
        `placement_region`, yawed `CUBE_YAW_DEG`; -> the cube's (x, y) [m]."""
        self.pull.reset(outcome)
        d = self.rig.data
        lo, hi = self.placement_region()
        xy = self._rng.uniform(lo, hi)
        d.qpos[self._qadr : self._qadr + 3] = (xy[0], xy[1], self.riser_rest_z)
        d.qpos[self._qadr + 3 : self._qadr + 7] = self._quat0
        d.qvel[self._dadr : self._dadr + 6] = 0.0
        mujoco.mj_forward(self.rig.model, d)
        self._opened = False
        return xy


__all__ = [
    "CUBE_GRASP_OFFSET_M",
    "CUBE_YAW_DEG",
    "LONG_HORIZON_DRAWER",
    "RISER_CENTER_XY",
    "TASK_STATE_DIM",
    "LongHorizon",
    "LongHorizonConfig",
    "Riser",
    "cube_on_riser",
    "long_horizon_scene",
]
