"""The simulated robot behind the `Robot` interface: `SimRig` with `.arm` (`SimArm`) and `.hand` (`SimHand`).

Time: physics runs in fixed steps of the scene's timestep (0.002 s, 500 Hz). `advance(now)` steps until
the simulated time catches up with ``now - t_start`` (``t_start`` = the `now` of the first `advance`
after `reset`); it never runs more than `SimRigConfig.max_catchup_s` in one call (a stalled loop drops
the excess instead of spiralling). `step(n)` runs n steps regardless of any clock (benchmarks, RL).
State timestamps are ``t_start + sim time`` on the loop's clock (plain sim time before the first
`advance`).

Arm control: `SimArm.command_pose(T_base_ee)` stores a flange target. At `IKConfig.rate_hz` (20 Hz of sim
time) mink differential IK turns it into joint position targets: a FrameTask on the flange site, a light
PostureTask toward the home posture, ConfigurationLimit + VelocityLimit (FR3 joint velocity limits),
solver daqp. The IK runs on a separate arm-only model (the project's `models/fr3.xml`, same kinematics
as both scene variants), so the hand and objects are never part of it. Its configuration is integrated
from its own previous solution (the commanded joint trajectory, reset to the measured q by `reset`),
so consecutive joint targets differ by at most ``v_max * dt``. Between IK ticks the arm's position
actuators follow a linear interpolation of consecutive targets (no steps in ctrl for the stiff FR3
servos); this adds one IK period (50 ms) of latency.

Hand control: `SimHand.command(q_leap)` clips to the model's joint limits and sets the 16 position
actuators (LEAP motor order, index arrays precomputed). `HandState.current_ma` is the actuator torque
divided by a nominal torque constant (`SimRigConfig.torque_constant`, default 0.52 N m/A: an XC330-M288
class Dynamixel, ~0.93 N m stall torque at ~1.8 A): a "present current"-like signal with the real
hand's sign and scale, not a motor model.

The physics loop allocates nothing per step: targets, interpolation buffers and ctrl views are
preallocated; only the 20 Hz IK solve (mink, numpy) allocates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray

from retarget.convention import N_JOINTS
from retarget.errors import ConfigError, InvalidInputError
from teleop.device import Device
from teleop.interfaces import Arm, ArmState, Hand, HandState, Robot
from teleop.sim.scene import FLANGE_SITE, Scene, build_scene, models_dir

N_ARM = 7
#: FR3 joint velocity limits [rad/s] (Franka FR3 datasheet), joints 1..7.
FR3_VELOCITY_LIMITS: tuple[float, ...] = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)
#: Home posture (7,) [rad]: flange pointing down at (0.45, 0, 0.30) m in the base frame, flange x forward,
#: so the (default-mounted) hand's palm faces the table ~23 cm above it, fingers forward over the cube.
ARM_HOME: tuple[float, ...] = (0.0, -0.0797, 0.0, -2.5441, 0.0, 2.4644, 0.0)
HAND_HOME: tuple[float, ...] = (0.0,) * N_JOINTS
IK_SOLVERS: tuple[str, ...] = ("daqp", "quadprog", "osqp", "proxqp")


@dataclass(frozen=True)
class IKConfig:
    """Differential IK of the arm (mink). Costs are mink task costs (position [1/m], orientation [1/rad])."""

    rate_hz: float = 20.0  # IK ticks per second of sim time
    iterations: int = 1  # sub-steps per tick, each of dt = 1 / (rate_hz * iterations)
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-2
    damping: float = 1e-3  # Levenberg-Marquardt damping of the QP
    solver: str = "daqp"
    velocity_scale: float = 1.0  # fraction of the FR3 velocity limits the IK may use, (0, 1]

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 500.0:
            raise ConfigError(f"ik rate_hz must be in [1, 500], got {self.rate_hz}")
        if not 1 <= self.iterations <= 20:
            raise ConfigError(f"ik iterations must be in [1, 20], got {self.iterations}")
        if self.position_cost <= 0.0 or self.orientation_cost < 0.0 or self.posture_cost < 0.0:
            raise ConfigError("ik costs must be >= 0 (position_cost > 0)")
        if self.damping < 0.0:
            raise ConfigError(f"ik damping must be >= 0, got {self.damping}")
        if self.solver not in IK_SOLVERS:
            raise ConfigError(f"ik solver must be one of {list(IK_SOLVERS)}, got {self.solver!r}")
        if not 0.0 < self.velocity_scale <= 1.0:
            raise ConfigError(f"velocity_scale must be in (0, 1], got {self.velocity_scale}")


@dataclass(frozen=True)
class SimRigConfig:
    ik: IKConfig = field(default_factory=IKConfig)
    q_arm_home: tuple[float, ...] = ARM_HOME  # (7,) [rad]
    q_hand_home: tuple[float, ...] = HAND_HOME  # (16,) [rad] LEAP motor order
    max_catchup_s: float = 0.25  # [s] most sim time one advance() runs
    torque_constant: float = 0.52  # [N m / A] nominal, for HandState.current_ma

    def __post_init__(self) -> None:
        if len(self.q_arm_home) != N_ARM or not all(math.isfinite(v) for v in self.q_arm_home):
            raise ConfigError(f"q_arm_home must be 7 finite angles [rad], got {self.q_arm_home}")
        if len(self.q_hand_home) != N_JOINTS or not all(math.isfinite(v) for v in self.q_hand_home):
            raise ConfigError(f"q_hand_home must be 16 finite angles [rad], got {self.q_hand_home}")
        if not 0.002 <= self.max_catchup_s <= 10.0:
            raise ConfigError(f"max_catchup_s must be in [0.002, 10] s, got {self.max_catchup_s}")
        if not 0.01 <= self.torque_constant <= 10.0:
            raise ConfigError(f"torque_constant must be in [0.01, 10] N m/A, got {self.torque_constant}")


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: tuple[str, ...]) -> NDArray[np.int64]:
    return np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=np.int64)


def _contiguous(idx: NDArray[np.int64]) -> slice | None:
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return None


def _pose(xpos: NDArray[np.float64], xmat: NDArray[np.float64]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = xmat.reshape(3, 3)
    T[:3, 3] = xpos
    return T


def _check_pose(T: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidInputError(f"{name} must be a finite (4, 4) homogeneous matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0.0:
        raise InvalidInputError(f"{name} must have a rotation block (orthonormal, det +1)")
    return T


class _SimDevice(Device):
    """Connect/disconnect are bookkeeping only: the simulator is always there."""

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass


class SimArm(_SimDevice, Arm):
    """The FR3 in the simulator, commanded by flange pose (see the module docstring)."""

    name = "sim-arm"

    def __init__(self, rig: SimRig) -> None:
        super().__init__()
        self._rig = rig
        model, data, scene = rig.model, rig.data, rig.scene
        cfg = rig.config.ik
        self._qadr = model.jnt_qposadr[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, scene.arm_joints)].astype(np.int64)
        self._dadr = model.jnt_dofadr[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, scene.arm_joints)].astype(np.int64)
        self._act = _ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, scene.arm_actuators)
        act_slice = _contiguous(self._act)
        self._ctrl_view = data.ctrl[act_slice] if act_slice is not None else None
        self._site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, scene.flange_site)
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, scene.arm_base_body)
        mujoco.mj_kinematics(model, data)
        self._T_base_world = np.linalg.inv(_pose(data.xpos[base], data.xmat[base]))
        self.q_min = model.jnt_range[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, scene.arm_joints), 0].copy()
        self.q_max = model.jnt_range[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, scene.arm_joints), 1].copy()
        self.v_max = np.asarray(FR3_VELOCITY_LIMITS) * cfg.velocity_scale  # (7,) [rad/s]

        # Arm-only IK model: same kinematics, nothing else in it.
        self.ik_model = mujoco.MjModel.from_xml_path(str(models_dir() / "fr3.xml"))
        self.ik = mink.Configuration(self.ik_model)
        self._frame_task = mink.FrameTask(
            FLANGE_SITE, "site", position_cost=cfg.position_cost, orientation_cost=cfg.orientation_cost, gain=1.0
        )
        self._posture_task = mink.PostureTask(self.ik_model, cost=cfg.posture_cost)
        self._posture_task.set_target(np.asarray(rig.config.q_arm_home))
        self._tasks = [self._frame_task, self._posture_task]
        names = [mujoco.mj_id2name(self.ik_model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(self.ik_model.njnt)]
        self._limits = [
            mink.ConfigurationLimit(self.ik_model),
            mink.VelocityLimit(self.ik_model, {n: float(v) for n, v in zip(names, self.v_max, strict=True)}),
        ]
        self._ik_dt = 1.0 / (cfg.rate_hz * cfg.iterations)
        self._ik_iterations = cfg.iterations
        self._solver = cfg.solver
        self._damping = cfg.damping
        self.ik_period = max(1, round(1.0 / (cfg.rate_hz * model.opt.timestep)))  # physics steps per IK tick
        # Interpolation of the joint targets between IK ticks (preallocated).
        self._q_prev = np.zeros(N_ARM)
        self._q_next = np.zeros(N_ARM)
        self._dq_tick = np.zeros(N_ARM)
        self._tmp = np.zeros(N_ARM)
        self._alpha = (np.arange(1, self.ik_period + 1) / self.ik_period).tolist()
        self._phase = 0
        self._target: mink.SE3 | None = None
        self.ik_solves = 0

    # --- Arm interface ---------------------------------------------------------------------------

    def command_pose(self, T_base_ee: NDArray[np.float64]) -> None:
        self._require_connected()
        self.set_target(T_base_ee)

    def read(self) -> ArmState:
        self._require_connected()
        return self.state()

    # --- simulator side (no connection needed) ----------------------------------------------------

    def set_target(self, T_base_ee: NDArray[np.float64]) -> None:
        """Store the flange target `(4, 4)` in the base frame [m]; the next IK tick moves toward it."""
        self._target = mink.SE3.from_matrix(_check_pose(T_base_ee, "T_base_ee"))
        self._frame_task.set_target(self._target)

    def state(self) -> ArmState:
        data = self._rig.data
        T_world_ee = _pose(data.site_xpos[self._site], data.site_xmat[self._site])
        return ArmState(
            t=self._rig.clock(),
            q=data.qpos[self._qadr].copy(),
            dq=data.qvel[self._dadr].copy(),
            T_base_ee=self._T_base_world @ T_world_ee,
        )

    @property
    def q_target(self) -> NDArray[np.float64]:
        """The latest IK joint target (7,) [rad] (what the actuators converge to)."""
        return self._q_next.copy()

    def ik_tick(self) -> None:
        """One IK update (`iterations` sub-steps) toward the stored target; a no-op without a target."""
        self._q_prev[:] = self._q_next
        if self._target is not None:
            for _ in range(self._ik_iterations):
                v = mink.solve_ik(
                    self.ik, self._tasks, self._ik_dt, self._solver, damping=self._damping, limits=self._limits
                )
                self.ik.integrate_inplace(v, self._ik_dt)
            np.clip(self.ik.q, self.q_min, self.q_max, out=self._q_next)
            self.ik_solves += 1
        np.subtract(self._q_next, self._q_prev, out=self._dq_tick)
        self._phase = 0

    def ctrl_step(self) -> None:
        """Write this physics step's interpolated joint targets into the actuators (no allocation)."""
        alpha = self._alpha[self._phase] if self._phase < self.ik_period else 1.0
        self._phase += 1
        np.multiply(self._dq_tick, alpha, out=self._tmp)
        if self._ctrl_view is not None:
            np.add(self._q_prev, self._tmp, out=self._ctrl_view)
        else:
            np.add(self._q_prev, self._tmp, out=self._tmp)
            self._rig.data.ctrl[self._act] = self._tmp

    def reset(self, q_arm: NDArray[np.float64]) -> None:
        """Sync the IK and the targets to `q_arm` (7,) [rad] and drop the Cartesian target."""
        self.ik.update(q_arm)
        self._q_prev[:] = q_arm
        self._q_next[:] = q_arm
        self._dq_tick[:] = 0.0
        self._phase = 0
        self._target = None

    def stand_at_target(self) -> None:
        """Put the joints at the current joint target, its interpolation done (the Cartesian target is kept)."""
        self._rig.data.qpos[self._qadr] = self._q_next
        self._q_prev[:] = self._q_next
        self._dq_tick[:] = 0.0
        self.ctrl_step()


class SimHand(_SimDevice, Hand):
    """The LEAP Hand in the simulator: 16 position servos in LEAP motor order."""

    name = "sim-hand"

    def __init__(self, rig: SimRig) -> None:
        super().__init__()
        self._rig = rig
        model, scene = rig.model, rig.scene
        jid = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, scene.hand_joints)
        self._qadr = model.jnt_qposadr[jid].astype(np.int64)
        self._dadr = model.jnt_dofadr[jid].astype(np.int64)
        self._act = _ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, scene.hand_actuators)
        self.q_min = model.jnt_range[jid, 0].copy()  # (16,) [rad]
        self.q_max = model.jnt_range[jid, 1].copy()
        self._q_cmd = np.zeros(N_JOINTS)
        self._ma_per_nm = 1000.0 / rig.config.torque_constant

    def command(self, q_leap: NDArray[np.float64]) -> None:
        self._require_connected()
        self.set_target(q_leap)

    def read(self) -> HandState:
        self._require_connected()
        return self.state()

    def set_target(self, q_leap: NDArray[np.float64]) -> None:
        q = np.asarray(q_leap, dtype=np.float64)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise InvalidInputError(f"q_leap must be a finite (16,) array [rad], got shape {q.shape}")
        np.clip(q, self.q_min, self.q_max, out=self._q_cmd)
        self._rig.data.ctrl[self._act] = self._q_cmd

    @property
    def q_target(self) -> NDArray[np.float64]:
        return self._q_cmd.copy()

    def state(self) -> HandState:
        data = self._rig.data
        return HandState(
            t=self._rig.clock(),
            q=data.qpos[self._qadr].copy(),
            dq=data.qvel[self._dadr].copy(),
            current_ma=data.actuator_force[self._act] * self._ma_per_nm,
        )

    def reset(self, q_hand: NDArray[np.float64]) -> None:
        data = self._rig.data
        data.qpos[self._qadr] = q_hand
        self.set_target(q_hand)


#: MuJoCo's warnings of a diverged simulation; on each it resets the data to the model's qpos0 by itself.
_W = mujoco.mjtWarning
_DIVERGED = tuple(int(w) for w in (_W.mjWARN_BADQPOS, _W.mjWARN_BADQVEL, _W.mjWARN_BADQACC))


class SimRig(_SimDevice, Robot):
    """FR3 + LEAP Hand in MuJoCo. ``SimRig()`` builds the default scene; pass a `Scene` from
    `build_scene(...)` for other objects or the Menagerie meshes. Use as a context manager (or
    `connect()`) before the `Arm`/`Hand` methods; `step`, `reset` and the ``state()``/``set_target()``
    methods of `arm` and `hand` work without connecting (benchmarks, RL)."""

    name = "sim"
    arm: SimArm
    hand: SimHand

    def __init__(self, scene: Scene | None = None, config: SimRigConfig | None = None) -> None:
        super().__init__()
        self.scene = scene if scene is not None else build_scene()
        self.config = config if config is not None else SimRigConfig()
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)  # [s]
        self.arm = SimArm(self)
        self.hand = SimHand(self)
        self._max_catchup_steps = max(1, int(self.config.max_catchup_s / self.dt))
        self._t_start: float | None = None
        self._ik_countdown = 0
        self.physics_faults = 0  # `step` calls in which the physics diverged (the state was reset; see `step`)
        self.reset()

    def _connect(self) -> None:
        self.arm.connect()
        self.hand.connect()

    def _disconnect(self) -> None:
        self.arm.disconnect()
        self.hand.disconnect()

    @property
    def sim_time(self) -> float:
        return float(self.data.time)

    def clock(self) -> float:
        """The loop-clock time of the simulated state [s] (sim time before the first `advance`)."""
        return self.data.time if self._t_start is None else self._t_start + self.data.time

    def reset(self, q_arm: NDArray[np.float64] | None = None, q_hand: NDArray[np.float64] | None = None) -> None:
        """Reset physics (objects back to their initial poses), put the arm at `q_arm` (7,) and the hand at
        `q_hand` (16,) [rad] (default: the config's home postures), hold them, and restart the clock."""
        qa = np.asarray(self.config.q_arm_home if q_arm is None else q_arm, dtype=np.float64)
        qh = np.asarray(self.config.q_hand_home if q_hand is None else q_hand, dtype=np.float64)
        if qa.shape != (N_ARM,) or not np.all(np.isfinite(qa)):
            raise InvalidInputError(f"q_arm must be a finite (7,) array [rad], got shape {qa.shape}")
        if qh.shape != (N_JOINTS,) or not np.all(np.isfinite(qh)):
            raise InvalidInputError(f"q_hand must be a finite (16,) array [rad], got shape {qh.shape}")
        qa = np.clip(qa, self.arm.q_min, self.arm.q_max)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm._qadr] = qa
        self.arm.reset(qa)
        self.hand.reset(np.clip(qh, self.hand.q_min, self.hand.q_max))
        self.arm.ctrl_step()
        mujoco.mj_forward(self.model, self.data)
        self._t_start = None
        self._ik_countdown = 0

    def step(self, n: int = 1) -> None:
        """Run `n` physics steps (n * dt of sim time), the arm IK at its rate on the way.

        Where the physics diverges on the way (MuJoCo's bad qpos/qvel/qacc warnings; it then resets the state
        to qpos0), `physics_faults` counts it once per call and the sim clock goes on as if it had not been
        reset: the state is not a continuation, so whoever judges the episode must end it (teleop.sim.fault).
        The robot is put back at rest where it was commanded (the arm at its joint target, the hand at its
        command; MuJoCo left them at the model's zero posture), so an operator's targets stay where they were;
        the objects stay where MuJoCo's reset put them (their initial poses) until the task resets them."""
        m, d, arm = self.model, self.data, self.arm
        t_end = d.time + n * self.dt
        period = arm.ik_period
        countdown = self._ik_countdown
        for _ in range(n):
            if countdown == 0:
                arm.ik_tick()
                countdown = period
            arm.ctrl_step()
            mujoco.mj_step(m, d)
            countdown -= 1
        self._ik_countdown = countdown
        if any(d.warning[w].number for w in _DIVERGED):
            self.physics_faults += 1
            for w in _DIVERGED:
                d.warning[w].number = 0
            d.time = t_end
            self._robot_to_its_commands()
        if n > 0:
            mujoco.mj_kinematics(m, d)  # site/body poses of the new state, for read()

    def _robot_to_its_commands(self) -> None:
        self.arm.stand_at_target()
        self.hand.reset(self.hand.q_target)
        self.data.qvel[:] = 0.0
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def advance(self, now: float) -> None:
        """Step until sim time reaches ``now - t_start`` (at most `max_catchup_s` per call)."""
        self._require_connected()
        if self._t_start is None:
            self._t_start = now - self.data.time
            return
        n = int((now - self._t_start - self.data.time) / self.dt + 1e-6)
        if n <= 0:
            return
        if n > self._max_catchup_steps:
            self._t_start += (n - self._max_catchup_steps) * self.dt  # drop the time we cannot catch up
            n = self._max_catchup_steps
        self.step(n)


__all__ = ["ARM_HOME", "FR3_VELOCITY_LIMITS", "IKConfig", "SimArm", "SimHand", "SimRig", "SimRigConfig"]
