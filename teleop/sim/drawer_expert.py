"""A scripted expert for `pull_drawer`: what a skilled operator does with the SpaceMouse and the glove.

Decisions come from the simulator state only: the handle bar position and the drawer opening of
`PullDrawer.state()`, and the measured flange `ArmState.T_base_ee`. The output (`ExpertCommand`, shared
with the cube expert) is what the operator commands through the devices: a flange target position (what
the SpaceMouse twist, integrated at 20 Hz, makes of the operator's push; orientation fixed at the task's
reset orientation) and the glove's ergonomics posture (20,) [deg] (Manus convention, thumb first), which
the hybrid retargeter turns, with the fingertips of `retarget.synthetic_glove.HumanHand`, into LEAP joint
targets exactly as for a real glove. With the nominal calibration the finger flexions map one to one
(1 deg of MCP/PIP/DIP stretch = 1 deg of LEAP joint).

The grasp is a hook from above: the hand hangs its fingers straight down (MCP 90 deg, PIP/DIP 0: a
"table-top" hand), lowers them into the gap between the bar and the drawer front, then curls PIP and
DIP (70 / 55 deg) so the distal pads wrap under and behind the bar, and pulls along the slide. Measured
in the scene: the hanging LEAP fingers occupy 0.031-0.066 m ahead of the flange along its x axis
(0.12-0.19 m below it); the bar centre sits `grasp_offset_m` = (0.018, 0, 0.165) m from the flange in the
flange frame at the grasp, 7 mm short of the fingers' palmar side and 12 mm clear of the drawer front.

Phases (`ExpertCommand.phase`): ``approach`` (hand to the hook, flange to `hover_m` above the grasp
pose), ``descend`` (straight down, fingers into the gap), ``grip`` (curl, `grip_steps` still),
``pull`` (along the slide until the opening passes the success distance), ``done`` (hold). When the
flange runs ahead of the drawer by `slip_m` (the hook slipped) or the pull ends short: ``release``
(uncurl, then up to the hover height) and a new ``approach`` at the handle's new position.

The target moves at most ``speed_scale * 0.005 m`` per axis per 20 Hz step (the SpaceMouse's 0.1 m/s
at full deflection), from the measured flange at the first call after `reset`, and stays
`box_margin_m` inside the task's workspace box.

`evaluate_expert` runs the real loop's command path on a `SimRig(drawer_scene())` + `PullDrawer`: the
arm at the task's reset pose (joint posture by IK), at 20 Hz ``p_cmd += clip(p_target - p_cmd, +-0.005)``
per axis and ``rig.arm.command_pose((R_reset, p_cmd))``; at 120 Hz (6 ticks per step) the glove (a
first-order lag of a human hand, as the live glove stand-in), the hybrid retargeter (nominal
calibration), the hand's 8 rad/s rate limit (`teleop.safety.HandRateLimiter`) and ``rig.hand.command``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from retarget.synthetic_glove import posture
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState
from teleop.sim.drawer import Drawer, PullDrawer, PullDrawerConfig, drawer_scene
from teleop.sim.expert_harness import MAX_STEP_M, ExpertCommand, ExpertHarness, step_toward
from teleop.sim.rig import SimRig
from teleop.sim.scene import Scene
from teleop.workspace import TASKS, TaskSpec

#: SpaceMouse full deflection: 0.1 m/s per axis, integrated at 20 Hz.


def _ergo(thumb: tuple[float, ...], finger: tuple[float, float, float]) -> NDArray[np.float64]:
    """Ergonomics (20,) [deg]: thumb [CMC spread, CMC flex, MCP, IP], then one [MCP, PIP, DIP] flexion
    triple for index, middle, ring and pinky, spreads 0."""
    g = np.zeros(20)
    g[0:4] = thumb
    for i in range(1, 5):
        g[4 * i + 1 : 4 * i + 4] = finger
    return g


#: Open hand (the glove's "open" calibration posture).
ERGO_OPEN = posture("open")
#: Pre-grasp hook: fingers hang straight down from the knuckles, thumb relaxed beside the index.
ERGO_HOOK = _ergo((0.0, 5.0, 5.0, 5.0), (90.0, 0.0, 0.0))
#: Grasp: fingers curled round the bar (PIP 70, DIP 55 deg; LEAP PIP 1.22, DIP 0.96 rad).
ERGO_GRIP = _ergo((0.0, 5.0, 5.0, 5.0), (90.0, 70.0, 55.0))
#: The postures a simulated operator blends to mirror the robot's hand (open, pre-grasp, grasp).
MIRROR_POSTURES: tuple[NDArray[np.float64], ...] = (ERGO_OPEN, ERGO_HOOK, ERGO_GRIP)


@dataclass(frozen=True)
class PullDrawerExpertConfig:
    """Expert knobs. Noise terms are drawn once per episode (at `reset`) from the expert's seed."""

    grasp_offset_m: tuple[float, float, float] = (0.018, 0.0, 0.165)  # bar centre in the flange frame at the grasp
    pull_yaw_deg: float = Drawer().yaw_deg  # [deg] the drawer's yaw: it opens along -(cos, sin, 0) of it
    success_m: float = PullDrawerConfig().success_m  # [m] opening the expert pulls to
    pull_extra_m: float = 0.015  # [m] pull target past the success opening
    hover_m: float = 0.05  # [m] flange above the grasp height before the descent
    tolerance_m: float = 0.004  # [m] arrival tolerance of approach/descend
    grip_steps: int = 8  # 20 Hz steps holding still while the fingers curl
    descend_steps: int = 30  # 20 Hz steps after which a descent that has not arrived counts as blocked
    slip_m: float = 0.03  # [m] flange ahead of the drawer (along the pull) that counts as a lost hook
    box_margin_m: float = 0.003  # [m] targets stay this far inside the workspace box
    speed_scale: float = 1.0  # fraction of the SpaceMouse's full speed
    speed_noise: float = 0.0  # speed scale drawn in [speed_scale * (1 - noise), speed_scale]
    lateral_noise_m: float = 0.0  # [m] std of where along the bar the hand grasps (clipped to 2 std)
    depth_noise_m: float = 0.0  # [m] std of the grasp depth error toward the drawer front (clipped to 2 std)
    hover_noise_m: float = 0.0  # [m] std of the hover height
    posture_noise_deg: float = 0.0  # [deg] std of the grip's finger flexion
    grip_steps_noise: int = 0  # extra grip steps drawn in [0, noise]

    def __post_init__(self) -> None:
        if not 0.0 < self.speed_scale <= 1.0 or not 0.0 <= self.speed_noise < 1.0:
            raise ConfigError(f"speed_scale must be in (0, 1] and speed_noise in [0, 1), got {self.speed_scale}")
        if min(self.lateral_noise_m, self.depth_noise_m, self.hover_noise_m, self.posture_noise_deg) < 0.0:
            raise ConfigError("noise terms must be >= 0")
        if self.depth_noise_m > 0.004:
            raise ConfigError(
                f"depth_noise_m > 4 mm puts the fingers on the bar or the drawer front, got {self.depth_noise_m}"
            )
        if not (0.0 < self.success_m and 0.0 <= self.pull_extra_m and 0.01 <= self.hover_m <= 0.15):
            raise ConfigError("need success_m > 0, pull_extra_m >= 0 and hover_m in [0.01, 0.15] m")
        if not (0.001 <= self.tolerance_m <= 0.02 and 0.005 <= self.slip_m and 0.0 <= self.box_margin_m <= 0.02):
            raise ConfigError("tolerance_m in [1, 20] mm, slip_m >= 5 mm and box_margin_m in [0, 20] mm required")
        if self.grip_steps < 1 or self.grip_steps_noise < 0:
            raise ConfigError("grip_steps must be >= 1 and grip_steps_noise >= 0")


def noisy_config() -> PullDrawerExpertConfig:
    """The knobs for diverse demonstrations (speed, where on the bar, depth, hover, grip posture and timing)."""
    return PullDrawerExpertConfig(
        speed_noise=0.3,
        lateral_noise_m=0.008,
        depth_noise_m=0.0015,
        hover_noise_m=0.01,
        posture_noise_deg=4.0,
        grip_steps_noise=4,
    )


class PullDrawerExpert:
    """See the module docstring. ``expert(task_state, arm, hand) -> ExpertCommand`` once per 20 Hz step."""

    def __init__(self, task: TaskSpec, config: PullDrawerExpertConfig | None = None, seed: int = 0) -> None:
        self.task = task
        self.config = c = config or PullDrawerExpertConfig()
        self._rng = np.random.default_rng(seed)
        self._R = task.R_reset
        yaw = math.radians(c.pull_yaw_deg)
        self.pull_direction = np.array([-math.cos(yaw), -math.sin(yaw), 0.0])  # (3,) world, unit
        self._lateral = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # along the bar
        m = c.box_margin_m
        self._lo = np.asarray(task.workspace.lo) + m
        self._hi = np.asarray(task.workspace.hi) - m
        self.reset()

    def reset(self) -> None:
        """Start a new episode (draws this episode's noise)."""
        c, rng = self.config, self._rng
        self.phase = "approach"
        self._k = 0  # steps in the current phase
        self._p_cmd: NDArray[np.float64] | None = None
        self._speed = c.speed_scale * (1.0 - c.speed_noise * rng.uniform())
        self._step = MAX_STEP_M * self._speed
        lateral = c.lateral_noise_m * float(np.clip(rng.standard_normal(), -2.0, 2.0))
        depth = c.depth_noise_m * float(np.clip(rng.standard_normal(), -2.0, 2.0))
        self._shift = lateral * self._lateral - depth * self.pull_direction
        self._hover = c.hover_m + c.hover_noise_m * float(np.clip(rng.standard_normal(), -2.0, 2.0))
        self._grip = ERGO_GRIP.copy()
        flex = c.posture_noise_deg * rng.standard_normal(3)
        for i in range(1, 5):
            self._grip[4 * i + 2 : 4 * i + 4] += flex[1:]
            self._grip[4 * i + 1] += 0.5 * flex[0]
        self._grip_steps = c.grip_steps + int(rng.integers(0, c.grip_steps_noise + 1))
        self._grasp = np.zeros(3)
        self._open0 = 0.0
        self.regrasps = 0

    @property
    def grip_posture(self) -> NDArray[np.float64]:
        """This episode's grip ergonomics (20,) [deg] (a copy)."""
        return self._grip.copy()

    @property
    def step_m(self) -> float:
        """This episode's flange target speed [m per 20 Hz step, per axis]."""
        return float(self._step)

    def _set(self, phase: str) -> None:
        self.phase, self._k = phase, 0

    def grasp_pose(self, handle: NDArray[np.float64]) -> NDArray[np.float64]:
        """Flange position (3,) [m] that puts the bar centre (3,) [m] at the grasp offset (this episode's noise in)."""
        p = handle - self._R @ np.asarray(self.config.grasp_offset_m) + self._shift
        return np.clip(p, self._lo, self._hi)

    def __call__(self, task_state: NDArray[np.float64], arm: ArmState, hand: HandState) -> ExpertCommand:
        c = self.config
        handle, opening = np.asarray(task_state[:3], dtype=np.float64), float(task_state[3])
        p = arm.T_base_ee[:3, 3]
        if self._p_cmd is None:
            self._p_cmd = p.copy()
        # Approach and descend aim at where the handle is with the drawer closed: a finger brushing the bar
        # on the way down must not drag the target (and the hand) along with the drawer.
        grasp = self.grasp_pose(handle if self.phase in ("pull", "done") else handle - opening * self.pull_direction)
        hover = grasp + np.array([0.0, 0.0, self._hover])
        ergo = ERGO_HOOK
        goal = p
        if self.phase == "approach":
            goal = hover
            if np.linalg.norm(p - hover) < c.tolerance_m and self._k >= 8:
                self._set("descend")
        if self.phase == "descend":
            goal = grasp
            if abs(p[2] - grasp[2]) < c.tolerance_m and np.linalg.norm(p[:2] - grasp[:2]) < c.tolerance_m:
                self._set("grip")
                self._grasp = grasp.copy()
            elif self._k > c.descend_steps:  # blocked (a finger on the bar or the drawer): back up, re-aim
                self._set("release")
                self.regrasps += 1
        if self.phase == "grip":
            goal, ergo = self._grasp, self._grip
            if self._k >= self._grip_steps:
                self._set("pull")
                self._open0 = opening
        if self.phase == "pull":
            ergo = self._grip
            end = self._grasp + self.pull_direction * (c.success_m + c.pull_extra_m - self._open0)
            goal = end
            travel = float((p - self._grasp) @ self.pull_direction)
            reached = np.linalg.norm(self._p_cmd - np.clip(end, self._lo, self._hi)) < 1e-6
            if opening >= c.success_m:
                self._set("done")
            elif travel - (opening - self._open0) > c.slip_m or (reached and self._k > 60):
                self._set("release")
                self.regrasps += 1
        if self.phase == "done":
            goal, ergo = self._p_cmd, self._grip
        if self.phase == "release":
            self._shift[:] = 0.0  # the operator re-aims at the bar's centre
            goal = self._p_cmd if self._k < self._grip_steps else self._p_cmd + np.array([0.0, 0.0, self._hover])
            if self._k >= self._grip_steps and p[2] > grasp[2] + self._hover - c.tolerance_m:
                self._set("approach")
        self._k += 1
        self._p_cmd = step_toward(self._p_cmd, goal, self._step, self._lo, self._hi)
        return ExpertCommand(self._p_cmd.copy(), np.array(ergo, dtype=np.float64), self.phase)


@dataclass
class DrawerEpisode:
    success: bool
    steps: int  # 20 Hz steps until success (or the horizon)
    reason: str  # "" on success
    min_margin_m: float  # smallest distance of the measured flange (and the targets) inside the workspace box
    final_opening_m: float
    regrasps: int
    wall_s: float
    phases: dict[str, int] = field(default_factory=dict)  # first step of each phase


class DrawerHarness(ExpertHarness):
    """`ExpertHarness` on a fresh `SimRig` + `PullDrawer`."""

    def __init__(
        self,
        task: TaskSpec | None = None,
        seed: int = 0,
        glove_tau_s: float = 0.12,
        scene: Scene | None = None,
        task_config: PullDrawerConfig | None = None,
    ) -> None:
        task = task or TASKS["pull_drawer"]
        rig = SimRig(scene if scene is not None else drawer_scene(cameras=False))
        self.pull = PullDrawer(rig, task, task_config, seed=seed)
        super().__init__(task, rig, self.pull, ERGO_OPEN, glove_tau_s)


def run_episode(h: DrawerHarness, expert: PullDrawerExpert, horizon: int | None = None) -> DrawerEpisode:
    """One episode from a fresh reset; ends at success or the horizon (20 Hz steps; `PullDrawer` has no
    failure outcome)."""
    r = h.rollout(expert, horizon)
    if r.feedback is not None and r.feedback.outcome is Outcome.SUCCESS:
        return DrawerEpisode(True, r.steps, "", r.margin_m, h.pull.opening, expert.regrasps, r.wall_s, r.phases)
    reason = f"timeout in phase {expert.phase} (opening {h.pull.opening:.3f} m, {expert.regrasps} regrasps)"
    return DrawerEpisode(False, r.steps, reason, r.margin_m, h.pull.opening, expert.regrasps, r.wall_s, r.phases)


def evaluate_expert(
    n: int,
    seed: int = 0,
    config: PullDrawerExpertConfig | None = None,
    task: TaskSpec | None = None,
    horizon: int | None = None,
    task_config: PullDrawerConfig | None = None,
) -> dict[str, Any]:
    """Run `n` episodes (cabinet placements from `seed`, expert noise from `seed`); -> a summary:
    ``successes``, ``success_rate``, ``steps`` (per episode), ``failures`` (reasons), ``min_margin_m``
    (smallest distance inside the workspace box over all episodes, measured flange and targets),
    ``wall_s`` (per episode), ``regrasps`` (per episode)."""
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n}")
    h = DrawerHarness(task, seed=seed, task_config=task_config)
    cfg = config or PullDrawerExpertConfig()
    if task_config is not None:
        cfg = replace(cfg, success_m=task_config.success_m)
    expert = PullDrawerExpert(h.task, cfg, seed=seed)
    eps = [run_episode(h, expert, horizon) for _ in range(n)]
    return {
        "episodes": n,
        "successes": sum(e.success for e in eps),
        "success_rate": sum(e.success for e in eps) / n,
        "steps": [e.steps for e in eps],
        "failures": [e.reason for e in eps if not e.success],
        "min_margin_m": min(e.min_margin_m for e in eps),
        "final_opening_m": [round(e.final_opening_m, 4) for e in eps],
        "regrasps": [e.regrasps for e in eps],
        "wall_s": [round(e.wall_s, 3) for e in eps],
    }


__all__ = [
    "ERGO_GRIP",
    "ERGO_HOOK",
    "ERGO_OPEN",
    "MIRROR_POSTURES",
    "DrawerEpisode",
    "DrawerHarness",
    "ExpertCommand",
    "PullDrawerExpert",
    "PullDrawerExpertConfig",
    "evaluate_expert",
    "noisy_config",
    "run_episode",
]
