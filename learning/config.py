"""Frozen configurations of the learner: every default of the paper's Table `tab:wm-hp` and the named methods.

Values from `tab:wm-hp` (Appendix `app:hyperparams`) are marked [paper]; everything else is an implementation
choice the paper does not state, marked [ours].

How the ambiguous entries are read:

- "Residual scales (arm / synergy / hand) = (1.5e-3, 0.25, 0.15)" (Section 3.2, `eq:actor_loss`):
  * arm:     `delta_arm = 1.5e-3 * tanh(u)`, u ~ N(mu, sigma) of 6 dims, so each of a[0:3] [m] and a[3:6] [rad]
             moves at most 1.5 mm / 1.5 mrad from the prior's target;
  * synergy: `z_hand = 0.25 * tanh(v)`, v of K dims: each synergy coefficient is at most 0.25 rad along its
             unit-norm principal direction (the rows of W are orthonormal);
  * hand:    the joint-space hand residual `W^T z_hand` (16,) is saturated per joint to +-0.15 rad with the
             smooth clip `0.15 * tanh(W^T z_hand / 0.15)` (identity to first order, differentiable).
- "Actor utility coeffs. (alpha_d, alpha_i, alpha_u) = (1.0, 0.4, 1.0)": the weights of d_hat, p_intv and u
  in `eq:actor_wm_utility`; r_hat has weight 1.
- "Uncertainty soft gate (tau, beta) = (0.03, 0.01)": `g_u = sigmoid((tau - u) / beta)`; beta is the gate's
  temperature, not the SAC entropy temperature (that one is `alpha`, learned).
- "Replay capacity (online / offline / intervention) = (10k, 500, 5k)": autonomous 10k, demonstrations 500,
  intervention 5k transitions. Demonstrations of more rows (20 of ~90 steps: 1700) are kept evenly spaced over all
  of them, not the newest 500 (the last 6 demonstrations alone); the prior and the synergy basis see them all.
- The L2 penalty weights alpha_arm, alpha_hand of `eq:actor_loss` are not in the table ("fixed per task, annealed
  once stable"): [ours] defaults below, applied to the physical residuals exactly as written in the equation,
  with an optional linear anneal to zero.

Readings of the equations (Section 3.3, `eq:td_critic_appendix`) where the text leaves a choice:
- u(z, a) = std_m z_hat^(m): the population std over the M members, averaged over the d_z latent dims (a scalar).
- z_hat_{t+1} in y_imag is the ensemble mean; y_imag has no entropy term (as written); y_TD has the SAC one.
- y_TD's real reward is put on the calibrated scale (R_succ where r > 0, else R_step) so that the real and the
  imagined targets estimate the same return ("a faithful estimate of return under the calibrated reward");
  `calibrate_td_reward=False` uses the recorded reward.
- The gate g_u weights L_WM_actor as a constant (no gradient through it: otherwise the actor could raise the
  gate's weight on negative utilities by seeking uncertainty); J_WM itself, u included, is differentiated with
  respect to the action.
- `eq:actor_loss` gets the SAC entropy term alpha log pi (SAC actor), the temperature is learned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from retarget.errors import ConfigError
from teleop.observation import OBS_GROUPS


def _require(config: object, positive_ints: tuple[str, ...] = (), positive: tuple[str, ...] = (),
             finite: tuple[str, ...] = ()) -> None:  # fmt: skip
    """ConfigError naming the first field of `config` that is not: an int >= 1 (`positive_ints`), a finite number
    > 0 (`positive`), a finite number (`finite`)."""
    name = type(config).__name__
    for f in positive_ints:
        v = getattr(config, f)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name}.{f} must be an integer >= 1, got {v!r}")
    for f in positive + finite:
        v = getattr(config, f)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{name}.{f} must be a finite number, got {v!r}")
        if f in positive and not v > 0:
            raise ConfigError(f"{name}.{f} must be > 0, got {v!r}")


@dataclass(frozen=True)
class WorldModelConfig:
    latent_dim: int = 256  # d_z [paper]
    hidden: int = 512  # head MLP width [paper] (2 hidden layers)
    depth: int = 2  # hidden layers per head / dynamics member [paper]
    ensemble: int = 5  # dynamics ensemble size M [paper]
    lr: float = 1e-4  # Adam [paper]
    r_succ: float = 10.0  # calibrated reward R_succ [paper]
    r_step: float = -0.01  # calibrated reward R_step [paper]

    def __post_init__(self) -> None:
        _require(self, ("latent_dim", "hidden", "depth", "ensemble"), ("lr",), ("r_succ", "r_step"))


@dataclass(frozen=True)
class ActorCriticConfig:
    gamma: float = 0.97  # discount [paper]
    lambda_c: float = 0.05  # imagined critic weight [paper]
    lambda_a: float = 0.40  # actor WM weight [paper]
    gate_tau: float = 0.03  # uncertainty gate threshold tau [paper]
    gate_beta: float = 0.01  # uncertainty gate temperature beta [paper]
    alpha_d: float = 1.0  # termination weight in J_WM [paper]
    alpha_i: float = 0.4  # intervention weight in J_WM [paper]
    alpha_u: float = 1.0  # disagreement weight in J_WM [paper]
    encoder_hidden: int = 512  # obs -> 512 -> d_z [ours]
    critic_hidden: int = 512  # each of the two Q MLPs: 2 x 512 [ours]
    actor_hidden: int = 256  # 2 x 256 [ours]
    critic_lr: float = 3e-4  # Adam, critic + encoder [ours]
    actor_lr: float = 3e-4  # Adam [ours]
    alpha_lr: float = 3e-4  # Adam on log(alpha) [ours]
    init_alpha: float = 0.05  # initial SAC temperature [ours]
    target_entropy: float | None = None  # None: -(6 + K) (one nat per residual dimension) [ours]
    target_tau: float = 0.005  # Polyak rate of the target critic + encoder [ours]
    calibrate_td_reward: bool = True  # y_TD uses R_succ 1[r > 0] + R_step 1[r <= 0], the scale of r_hat [ours]
    log_std_min: float = -5.0  # [ours]
    log_std_max: float = 2.0  # [ours]

    def __post_init__(self) -> None:
        _require(
            self, ("encoder_hidden", "critic_hidden", "actor_hidden"),
            ("gamma", "gate_beta", "critic_lr", "actor_lr", "alpha_lr", "init_alpha", "target_tau"),
            ("lambda_c", "lambda_a", "gate_tau", "alpha_d", "alpha_i", "alpha_u", "log_std_min", "log_std_max"),
        )  # fmt: skip
        if not (self.gamma <= 1.0 and self.target_tau <= 1.0 and self.log_std_min < self.log_std_max):
            raise ConfigError(
                f"gamma and target_tau must be in (0, 1] and log_std_min < log_std_max, got {self.gamma}, "
                f"{self.target_tau}, {self.log_std_min}, {self.log_std_max}"
            )
        if self.target_entropy is not None:
            _require(self, finite=("target_entropy",))


ARM_MODES = ("offset", "increment")


@dataclass(frozen=True)
class ResidualConfig:
    synergies: int = 3  # K [paper]
    arm_scale: float = 1.5e-3  # delta_arm = arm_scale * tanh(.) [m | rad] [paper]
    synergy_scale: float = 0.25  # z_hand = synergy_scale * tanh(.) [rad] [paper]
    hand_scale: float = 0.15  # per-joint saturation of W^T z_hand [rad] [paper]
    # The penalties must matter on the critic's scale (returns up to R_succ = 10): at full residual each costs
    # ~1, a tenth of a success. (1e3 / 0.1, costing ~0.02, let the residual wreck the prior's grasp: on the
    # simulated pick_cube, residual_rl evaluated 12/30 with them vs 21/30 with these, one seed, prior 25/30.)
    alpha_arm: float = 7e4  # L2 weight on ||delta_arm||^2 [1/m^2] (max penalty 7e4 * 6 * 1.5e-3^2 = 0.95) [ours]
    alpha_hand: float = 5.0  # L2 weight on ||z_hand||^2 [1/rad^2] (max penalty 5 * 3 * 0.25^2 = 0.94) [ours]
    penalty_anneal_updates: int = 0  # >0: alpha_arm, alpha_hand fall linearly to 0 over this many updates [ours]
    # ... after this many updates at full weight (the paper anneals "once the residual policy reaches stable
    # task execution", on a schedule fixed before training) [ours]
    penalty_anneal_start: int = 0
    # How the arm residual acts (`learning/arm_carry.py`) [ours]: "offset" of the prior's absolute target, or
    # "increment": added to the offset the arm carried from the prior at the last step, kept within the bounds.
    arm_mode: str = "offset"
    carry_max_m: float = 0.05  # [m] most the carried position offset (the safety layer's target lead, 5 cm)
    carry_max_rad: float = 0.1  # [rad] most the carried orientation offset
    carry_keep: float = 1.0  # lambda: the share of the carried offset that survives a step (1 - the prior's pull back)

    def penalty_factor(self, updates: int) -> float:
        """The factor on alpha_arm, alpha_hand after `updates` updates: 1, then linearly to 0 over
        `penalty_anneal_updates` from `penalty_anneal_start` (always 1 without an anneal)."""
        n = self.penalty_anneal_updates
        return 1.0 if n <= 0 else min(1.0, max(0.0, 1.0 - (updates - self.penalty_anneal_start) / n))

    def __post_init__(self) -> None:
        if not (self.alpha_arm >= 0.0 and self.alpha_hand >= 0.0):
            raise ConfigError(
                f"alpha_arm and alpha_hand (the residual L2 penalties) must be >= 0, "
                f"got {self.alpha_arm}, {self.alpha_hand}"
            )
        if not (self.arm_scale > 0.0 and self.synergy_scale > 0.0 and self.hand_scale > 0.0):
            raise ConfigError(
                f"arm_scale, synergy_scale and hand_scale must be > 0, "
                f"got {self.arm_scale}, {self.synergy_scale}, {self.hand_scale}"
            )
        if self.arm_mode not in ARM_MODES:
            raise ConfigError(f"arm_mode must be one of {ARM_MODES}, got {self.arm_mode!r}")
        if not 0.0 <= self.carry_keep <= 1.0:
            raise ConfigError(f"carry_keep must be in [0, 1], got {self.carry_keep}")
        if self.penalty_anneal_updates < 0 or self.penalty_anneal_start < 0:
            raise ConfigError(
                f"penalty_anneal_updates and penalty_anneal_start must be >= 0 updates, "
                f"got {self.penalty_anneal_updates}, {self.penalty_anneal_start}"
            )
        if not (0.0 < self.carry_max_m <= 0.2 and 0.0 < self.carry_max_rad <= 0.5):
            raise ConfigError(
                f"carry_max_m must be in (0, 0.2] m and carry_max_rad in (0, 0.5] rad, "
                f"got {self.carry_max_m}, {self.carry_max_rad}"
            )


@dataclass(frozen=True)
class ReplayConfig:
    demo_capacity: int = 500  # offline [paper]; more demonstration rows: evenly spaced over all of them [ours]
    auto_capacity: int = 10_000  # online [paper]
    intervention_capacity: int = 5_000  # intervention [paper]
    batch_size: int = 128  # [paper]
    # Sampling mix (demo, autonomous, intervention) [ours]: RLPD-style half offline+intervention, half online;
    # the share of an empty buffer goes to the others in proportion.
    mix: tuple[float, float, float] = (0.25, 0.5, 0.25)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mix", tuple(self.mix))  # (a JSON list back to a tuple)
        _require(self, ("demo_capacity", "auto_capacity", "intervention_capacity", "batch_size"))
        if len(self.mix) != 3 or not all(isinstance(m, int | float) and math.isfinite(m) and m >= 0 for m in self.mix):
            raise ConfigError(f"mix is 3 shares >= 0 (demo, autonomous, intervention), got {self.mix!r}")
        if not sum(self.mix) > 0:
            raise ConfigError(f"mix must give some buffer a share, got {self.mix!r}")


IMAGE_POOLS = ("flatten", "keypoints")

#: Which demonstration episodes `whirl train` fits the prior on (`tools.train.train`'s docstring)
DEMO_OUTCOMES = ("auto", "success", "all")


@dataclass(frozen=True)
class ImageConfig:
    """Which camera streams the critic encoder sees, and how (all [ours]: the paper does not describe its encoder)."""

    cameras: tuple[str, ...] = ()  # stream names (`/camera/<name>`); (): the state vector alone (the default)
    height: int = 60  # [px] the image the encoder sees (the simulator's 160 x 120 JPEG decoded at half size)
    width: int = 80  # [px]
    channels: tuple[int, ...] = (16, 32, 32)  # the conv trunk: 3 x 3 kernels, stride 2, ReLU, per camera
    features: int = 64  # per camera: linear -> LayerNorm -> tanh
    # what the linear map reads of the last feature map: "flatten" (every cell), or "keypoints": per channel the
    # softmax-weighted mean image position (x, y) (spatial softmax, as robomimic's visual encoders)
    pool: str = "flatten"
    shift_px: int = 4  # DrQ random shift (replicate-padded) in training, per image; 0: none
    max_age_s: float = 0.2  # [s] the newest frame older than this at a step: no image for that step

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))  # (a JSON list back to a tuple)
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not all(isinstance(c, str) and c and "/" not in c for c in self.cameras):
            raise ConfigError(f"cameras must be stream names such as 'wrist' or 'front', got {self.cameras!r}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"cameras must be distinct, got {self.cameras!r}")
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 16 <= v <= 512:
                raise ConfigError(f"{name} must be an int in [16, 512] px, got {v!r}")
        if not self.channels or any(not 1 <= c <= 256 for c in self.channels):
            raise ConfigError(f"channels must be 1 to 256 per layer, at least one layer, got {self.channels}")
        if not 1 <= self.features <= 1024:
            raise ConfigError(f"features must be in [1, 1024] per camera, got {self.features}")
        if self.pool not in IMAGE_POOLS:
            raise ConfigError(f"pool must be one of {IMAGE_POOLS}, got {self.pool!r}")
        if not 0 <= self.shift_px <= 16:
            raise ConfigError(f"shift_px must be in [0, 16] px, got {self.shift_px}")
        if not (math.isfinite(self.max_age_s) and 0.0 < self.max_age_s <= 5.0):
            raise ConfigError(f"max_age_s must be in (0, 5] s, got {self.max_age_s}")

    @property
    def enabled(self) -> bool:
        return bool(self.cameras)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """A step's images: (C cameras, 3, H, W) uint8."""
        return len(self.cameras), 3, self.height, self.width


#: Observation groups a prior can be kept from seeing (`PriorConfig.hide`; `teleop.observation.OBS_GROUPS`).
PRIOR_HIDEABLE: tuple[str, ...] = tuple(OBS_GROUPS)


@dataclass(frozen=True)
class PriorConfig:
    """The ACT-style chunk behaviour prior (an MLP over the chunk, no CVAE) [ours unless marked]."""

    chunk: int = 10  # H future actions per prediction (0.5 s at 20 Hz)
    hidden: int = 512
    depth: int = 3
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 256
    steps: int = 2000
    ensemble_m: float = 0.01  # temporal-ensembling weights exp(-m * i), i = 0 the oldest prediction (ACT)
    # True: the chunk's flange positions are predicted relative to the flange at issue time, and the net also
    # sees the offsets from the flange of the task state's 3-D positions starting at `objects`; see `learning.prior`
    relative: bool = True
    # where those positions start in the task state (`teleop.observation.TASK_STATE_POSITIONS`: the
    # long-horizon task's handle and cube are (0, 4)); ignored without a task state or when not relative
    objects: tuple[int, ...] = (0,)
    # camera streams the prior also sees (`learning.images`: its own conv trunks, fit with the BC loss); none: state
    images: ImageConfig = field(default_factory=ImageConfig)
    # observation groups the prior does not see (`PRIOR_HIDEABLE`; e.g. ("arm_dq",): an image prior that cannot
    # read where the arm is heading from its velocity, the copycat shortcut of behaviour cloning); the agent's
    # actor and critic still see everything
    hide: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(int(i) for i in self.objects))  # (a JSON list back to a tuple)
        object.__setattr__(self, "hide", tuple(self.hide))
        bad = [h for h in self.hide if h not in PRIOR_HIDEABLE]
        if bad or len(set(self.hide)) != len(self.hide):
            raise ConfigError(
                f"hide: {bad or list(self.hide)} {'unknown' if bad else 'repeats a group'}; valid, each once: "
                f"{list(PRIOR_HIDEABLE)}"
            )
        if isinstance(self.images, dict):  # (from a saved prior's or a run's JSON)
            object.__setattr__(self, "images", ImageConfig(**self.images))
        if self.steps < 1 or self.chunk < 1 or self.batch_size < 1:
            raise ConfigError(
                f"the prior's steps, chunk and batch_size must be >= 1, "
                f"got {self.steps}, {self.chunk}, {self.batch_size}"
            )
        if self.chunk > MAX_CHUNK:
            raise ConfigError(
                f"the prior's chunk is at most {MAX_CHUNK} steps ({MAX_CHUNK / 20:g} s at 20 Hz; episodes are 300-450 "
                f"steps), got {self.chunk}"
            )
        if any(i < 0 for i in self.objects) or len(set(self.objects)) != len(self.objects):
            raise ConfigError(f"objects must be distinct task-state indices >= 0, got {self.objects}")


MAX_CHUNK = 200  # the prior's longest chunk [20 Hz steps]


@dataclass(frozen=True)
class MethodFlags:
    """One implementation, these switches (Section `sec:exp-baselines`, the ablations of `sec:exp-ablation`)."""

    learn_residual: bool = True  # False: the frozen prior alone (bc)
    use_interventions: bool = True  # intervention transitions enter replay / the critic (HIL)
    use_world_model: bool = True  # imagined critic target + actor shaping (+ WM training)
    alpha_i: float | None = None  # overrides ActorCriticConfig.alpha_i when set


@dataclass(frozen=True)
class LearnerConfig:
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    ac: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    method: MethodFlags = field(default_factory=MethodFlags)
    images: ImageConfig = field(default_factory=ImageConfig)  # camera streams for the critic encoder (none: state)
    seed: int = 0
    bf16: bool = False  # bf16 compute copies for the world-model / critic matmuls (CPU AMX); fp32 masters [ours]
    # glibc malloc: keep freed memory for reuse (no mmap / page-fault churn of the ~MB tensors of each update;
    # ~3 ms of kernel time an update on a VM); process-wide, set when an agent is built, no numeric effect [ours]
    retain_memory: bool = True
    # the world model's step (its casts, L_WM backward, Adam: about 40% of a whirl update) on a worker thread,
    # concurrent with the actor-critic step; bit-identical to running them in turn; used when torch has one
    # intra-op thread and the process two CPUs (else the update runs serially) [ours]
    parallel_world_model: bool = True

    @property
    def alpha_i(self) -> float:
        return self.ac.alpha_i if self.method.alpha_i is None else self.method.alpha_i


METHODS: dict[str, MethodFlags] = {
    "bc": MethodFlags(learn_residual=False, use_interventions=False, use_world_model=False),
    "resfit": MethodFlags(use_interventions=False, use_world_model=False),
    "residual_rl": MethodFlags(use_interventions=True, use_world_model=False),
    "whirl": MethodFlags(),
    "whirl_ai0": MethodFlags(alpha_i=0.0),
}


def method_config(name: str, base: LearnerConfig | None = None) -> LearnerConfig:
    """`base` (defaults) with the switches of the named method (`METHODS`)."""
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; valid: {', '.join(METHODS)}")
    return replace(base or LearnerConfig(), method=METHODS[name])
