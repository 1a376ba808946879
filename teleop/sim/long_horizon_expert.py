"""A scripted expert for `long_horizon`: pull the drawer open, put the cube in, push the drawer shut.

It composes the existing experts: `PullDrawerExpert` (hook the bar, pull) and `PickCubeExpert` (the top-down
tripod, here at the drawer family's orientation with `CUBE_GRASP_OFFSET_M`, on the riser), and adds the
moves between them. Decisions come from the simulator state only (`LongHorizon.state()`: handle, opening,
cube pose; the measured flange and hand); the output is the same `ExpertCommand` the other experts give
(a flange target position, what the SpaceMouse twist integrated at 20 Hz makes of the operator's push, at
the task's fixed reset orientation, and the glove's ergonomics posture (20,) [deg]), so it drives the
same stand-in device path (`whirl demos`).

Which stage to work on is read from the state at the first call after `reset` (and after a drop): the cube
inside the drawer -> close it; the drawer opened by less than `place_open_m` -> pull; else pick and place (the
pick straight away, without the transit, when the flange is already within `regrasp_xy_m` of the cube's
grasp pose: the hand over the cube, as after a drop). The simulated operator resets the expert at each
takeover, so a rescue resumes from what the scene shows.

Phases (`ExpertCommand.phase`):
- the pull: ``approach``, ``descend``, ``grip``, ``pull``, ``release`` (`PullDrawerExpert`, pulling to its
  `success_m`), then ``unhook`` (the grip held at the pull's end until the flange and the drawer have stopped;
  then the fingers uncurl to the hook posture for `unhook_steps`), then ``lift_off`` (up to `carry_z_m`
  and `lift_off_back_m` back along the pull: out of the gap between bar and front);
- the pick: ``transit`` (up to `carry_z_m`, then over the cube's grasp pose at that height: the hand never
  crosses the drawer low), then ``pick_approach``, ``pick_descend``, ``pick_close``, ``pick_lift``
  (`PickCubeExpert` at `grasp_height_m`);
- the place: ``raise`` (straight up to `carry_z_m`, the cube's bottom above the drawer's walls),
  ``carry`` (over the place pose: the cube's centre `LongHorizonConfig.place_in_front_m` in front of the
  carcass, on the drawer's centre line), ``lower`` (to `place_height_m`, the cube's bottom ~8 mm above the
  drawer floor), ``let_go`` (thumb back and fingers a little forward, `ERGO_RELEASE`: they move off the
  cube without swinging into the carcass's front rail; `release_steps` + `settle_steps`), ``retreat``
  (up to `carry_z_m`);
- the close: ``close_approach`` (hook posture, across at `carry_z_m` to above the bar where it is now, then
  down to the pull's hover height),
  ``close_descend`` (fingers into the gap), ``push`` (along the slide into the cabinet, to
  `push_extra_m` past shut, until the opening is under `closed_m`), ``leave`` (straight up by
  `leave_m`), ``done`` (holds).
If the drawer is found opened by less than `place_open_m` after the lift-off (the fingers pushed it back
in on their way out), it is pulled again, the drawer expert aiming at the bar where it is now; if the cube
is seen back on the riser while carried (dropped), the pick starts over; a close descent that
does not arrive (blocked on the bar) or a push that stalls is retried from ``close_approach``.

The target moves at most ``speed * 0.005 m`` per axis per 20 Hz step (the SpaceMouse's 0.1 m/s at full
deflection; the speed is the pull expert's draw for the pull and the close, the pick expert's for the rest)
and stays inside the task's workspace box less each sub-expert's margin.

`evaluate_expert` runs it in the fast `ExpertHarness` (the stand-in for the device path, see
`teleop.sim.expert_harness`) on a `SimRig(long_horizon_scene())` + `LongHorizon`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.episode import Outcome
from teleop.interfaces import ArmState, HandState
from teleop.sim import drawer_expert as de
from teleop.sim import pick_expert as pe
from teleop.sim.drawer import Drawer
from teleop.sim.expert_harness import ExpertCommand, ExpertHarness, step_toward
from teleop.sim.long_horizon import (
    CUBE_GRASP_OFFSET_M,
    LONG_HORIZON_DRAWER,
    LongHorizon,
    LongHorizonConfig,
    Riser,
    long_horizon_scene,
)
from teleop.sim.rig import SimRig
from teleop.workspace import TASKS, TaskSpec

#: Letting go inside the drawer: the thumb back as in the pick's pre-grasp, the fingers hanging 10 deg forward
#: of vertical (MCP 80, PIP/DIP 0): off the cube's far face, their upper links clear of the front rail.
ERGO_RELEASE = pe.ERGO_PREGRASP.copy()
for _f in range(1, 5):
    ERGO_RELEASE[4 * _f + 1 : 4 * _f + 4] = (80.0, 0.0, 0.0)
#: The postures a simulated operator blends to mirror the robot's hand: open, the hook pair, then the pick's
#: pre-grasp -> grasp (the last two: the closure path of its failed-grasp check).
MIRROR_POSTURES: tuple[NDArray[np.float64], ...] = (
    pe.ERGO_OPEN, de.ERGO_HOOK, de.ERGO_GRIP, pe.ERGO_PREGRASP, pe.ERGO_GRASP,
)  # fmt: skip
#: The cube's centre on the riser [m] (the riser's 2 cm top plus the cube's half edge).
_RISER_REST_Z = Riser().top_z + 0.025


@dataclass(frozen=True)
class LongHorizonExpertConfig:
    """The expert's plan and its demonstration-diversity knobs (drawn per episode from the seed)."""

    pull: de.PullDrawerExpertConfig = field(
        default_factory=lambda: de.PullDrawerExpertConfig(success_m=0.155, pull_extra_m=0.01)
    )
    pick: pe.PickExpertConfig = field(
        default_factory=lambda: pe.PickExpertConfig(
            grasp_offset_m=CUBE_GRASP_OFFSET_M[:2], grasp_height_m=_RISER_REST_Z - CUBE_GRASP_OFFSET_M[2]
        )
    )
    drawer: Drawer = LONG_HORIZON_DRAWER  # the cabinet's geometry (where the cube goes relative to the bar)
    task: LongHorizonConfig = field(default_factory=LongHorizonConfig)  # open_m, closed_m, place_in_front_m
    place_open_m: float = 0.145  # [m] the opening the place needs (the thumb behind the cube clears the front)
    carry_z_m: float = 0.52  # [m] flange height for moves across the scene (the held cube's bottom 0.31 m up)
    place_height_m: float = 0.42  # [m] flange height when letting go (the cube ~8 mm above the drawer floor)
    settle_tolerance_m: float = 0.003  # [m] the unhook uncurls once the flange is this close to the pull's end ...
    settle_max_steps: int = 30  # ... or after this many 20 Hz steps
    still_m_per_step: float = 0.0005  # [m] the drawer counts as stopped when its opening changes less per step
    unhook_steps: int = 14  # 20 Hz steps uncurling before rising out of the handle gap
    lift_off_back_m: float = 0.015  # [m] the rise out of the gap also moves this far back along the pull
    push_steps: int = 120  # 20 Hz steps after which a push that has not shut the drawer counts as stalled
    release_steps: int = 6  # 20 Hz steps blending the grasp into `ERGO_RELEASE` inside the drawer ...
    settle_steps: int = 6  # ... then this many still before the retreat
    push_extra_m: float = 0.01  # [m] push target past shut (the slide's limit stops the drawer)
    leave_m: float = 0.08  # [m] rise after the push
    xy_tolerance_m: float = 0.005  # [m] a move across is done this close (x, y)
    #: [m] a pick read from the scene (`reset`) starts without the transit's climb when the flange is already
    #: this close (x, y, per axis) to the cube's grasp pose: the hand over the cube (a drop), no drawer to cross
    regrasp_xy_m: float = 0.02
    place_noise_m: float = 0.0  # [m] per-episode error of where the cube goes, uniform +-this per axis
    max_close_tries: int = 4  # close descents / pushes tried before the expert gives up (``leave``, ``done``)

    def __post_init__(self) -> None:
        lo, hi = 0.30, 0.64
        if not lo <= self.carry_z_m <= hi:
            raise ConfigError(f"carry_z_m must be in [{lo}, {hi}] m, got {self.carry_z_m}")
        if not 0.30 <= self.place_height_m <= self.carry_z_m:
            raise ConfigError(
                f"place_height_m must be in [0.30, carry_z_m = {self.carry_z_m}] m, got {self.place_height_m}"
            )
        steps = (self.unhook_steps, self.release_steps, self.max_close_tries, self.settle_max_steps, self.push_steps)
        if min(steps) < 1 or self.settle_steps < 0:
            raise ConfigError(
                "unhook_steps, release_steps, max_close_tries, settle_max_steps and push_steps must be >= 1, "
                f"settle_steps >= 0, got {steps}, {self.settle_steps}"
            )
        if not 0.0 <= self.lift_off_back_m <= 0.05:
            raise ConfigError(f"lift_off_back_m must be in [0, 0.05] m, got {self.lift_off_back_m}")
        if not 0.0005 <= self.settle_tolerance_m <= 0.02:
            raise ConfigError(f"settle_tolerance_m must be in [0.0005, 0.02] m, got {self.settle_tolerance_m}")
        if not (0.0 <= self.push_extra_m <= 0.03 and 0.02 <= self.leave_m <= 0.2):
            raise ConfigError("push_extra_m must be in [0, 0.03] m and leave_m in [0.02, 0.2] m")
        if not (0.0 < self.xy_tolerance_m <= 0.02 and 0.0 <= self.place_noise_m <= 0.015):
            raise ConfigError("xy_tolerance_m must be in (0, 0.02] m and place_noise_m in [0, 0.015] m")
        if not 0.0 <= self.regrasp_xy_m <= 0.03:
            raise ConfigError(f"regrasp_xy_m must be in [0, 0.03] m, got {self.regrasp_xy_m}")
        if not self.task.open_m <= self.place_open_m <= self.pull.success_m:
            raise ConfigError(
                f"place_open_m must be in [open_m = {self.task.open_m}, the pull's success_m = "
                f"{self.pull.success_m}] m, got {self.place_open_m}"
            )


def noisy_config() -> LongHorizonExpertConfig:
    """The knobs for diverse demonstrations: the pull's and the pick's noise, and where the cube goes."""
    c = LongHorizonExpertConfig()
    pull = replace(de.noisy_config(), success_m=c.pull.success_m, pull_extra_m=c.pull.pull_extra_m)
    pick = replace(c.pick, speed_noise=0.3, approach_noise_m=0.004, grasp_blend=0.5)
    return replace(c, pull=pull, pick=pick, place_noise_m=0.008)


class LongHorizonExpert:
    """See the module docstring. ``expert(task_state, arm, hand) -> ExpertCommand`` once per 20 Hz step."""

    def __init__(self, task: TaskSpec, config: LongHorizonExpertConfig | None = None, seed: int = 0) -> None:
        self.task = task
        self.config = c = config or LongHorizonExpertConfig()
        self._rng = np.random.default_rng(seed)
        self.puller = de.PullDrawerExpert(task, c.pull, seed=int(self._rng.integers(2**31)))
        self.picker = pe.PickCubeExpert(task, c.pick, seed=int(self._rng.integers(2**31)))
        yaw = math.radians(c.pull.pull_yaw_deg)
        self._R_cab = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0, 0, 1.0]])
        self._handle_in_drawer = c.drawer.handle_in_cabinet  # the bar in the drawer frame (3,) [m]
        lo, hi = np.asarray(task.workspace.lo), np.asarray(task.workspace.hi)
        self._box_pull = (lo + c.pull.box_margin_m, hi - c.pull.box_margin_m)  # the pull and the close
        self._box_pick = (lo + c.pick.box_margin_m, hi - c.pick.box_margin_m)  # the pick and the place
        self._lo, self._hi = self._box_pick
        self.reset()

    def reset(self) -> None:
        """A new episode (or a takeover): draw the noise; the stage is read from the state at the next call."""
        self.puller.reset()
        self.picker.reset()
        self.phase = "start"
        self._k = 0
        self._p_cmd: NDArray[np.float64] | None = None
        self._place_shift = self._rng.uniform(-1.0, 1.0, 2) * self.config.place_noise_m
        self._hold = np.zeros(3)
        self._unhook_at: int | None = None  # the unhook's step at which the fingers started to uncurl
        self._over_bar = False  # the close's approach has crossed to above the bar
        self._opening_prev = 0.0  # [m] the opening at the previous step (the unhook waits for the drawer to stop)
        self._pull_origin = 0.0  # [m] the opening when the current pull began
        self.close_tries = 0

    def _set(self, phase: str) -> None:
        self.phase, self._k = phase, 0

    # --- geometry from the state --------------------------------------------------------------------

    def cube_in_drawer_frame(self, task_state: NDArray[np.float64]) -> NDArray[np.float64]:
        """The cube's centre (3,) [m] in the drawer frame, from the handle and cube positions of the state."""
        handle, cube = task_state[:3], task_state[4:7]
        return self._R_cab.T @ (cube - handle) + self._handle_in_drawer

    def cube_in_drawer(self, task_state: NDArray[np.float64]) -> bool:
        p, d = self.cube_in_drawer_frame(task_state), self.config.drawer
        return bool(0.0 < p[0] < d.drawer_depth and abs(p[1]) < d.front_size[0] / 2 and p[2] < d.handle_height)

    def place_xy(self, task_state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Flange (x, y) [m] that puts the held cube's centre `place_in_front_m` in front of the carcass."""
        handle, opening = task_state[:3], float(task_state[3])
        x_drawer = opening - self.config.task.place_in_front_m  # the cube's centre, drawer frame
        target = handle + self._R_cab @ (np.array([x_drawer, 0.0, 0.0]) - self._handle_in_drawer)
        return target[:2] + self._place_shift - self.picker.grasp_offset

    def _grasp_xy(self, cube_xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """The flange's (x, y) [m] at the grasp of a cube centred at `cube_xy`, inside the pick's margin box."""
        lo, hi = self._box_pick
        return np.clip(cube_xy - self.picker.grasp_offset, lo[:2], hi[:2])

    def _stage_phase(self, task_state: NDArray[np.float64], p: NDArray[np.float64]) -> str:
        if self.cube_in_drawer(task_state):
            return "close_approach"
        if float(task_state[3]) < self.config.place_open_m:
            self._start_pull(float(task_state[3]))
            return "approach"
        self.picker.reset()
        if np.abs(p[:2] - self._grasp_xy(task_state[4:6])).max() <= self.config.regrasp_xy_m:
            return "pick_approach"  # the hand is over the cube already (a rescue after a drop): pick it up there
        return "transit"

    def _start_pull(self, opening: float) -> None:
        self.puller.reset()
        self._pull_origin = opening  # [m] the opening when this pull began

    def _across(self, p: NDArray[np.float64], xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """Goal for a move across at `carry_z_m`: first straight up, then over; -> (goal, arrived)."""
        assert self._p_cmd is not None
        z = self.config.carry_z_m
        near = bool(np.abs(p[:2] - xy).max() < self.config.xy_tolerance_m)
        if p[2] < z - 0.01 and not near:
            return np.array([self._p_cmd[0], self._p_cmd[1], z]), False
        return np.array([xy[0], xy[1], z]), near and p[2] > z - 0.01

    # --- the plan -----------------------------------------------------------------------------------

    def __call__(self, task_state: NDArray[np.float64], arm: ArmState, hand: HandState) -> ExpertCommand:
        c = self.config
        s = np.asarray(task_state, dtype=np.float64)
        p = arm.T_base_ee[:3, 3]
        if self._p_cmd is None:
            self._p_cmd = np.clip(p, self._lo, self._hi)
        if self.phase == "start":
            self._set(self._stage_phase(s, p))
        step = self.puller.step_m
        # The pull: the drawer expert (its phases), until it reports the drawer open.
        if self.phase == "approach" and float(s[3]) >= c.place_open_m:
            self.picker.reset()  # (a re-grasp after a slip, with the drawer already open far enough)
            self._set("lift_off")
            self._hold = self._p_cmd.copy()
        if self.phase in ("approach", "descend", "grip", "pull", "release"):
            pull_state = s[:4].copy()
            if self.phase in ("approach", "descend", "release"):
                # The drawer expert aims at the bar with the drawer shut; from a drawer already open, at the bar
                # where it was when this pull began (a finger brushing it must not drag the target along).
                pull_state[3] -= self._pull_origin
            cmd = self.puller(pull_state, arm, hand)
            self.phase = cmd.phase
            self._p_cmd = cmd.p_target.copy()
            if cmd.phase != "done":
                return cmd
            self._hold = self._p_cmd.copy()
            self._unhook_at = None
            self._opening_prev = float(s[3])
            self._set("unhook")
        ergo: NDArray[np.float64] = de.ERGO_HOOK
        goal = self._p_cmd.copy()
        if self.phase == "unhook":
            # Hold the grip at the pull's end until the flange and the drawer have stopped (through the
            # devices the flange lags the plan by ~2 cm and catches up after it stops), uncurl there, and
            # only then rise (`lift_off`): fingers that uncurl while the arm still pulls are bent back by
            # the bar and, springing back as they rise, push the drawer in again.
            opening = float(s[3])
            goal = self._hold
            moving = abs(opening - self._opening_prev) > c.still_m_per_step
            if self._unhook_at is None:
                ergo = self.puller.grip_posture
                settled = np.linalg.norm(p - goal) < c.settle_tolerance_m and not moving
                if settled or self._k >= c.settle_max_steps:
                    self._unhook_at = self._k
            elif self._k - self._unhook_at >= c.unhook_steps:
                self._set("lift_off")
            self._opening_prev = opening
        if self.phase == "lift_off":  # up, and back toward the robot: a finger caught on the bar pulls, never pushes
            goal = self._hold + self.puller.pull_direction * c.lift_off_back_m
            goal[2] = c.carry_z_m
            if p[2] > c.carry_z_m - 0.01:
                if float(s[3]) < c.place_open_m:  # pushed back in on the way out: pull it open again
                    self._start_pull(float(s[3]))
                    self._set("approach")
                else:
                    self.picker.reset()
                    self._set("transit")
        if self.phase == "transit":
            ergo = pe.ERGO_PREGRASP
            goal, arrived = self._across(p, self._grasp_xy(s[4:6]))
            if arrived:
                self._set("pick_approach")
        if self.phase.startswith("pick_"):
            cmd = self.picker(s[4:11], arm, hand)
            self._p_cmd = cmd.p_target.copy()
            if cmd.phase != "done":
                self.phase = f"pick_{cmd.phase}"
                return ExpertCommand(cmd.p_target, cmd.ergonomics, self.phase)
            self._set("raise")
        if self.phase in ("transit", "raise", "carry", "lower", "let_go", "retreat"):
            step, (self._lo, self._hi) = self.picker.step_m, self._box_pick
        else:
            self._lo, self._hi = self._box_pull
        grasp = self.picker.grasp_posture
        if self.phase in ("raise", "carry", "lower") and s[6] < _RISER_REST_Z + 0.01:
            self.picker.reset()  # dropped back onto the riser: pick it up again
            self._set("transit")
            ergo, goal = pe.ERGO_PREGRASP, np.array([p[0], p[1], c.carry_z_m])
        if self.phase in ("raise", "carry"):
            ergo = grasp
            goal, arrived = self._across(p, self.place_xy(s))
            if self.phase == "raise" and p[2] > c.carry_z_m - 0.01:
                self._set("carry")
            if arrived:
                self._set("lower")
        if self.phase == "lower":
            ergo = grasp
            xy = self.place_xy(s)
            goal = np.array([xy[0], xy[1], c.place_height_m])
            if p[2] < c.place_height_m + 0.004:
                self._set("let_go")
        if self.phase == "let_go":
            f = min(1.0, (self._k + 1) / c.release_steps)
            ergo = (1.0 - f) * grasp + f * ERGO_RELEASE
            goal = np.array([self._p_cmd[0], self._p_cmd[1], c.place_height_m])
            if self._k >= c.release_steps + c.settle_steps:
                self._set("retreat")
        if self.phase == "retreat":
            ergo = ERGO_RELEASE
            goal = np.array([self._p_cmd[0], self._p_cmd[1], c.carry_z_m])
            if p[2] > c.carry_z_m - 0.01:
                self._set("close_approach")
        if self.phase.startswith("close_") or self.phase in ("push", "leave", "done"):
            ergo = de.ERGO_HOOK
            goal = self._close(s, p, goal)
        self._k += 1
        self._p_cmd = step_toward(self._p_cmd, goal, step, self._lo, self._hi)
        return ExpertCommand(self._p_cmd.copy(), np.array(ergo, dtype=np.float64), self.phase)

    def _close(self, s: NDArray[np.float64], p: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.float64]:
        """The close phases' goal (updates the phase)."""
        c, pc = self.config, self.config.pull
        handle, opening = s[:3], float(s[3])
        push_dir = -self.puller.pull_direction
        grasp = self.puller.grasp_pose(handle)
        hover = grasp + np.array([0.0, 0.0, pc.hover_m])
        if self.phase == "close_approach":  # across at the carry height, then down to the hover
            goal, over = self._across(p, hover[:2])
            if over or self._over_bar:
                self._over_bar, goal = True, hover
            if self._over_bar and np.linalg.norm(p - hover) < pc.tolerance_m:
                self._set("close_descend")
        if self.phase == "close_descend":
            goal = grasp
            if abs(p[2] - grasp[2]) < pc.tolerance_m and np.linalg.norm(p[:2] - grasp[:2]) < pc.tolerance_m:
                self._hold = grasp.copy()
                self._set("push")
            elif self._k > pc.descend_steps:  # blocked on the bar: back up and re-aim
                self._retry_close()
        if self.phase == "push":
            goal = self.puller.grasp_pose(handle - opening * self.puller.pull_direction) + push_dir * c.push_extra_m
            if opening <= c.task.closed_m * 0.5:
                self._hold = self._p_cmd.copy()  # type: ignore[union-attr]
                self._set("leave")
            elif self._k > c.push_steps:  # stalled: lift out and start the close over
                self._retry_close()
        if self.phase == "leave":
            goal = self._hold + np.array([0.0, 0.0, c.leave_m])
            if p[2] > self._hold[2] + c.leave_m - 0.01:
                self._set("done")
        if self.phase == "done":
            goal = self._hold + np.array([0.0, 0.0, c.leave_m])
        return goal

    def _retry_close(self) -> None:
        self.close_tries += 1
        self._over_bar = False
        self._hold = self._p_cmd.copy()  # type: ignore[union-attr]
        self._set("leave" if self.close_tries >= self.config.max_close_tries else "close_approach")


@dataclass
class LongHorizonEpisode:
    success: bool
    steps: int  # 20 Hz steps until the outcome (or the horizon)
    reason: str  # "" on success
    min_margin_m: float  # smallest distance of the measured flange (and the targets) inside the workspace box
    wall_s: float
    phases: dict[str, int] = field(default_factory=dict)  # first step of each phase


class LongHorizonHarness(ExpertHarness):
    """`ExpertHarness` on a fresh `SimRig(long_horizon_scene())` + `LongHorizon`."""

    def __init__(
        self, task: TaskSpec | None = None, seed: int = 0, glove_tau_s: float = 0.12,
        task_config: LongHorizonConfig | None = None,
    ) -> None:  # fmt: skip
        task = task or TASKS["long_horizon"]
        rig = SimRig(long_horizon_scene(cameras=False))
        self.lh = LongHorizon(rig, task, task_config, seed=seed)
        super().__init__(task, rig, self.lh, de.ERGO_OPEN, glove_tau_s)


def run_episode(h: LongHorizonHarness, expert: LongHorizonExpert, horizon: int | None = None) -> LongHorizonEpisode:
    """One episode from a fresh reset; ends at success, failure or the horizon (20 Hz steps)."""
    r = h.rollout(expert, horizon)
    lh = h.lh
    if r.feedback is not None:
        ok = r.feedback.outcome is Outcome.SUCCESS
        reason = "" if ok else f"failure in phase {expert.phase} (cube at {np.round(lh.cube_pos, 3)})"
        return LongHorizonEpisode(ok, r.steps, reason, r.margin_m, r.wall_s, r.phases)
    reason = (
        f"timeout in phase {expert.phase} (stage {lh.stage}, opening {lh.opening:.3f} m, "
        f"cube at {np.round(lh.cube_pos, 3)}, hand on cube {lh.hand_touching_cube()})"
    )
    return LongHorizonEpisode(False, r.steps, reason, r.margin_m, r.wall_s, r.phases)


def evaluate_expert(
    n: int,
    seed: int = 0,
    config: LongHorizonExpertConfig | None = None,
    task: TaskSpec | None = None,
    horizon: int | None = None,
    task_config: LongHorizonConfig | None = None,
) -> dict[str, Any]:
    """Run `n` episodes on one rig (placements and expert noise from `seed`); -> a summary: ``episodes``,
    ``successes``, ``success_rate``, ``steps`` (per episode), ``failures`` (reasons), ``min_margin_m``
    (smallest distance inside the workspace box over all episodes, measured flange and targets), ``wall_s``
    (per episode)."""
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n}")
    h = LongHorizonHarness(task, seed=seed, task_config=task_config)
    expert = LongHorizonExpert(h.task, config, seed=seed)
    eps = [run_episode(h, expert, horizon) for _ in range(n)]
    return {
        "episodes": n,
        "successes": sum(e.success for e in eps),
        "success_rate": sum(e.success for e in eps) / n,
        "steps": [e.steps for e in eps],
        "failures": [e.reason for e in eps if not e.success],
        "min_margin_m": min(e.min_margin_m for e in eps),
        "wall_s": [round(e.wall_s, 3) for e in eps],
    }


__all__ = [
    "ERGO_RELEASE",
    "MIRROR_POSTURES",
    "LongHorizonEpisode",
    "LongHorizonExpert",
    "LongHorizonExpertConfig",
    "LongHorizonHarness",
    "evaluate_expert",
    "noisy_config",
    "run_episode",
]
