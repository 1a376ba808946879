"""`whirl experiment ladder`: the paper's baseline ladder (bc -> resfit -> residual_rl -> whirl, and with
`--ablations` whirl_ai0) in simulation, on several seeds, with a simulated operator; then the report.

Per seed:
1. Demonstrations: the scripted expert teleoperates through the stand-in devices (`whirl demos`) until
   `demos` episodes succeeded; they are recorded sessions like a person's (`seed<k>/demos/*.mcap`).
2. The synergy basis (K = 3) and the frozen behaviour prior are fit on the successful demonstrations.
3. Each method trains online for `steps` 20 Hz transitions (tallied at episode ends, as in the paper's
   `app:protocol`) through the same session path: the policy drives, the simulated operator follows the
   paper's procedure (pedal only for residual_rl / whirl / whirl_ai0: ResFiT and BC run with the pedal off),
   the learner updates `updates_per_step` times per transition inside the loop (simulated time stands still
   while it learns, so the update-to-data ratio is exact). bc does not train.
4. Each converged policy is evaluated autonomously with the pedal disabled: `eval_episodes` rollouts (30 for
   the pick tasks, 20 for the drawer) under fresh in-region randomisation.

Cells (seed, method) run in `jobs` worker processes (one torch thread each); a cell whose result file
exists is not run again, so an interrupted experiment resumes. The report (`report.md`, `report.json`,
PNG figures) is written by `tools.ladder_report` from the cell files.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from learning.arm_carry import arm_carry
from learning.checkpoint import write_text_atomic
from retarget.errors import CheckpointError, ConfigError, InvalidInputError
from tools.result_files import CELL_KEYS
from tools.worker_pool import init_worker, sigterm_raises, worker_pool

if TYPE_CHECKING:
    from learning.config import ImageConfig, PriorConfig, ResidualConfig
    from learning.synergy import SynergyBasis
    from teleop.sim.shift import ObjectShift
    from tools.sim_session import EpisodeLog, SimSessionConfig

LADDER = ("bc", "resfit", "residual_rl", "whirl")
ABLATIONS = ("whirl_ai0",)
HIL_METHODS = ("residual_rl", "whirl", "whirl_ai0")


def default_demos(task: str) -> int:
    """Demonstrations per seed: 20, but 15 for the drawer family (the paper's lower bound: with 20 the drawer's
    prior succeeded on 60/60 rollouts over 3 seeds (8ab85c1), and the issue wants an imperfect prior; with 15,
    45/60)."""
    return 15 if task in ("pull_drawer", "long_horizon") else 20


@dataclass(frozen=True)
class LadderConfig:
    task: str = "pick_cube"
    seeds: int = 3
    steps: int = 8000  # online transitions per (seed, method) [paper app:protocol: ~8,000 for pick and drawer]
    demos: int | None = None  # successful demonstrations per seed [paper: 15-30]; None: `default_demos(task)`
    prior_steps: int = 2000
    # the prior's arm targets: relative to the flange, seeing the object's offset (`PriorConfig.relative`), or
    # absolute (every ladder before 2026-12-17; a config.json without this field is read as absolute)
    prior_relative: bool = True
    # with prior_relative: where in the task state the positions it measures from the flange start (None: the
    # task's, `teleop.observation.TASK_STATE_POSITIONS`; the ladders before 2026-12-18 used (0,) for every task)
    prior_objects: tuple[int, ...] | None = None
    eval_episodes: int | None = None  # None: 30 for pick tasks, 20 for the drawer [paper]
    ablations: bool = False
    jobs: int = 2
    updates_per_step: int = 1
    min_rows: int = 256  # replay rows before the first update
    first_seed: int = 0
    methods: tuple[str, ...] | None = None  # None: the ladder (+ ablations)
    # bf16 compute copies in the learner (fp32 masters); None: only where the CPU has hardware bf16
    # (`learning.precision`: 1.5x faster with AMX, ~60x slower emulated on an AVX2-only CPU)
    bf16: bool | None = None
    alpha_arm: float | None = None  # override the residual L2 penalty weights (None: the learner's defaults)
    alpha_hand: float | None = None
    penalty_anneal: int | None = None  # >0: the penalties fall linearly to 0 over this many updates (None: config)
    penalty_anneal_start: int | None = None  # ... beginning after this many updates (None: config, 0)
    arm_scale: float | None = None  # override the arm residual's full scale [m | rad] (None: the paper's 1.5e-3)
    arm_mode: str | None = None  # "offset" | "increment" (`learning/arm_carry.py`; None: the learner's default)
    carry_keep: float | None = None  # the increment's lambda (None: the learner's default, 1)
    # pick tasks: the object in the training and evaluation sessions weighs this many times the demonstrations'
    # (a deployment shift, `teleop/sim/shift.py`; 1: none)
    object_mass_scale: float = 1.0
    # what the policy observes (`whirl demos --cameras --no-task-state`): simulator cameras rendered in lockstep in
    # every session, which the prior and the critic encoder also see (`learning.images`; (): the state alone), and
    # whether the observation holds the task state (False: the robot's 36 entries, as on a rig without an object pose)
    cameras: tuple[str, ...] = ()
    task_state: bool = True
    prior_hide: tuple[str, ...] = ()  # observation groups the prior does not see (`PriorConfig.hide`)
    # training and evaluation episodes' length in 20 Hz steps (None: the task's, `tab:workspace`; the demonstrations
    # always have the task's)
    horizon: int | None = None

    def __post_init__(self) -> None:
        from teleop.sim.registry import SIMULATED_TASKS

        if self.task not in SIMULATED_TASKS:
            raise ConfigError(f"task {self.task!r} is not simulated; choose one of {SIMULATED_TASKS}")
        if self.demos is None:  # resolved here, so the run's config.json records the number used
            object.__setattr__(self, "demos", default_demos(self.task))
        from teleop.observation import TASK_STATE_DIMS, TASK_STATE_POSITIONS

        objects = TASK_STATE_POSITIONS[self.task] if self.prior_objects is None else self.prior_objects
        from learning.config import PriorConfig

        objects = PriorConfig(objects=objects).objects  # validated; a tuple
        object.__setattr__(self, "cameras", self.image_config.cameras)  # validated; a JSON list back to a tuple
        object.__setattr__(self, "prior_hide", PriorConfig(hide=tuple(self.prior_hide)).hide)
        if not isinstance(self.task_state, bool):
            raise ConfigError(f"task_state must be a bool, got {self.task_state!r}")
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ConfigError(f"horizon must be None (the task's) or >= 1 steps, got {self.horizon!r}")
        object.__setattr__(self, "prior_objects", objects)
        dim = TASK_STATE_DIMS[self.task]
        if max(objects) + 3 > dim:
            raise ConfigError(
                f"prior_objects {objects}: {self.task}'s task state has {dim} entries, so a position "
                f"(3 entries) starts at 0..{dim - 3}; the task's own: {TASK_STATE_POSITIONS[self.task]}"
            )
        if self.bf16 is None:  # (likewise: a resume on a machine that resolves otherwise is refused)
            from learning.precision import native_bf16

            object.__setattr__(self, "bf16", native_bf16())
        for name in ("seeds", "steps", "demos", "prior_steps", "jobs", "updates_per_step"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        try:
            self.shift.check(self.task)  # (ObjectShift validates the scale)
        except ConfigError as e:  # named as the command line names it
            raise ConfigError(f"object_mass_scale (--object-mass) {self.object_mass_scale}: {e}") from None
        from learning.config import ARM_MODES

        if self.arm_mode is not None and self.arm_mode not in ARM_MODES:
            raise ConfigError(f"arm_mode must be one of {ARM_MODES}, got {self.arm_mode!r}")
        if self.carry_keep is not None and not 0.0 <= self.carry_keep <= 1.0:
            raise ConfigError(f"carry_keep must be in [0, 1], got {self.carry_keep}")
        if self.arm_scale is not None and not 0.0 < self.arm_scale <= 0.1:
            raise ConfigError(f"arm_scale must be in (0, 0.1] m | rad, got {self.arm_scale}")
        if self.penalty_anneal is not None and self.penalty_anneal < 0:
            raise ConfigError(f"penalty_anneal must be >= 0 updates, got {self.penalty_anneal}")
        if self.penalty_anneal_start is not None:
            if self.penalty_anneal_start < 0:
                raise ConfigError(f"penalty_anneal_start must be >= 0 updates, got {self.penalty_anneal_start}")
            if not self.penalty_anneal:
                raise ConfigError(
                    f"penalty_anneal_start ({self.penalty_anneal_start}) needs an anneal: "
                    "give --penalty-anneal N > 0, the updates over which the penalties then fall to 0"
                )
        if self.eval_episodes is not None and self.eval_episodes < 1:
            raise ConfigError(f"eval_episodes must be >= 1, got {self.eval_episodes}")
        for name in ("alpha_arm", "alpha_hand"):
            value = getattr(self, name)
            if value is not None and not value >= 0.0:
                raise ConfigError(f"{name} (--{name.replace('_', '-')}) is an L2 penalty weight >= 0, got {value}")
        from learning.config import METHODS, ResidualConfig

        try:  # (the learner's own checks of the combination, before any seed is prepared)
            self.residual_config(ResidualConfig())
        except ConfigError as e:
            raise ConfigError(f"the ladder's residual settings: {e}") from None
        for m in self.methods or ():
            if m not in METHODS:
                raise ConfigError(f"unknown method {m!r}; valid: {', '.join(METHODS)}")

    @property
    def n_demos(self) -> int:
        assert self.demos is not None  # (resolved in __post_init__)
        return self.demos

    def residual_config(self, base: ResidualConfig) -> ResidualConfig:
        """The learner's residual config with this ladder's overrides (penalties, anneal, arm scale and mode)."""
        keep: dict[str, Any] = {"alpha_arm": self.alpha_arm, "alpha_hand": self.alpha_hand, "arm_scale": self.arm_scale,
                "penalty_anneal_updates": self.penalty_anneal, "penalty_anneal_start": self.penalty_anneal_start,
                "arm_mode": self.arm_mode, "carry_keep": self.carry_keep}  # fmt: skip
        return dataclasses.replace(base, **{k: v for k, v in keep.items() if v is not None})

    def prior_config(self, base: PriorConfig) -> PriorConfig:
        """The learner's prior config with this ladder's prior settings (the ladder and `prior-spread` fit so)."""
        assert self.prior_objects is not None  # (resolved in __post_init__)
        return dataclasses.replace(
            base, steps=self.prior_steps, relative=self.prior_relative, objects=self.prior_objects,
            images=self.image_config, hide=self.prior_hide,
        )  # fmt: skip

    @property
    def image_config(self) -> ImageConfig:
        """The cameras the prior and the critic encoder see (none: the state alone)."""
        from learning.config import ImageConfig

        return ImageConfig(cameras=self.cameras)

    @property
    def observed(self) -> dict[str, Any]:
        """What every session of this ladder records beside the robot (`SimSessionConfig` fields)."""
        return {"cameras": self.cameras, "task_state": self.task_state}

    def session(self, **fields: Any) -> SimSessionConfig:
        """A training or evaluation session of this ladder: its task, object, observations and horizon, and
        `fields` (`SimSessionConfig`'s others)."""
        from tools.sim_session import SimSessionConfig

        return SimSessionConfig(task=self.task, shift=self.shift, horizon=self.horizon, **self.observed, **fields)

    def images(self, batch: Any) -> Any:
        """The camera images of a batch's transitions, as the prior and the encoder see them (None: no cameras)."""
        if not self.cameras:
            return None
        from learning.images import transition_images

        return transition_images(batch, self.image_config)

    def state_only(self, what: str) -> None:
        """`what` runs the prior on observations alone: refused where the ladder's policies also see cameras."""
        if self.cameras:
            raise ConfigError(
                f"{what} is for ladders whose policies see the state alone; this one's also see the cameras "
                f"{list(self.cameras)}"
            )

    @property
    def shift(self) -> ObjectShift:
        """The object as the training and evaluation sessions meet it (never the demonstrations)."""
        from teleop.sim.shift import ObjectShift

        return ObjectShift(self.object_mass_scale)

    def eval_session(self, seed: int, method: str) -> SimSessionConfig:
        """The autonomous evaluation of a cell of `seed` (pedal off; every policy of a seed meets the same
        placements); the controls (placebo, parts, squeeze) evaluate through it too."""
        return self.session(episodes=self.n_eval, operator=False, seed=20_000 + 100 * seed, method=method)

    @property
    def n_eval(self) -> int:
        if self.eval_episodes is not None:
            return self.eval_episodes
        return 20 if self.task in ("pull_drawer", "long_horizon") else 30

    @property
    def method_list(self) -> tuple[str, ...]:
        if self.methods is not None:
            return self.methods
        return LADDER + (ABLATIONS if self.ablations else ())

    @property
    def seed_list(self) -> tuple[int, ...]:
        return tuple(range(self.first_seed, self.first_seed + self.seeds))


QUICK: dict[str, Any] = {
    "seeds": 1,
    "demos": 2,
    "prior_steps": 64,
    "steps": 60,
    "eval_episodes": 2,
    "min_rows": 32,
    "horizon": 100,
}


def quick(config: LadderConfig, keep: frozenset[str] = frozenset()) -> LadderConfig:
    """A tiny budget for CI smoke tests: one seed, 2 demos, 64 prior steps, 60 online steps (one training episode),
    2 evaluations, training and evaluation episodes of 100 steps (the cells still run in `config.jobs` workers);
    the fields in `keep` (the flags a user gave) stay as they are."""
    return dataclasses.replace(config, **{k: v for k, v in QUICK.items() if k not in keep})


# -- the work of one seed / one cell (run in worker processes) ---------------------------------------------


def prepare_seed(cfg: LadderConfig, seed: int, out: str) -> dict[str, Any]:
    """Demonstrations, synergy basis and prior for one seed (skipped when already there)."""
    import torch

    from learning.prior import fit_prior
    from learning.synergy import SynergyBasis, fit_synergies
    from teleop.record.reader import load_transitions
    from tools.sim_session import record_demos

    sdir = Path(out) / f"seed{seed}"
    done = sdir / "prepared.json"
    info = _read_json(done)
    missing = [n for n in PREPARED_FILES if not (sdir / n).exists()]
    if info is not None and not missing:
        return info
    recorded_basis = None
    if info is not None:  # a committed results folder keeps prepared.json and the basis, not the prior or demos
        _log(f"seed {seed}: {', '.join(missing)} missing; preparing again, checked against its prepared.json")
        if (sdir / "synergy.npz").is_file():
            recorded_basis = SynergyBasis.load(sdir / "synergy.npz")
    init_worker()
    demos_dir = sdir / "demos"
    if demos_dir.is_dir():  # a preparation cut short: its partial session must not join the new demonstrations
        _log(f"seed {seed}: preparation was cut short; recording its demonstrations again")
        shutil.rmtree(demos_dir)
    t0 = time.perf_counter()
    rep = record_demos(cfg.task, cfg.n_demos, demos_dir, seed=seed, max_episodes=3 * cfg.n_demos, **cfg.observed)
    t_demos = time.perf_counter() - t0
    batch = load_transitions(demos_dir, outcomes=("success",))
    if len(batch) == 0:
        raise ConfigError(f"seed {seed}: the expert succeeded in none of {len(rep.episodes)} demonstrations")
    from learning.config import LearnerConfig

    lc = LearnerConfig()
    synergy = fit_synergies(batch, lc.residual.synergies)
    if recorded_basis is None:
        synergy.save(sdir / "synergy.npz")
    else:  # (kept as recorded: the seed's cells were trained on it)
        check_same_basis(recorded_basis, synergy, sdir)
    torch.manual_seed(seed)
    prior, losses = fit_prior(batch, cfg.prior_config(lc.prior), seed, cfg.images(batch))
    prior.save(sdir / "prior.pt")
    info = {
        "seed": seed,
        "demo_episodes": len(rep.episodes),
        "demo_successes": rep.successes,
        "expert_success_rate": rep.successes / max(1, len(rep.episodes)),
        "demo_transitions": len(batch),
        "demo_wall_s": t_demos,
        "prior_final_loss": losses[-1] if losses else float("nan"),
        "prior_wall_s": time.perf_counter() - t0 - t_demos,
    }
    if before := _read_json(done):
        check_reprepared(before, info, sdir, basis_checked=recorded_basis is not None)
        info = {**before, "reprepared_prior_final_loss": info["prior_final_loss"]}
    _write_json(done, info)
    return info


#: What `prepare_seed` leaves in seed<k>/ besides prepared.json; a missing one is made again.
PREPARED_FILES = ("demos", "synergy.npz", "prior.pt")


def check_reprepared(
    before: dict[str, Any], now: dict[str, Any], sdir: Path, rel_loss: float = 1e-4, basis_checked: bool = False
) -> None:
    """A seed prepared again (its prior or demonstrations were not kept) must have recorded the same demonstrations
    and fit the same prior (its final loss within `rel_loss`): cells on the earlier prior would otherwise be mixed
    with cells on this one. On the same kind of CPU the fit repeats to float precision; on another (AVX-512 against
    AVX2) it can drift by percents. On a mismatch the new prior and demonstrations are removed (the seed stays
    unprepared, its recorded files as they were) and a ConfigError names what differs (with `basis_checked`, the
    demonstrations' synergy basis matched the recorded one: only the prior's fit differs)."""
    keys = ("demo_episodes", "demo_successes", "demo_transitions")
    diff = {k: (before.get(k), now[k]) for k in keys if before.get(k) != now[k]}
    old_loss, new_loss = before.get("prior_final_loss"), now["prior_final_loss"]
    if not isinstance(old_loss, float) or not abs(new_loss - old_loss) <= rel_loss * abs(old_loss):
        diff["prior_final_loss"] = (old_loss, new_loss)
    if diff:
        _unprepare(sdir)
        hint = ""
        if list(diff) == ["prior_final_loss"] and basis_checked:
            from learning.precision import cpu_model

            hint = (
                f"; the demonstrations are the recorded ones (same counts and synergy basis), so the prior's fit"
                f" differs, most likely by another CPU's fp32 rounding (this one: {cpu_model()})"
            )
        raise ConfigError(
            f"{sdir}: preparing again did not reproduce its prepared.json ("
            + ", ".join(f"{k}: recorded {a}, now {b}" for k, (a, b) in diff.items())
            + f"){hint}; its earlier cells cannot be mixed with new ones: use a new --output"
        )
    _log(f"{sdir.name}: prepared again, same demonstrations; prior final loss {new_loss:.7g} (recorded {old_loss:.7g})")


def check_same_basis(recorded: SynergyBasis, now: SynergyBasis, sdir: Path, atol: float = 1e-6) -> None:
    """The synergy basis of the demonstrations recorded again must be the seed's recorded one (PCA of the same
    postures repeats to float precision; its sign is fixed by `fit_synergies`): the counts in prepared.json can
    match while the demonstrations differ (a change to the expert or the simulator since). Otherwise the new
    demonstrations are removed, the recorded basis is left as it was, and a ConfigError says by how much they
    differ."""
    import numpy as np

    diff = {}
    for name in ("components", "mean", "explained_variance"):
        a, b = np.asarray(getattr(recorded, name)), np.asarray(getattr(now, name))
        if a.shape != b.shape:
            diff[name] = f"shape {a.shape} recorded, {b.shape} now"
        elif not np.allclose(a, b, rtol=1e-6, atol=atol):
            diff[name] = f"max |difference| {float(np.abs(a - b).max()):.3g}"
    if diff:
        _unprepare(sdir)
        raise ConfigError(
            f"{sdir}: preparing again recorded other demonstrations than its synergy.npz was fit on ("
            + ", ".join(f"{k}: {v}" for k, v in diff.items())
            + "); its earlier cells cannot be mixed with new ones: use a new --output"
        )


def _unprepare(sdir: Path) -> None:
    """Remove what a refused re-preparation made (its prior and demonstrations); prepared.json and the recorded
    synergy.npz are not touched."""
    (sdir / "prior.pt").unlink(missing_ok=True)
    shutil.rmtree(sdir / "demos", ignore_errors=True)


def run_cell(cfg: LadderConfig, seed: int, method: str, out: str) -> dict[str, Any]:
    """Online training (unless bc) and autonomous evaluation of one (seed, method) cell.

    A finished cell is not run again; one finished before the evaluation measured the residual's use
    (`residual_usage`) has its evaluation re-run from its saved agent to add it (the evaluation is
    deterministic: the re-run's outcomes are checked against the recorded ones, `reeval_same_outcomes`)."""
    import torch

    from learning.online import AgentPolicy, SyncLearner
    from learning.replay import Replay
    from tools.sim_session import run_sim_session

    path = Path(out) / "cells" / f"{method}_seed{seed}.json"
    done = _read_json(path, CELL_KEYS)
    if done is not None and ("residual_usage" in done or (method != "bc" and not path.with_suffix(".pt").is_file())):
        return done
    if done is not None:
        init_worker()
        agent, _ = _cell_agent(cfg, seed, method, out)
        try:
            if method != "bc":
                agent.load(path.with_suffix(".pt"))
        except CheckpointError as e:
            _log(f"cell {method} seed {seed}: {e}; training the cell again")
            done = None
    if done is not None:
        ev, usage, _ = _evaluate(cfg, seed, method, agent)
        done["residual_usage"] = usage
        done["reeval_same_outcomes"] = [e["outcome"] for e in ev["episodes"]] == [
            e["outcome"] for e in done["eval_episodes"]
        ]
        _write_json(path, done)
        return done
    path.parent.mkdir(parents=True, exist_ok=True)
    init_worker()
    torch.manual_seed(seed)
    agent, demos = _cell_agent(cfg, seed, method, out)
    config, res, prior = agent.config, agent.config.residual, agent.prior
    result_config = {
        "bf16": config.bf16, "alpha_arm": res.alpha_arm, "alpha_hand": res.alpha_hand,
        "penalty_anneal_updates": res.penalty_anneal_updates, "penalty_anneal_start": res.penalty_anneal_start,
        "arm_scale": res.arm_scale, "arm_mode": res.arm_mode,
        "carry_keep": res.carry_keep,
    }  # fmt: skip
    result: dict[str, Any] = {
        "seed": seed, "method": method, "task": cfg.task, "steps_budget": cfg.steps, "learner": result_config,
    }  # fmt: skip
    t0 = time.perf_counter()
    if config.method.learn_residual:
        img = config.images
        replay = Replay(
            config.replay, agent.obs_dim, config.method.use_interventions, img.shape if img.enabled else None
        )
        replay.add_transitions(demos, demo=True, prior=prior, carry=arm_carry(res), images=cfg.images(demos))
        learner = SyncLearner(agent, replay, cfg.updates_per_step, cfg.min_rows, seed=seed)
        progress = _Progress(f"{method} seed {seed}", cfg.steps, learner)
        hil = method in HIL_METHODS
        train = run_sim_session(
            cfg.session(episodes=10**6, steps=cfg.steps, role="intervene", operator=hil, seed=10_000 + 100 * seed,
                        method=method),
            AgentPolicy(agent, deterministic=False),
            sinks=(learner,),
            on_episode=progress,
        )  # fmt: skip
        result["train"] = train.summary()
        result["train_episodes"] = [dataclasses.asdict(e) for e in train.episodes]
        result["learner"] |= {
            "updates": learner.updates, "rows": learner.rows, "dropped_non_finite": replay.dropped_non_finite,
            "per_episode": learner.metrics,
        }  # fmt: skip
        agent.save(path.with_suffix(".pt"))
        _tensorboard(Path(out) / "tb" / f"{method}_seed{seed}", result)
    result["train_wall_s"] = time.perf_counter() - t0
    ev, usage, wall = _evaluate(cfg, seed, method, agent)
    result["eval"] = ev["summary"]
    result["eval_episodes"] = ev["episodes"]
    result["eval_wall_s"] = wall
    result["residual_usage"] = usage
    _write_json(path, result)
    return result


def trained_cell_agent(out: str | Path, seed: int, method: str) -> tuple[LadderConfig, Any, Any]:
    """(the ladder's config, a trained cell's agent loaded from cells/<method>_seed<s>.pt, the seed's
    demonstrations): what the controls (diagnose, residual-parts, intervention-head) start from."""
    cfg = load_ladder_config(out)
    agent, demos = _cell_agent(cfg, seed, method, str(out))
    try:
        agent.load(Path(out) / "cells" / f"{method}_seed{seed}.pt")
    except CheckpointError as e:
        raise e.with_hint(
            "a control needs the trained cell: restore the file, or delete it and its .json and run the ladder again "
            "to train the cell anew"
        ) from e
    return cfg, agent, demos


def seed_demonstrations(sdir: Path) -> Any:
    """A prepared seed's successful demonstrations (a `TransitionBatch`), whole: a control reads the states its
    cells were trained on, so a truncated or damaged file there is an error, not a smaller sample."""
    from teleop.record.reader import load_transitions

    demos = load_transitions(sdir / "demos", outcomes=("success",))
    if demos.incomplete:
        raise InvalidInputError(
            f"{sdir.name}'s demonstrations are truncated or damaged: {list(demos.incomplete)} (`whirl sessions "
            f"verify` tells what is left), and its cells trained on whole ones; restore them, or delete {sdir} and "
            f"the seed's cells to prepare and train it again"
        )
    return demos


def _cell_agent(cfg: LadderConfig, seed: int, method: str, out: str) -> tuple[Any, Any]:
    """(the cell's untrained agent over its seed's prior and synergy basis, the seed's demonstrations)."""
    from learning.agent import WhirlAgent
    from learning.config import method_config
    from learning.prior import BehaviourPrior
    from learning.synergy import SynergyBasis

    sdir = Path(out) / f"seed{seed}"
    synergy, prior = SynergyBasis.load(sdir / "synergy.npz"), BehaviourPrior.load(sdir / "prior.pt")
    demos = seed_demonstrations(sdir)
    config = dataclasses.replace(method_config(method), seed=seed, bf16=bool(cfg.bf16))
    config = dataclasses.replace(config, residual=cfg.residual_config(config.residual), images=cfg.image_config)
    return WhirlAgent(config, demos.obs.shape[1], synergy, prior), demos


def _evaluate(
    cfg: LadderConfig, seed: int, method: str, agent: Any, parts: tuple[str, ...] | None = None
) -> tuple[dict[str, Any], dict[str, Any], float]:
    """The autonomous evaluation (pedal disabled, deterministic policy): ({"summary", "episodes"}, the residual's
    use, wall time [s]). `parts`: keep only those parts of the residual (`learning.online.RESIDUAL_PARTS`)."""
    from learning.online import RESIDUAL_PARTS, AgentPolicy
    from learning.residual_usage import ResidualUsage
    from tools.sim_session import run_sim_session

    res = agent.config.residual
    usage = ResidualUsage(agent.actor.synergy.numpy(), res.arm_scale, res.synergy_scale, res.hand_scale)
    t1 = time.perf_counter()
    ev = run_sim_session(
        cfg.eval_session(seed, method),
        AgentPolicy(agent, deterministic=True, parts=RESIDUAL_PARTS if parts is None else parts),
        sinks=(usage,),
    )
    episodes = [dataclasses.asdict(e) for e in ev.episodes]
    return {"summary": ev.summary(), "episodes": episodes}, usage.summary(), time.perf_counter() - t1


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(obj, indent=1))


def _read_json(path: Path, required: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """A finished step's record, or None when there is none or it is unreadable or lacks a `required` entry (that
    step is then redone: the ladder writes atomically, so a damaged file was damaged after the fact, and is logged)."""
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        _log(f"{path}: unreadable ({e}); redoing that step")
        return None
    if not isinstance(obj, dict):
        _log(f"{path}: not a JSON object; redoing that step")
        return None
    if missing := [k for k in required if k not in obj]:
        _log(f"{path}: no {', '.join(missing)}; redoing that step")
        return None
    return obj


class _Progress:
    """`on_episode` of a training session: a progress line every `every` episodes (steps, recent success and
    intervention, update rate), from the session's own episode records."""

    def __init__(self, name: str, budget: int, learner: Any, every: int = 10) -> None:
        self.name, self.budget, self.learner, self.every = name, budget, learner, every
        self._t0 = time.perf_counter()

    def __call__(self, log: EpisodeLog) -> None:
        if len(log.records) % self.every:
            return
        last = log.records[-self.every :]
        succ = sum(r.outcome == "success" for r in last) / len(last)
        rho = sum(r.human_steps for r in last) / max(1, sum(r.steps for r in last))
        rate = self.learner.updates / (time.perf_counter() - self._t0)
        _log(f"{self.name}: episode {len(log.records)}, {log.transitions}/{self.budget} steps, last {self.every}: "
             f"success {succ:.0%}, intervention {rho:.3f}; {rate:.1f} upd/s")  # fmt: skip


def _tensorboard(logdir: Path, result: dict[str, Any]) -> None:
    """Per training episode: u_i / T_i, rho_k, success, and the learner's mean losses over the episode."""
    import numpy as np

    from learning.metrics import rolling_intervention_fraction
    from learning.tensorboard import ScalarWriter

    eps = result["train_episodes"]
    u = np.array([e["human_steps"] for e in eps], dtype=float)
    T = np.array([e["steps"] for e in eps], dtype=float)
    rho = rolling_intervention_fraction(u, T) if len(eps) else np.zeros(0)
    per_update = {int(m["updates"]): m for m in result["learner"]["per_episode"]}
    with ScalarWriter(logdir) as tb:
        total = 0
        for i, e in enumerate(eps):
            total += e["steps"]
            tb.add(total, {"episode/u_over_T": u[i] / T[i], "episode/rho_k": rho[i],
                           "episode/success": float(e["outcome"] == "success")})  # fmt: skip
        for n, m in sorted(per_update.items()):
            tb.add(n, {f"learner/{k}": v for k, v in m.items() if k != "updates"})


# -- orchestration -----------------------------------------------------------------------------------------


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


#: What a resumed ladder may change: which cells it runs and how. Every other field shapes the cells' results.
RESUME_FREE = ("seeds", "first_seed", "methods", "ablations", "jobs")


#: Fields added to LadderConfig since the first ladders, and what the runs before them did.
_OLD_DEFAULTS: dict[str, Any] = {
    "prior_relative": False, "prior_objects": [0], "cameras": [], "task_state": True, "prior_hide": [],
    "horizon": None,
}  # fmt: skip


def _with_old_defaults(raw: dict[str, Any]) -> dict[str, Any]:
    return {**_OLD_DEFAULTS, **raw}


def require_ladder_folder(out: Path) -> None:
    """A ConfigError unless `out` holds a ladder run (its config.json)."""
    if not (out / "config.json").is_file():
        raise ConfigError(f"{out} is not a ladder's output folder (no config.json): run `whirl experiment ladder`")


def load_ladder_config(out: str | Path) -> LadderConfig:
    """The config a ladder run in `out` recorded (config.json; JSON lists back to tuples); a ConfigError where
    `out` holds none."""
    require_ladder_folder(Path(out))
    path = Path(out) / "config.json"
    try:
        raw: dict[str, Any] = _with_old_defaults(json.loads(path.read_text()))
        if raw.get("methods"):
            raw["methods"] = tuple(raw["methods"])
        return LadderConfig(**raw)
    except (OSError, ValueError, TypeError, AttributeError) as exc:  # (a `whirl train` run's config: TypeError)
        raise ConfigError(
            f"{path} is not a readable ladder config ({type(exc).__name__}: {str(exc)[:120]}): give a folder "
            "`whirl experiment ladder` wrote (restore the file if it was one)"
        ) from None


def _check_resume(cfg: LadderConfig, out: Path) -> None:
    """A folder holding another ladder's cells is not resumed with settings that would mix their results."""
    if not (any((out / "cells").glob("*.json")) or any(out.glob("seed*/prepared.json"))):
        return
    if not (out / "config.json").is_file():
        raise ConfigError(
            f"{out} holds a ladder's cells but no config.json: its settings cannot be checked against these; restore "
            "it, or choose another --output"
        )
    old = dataclasses.asdict(load_ladder_config(out))  # (an unreadable one: a ConfigError naming it)
    old = json.loads(json.dumps(old))
    new = json.loads(json.dumps(dataclasses.asdict(cfg)))  # (tuples as the JSON lists `old` holds)
    changed = {k: (old.get(k), v) for k, v in new.items() if k not in RESUME_FREE and k in old and old[k] != v}
    if changed:
        diff = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in changed.items())
        raise ConfigError(
            f"{out} holds a ladder run with other settings ({diff}); resume it with the same ones "
            f"(only {', '.join(RESUME_FREE)} may change) or choose another --output"
        )


def run_ladder(cfg: LadderConfig, output: str | Path, command: list[str] | None = None) -> dict[str, Any]:
    from tools.ladder_report import _versions, write_report

    out = Path(output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"--output {out}: a file is in the way (a ladder's output is a folder)") from None
    _check_resume(cfg, out)
    _write_json(out / "config.json", dataclasses.asdict(cfg))
    t0 = time.perf_counter()
    cells_before = {p.stem for p in (out / "cells").glob("*.json")}
    error = None
    try:
        with sigterm_raises():  # (a ladder killed with SIGTERM is logged too, and its workers stopped)
            _run_cells(cfg, out)
    except BaseException as exc:  # (a call that fails, or is interrupted, took its time too: logged, then raised)
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        wall = time.perf_counter() - t0
        ran = sorted({p.stem for p in (out / "cells").glob("*.json")} - cells_before)
        versions = _versions()
        record_invocation(out, command or sys.argv, wall, ran, versions.get("git_commit"), error=error)
    return write_report(out, cfg, wall_s=wall, command=command, versions=versions)


def _run_cells(cfg: LadderConfig, out: Path) -> None:
    """Prepare every seed, then run every (seed, method) cell not already done."""
    seeds = cfg.seed_list
    cells = [(s, m) for m in cfg.method_list for s in seeds]
    # The slow cells (world model) first, so the workers finish together.
    cost = {"whirl": 4, "whirl_ai0": 4, "residual_rl": 2, "resfit": 2, "bc": 1}
    cells.sort(key=lambda c: -cost.get(c[1], 1))
    failed: list[tuple[int, str, Exception]] = []

    def collect(s: int, m: str, result: Callable[[], dict[str, Any]]) -> None:
        """A cell that fails is logged and the others go on; the first failure is raised once all have run."""
        try:
            r = result()
        except Exception as e:  # (not KeyboardInterrupt / Terminated: those stop the ladder at once)
            _log(f"cell {m} seed {s} FAILED: {type(e).__name__}: {e}")
            failed.append((s, m, e))
            return
        _log(f"cell {m} seed {s}: eval {r['eval']['successes']}/{r['eval']['episodes']}")

    if cfg.jobs == 1:
        for s in seeds:
            _log(f"seed {s}: demonstrations and prior")
            prepare_seed(cfg, s, str(out))
        for s, m in cells:
            _log(f"cell {m} seed {s}")
            collect(s, m, functools.partial(run_cell, cfg, s, m, str(out)))
    else:
        with worker_pool(cfg.jobs) as pool:
            for s, info in zip(seeds, pool.map(prepare_seed, [cfg] * len(seeds), seeds, [str(out)] * len(seeds)),
                               strict=True):  # fmt: skip
                _log(f"seed {s}: {info['demo_successes']}/{info['demo_episodes']} demonstrations succeeded")
            futures = {pool.submit(run_cell, cfg, s, m, str(out)): (s, m) for s, m in cells}
            for fut, (s, m) in futures.items():
                collect(s, m, fut.result)
    if failed:
        names = ", ".join(f"{m} seed {s}" for s, m, _ in failed)
        _log(f"{len(failed)} of {len(cells)} cells failed ({names}); the others are done. The first failure:")
        raise failed[0][2]


#: Each `whirl experiment ladder` call on a folder, in order: its command, commit, wall time and the cells it ran.
INVOCATIONS = "invocations.json"


def record_invocation(
    out: Path, command: list[str], wall_s: float, cells: list[str], git_commit: str | None,
    error: str | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Append this call to the folder's invocation log (`error`: what ended a call that failed). A folder from
    before the log (its report.json holds only the last call's wall time and command) starts it with that call,
    marked `from_report`."""
    path = out / INVOCATIONS
    if path.is_file() and _read_json(path) is None:  # (damaged: kept aside, not overwritten: it is the run's record)
        kept = path.with_name(f"{INVOCATIONS}.damaged-{time.strftime('%Y%m%dT%H%M%S')}")
        path.replace(kept)
        _log(f"{path}: unreadable; kept as {kept.name}, a new log starts")
    log = read_invocations(out)
    if not log:
        old = _read_json(out / "report.json")
        if old is not None and old.get("wall_s") is not None:
            commit = (old.get("versions") or {}).get("git_commit")
            log.append({"command": old.get("command"), "git_commit": commit, "wall_s": old["wall_s"],
                        "cells": None, "from_report": True})  # fmt: skip
    entry: dict[str, Any] = {"command": list(command), "git_commit": git_commit, "wall_s": wall_s, "cells": cells}
    if error is not None:
        entry["error"] = error
    log.append(entry)
    _write_json(out / INVOCATIONS, {"invocations": log})
    return log


def read_invocations(out: Path) -> list[dict[str, Any]]:
    raw = _read_json(Path(out) / INVOCATIONS)
    return list(raw.get("invocations", [])) if raw is not None else []
