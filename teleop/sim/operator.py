"""A simulated human operator who works the stand-in devices, for demonstrations and HIL training runs.

It plays the person at the rig: it watches the simulator (never the policy's internals), steps on the pedal
(injected evdev events with contact bounce), pushes the SpaceMouse cap (HID reports through pyspacemouse's
decoder) and shapes its gloved hand (the lock-step glove stand-in, through the retargeter), all through the
same drivers, mux, safety layer and recorder as a real session.

Roles:

- ``demonstrate``: it holds the pedal for whole episodes and drives a scripted expert's plan (`whirl demos`).
- ``intervene``: the paper's operator procedure (`app:protocol`): it presses the pedal only when (i) the
  policy is about to leave the task's workspace box (the flange, extrapolated `lookahead_s` ahead at its
  measured velocity, would be outside) or (ii) the policy has dropped the object or lost grasp while the
  object is still graspable, and still so when its reaction time has passed (a grip that came back by itself
  is left alone). (ii) reads two ways: a drop (it was held, by at least two hand links with the object off
  its rest, and is no longer) and, with `watch_misses` (pick tasks), a grasp closure that failed (the hand
  closed past `miss_closure` of the way from its pre-grasp to its grasp posture within `miss_near_m` of the
  object, and has had fewer than `held_links` links on it for `miss_dwell_s`). It then recovers: (i) back
  into the box until `release_margin_m` inside; (ii) the expert's plan from the current state until the
  object is held again. It releases as soon as the failure mode is averted; no preemptive corrections.
  `pedal_enabled=False` runs (autonomous evaluation) never press.

Human imperfections: a reaction delay (uniform in `reaction_delay_s`) between noticing and pressing, a
per-takeover misjudgement of the SpaceMouse gain on each axis, noise on every cap report, a per-takeover
offset of the hand posture, the glove stand-in's lag and tremor, and a P-controller on the *seen* flange
position (not on the mux's target). Before pressing, it shapes its hand like the robot's (the pedal rebases
the hand on the glove pose at the press, paper `eq:teleop_rebase`), choosing the blend of its open and
grasp postures whose retargeted posture is nearest the measured hand.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import mujoco
import numpy as np
from numpy.typing import NDArray

from calibration.calibration import Calibration
from retarget import make_retargeter
from retarget.errors import ConfigError
from retarget.glove import GloveSample
from retarget.synthetic_glove import HumanHand, posture
from teleop.devices import Devices
from teleop.interfaces import ArmState, HandState
from teleop.pedal_standin import InjectedInputDevice
from teleop.sim.rig import SimRig
from teleop.sim.scene import HAND_PREFIX
from teleop.spacemouse import SpaceMouseConfig
from teleop.spacemouse_standin import ScriptedSpaceMouse, SpaceMouseReport
from teleop.workspace import TaskSpec

Role = Literal["demonstrate", "intervene"]


class ExpertPlan(Protocol):
    """What a scripted expert returns each 20 Hz step (see teleop/sim/pick_expert.py)."""

    @property
    def p_target(self) -> NDArray[np.float64]: ...  # (3,) [m] flange target, base frame

    @property
    def ergonomics(self) -> NDArray[np.float64]: ...  # (20,) [deg] glove posture

    @property
    def phase(self) -> str: ...


class Expert(Protocol):
    def reset(self) -> None: ...

    def __call__(self, task_state: NDArray[np.float64], arm: ArmState, hand: HandState, /) -> ExpertPlan: ...


@dataclass(frozen=True)
class OperatorConfig:
    reaction_delay_s: tuple[float, float] = (0.25, 0.45)  # uniform, noticing -> pedal down
    lookahead_s: float = 0.15  # (i): extrapolate the flange this far at its measured velocity
    release_margin_m: float = 0.02  # (i): release once this far inside every face of the box
    held_links: int = 2  # (ii): the object counts as held when >= this many hand links touch it ...
    held_lift_m: float = 0.01  # ... and it is this far above its rest height (pick) / moving with the hand
    gain: float = 4.0  # [1/s] P-gain from seen position error to commanded speed
    gain_error: float = 0.15  # std of the per-takeover, per-axis misjudged SpaceMouse gain (multiplicative)
    deflection_noise: float = 0.04  # std of noise on each cap report, fraction of full scale
    posture_noise_deg: float = 2.0  # std of the per-takeover offset of the hand posture [deg]
    report_every: int = 2  # SpaceMouse cap reports every this many 120 Hz ticks (60 Hz)
    max_takeover_s: float = 8.0  # give up a recovery after this long (releases; the policy continues)
    # (ii), a failed closure (`watch_misses`): the hand this far from its pre-grasp to its grasp posture (the
    # projection of its joints on that path; a closed hand measured 0.93-1.04 on air, 0.8-0.84 on the cube, a
    # hand left to sag from open 0.33 -> 0.69 in 2.5 s) ...
    miss_closure: float = 0.85
    miss_dwell_s: float = 0.5  # ... with the object not in the hand, seen for this long ...
    # ... having closed with a hand link (body origin) within this of it: a grasp that failed, not a fist elsewhere
    # (closed 6 / 10 cm beside the cube: 6.7 / 7.2 cm; a hand drifting out of the box: 24 cm)
    miss_near_m: float = 0.10
    bounces: int = 2  # pedal contact bounce cycles per press

    def __post_init__(self) -> None:
        if len(self.reaction_delay_s) != 2:
            raise ConfigError(f"reaction_delay_s must be (lo, hi) [s], got {self.reaction_delay_s}")
        lo, hi = self.reaction_delay_s
        if not 0.0 <= lo <= hi < math.inf:
            raise ConfigError(f"reaction_delay_s must be (lo, hi) with 0 <= lo <= hi, got {self.reaction_delay_s}")
        nonneg = (
            "lookahead_s",
            "release_margin_m",
            "held_lift_m",
            "gain_error",
            "deflection_noise",
            "posture_noise_deg",
        )
        for name in (*nonneg, "miss_dwell_s", "miss_near_m", "bounces"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):  # (a NaN passes `v < 0`)
                raise ConfigError(f"{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.gain) and math.isfinite(self.max_takeover_s)):
            raise ConfigError(f"gain and max_takeover_s must be finite, got {self.gain}, {self.max_takeover_s}")
        if not (self.gain > 0 and self.report_every >= 1 and self.held_links >= 1 and self.max_takeover_s > 0):
            raise ConfigError("gain and max_takeover_s must be > 0, report_every and held_links >= 1")
        if not 0.0 < self.miss_closure <= 1.5:
            raise ConfigError(f"miss_closure must be in (0, 1.5] (1: the grasp posture), got {self.miss_closure}")


#: (glove ergonomics slice, LEAP motors) per finger: thumb, index, middle, ring.
_FINGER_SLICES: tuple[tuple[slice, slice], ...] = (
    (slice(0, 4), slice(12, 16)),
    (slice(4, 8), slice(0, 4)),
    (slice(8, 12), slice(4, 8)),
    (slice(12, 16), slice(8, 12)),
)


class Why(enum.Enum):
    WORKSPACE = "workspace"
    DROP = "drop"
    MISS = "miss"  # a grasp closure that failed: the hand closed on no object (still graspable)
    DEMO = "demo"


def _twist_to_axes(v_base: NDArray[np.float64], config: SpaceMouseConfig) -> NDArray[np.float64]:
    """Cap deflection (6,) in [-1, 1] that the driver turns into the base-frame linear velocity `v_base` (3,)
    [m/s] (no rotation): the inverse of `axes_to_twist`, deadzone included."""
    twist = np.zeros(6)
    twist[:3] = v_base
    d = np.linalg.solve(config.twist_gain, twist)
    d = np.clip(d, -1.0, 1.0)
    dz = float(config.deadzone)
    a = np.where(np.abs(d) > 1e-9, np.sign(d) * (dz + np.abs(d) * (1.0 - dz)), 0.0)
    return np.clip(a, -1.0, 1.0)


class GraspWatch:
    """Is the task's object held by the hand? Contacts between hand links and the object's bodies."""

    def __init__(self, rig: SimRig, object_bodies: tuple[str, ...]) -> None:
        m = rig.model
        self.rig = rig
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in object_bodies]
        if any(i < 0 for i in ids) or not ids:
            raise ConfigError(f"no bodies {object_bodies} in the scene")
        self.object_ids = frozenset(ids)
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]
        self.hand_ids = frozenset(b for b, n in enumerate(names) if n.startswith(HAND_PREFIX))
        self._object_idx, self._hand_idx = np.array(sorted(self.object_ids)), np.array(sorted(self.hand_ids))
        # per geom: its body is the object's / a hand link's (contacts are read as arrays, not one by one)
        self._geom_body = np.asarray(m.geom_bodyid)
        self._geom_on_object = np.isin(self._geom_body, self._object_idx)
        self._geom_on_hand = np.isin(self._geom_body, self._hand_idx)

    def nearest_link_m(self) -> float:
        """The distance from the object's bodies to the nearest hand link (body origins) [m]."""
        x = self.rig.data.xpos
        d = x[self._hand_idx][:, None, :] - x[self._object_idx][None, :, :]
        return float(np.sqrt((d * d).sum(-1)).min())

    def links_touching(self) -> int:
        """How many hand links touch the object."""
        contact = self.rig.data.contact
        g1, g2 = contact.geom1, contact.geom2  # (ncon,)
        links = np.concatenate((
            self._geom_body[g2[self._geom_on_object[g1] & self._geom_on_hand[g2]]],
            self._geom_body[g1[self._geom_on_object[g2] & self._geom_on_hand[g1]]],
        ))  # fmt: skip
        return len(np.unique(links))


#: The mirror tables built in this process, by their key postures (`SimulatedOperator._mirror_table`).
_MIRROR_TABLES: dict[tuple[tuple[int, ...], bytes], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}


class SimulatedOperator:
    """Call `on_tick(now)` at the start of every loop tick (`TeleopLoop(on_tick=...)`) and `on_episode_end`
    after each episode; see the module docstring."""

    def __init__(
        self,
        devices: Devices,
        rig: SimRig,
        spec: TaskSpec,
        task_state: Callable[[], NDArray[np.float64]],
        expert: Expert,
        watch: GraspWatch,
        role: Role = "intervene",
        config: OperatorConfig | None = None,
        spacemouse_config: SpaceMouseConfig | None = None,
        seed: int = 0,
        mirror_postures: tuple[NDArray[np.float64], ...] | None = None,
        object_graspable: Callable[[], bool] | None = None,
        object_lifted: Callable[[], bool] | None = None,
        watch_misses: bool = False,
    ) -> None:
        if devices.glove_posture is None or devices.pedal_standin is None or devices.spacemouse_standin is None:
            raise ConfigError(
                "the simulated operator works the lock-step stand-ins (open_devices with a SimulatedClock)"
            )
        if role not in ("demonstrate", "intervene"):
            raise ConfigError(f"role must be 'demonstrate' or 'intervene', got {role!r}")
        self.devices, self.rig, self.spec, self.expert, self.watch = devices, rig, spec, expert, watch
        self.role: Role = role
        self.config = config or OperatorConfig()
        self.sm_config = spacemouse_config or SpaceMouseConfig()
        self.task_state = task_state  # () -> task state (the object's pose); from the simulator
        self.object_graspable = object_graspable  # () -> bool; None: always
        self.object_lifted = object_lifted  # () -> bool: the object is off its rest (held up); None: use contacts
        self.pedal: InjectedInputDevice = devices.pedal_standin
        self.spacemouse: ScriptedSpaceMouse = devices.spacemouse_standin
        self.rng = np.random.default_rng(seed)
        self.box_lo, self.box_hi = np.asarray(spec.workspace.lo), np.asarray(spec.workspace.hi)
        self._open = posture("open")
        keys = mirror_postures if mirror_postures is not None else (self._open, posture("closed"))
        self._mirror_ergo, self._mirror_q = self._mirror_table([np.asarray(k, np.float64) for k in keys])
        # the closure path of a failed-grasp check: the retargeted last two key postures (pre-grasp -> grasp)
        n_path = 11 * (len(keys) - 1)
        self._q_pre, self._q_grasp = self._mirror_q[n_path - 11], self._mirror_q[n_path - 1]
        self.watch_misses = watch_misses
        self._empty_closed_since: float | None = None
        self._tick = 0
        self._pressed = False
        self._why: Why | None = None
        self._v_cmd = np.zeros(3)
        self._goal_prev: NDArray[np.float64] | None = None
        self._noticed_at: float | None = None
        self._pending: Why | None = None
        self._press_t = 0.0
        self._gain = np.ones(3)
        self._posture_offset = np.zeros(20)
        self._p_prev: NDArray[np.float64] | None = None
        self._t_prev = 0.0
        self._v = np.zeros(3)
        self._was_held = False
        self._plan: ExpertPlan | None = None
        self._demo_armed = role == "demonstrate"
        self.enabled = True  # False: never press (autonomous evaluation)
        self.takeovers: dict[str, int] = {w.value: 0 for w in Why}
        self.gave_up = 0
        self.cancelled = 0

    # -- set-up --------------------------------------------------------------------------------------
    @staticmethod
    def _mirror_table(keys: list[NDArray[np.float64]]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Glove postures (S, 20) and their retargeted LEAP postures (S, 16), to shape the glove like the robot's
        hand before pressing: the path through the key postures (open -> ... -> grasp), plus grids of thumb
        angles and of finger flexions spanning them (the hand can be anywhere after a policy's drop). A function
        of the key postures alone (about 1700 retargets, 0.3-0.6 s): each process builds a table once, read-only."""
        K = np.stack(keys)
        cache_key = (K.shape, K.tobytes())
        if (table := _MIRROR_TABLES.get(cache_key)) is None:
            table = _MIRROR_TABLES[cache_key] = SimulatedOperator._build_mirror_table(keys)
        return table

    @staticmethod
    def _build_mirror_table(keys: list[NDArray[np.float64]]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        retargeter = make_retargeter("hybrid", Calibration.nominal())
        hand = HumanHand()
        ergos = [(1 - s) * a + s * b for a, b in itertools.pairwise(keys) for s in np.linspace(0.0, 1.0, 11)]
        K = np.stack(keys)
        lo, hi = K.min(0) - 10.0, K.max(0) + 10.0
        base = keys[0]
        for grid in itertools.product(*(np.linspace(lo[i], hi[i], 6) for i in range(4))):  # thumb
            e = base.copy()
            e[0:4] = grid
            ergos.append(e)
        for mcp, pip, dip in itertools.product(*(np.linspace(max(0.0, lo[5 + j]), hi[5 + j], 7) for j in range(3))):
            e = base.copy()
            for f in range(1, 5):  # the same flexion on every finger: each is mapped on its own
                e[4 * f + 1 : 4 * f + 4] = (mcp, pip, dip)
            ergos.append(e)
        qs = []
        for k, ergo in enumerate(ergos):
            res = retargeter.retarget(GloveSample(float(k), ergo, hand.fingertips(ergo)))
            qs.append(res.q if res.ok else np.full(16, np.nan))
        ergo_table, q_table = np.asarray(ergos), np.asarray(qs)
        ergo_table.setflags(write=False)
        q_table.setflags(write=False)
        return ergo_table, q_table

    def _mirror_posture(self, q_hand: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per finger, the table posture whose retargeted joints are nearest the robot's (the retargeter maps
        each non-thumb finger on its own, the thumb from the thumb's angles)."""
        ergo = np.empty(20)
        for ergo_idx, motors in _FINGER_SLICES:
            err = np.nansum((self._mirror_q[:, motors] - q_hand[motors]) ** 2, axis=1)
            ergo[ergo_idx] = self._mirror_ergo[int(np.argmin(err)), ergo_idx]
        ergo[16:20] = ergo[12:16]  # the pinky (not on the LEAP) follows the ring finger
        return ergo

    # -- the loop's hooks ----------------------------------------------------------------------------
    def on_episode_end(self, outcome: object = None) -> None:
        """A demonstrator keeps the pedal down into the next episode (the hand's rebase stays valid: the reset
        opens both the robot's hand and the glove); an intervening operator lets go."""
        if self._pressed and self.role == "intervene":
            self._release(self.rig.clock())
        if self.role == "demonstrate":
            self.expert.reset()
            self._goal_prev = None
            self.devices.glove_posture.set_ergonomics(self._open)  # type: ignore[union-attr]
        self._pending = None
        self._noticed_at = None
        self._was_held = False
        self._empty_closed_since = None
        self._p_prev = None

    def on_tick(self, now: float) -> None:
        arm, hand = self.rig.arm.state(), self.rig.hand.state()
        self._observe(now, arm)
        c = self.config
        if self._pressed:
            give_up = self._why is not Why.DEMO and now - self._press_t > c.max_takeover_s
            if self._averted(now, arm) or give_up:
                self.gave_up += give_up
                self._release(now)
            elif self._tick % 6 == 0:
                self._drive(now, arm, hand)
        elif self.enabled:
            self._watch(now, arm, hand)
        if self._tick % c.report_every == 0 and self._pressed:
            self._send_cap(now)
        self.devices.publish_glove(now)
        self._tick += 1

    # -- perception ----------------------------------------------------------------------------------
    def _observe(self, now: float, arm: ArmState) -> None:
        p = arm.T_base_ee[:3, 3]
        if self._p_prev is not None and now > self._t_prev:
            v = (p - self._p_prev) / (now - self._t_prev)
            self._v = 0.7 * self._v + 0.3 * v  # what a person sees is smoothed
        self._p_prev, self._t_prev = p.copy(), now

    def _held(self) -> bool:
        """Is the object held now? (A hold, once seen, is remembered for the drop rule.)"""
        touching = self.watch.links_touching() >= self.config.held_links
        held = touching and (True if self.object_lifted is None else self.object_lifted())
        self._was_held |= held
        return held

    def _leaving_box(self, arm: ArmState) -> bool:
        """The flange, extrapolated `lookahead_s` at its seen velocity, would be outside the box."""
        p_ahead = arm.T_base_ee[:3, 3] + self._v * self.config.lookahead_s
        return bool(np.any(p_ahead < self.box_lo) or np.any(p_ahead > self.box_hi))

    def closure(self, q_hand: NDArray[np.float64]) -> float:
        """How far the hand (16,) [rad] is along its pre-grasp -> grasp path: 0 at pre-grasp, 1 at grasp."""
        d = self._q_grasp - self._q_pre
        return float((q_hand - self._q_pre) @ d / (d @ d))

    def _failure(self, now: float, arm: ArmState, hand: HandState) -> Why | None:
        if self._leaving_box(arm):
            return Why.WORKSPACE
        was_held = self._was_held
        held = self._held()
        graspable = True if self.object_graspable is None else self.object_graspable()
        if not held and was_held:
            self._was_held = False
            if graspable:
                return Why.DROP
        if self.watch_misses:
            c = self.config
            empty_closed = (
                graspable and self.closure(hand.q) >= c.miss_closure and self.watch.links_touching() < c.held_links
            )
            if not empty_closed:
                self._empty_closed_since = None
            elif self._empty_closed_since is None:  # (it closed beside the object; it may lift away meanwhile)
                if self.watch.nearest_link_m() <= c.miss_near_m:
                    self._empty_closed_since = now
            elif now - self._empty_closed_since >= c.miss_dwell_s:
                self._empty_closed_since = None
                return Why.MISS
        return None

    def _watch(self, now: float, arm: ArmState, hand: HandState) -> None:
        if self._demo_armed:
            self._demo_armed = False
            self._press(now, Why.DEMO, hand)
            return
        if self.role != "intervene":
            return
        if self._pending is None:
            why = self._failure(now, arm, hand)
            if why is not None:
                lo, hi = self.config.reaction_delay_s
                self._pending, self._noticed_at = why, now + float(self.rng.uniform(lo, hi))
            return
        # Meanwhile the operator shapes its gloved hand like the robot's (the press rebases on it) and
        # steps on the pedal once the reaction time has passed and its hand has settled.
        self.devices.glove_posture.set_ergonomics(self._mirror_posture(hand.q))  # type: ignore[union-attr]
        if self._noticed_at is not None and now >= self._noticed_at and self._glove_settled():
            why, self._pending, self._noticed_at = self._pending, None, None
            if why in (Why.DROP, Why.MISS) and self.object_graspable is not None and not self.object_graspable():
                self.cancelled += 1  # it rolled out of reach meanwhile: nothing left to rescue
                return
            if not self._still_failing(why, arm):
                self.cancelled += 1  # averted by itself meanwhile (a contact flicker): no preemptive correction
                return
            self._press(now, why, hand)

    def _still_failing(self, why: Why, arm: ArmState) -> bool:
        return self._leaving_box(arm) if why is Why.WORKSPACE else not self._held()

    def _glove_settled(self, tol_deg: float = 4.0) -> bool:
        live, target = self.devices.glove_live, self.devices.glove_posture
        assert live is not None and target is not None
        return bool(np.abs(live.ergonomics - target.target()).max() <= tol_deg)

    def _averted(self, now: float, arm: ArmState) -> bool:
        if self._why is Why.DEMO:
            return False
        if self._why is Why.WORKSPACE:
            p = arm.T_base_ee[:3, 3]
            m = self.config.release_margin_m
            return bool(np.all(p >= self.box_lo + m) and np.all(p <= self.box_hi - m))
        return self._held()

    # -- acting --------------------------------------------------------------------------------------
    def _press(self, now: float, why: Why, hand: HandState) -> None:
        c = self.config
        self._why = why
        self._press_t = now
        self._gain = np.clip(self.rng.normal(1.0, c.gain_error, 3), 0.5, 1.5)
        self._posture_offset = self.rng.normal(0.0, c.posture_noise_deg, 20)
        self.expert.reset()
        self._plan = None
        self._goal_prev = None
        self.pedal.press(now, bounces=c.bounces)
        self._pressed = True
        self.takeovers[why.value] += 1

    def _release(self, now: float) -> None:
        self.pedal.release(now, bounces=1)
        self._pressed = False
        self._why = None
        self._v_cmd = np.zeros(3)
        self._send_cap(now, zero=True)

    def _drive(self, now: float, arm: ArmState, hand: HandState) -> None:
        p = arm.T_base_ee[:3, 3]
        if self._why is Why.WORKSPACE:
            m = self.config.release_margin_m + 0.01
            goal = np.clip(p, self.box_lo + m, self.box_hi - m)
            ergo = None  # the hand holds (the glove stays as it was shaped at the press)
        else:
            self._plan = self.expert(self.task_state(), arm, hand)
            goal = np.clip(self._plan.p_target, self.box_lo, self.box_hi)
            ergo = self._plan.ergonomics
        v_max = self.sm_config.max_linear_speed_mps
        # Follow the plan: its own motion (feed-forward) plus a correction of what is seen to lag.
        v_ff = np.zeros(3) if self._goal_prev is None else (goal - self._goal_prev) / 0.05
        self._goal_prev = goal
        self._v_cmd = np.clip(v_ff + self.config.gain * (goal - p), -v_max, v_max) * self._gain
        if ergo is not None:
            self.devices.glove_posture.set_ergonomics(np.asarray(ergo) + self._posture_offset)  # type: ignore[union-attr]

    def _send_cap(self, now: float, zero: bool = False) -> None:
        t_open = self.spacemouse.opened_at
        if t_open is None:
            return
        if zero:
            axes = np.zeros(6)
        else:
            axes = _twist_to_axes(self._v_cmd, self.sm_config)
            axes[:3] += self.rng.normal(0.0, self.config.deflection_noise, 3) * (np.abs(axes[:3]) > 0)
            axes = np.clip(axes, -1.0, 1.0)
        self.spacemouse.extend([SpaceMouseReport(max(0.0, now - t_open), tuple(float(a) for a in axes))])
