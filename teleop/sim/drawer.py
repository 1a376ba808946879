"""The paper's `pull_drawer` task in simulation: a desktop drawer cabinet, its scene and task feedback.

`Drawer` is a `SceneObject`: a cabinet carcass on the table, a drawer on a prismatic (slide) joint and a
bar handle on standoffs that the LEAP fingers hook from above. `PullDrawer` is the task monitor (same
interface as `teleop.sim.tasks.PickCube`): success when the drawer is open by `success_m`; at reset the
drawer is closed and the cabinet moved to a random spot (the handle-position randomisation).

Frames and units [m, kg, s]: the world frame is the arm base frame (x forward, y left, z up; table top
z = 0). The cabinet frame has its origin on the table top at the centre of the carcass's front plane,
its x axis pointing *into* the cabinet (away from the robot), z up, yawed by `Drawer.yaw_deg` about the
world z axis. The default yaw (19 deg) is the yaw of the drawer task's reset orientation (RPY (-179, 3,
19) deg), so the hand, fingers along the flange x axis, faces the cabinet squarely and the pull is
along the flange's -x axis. The drawer's slide joint opens along the cabinet's -x axis (toward the
robot): its position is the opening [m], 0 = closed.

Design (sizes from measuring the scene, see `PullDrawerConfig` for the workspace reasoning):

- The flange may not go below z = 0.38 m (the task's workspace box). With the orientation fixed hand
  down, the LEAP palm's palmar face is 0.067 m below the flange and fully extended fingers reach
  0.179 m ahead of it; the hook posture used to pull (MCP ~ 80 deg) hangs the fingertips ~0.15-0.18 m
  below the flange. So the handle bar sits high: 0.29 m above the table (flange at ~0.43-0.45 m while
  hooked, inside the box with a margin), on a 0.40 m tall cabinet (a desktop drawer unit; real ones are
  0.3-0.6 m).
- The bar stands 0.05 m proud of the drawer front (centre to front face), so the LEAP's fingers
  (~0.024 m thick, thicker than human fingers) fit between bar and front.
- The cabinet is a mocap body (fixed to the world while the physics runs; `PullDrawer.reset` moves it
  through ``data.mocap_pos``), the drawer a child body on the slide joint, so the drawer moves with it.

Elements (``n`` = the object's name): mocap body ``n`` (the cabinet, geoms ``n_carcass_*``), body
``f"{n}_drawer"`` with slide joint ``f"{n}_slide"``, handle geom ``f"{n}_handle"`` and site
``f"{n}_handle_site"`` at the bar's centre, site ``f"{n}_site"`` at the cabinet frame's origin.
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
from teleop.sim.rig import SimRig
from teleop.sim.scene import Scene, SceneObject, build_scene
from teleop.workspace import TaskSpec

#: The cabinet stands this far above the table top [m]: a mocap body and the static table need no contact.
CABINET_CLEARANCE_M = 0.001
#: Task state the policy observes: handle bar centre [m] in the base frame (3,), then the drawer opening [m] (1,).
TASK_STATE_DIM = 4


@dataclass(frozen=True)
class Drawer(SceneObject):
    """A drawer cabinet standing on the table (see the module docstring for frames and names).

    Carcass: `cabinet_size` (depth along the cabinet x, width, height) with `wall` thick panels; the top
    drawer's opening is in its front plane. Drawer: a front panel of `front_size` (width, height,
    thickness) whose top edge is `handle_from_top` above the bar, a box behind it (bottom, sides, back) `drawer_depth`
    deep, total mass `drawer_mass`. Slide joint: range [0, `slide_range`], viscous `damping` [N s/m],
    dry `frictionloss` [N] and `armature` [kg] (the runners' resistance). Handle: a bar of
    `handle_length` and `handle_radius` along the cabinet y axis, its axis `handle_standoff` in front of
    the drawer front, at `handle_height` above the table, on two posts.
    """

    name: str = "drawer"
    pos: tuple[float, float] = (0.5795, 0.121)  # [m] cabinet frame origin (front plane centre) on the table
    yaw_deg: float = 19.0  # [deg] about the world z axis
    cabinet_size: tuple[float, float, float] = (0.30, 0.36, 0.31)  # [m] depth, width, height
    wall: float = 0.015  # [m] carcass panel thickness
    front_size: tuple[float, float, float] = (0.32, 0.10, 0.018)  # [m] drawer front width, height, thickness
    drawer_depth: float = 0.26  # [m] drawer box depth behind the front
    drawer_mass: float = 1.2  # [kg] drawer (box + front + handle)
    handle_height: float = 0.264  # [m] bar axis above the table top
    handle_from_top: float = 0.022  # [m] bar axis below the top edge of the drawer front
    handle_length: float = 0.20  # [m] bar length (posts 0.18 m apart)
    handle_radius: float = 0.006  # [m] bar radius (12 mm bar)
    handle_standoff: float = 0.06  # [m] bar axis in front of the drawer front face
    slide_range: float = 0.20  # [m] travel of the slide joint
    damping: float = 5.0  # [N s/m]
    frictionloss: float = 2.0  # [N]
    armature: float = 0.05  # [kg]
    friction: float = 0.8
    rgba: tuple[float, float, float, float] = (0.78, 0.74, 0.66, 1.0)
    drawer_rgba: tuple[float, float, float, float] = (0.62, 0.45, 0.3, 1.0)
    handle_rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.72, 1.0)

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("object name must not be empty")
        d, w, h = self.cabinet_size
        fw, fh, ft = self.front_size
        if not (0.1 <= d <= 1.0 and 0.1 <= w <= 1.5 and 0.1 <= h <= 1.5):
            raise ConfigError(
                f"cabinet_size must be in [0.1, 1.0] x [0.1, 1.5] x [0.1, 1.5] m, got {self.cabinet_size}"
            )
        if not 0.005 <= self.wall <= 0.05:
            raise ConfigError(f"wall must be in [0.005, 0.05] m, got {self.wall}")
        if not (0 < fw <= w - 2 * self.wall + 1e-9 and 0.03 <= fh and 0.005 <= ft <= 0.05):
            raise ConfigError(
                f"front_size must fit the carcass opening (width <= {w - 2 * self.wall:.3f} m), got {self.front_size}"
            )
        if not 0.05 <= self.drawer_depth <= d - self.wall - ft:
            raise ConfigError(f"drawer_depth must be in [0.05, {d - self.wall - ft:.3f}] m, got {self.drawer_depth}")
        if not 0.0 < self.handle_from_top < fh:
            raise ConfigError(f"handle_from_top must be in (0, front height {fh}) m, got {self.handle_from_top}")
        lo, hi = fh - self.handle_from_top + self.wall + 0.005, h - self.wall - 0.003 - self.handle_from_top
        if not lo <= self.handle_height <= hi:
            raise ConfigError(
                f"handle_height must be in [{lo:.3f}, {hi:.3f}] m for this cabinet, got {self.handle_height}"
            )
        if not 0.0 < self.drawer_mass <= 20.0:
            raise ConfigError(f"drawer_mass must be in (0, 20] kg, got {self.drawer_mass}")
        if not (0.03 <= self.handle_length <= fw and 0.003 <= self.handle_radius <= 0.02):
            raise ConfigError(
                f"handle_length must be in [0.03, {fw}] m and handle_radius in [0.003, 0.02] m, "
                f"got {self.handle_length}, {self.handle_radius}"
            )
        if not self.handle_radius + 0.01 <= self.handle_standoff <= 0.12:
            raise ConfigError(f"handle_standoff must be in [radius + 0.01, 0.12] m, got {self.handle_standoff}")
        if not 0.02 <= self.slide_range <= self.drawer_depth:
            raise ConfigError(f"slide_range must be in [0.02, drawer_depth] m, got {self.slide_range}")
        if self.damping < 0.0 or self.frictionloss < 0.0 or self.armature < 0.0:
            raise ConfigError("damping, frictionloss and armature must be >= 0")
        if not 0.0 < self.friction <= 5.0:
            raise ConfigError(f"friction must be in (0, 5], got {self.friction}")
        if not (math.isfinite(self.yaw_deg) and all(math.isfinite(v) for v in self.pos)):
            raise ConfigError("pos and yaw_deg must be finite")

    # --- geometry (cabinet frame unless stated) ---------------------------------------------------

    @property
    def yaw(self) -> float:
        """[rad]"""
        return math.radians(self.yaw_deg)

    @property
    def R_world_cabinet(self) -> NDArray[np.float64]:
        """Rotation (3, 3) of the cabinet frame in the world (base) frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def pull_direction(self) -> NDArray[np.float64]:
        """Unit vector (3,) in the world frame along which the drawer opens (the cabinet's -x)."""
        return -self.R_world_cabinet[:, 0]

    @property
    def handle_in_cabinet(self) -> NDArray[np.float64]:
        """Bar centre (3,) [m] in the cabinet frame with the drawer closed."""
        return np.array([-(self.front_size[2] + self.handle_standoff), 0.0, self.handle_height])

    def handle_world(self, cabinet_xy: tuple[float, float] | NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Bar centre (3,) [m] in the world frame, drawer closed, cabinet at `cabinet_xy` (default `pos`)."""
        xy = np.asarray(self.pos if cabinet_xy is None else cabinet_xy, dtype=np.float64)
        return np.array([xy[0], xy[1], CABINET_CLEARANCE_M]) + self.R_world_cabinet @ self.handle_in_cabinet

    # --- SceneObject --------------------------------------------------------------------------------

    def add_to(self, spec: mujoco.MjSpec) -> None:
        n, box = self.name, mujoco.mjtGeom.mjGEOM_BOX
        d, w, h = self.cabinet_size
        t = self.wall
        fw, fh, ft = self.front_size
        c, s = math.cos(self.yaw / 2), math.sin(self.yaw / 2)
        fr = [self.friction, 0.005, 0.0001]
        cab = spec.worldbody.add_body(
            name=n, pos=[self.pos[0], self.pos[1], CABINET_CLEARANCE_M], quat=[c, 0.0, 0.0, s], mocap=True
        )
        cab.add_site(name=f"{n}_site", size=[0.005, 0.0, 0.0], group=4)
        hz_top = self.handle_height + self.handle_from_top  # top of the drawer opening (and front)
        hz_bot = hz_top - fh
        hz_mid = hz_top - fh / 2
        panels = {
            "bottom": ((d / 2, 0.0, t / 2), (d / 2, w / 2, t / 2)),
            "top": ((d / 2, 0.0, h - t / 2), (d / 2, w / 2, t / 2)),
            "left": ((d / 2, w / 2 - t / 2, h / 2), (d / 2, t / 2, h / 2)),
            "right": ((d / 2, -w / 2 + t / 2, h / 2), (d / 2, t / 2, h / 2)),
            "back": ((d - t / 2, 0.0, h / 2), (t / 2, w / 2, h / 2)),
            # The front below the drawer opening and the rail above it.
            "front_low": ((t / 2, 0.0, (hz_bot - 0.003) / 2), (t / 2, w / 2 - t, (hz_bot - 0.003) / 2)),
        }
        if h - t - hz_top > 0.006:
            gap = h - t - hz_top - 0.003
            panels["front_high"] = ((t / 2, 0.0, h - t - gap / 2), (t / 2, w / 2 - t, gap / 2))
        for key, (p, size) in panels.items():
            cab.add_geom(
                name=f"{n}_carcass_{key}", type=box, pos=list(p), size=list(size), friction=fr, rgba=list(self.rgba)
            )
        # The drawer: its frame is the cabinet frame at opening 0.
        drawer = cab.add_body(name=f"{n}_drawer")
        drawer.add_joint(
            name=f"{n}_slide",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[-1.0, 0.0, 0.0],
            range=[0.0, self.slide_range],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=self.damping,
            frictionloss=self.frictionloss,
            armature=self.armature,
        )
        bw, bh, bt, dd = fw - 0.02, fh - 0.02, 0.008, self.drawer_depth  # the box behind the front
        parts = {
            "front": ((-ft / 2, 0.0, hz_mid), (ft / 2, fw / 2, fh / 2), 0.35),
            "box_bottom": ((dd / 2, 0.0, hz_bot + 0.01 + bt / 2), (dd / 2, bw / 2, bt / 2), 0.25),
            "box_left": ((dd / 2, bw / 2 - bt / 2, hz_mid), (dd / 2, bt / 2, bh / 2), 0.15),
            "box_right": ((dd / 2, -bw / 2 + bt / 2, hz_mid), (dd / 2, bt / 2, bh / 2), 0.15),
            "box_back": ((dd - bt / 2, 0.0, hz_mid), (bt / 2, bw / 2, bh / 2), 0.05),
        }
        handle_share = 0.05
        for key, (p, size, share) in parts.items():
            drawer.add_geom(
                name=f"{n}_{key}",
                type=box,
                pos=list(p),
                size=list(size),
                mass=self.drawer_mass * share,
                friction=fr,
                rgba=list(self.drawer_rgba),
            )
        hp = self.handle_in_cabinet
        post_len = self.handle_standoff - self.handle_radius
        for side, y in (("left", self.handle_length / 2 - 0.01), ("right", -self.handle_length / 2 + 0.01)):
            drawer.add_geom(
                name=f"{n}_handle_post_{side}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                fromto=[-ft, y, hp[2], -ft - post_len, y, hp[2]],
                size=[0.006, 0.0, 0.0],
                mass=self.drawer_mass * handle_share / 4,
                friction=fr,
                rgba=list(self.handle_rgba),
            )
        drawer.add_geom(
            name=f"{n}_handle",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[hp[0], -self.handle_length / 2, hp[2], hp[0], self.handle_length / 2, hp[2]],
            size=[self.handle_radius, 0.0, 0.0],
            mass=self.drawer_mass * handle_share / 2,
            friction=[1.0, 0.01, 0.0001],
            condim=4,
            rgba=list(self.handle_rgba),
        )
        drawer.add_site(name=f"{n}_handle_site", pos=list(hp), size=[0.004, 0.0, 0.0], group=4)


def drawer_scene(drawer: Drawer | None = None, **overrides: object) -> Scene:
    """The workcell with the drawer cabinet (and nothing else): ``build_scene(objects=(drawer,), ...)``;
    keyword overrides are `SceneConfig` fields (e.g. ``meshes="menagerie"``, ``cameras=False``)."""
    return build_scene(objects=(drawer or Drawer(),), **overrides)


@dataclass(frozen=True)
class PullDrawerConfig:
    """Success, and where the cabinet may be put at reset.

    Feasibility along the pull: the workspace box of `pull_drawer` is only 0.12 m deep in x (0.39-0.51
    m) and the pull, along the flange -x axis yawed 19 deg, moves the flange by cos(19 deg) = 0.946 m
    in x per metre opened: opening by `success_m` = 0.10 m takes 0.095 m of the 0.12 m. So the cabinet
    can only move ``depth_randomization_m`` (default +-0.008 m) along world x while the hook grasp and
    the full pull stay inside the box; the full +-`object_randomization_m` (0.05 m) of the task is
    applied along world y (across the pull, where the box is 0.21 m wide). Offsets are drawn uniform
    in +-object_randomization_m per axis and then clipped to these limits.
    """

    object: str = "drawer"
    success_m: float = 0.10  # [m] opening that counts as done
    depth_randomization_m: float = 0.008  # [m] most the cabinet moves along world x at reset
    lateral_randomization_m: float | None = None  # [m] along world y; None: the task's randomisation

    def __post_init__(self) -> None:
        if not 0.0 < self.success_m <= 0.5:
            raise ConfigError(f"success_m must be in (0, 0.5] m, got {self.success_m}")
        if not 0.0 <= self.depth_randomization_m <= 0.2:
            raise ConfigError(f"depth_randomization_m must be in [0, 0.2] m, got {self.depth_randomization_m}")
        if self.lateral_randomization_m is not None and not 0.0 <= self.lateral_randomization_m <= 0.2:
            raise ConfigError(f"lateral_randomization_m must be in [0, 0.2] m, got {self.lateral_randomization_m}")


class PullDrawer:
    """Task feedback for `pull_drawer` on a `SimRig` whose scene holds a `Drawer` (see `drawer_scene`).

    `state()` -> (TASK_STATE_DIM,) = handle bar centre (3,) [m] base frame, opening (1,) [m].
    `__call__` -> success (reward 1, terminal) once the opening is >= `success_m`, else reward 0 (no
    failure mode: the drawer cannot be broken or dropped). `reset` closes the drawer and moves the
    cabinet (seeded by `seed`).
    """

    def __init__(self, rig: SimRig, task: TaskSpec, config: PullDrawerConfig | None = None, seed: int = 0) -> None:
        self.rig, self.task = rig, task
        self.config = c = config or PullDrawerConfig()
        m = rig.model
        objs = [o for o in rig.scene.config.objects if isinstance(o, Drawer) and o.name == c.object]
        if not objs:
            raise ConfigError(f"the scene has no Drawer {c.object!r}; objects: {list(rig.scene.object_bodies)}")
        self.drawer: Drawer = objs[0]
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c.object)
        self._mocap = int(m.body_mocapid[bid])
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{c.object}_slide")
        if self._mocap < 0 or jid < 0:
            raise ConfigError(f"drawer {c.object!r} needs a mocap cabinet body and a slide joint")
        self._qadr = int(m.jnt_qposadr[jid])
        self._dadr = int(m.jnt_dofadr[jid])
        self._site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{c.object}_handle_site")
        self._z = float(m.body_pos[bid][2])
        self._rng = np.random.default_rng(seed)
        self._state = np.zeros(TASK_STATE_DIM)

    @property
    def opening(self) -> float:
        """How far the drawer is open [m] (the slide joint's position; 0 = closed)."""
        return float(self.rig.data.qpos[self._qadr])

    @property
    def handle_pos(self) -> NDArray[np.float64]:
        """Bar centre (3,) [m] in the base frame (a copy)."""
        return self.rig.data.site_xpos[self._site].copy()

    @property
    def cabinet_xy(self) -> NDArray[np.float64]:
        """Where the cabinet frame's origin is on the table (2,) [m]."""
        return self.rig.data.mocap_pos[self._mocap, :2].copy()

    def state(self) -> NDArray[np.float64]:
        """Handle position (3,) [m] and opening (1,) [m] from the simulator (a copy)."""
        self._state[:3] = self.rig.data.site_xpos[self._site]
        self._state[3] = self.rig.data.qpos[self._qadr]
        return self._state.copy()

    def __call__(self, arm: ArmState, hand: HandState) -> TaskFeedback:
        if self.opening >= self.config.success_m:
            return TaskFeedback(1.0, True, Outcome.SUCCESS)
        return TaskFeedback()

    def randomization_limits(self) -> NDArray[np.float64]:
        """Half-widths (2,) [m] of the cabinet placement along world x and y."""
        r = self.task.object_randomization_m
        lat = r if self.config.lateral_randomization_m is None else self.config.lateral_randomization_m
        return np.array([min(r, self.config.depth_randomization_m), min(r, lat)])

    def reset(self, outcome: Outcome | None = None) -> NDArray[np.float64]:
        """Close the drawer (at rest) and put the cabinet at a random spot around `Drawer.pos`:
        uniform in +-object_randomization_m per axis, clipped to `randomization_limits`; -> the
        cabinet's (x, y) [m]."""
        d = self.rig.data
        r = self.task.object_randomization_m
        offset = np.clip(self._rng.uniform(-r, r, 2), -self.randomization_limits(), self.randomization_limits())
        xy = np.asarray(self.drawer.pos) + offset
        d.mocap_pos[self._mocap] = (xy[0], xy[1], self._z)
        d.qpos[self._qadr] = 0.0
        d.qvel[self._dadr] = 0.0
        mujoco.mj_forward(self.rig.model, d)
        return xy


__all__ = ["TASK_STATE_DIM", "Drawer", "PullDrawer", "PullDrawerConfig", "drawer_scene"]
