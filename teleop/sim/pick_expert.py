"""A scripted expert for `pick_cube` and `pick_lego`: what a skilled operator does with the SpaceMouse and the
glove (`expert_config` gives each task's plan).

Decisions come from the simulator state only (the cube pose of `PickCube.state()`, the measured flange
`ArmState.T_base_ee`, the measured `HandState`); the output is what the operator commands through the
devices (`ExpertCommand`): a flange target position (what the SpaceMouse twist, integrated at 20 Hz,
makes of the operator's push) and the glove's ergonomics posture (20,) [deg] (Manus convention, thumb
first; the hybrid retargeter turns it, with the fingertips of `retarget.synthetic_glove.HumanHand`,
into LEAP joint targets, exactly as for a real glove).

The grasp: a top-down tripod. The palm stays above the cube (the workspace floor keeps the flange
>= 0.19 m, the palm's face 6.7 cm under it), the fingers flex at the MCP to hang almost vertically: the
index and middle pads press the cube's far (+y, finger-side) face, the ring hangs beside the cube, and
the thumb's pad opposes them on its near (-y) face, all at about mid-height. The commanded posture
lies ~2-3 cm past the faces, so the position servos press (kp x deflection, under the servo torque
limit); the cube hangs on pad friction (no attachment), ~1 mm contact penetration. Measured with the
unchanged hand model (kp 3 N m/rad, 0.95 N m, pad friction 1.0): 40/40 seeds, 80 steps each.
With the flange at the task's reset orientation (flange x = base +y: the fingers point to +y, the
thumb sits at -x of the index) the cube's centre is `GRASP_OFFSET_M` from the flange at the grasp.

Phases (`ExpertCommand.phase`):
- ``approach``: hand in the pre-grasp posture (fingers raised forward, thumb pulled back), flange to
  the hover height over the grasp pose (fingertips > `hover_clearance_m` above the cube top);
- ``descend``: straight down to `grasp_height_m`, correcting x/y for the measured cube;
- ``close``: blend pre-grasp -> grasp over `close_steps` steps (the thumb `thumb_lead` times faster), then
  `settle_steps` steps still, while the plan finishes its descent to `grasp_height_m`;
- ``lift``: straight up by `lift_height_m`; ``done`` once the cube is up (then holds).

The arm's target moves at most ``speed_scale * 0.005 m`` per axis per 20 Hz step (the SpaceMouse's
0.1 m/s at full deflection), integrated from the measured flange at the first call after `reset`, and
stays `box_margin_m` inside the task's workspace box.

`evaluate_expert` runs the real-loop emulation on a fresh `SimRig(build_scene())` + `PickCube`: at 20 Hz
the SpaceMouse-rate clip of the flange target and ``rig.arm.command_pose`` at the task's reset
orientation; at 120 Hz the glove
(first-order lag of a human hand, as the live glove stand-in), the hybrid retargeter (nominal
calibration) and the hand's 8 rad/s rate limiter (`teleop.safety.HandRateLimiter`), then
``rig.hand.command`` and the physics for 1/120 s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState
from teleop.sim.expert_harness import MAX_STEP_M, ExpertCommand, ExpertHarness, step_toward
from teleop.sim.rig import SimRig
from teleop.sim.scene import Scene, build_scene
from teleop.sim.tasks import BRICK_GRASP_OFFSET_M, GRASP_OFFSET_M, PickCube, PickCubeConfig
from teleop.workspace import TASKS, TaskSpec

#: Flange height at the grasp [m]: the cube's centre (0.025 m) is then 0.18 m below the flange.
GRASP_HEIGHT_M = 0.205
#: For `pick_lego`: the brick's walls are 24 mm tall, so the flange goes as low as the workspace box lets the
#: expert (its floor 0.19 m + `box_margin_m`): the pads close on the upper half of the walls, the stud tops
#: 17 mm above the brick's centre.
BRICK_GRASP_HEIGHT_M = 0.201
BRICK_TOP_M = 0.017
#: The brick is light (28 g): fingers that reach its wall before the thumb reaches the other push it away
#: (3 cm, yawing it, in a failed grasp), so for it the thumb closes in half the blend.
BRICK_THUMB_LEAD = 2.0


def _ergo(thumb: tuple[float, ...], finger: tuple[float, ...], spread: tuple[float, ...] = (0.0,) * 4) -> NDArray:
    """Ergonomics (20,) [deg]: thumb [CMC spread, CMC flex, MCP, IP], one flexion triple for the fingers
    (index, middle, ring, pinky: [MCP, PIP, DIP]), per-finger MCP spread."""
    g = np.zeros(20)
    g[0:4] = thumb
    for i in range(4):
        g[4 * (i + 1)] = spread[i]
        g[4 * (i + 1) + 1 : 4 * (i + 1) + 4] = finger
    return g


#: Open hand (the glove's "open" calibration posture).
ERGO_OPEN = _ergo((0.0, 5.0, 5.0, 5.0), (0.0, 0.0, 0.0), (2.0, 0.0, -2.0, -4.0))
#: Pre-grasp: fingers raised forward (MCP 35, PIP 30, DIP 10 deg: tips ~0.12 m ahead of the flange,
#: 0.155 m below it) and the thumb pulled back (its tip retargets to ~(-0.025, -0.035, -0.17) m from the
#: flange): the open jaw spans ~0.15 m along y around the cube.
ERGO_PREGRASP = _ergo((48.7, 73.5, 15.8, 85.2), (35.0, 30.0, 10.0), (0.0, 0.0, 0.0, 0.0))
#: Grasp (tripod): fingers hanging (MCP 90, PIP 10, DIP 0: tips ~0.046 m ahead, 0.186 m below the
#: flange), thumb tip toward ~(-0.025, 0.03, -0.175) m: both ~2-3 cm past the cube's faces.
ERGO_GRASP = _ergo((19.9, 75.2, 23.9, 19.1), (90.0, 10.0, 0.0), (0.0, 0.0, 0.0, 0.0))
#: The alternative grasp the blend moves toward: fingers curled more at the PIP (a hook on the far
#: face), thumb a little deeper.
ERGO_GRASP_ALT = _ergo((22.0, 75.0, 25.0, 25.0), (80.0, 30.0, 10.0), (0.0, 0.0, 0.0, 0.0))


@dataclass(frozen=True)
class PickExpertConfig:
    """The expert's plan and its demonstration-diversity knobs (all drawn per episode from the seed)."""

    grasp_offset_m: tuple[float, float] = GRASP_OFFSET_M  # cube centre - flange (x, y) at the grasp [m]
    grasp_height_m: float = GRASP_HEIGHT_M  # flange z at the grasp [m]
    object_top_m: float = 0.025  # the object's top above its centre [m] (the cube's half edge)
    hover_clearance_m: float = 0.03  # pre-grasp fingertips above the cube top while approaching [m]
    lift_height_m: float = 0.10  # flange rise after the grasp [m]
    close_steps: int = 8  # 20 Hz steps blending pre-grasp -> grasp
    thumb_lead: float = 1.0  # the thumb closes this many times faster than the fingers (> 1: it arrives first)
    settle_steps: int = 6  # 20 Hz steps holding still after the blend, before lifting
    xy_tolerance_m: float = 0.004  # approach done when the flange is this close (x, y) [m]
    box_margin_m: float = 0.011  # the target stays this far inside the workspace box [m] (the
    # measured flange lags/overshoots the target by < 1 mm, so it stays >= 1 cm inside)
    speed_scale: float = 1.0  # fraction of the SpaceMouse's full speed, (0, 1]
    speed_noise: float = 0.0  # per-episode speed factor uniform in [1 - n, 1] x speed_scale
    approach_noise_m: float = 0.0  # per-episode grasp offset noise, uniform +-this per x/y axis [m]
    grasp_blend: float = 0.0  # per-episode blend toward ERGO_GRASP_ALT, uniform in [0, grasp_blend]

    def __post_init__(self) -> None:
        if not 0.19 <= self.grasp_height_m <= 0.40:
            raise ConfigError(f"grasp_height_m must be in [0.19, 0.40] m, got {self.grasp_height_m}")
        if not 0.0 < self.speed_scale <= 1.0:
            raise ConfigError(f"speed_scale must be in (0, 1], got {self.speed_scale}")
        if not 0.0 <= self.speed_noise < 1.0:
            raise ConfigError(f"speed_noise must be in [0, 1), got {self.speed_noise}")
        if not 0.0 <= self.approach_noise_m <= 0.02:
            raise ConfigError(f"approach_noise_m must be in [0, 0.02] m, got {self.approach_noise_m}")
        if not 0.0 <= self.grasp_blend <= 1.0:
            raise ConfigError(f"grasp_blend must be in [0, 1], got {self.grasp_blend}")
        if not 1.0 <= self.thumb_lead <= 10.0:
            raise ConfigError(f"thumb_lead must be in [1, 10], got {self.thumb_lead}")
        if self.close_steps < 1 or self.settle_steps < 0:
            raise ConfigError("close_steps must be >= 1 and settle_steps >= 0")
        if not 0.0 < self.object_top_m <= 0.1:
            raise ConfigError(f"object_top_m must be in (0, 0.1] m, got {self.object_top_m}")
        if not (0.0 <= self.hover_clearance_m <= 0.2 and 0.0 < self.lift_height_m <= 0.25):
            raise ConfigError("hover_clearance_m must be in [0, 0.2] m and lift_height_m in (0, 0.25] m")
        if not (0.0 < self.xy_tolerance_m <= 0.05 and 0.0 <= self.box_margin_m <= 0.05):
            raise ConfigError("xy_tolerance_m must be in (0, 0.05] m and box_margin_m in [0, 0.05] m")
        if len(self.grasp_offset_m) != 2 or not all(math.isfinite(v) for v in self.grasp_offset_m):
            raise ConfigError(f"grasp_offset_m must be 2 finite values [m], got {self.grasp_offset_m}")


def expert_config(task_name: str, noisy: bool) -> PickExpertConfig:
    """The expert's plan for a pick-family task; `noisy`: the demonstrations' per-episode variation."""
    c = PickExpertConfig()
    if task_name == "pick_lego":
        c = replace(
            c, grasp_offset_m=BRICK_GRASP_OFFSET_M, grasp_height_m=BRICK_GRASP_HEIGHT_M, object_top_m=BRICK_TOP_M,
            thumb_lead=BRICK_THUMB_LEAD,
        )  # fmt: skip
    return replace(c, speed_noise=0.3, approach_noise_m=0.004, grasp_blend=0.5) if noisy else c


#: Fingertips of the pre-grasp posture below the flange [m] (the lowest: the thumb).
_PREGRASP_DEPTH_M = 0.17


class PickCubeExpert:
    def __init__(self, task: TaskSpec, config: PickExpertConfig | None = None, seed: int = 0) -> None:
        self.task = task
        self.config = config or PickExpertConfig()
        self._rng = np.random.default_rng(seed)
        m = self.config.box_margin_m
        self._lo = np.asarray(task.workspace.lo) + m
        self._hi = np.asarray(task.workspace.hi) - m
        self.reset()

    def reset(self) -> None:
        """A new episode: draw its noise, restart the target from the measured flange at the next call."""
        c = self.config
        self._p_cmd: NDArray[np.float64] | None = None
        self.phase = "approach"
        self._k = 0  # steps in the current phase
        self._lift_z = 0.0
        self._offset = np.asarray(c.grasp_offset_m) + self._rng.uniform(-c.approach_noise_m, c.approach_noise_m, 2)
        self._step = MAX_STEP_M * c.speed_scale * self._rng.uniform(1.0 - c.speed_noise, 1.0)
        blend = self._rng.uniform(0.0, c.grasp_blend)
        self._grasp = (1.0 - blend) * ERGO_GRASP + blend * ERGO_GRASP_ALT

    @property
    def grasp_posture(self) -> NDArray[np.float64]:
        """This episode's grasp ergonomics (20,) [deg] (a copy)."""
        return self._grasp.copy()

    @property
    def grasp_offset(self) -> NDArray[np.float64]:
        """This episode's object centre - flange (x, y) at the grasp [m] (a copy)."""
        return self._offset.copy()

    @property
    def step_m(self) -> float:
        """This episode's flange target speed [m per 20 Hz step, per axis]."""
        return float(self._step)

    def _set(self, phase: str) -> None:
        self.phase, self._k = phase, 0

    def __call__(self, cube_pose: NDArray[np.float64], arm: ArmState, hand: HandState) -> ExpertCommand:
        c = self.config
        p_meas = arm.T_base_ee[:3, 3]
        if self._p_cmd is None:
            self._p_cmd = np.clip(p_meas, self._lo, self._hi)
        cube = np.asarray(cube_pose[:3], dtype=np.float64)
        # Where the flange grasps (kept inside the margin box: a cube at the region's edge is grasped a
        # little off-centre rather than the box left).
        grasp_xy = np.clip(cube[:2] - self._offset, self._lo[:2], self._hi[:2])
        hover_z = cube[2] + c.object_top_m + _PREGRASP_DEPTH_M + c.hover_clearance_m
        ergo = ERGO_PREGRASP
        if self.phase == "approach":
            goal = np.array([grasp_xy[0], grasp_xy[1], hover_z])
            if np.abs(p_meas[:2] - grasp_xy).max() < c.xy_tolerance_m and p_meas[2] < hover_z + 0.02:
                self._set("descend")
        if self.phase == "descend":
            goal = np.array([grasp_xy[0], grasp_xy[1], c.grasp_height_m])
            if p_meas[2] < c.grasp_height_m + 0.004:
                self._set("close")
        if self.phase == "close":
            # (the plan itself goes on to the grasp height: through the devices the flange can run a few mm ahead
            # of the plan, and closing where the plan was then would grasp ~1 cm high)
            goal = np.array([self._p_cmd[0], self._p_cmd[1], c.grasp_height_m])
            s = min(1.0, (self._k + 1) / c.close_steps)
            ergo = (1.0 - s) * ERGO_PREGRASP + s * self._grasp
            s_th = min(1.0, s * c.thumb_lead)  # the thumb's part of the blend (ergonomics [0:4])
            ergo[:4] = (1.0 - s_th) * ERGO_PREGRASP[:4] + s_th * self._grasp[:4]
            if self._k >= c.close_steps + c.settle_steps:
                self._lift_z = p_meas[2] + c.lift_height_m
                self._set("lift")
        if self.phase in ("lift", "done"):
            goal = np.array([self._p_cmd[0], self._p_cmd[1], self._lift_z])
            ergo = self._grasp
            if self.phase == "lift" and p_meas[2] > self._lift_z - 0.01:
                self._set("done")
        self._k += 1
        self._p_cmd = step_toward(self._p_cmd, goal, self._step, self._lo, self._hi)
        return ExpertCommand(self._p_cmd.copy(), np.array(ergo, dtype=np.float64), self.phase)


@dataclass
class _Episode:
    success: bool
    steps: int
    reason: str
    min_margin_m: float
    max_penetration_m: float
    max_tilt_deg: float
    phases: dict[str, int] = field(default_factory=dict)


def _tilt_deg(T: NDArray[np.float64], R_ref: NDArray[np.float64]) -> float:
    """Angle between the flange's rotation and `R_ref` [deg]."""
    c = (np.trace(R_ref.T @ T[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def cube_penetration(rig: SimRig, body: str = "cube") -> float:
    """Deepest penetration of any contact involving `body`'s geoms [m] (0 when none)."""
    m, d = rig.model, rig.data
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    worst = 0.0
    for i in range(d.ncon):
        con = d.contact[i]
        if bid in (m.geom_bodyid[con.geom1], m.geom_bodyid[con.geom2]):
            worst = max(worst, -float(con.dist))
    return worst


def cube_hand_contacts(rig: SimRig, body: str = "cube") -> list[str]:
    """Names of the hand geoms touching `body`."""
    m, d = rig.model, rig.data
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    out = []
    for i in range(d.ncon):
        g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
        for a, b in ((g1, g2), (g2, g1)):
            if m.geom_bodyid[a] == bid:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, b) or ""
                if name.startswith("hand/"):
                    out.append(name)
    return out


class PickHarness(ExpertHarness):
    """`ExpertHarness` on a fresh `SimRig` + `PickCube`."""

    def __init__(
        self, task: TaskSpec, seed: int = 0, glove_tau_s: float = 0.12, scene: Scene | None = None,
        pick: PickCubeConfig | None = None,
    ) -> None:  # fmt: skip
        rig = SimRig(scene if scene is not None else build_scene())
        self.pick = PickCube(rig, task, pick, seed=seed)
        super().__init__(task, rig, self.pick, ERGO_OPEN, glove_tau_s)


def run_episode(h: PickHarness, expert: PickCubeExpert, horizon: int | None = None) -> _Episode:
    worst = {"pen": 0.0, "tilt": 0.0}  # cube penetration while lifting [m], flange tilt [deg]

    def measure(cmd: ExpertCommand) -> None:
        worst["tilt"] = max(worst["tilt"], _tilt_deg(h.rig.arm.state().T_base_ee, h.task.R_reset))
        if cmd.phase in ("lift", "done"):
            worst["pen"] = max(worst["pen"], cube_penetration(h.rig, h.pick.config.body))

    r = h.rollout(expert, horizon, on_step=measure)
    pen, tilt = worst["pen"], worst["tilt"]
    if r.feedback is not None:
        ok = r.feedback.outcome is Outcome.SUCCESS
        return _Episode(ok, r.steps, "" if ok else "cube fell off the table", r.margin_m, pen, tilt, r.phases)
    z = h.pick.state()[2]
    touching = cube_hand_contacts(h.rig, h.pick.config.body)
    reason = f"timeout in phase {expert.phase} (object z {z:.3f} m, hand contacts {touching})"
    return _Episode(False, r.steps, reason, r.margin_m, pen, tilt, r.phases)


def evaluate_expert(
    n: int,
    seed: int = 0,
    config: PickExpertConfig | None = None,
    task: TaskSpec | None = None,
    horizon: int | None = None,
    scene_overrides: dict[str, Any] | None = None,
    pick: PickCubeConfig | None = None,
) -> dict[str, Any]:
    """Run `n` episodes (placement seeds `seed .. seed + n - 1`, one fresh rig each) ->
    ``{"n", "successes", "success_rate", "steps", "failures": [(seed, reason)], "min_margin_m",
    "max_penetration_m", "max_tilt_deg", "wall_s_per_episode"}``; `scene_overrides` go to `build_scene` (e.g. another
    cube: ``{"objects": (Box(friction=0.6),)}``); `min_margin_m` is the smallest distance of the
    commanded and measured flange to the workspace box's faces over all episodes (> 0: inside),
    `max_penetration_m` the deepest cube contact while lifting, `max_tilt_deg` the largest deviation of
    the measured flange orientation from the task's reset orientation."""
    task = task or TASKS["pick_cube"]
    steps: list[int] = []
    failures: list[tuple[int, str]] = []
    margin, pen, tilt = math.inf, 0.0, 0.0
    t0 = time.perf_counter()
    for s in range(seed, seed + n):
        h = PickHarness(task, seed=s, scene=build_scene(**(scene_overrides or {})), pick=pick)
        ep = run_episode(h, PickCubeExpert(task, config, seed=s), horizon)
        steps.append(ep.steps)
        margin, pen, tilt = min(margin, ep.min_margin_m), max(pen, ep.max_penetration_m), max(tilt, ep.max_tilt_deg)
        if not ep.success:
            failures.append((s, ep.reason))
    wall = time.perf_counter() - t0
    return {
        "n": n,
        "successes": n - len(failures),
        "success_rate": (n - len(failures)) / max(n, 1),
        "steps": steps,
        "failures": failures,
        "min_margin_m": margin,
        "max_penetration_m": pen,
        "max_tilt_deg": tilt,
        "wall_s_per_episode": wall / max(n, 1),
    }


__all__ = [
    "ERGO_GRASP",
    "ERGO_OPEN",
    "ERGO_PREGRASP",
    "GRASP_OFFSET_M",
    "ExpertCommand",
    "PickCubeExpert",
    "PickExpertConfig",
    "PickHarness",
    "evaluate_expert",
]
