"""A trained run as the teleop loop's policy, and the online learner that keeps training it.

`RunPolicy(run_dir)` loads a run folder (`whirl train`): the synergy basis, the frozen prior and the
agent; called at 20 Hz with an observation it returns `PolicyOutput(a, a_bc)`, so the recorder logs the
behaviour-prior action. It acts with its own copy of the networks.

`OnlineLearner` is a `LoopSink`: the loop hands it every 20 Hz transition (a few list appends); it turns
consecutive steps (k, k+1) of an episode into replay rows (o_k, a_k, a_bc_k, o_{k+1}, a_bc_{k+1},
r_{k+1}, d_{k+1}, i_k, i_{k+1}, m_k) and a learner thread updates its own agent from the replay, never
blocking the loop. Every `sync_every` updates the acting copy takes the learner's encoder, actor and
normalisers under a lock (a swap between two 20 Hz calls). Every `log_every` updates the learner thread appends
its figures to the run's `metrics.jsonl` (with `"online": true`) and TensorBoard scalars (`tb/`), at the run's
update count, as `whirl train` logs its own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import threading
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from learning.agent import WhirlAgent
from learning.arm_carry import arm_carry
from learning.checkpoint import trim_metrics, write_atomic, write_text_atomic
from learning.config import METHODS, ImageConfig, method_config
from learning.images import FrameBuffer, transition_images
from learning.precision import native_bf16
from learning.prior import BehaviourPrior
from learning.replay import Replay, batch_rows, finite_rows, operated_throughout
from learning.synergy import SynergyBasis
from learning.tensorboard import ScalarWriter
from retarget.errors import CheckpointError, ConfigError, InvalidInputError
from teleop.action import ACTION_DIM, ARM, HAND
from teleop.camera import CameraFrame
from teleop.episode import Outcome
from teleop.interfaces import HandState
from teleop.mux import PolicyOutput, Transition
from teleop.record.reader import load_transitions, session_files
from teleop.sink import LoopSink
from teleop.timing import renice_this_thread

_logger = logging.getLogger(__name__)

_ACTING = ("encoder", "actor", "obs_norm", "bc_norm")
Picked = tuple[tuple[float, bytes], ...] | None  # `FrameBuffer.pick`: a step's frames, undecoded


class StepPairer:
    """The one rule both learners pair the loop's transitions by: a transition pairs with the one before it
    when both are consecutive steps (k, k+1) of one episode and the new one is not into a diverged state
    (`Transition.fault`). A terminal or truncated step (a fault is a truncation) pairs with nothing after it."""

    def __init__(self) -> None:
        self._prev: Transition | None = None

    def reset(self) -> None:
        self._prev = None

    def pair(self, tr: Transition) -> tuple[Transition, Transition] | None:
        prev = self._prev
        self._prev = None if (tr.done or tr.truncated) else tr
        if tr.fault or prev is None or tr.episode != prev.episode or tr.step != prev.step + 1:
            return None
        return prev, tr


def run_task(run_dir: str | Path) -> str | None:
    """The task a `whirl train` run's sessions were recorded on (None: not recorded, several, or no run there)."""
    try:
        task = json.loads((Path(run_dir) / "config.json").read_text()).get("task")
    except (OSError, ValueError, AttributeError):
        return None
    return task if isinstance(task, str) else None


def load_run(run_dir: str | Path) -> tuple[WhirlAgent, dict[str, Any]]:
    run = Path(run_dir)
    for name in ("config.json", "synergy.npz", "prior.pt"):
        if not (run / name).is_file():
            raise ConfigError(f"{run} is not a whirl run folder: no {name} (make one with `whirl train`)")
    if not (run / "agent.pt").is_file():  # (an untrained residual would act, looking like the run)
        raise ConfigError(
            f"{run} has no agent.pt: its training stopped before the first checkpoint; continue it with "
            "`whirl train ... --resume` (or restore the file)"
        )
    try:
        meta = json.loads((run / "config.json").read_text())
        method = meta["method"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(
            f"{run / 'config.json'} is unreadable (truncated or edited?): not a `whirl train` run's config"
        ) from None
    if method not in METHODS:
        raise ConfigError(f"{run / 'config.json'}: unknown method {method!r}; valid: {', '.join(METHODS)}")
    synergy, prior = SynergyBasis.load(run / "synergy.npz"), BehaviourPrior.load(run / "prior.pt")
    obs_dim = int(prior.policy.obs_norm.mean.numel())
    # (the online learner's matmuls: bf16 compute copies where the CPU has hardware bf16, `learning.precision`)
    images = run_images(meta, run) or ImageConfig()
    config = dataclasses.replace(method_config(method), bf16=native_bf16(), images=images)
    agent = WhirlAgent(config, obs_dim, synergy, prior)
    agent.load(run / "agent.pt")
    return agent, meta


def run_images(meta: dict[str, Any], run: Path) -> ImageConfig | None:
    """The image config a run was trained with, from its config.json `meta` (learner.images); None where it has
    none (a run from before images). An unreadable one -> ConfigError naming the file."""
    held = (meta.get("learner") or {}).get("images") if isinstance(meta.get("learner"), dict) else None
    if not isinstance(held, dict):
        return None
    try:
        return ImageConfig(**held)
    except (TypeError, ConfigError) as exc:
        raise ConfigError(f"{run / 'config.json'}: unreadable image config {held!r}: {exc}") from None


class AgentActs(LoopSink):
    """A `WhirlAgent` acting in the loop, with the camera frames it needs: their frames as the loop delivers them,
    and the loop's time (the hand state's, each tick before the control tick) to pick the frames a step sees
    (`learning.images`). Also a sink: each step's executed action reaches the agent (`observe_executed`)."""

    def __init__(self, agent: WhirlAgent, deterministic: bool) -> None:
        self.agent, self.deterministic = agent, deterministic
        self.frames = FrameBuffer(agent.image_config) if agent.cameras else None
        self._now = float("-inf")
        # steps a camera had no frame in time: acted with a state prior alone, or no action (the mux holds the
        # last safe target) where the prior sees the cameras
        self.steps_without_image = 0

    @property
    def obs_dim(self) -> int:
        return self.agent.obs_dim

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.agent.cameras

    def reset(self) -> None:
        self.agent.reset()

    def hand_state(self, state: HandState) -> None:
        self._now = state.t

    def camera(self, frame: CameraFrame) -> None:
        if self.frames is not None:
            self.frames.add(frame.name, frame.t, frame.data)

    def _act(self, obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(a, a_bc), or None: no action this step (a camera's frame is missing and the prior needs it)."""
        images = None if self.frames is None else self.frames.at(self._now)
        if self.frames is not None and images is None:
            return self._without_image(obs)
        with torch.no_grad():
            return self.agent.act(obs, deterministic=self.deterministic, images=images)

    def _without_image(self, obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """A step a camera had no frame in time for (counted): the state prior alone, or None where it sees them."""
        self.steps_without_image += 1
        if self.agent.prior is not None and self.agent.prior.cameras:
            return None
        with torch.no_grad():
            return self.agent.act_prior(obs)

    def transition(self, tr: Transition) -> None:
        if tr.prior_action is not None:
            self.agent.observe_executed(tr.action, tr.prior_action)


class RunPolicy(AgentActs):
    """A `whirl train` run's policy for the loop (weights swapped in by an `OnlineLearner`); also a sink, as
    `AgentPolicy`."""

    def __init__(self, run_dir: str | Path, deterministic: bool = True) -> None:
        # Batch-1 inference gains nothing from a second intra-op thread, and an OpenMP worker spinning on
        # the other core after every call starves the 120 Hz loop (tick work p99 20 ms here with 2).
        torch.set_num_threads(1)
        agent, self.meta = load_run(run_dir)
        super().__init__(agent, deterministic)
        self.run_dir = Path(run_dir)
        self.lock = threading.Lock()
        self.swaps = 0

    def __call__(self, obs: NDArray[np.float64]) -> PolicyOutput | None:
        with self.lock:
            out = self._act(obs)
        return None if out is None else PolicyOutput(*out)

    def take_weights(self, learner: WhirlAgent) -> None:
        states = {n: getattr(learner, n).state_dict() for n in _ACTING}
        with self.lock:
            for n, st in states.items():
                getattr(self.agent, n).load_state_dict(st)
            self.swaps += 1


#: Niceness the learner thread adds to its own: unpinned on 2 cores, `whirl teleop --policy RUN --learn --scripted
#: --duration 90` overran the 120 Hz period in 249-289 of 10800 ticks with it against 551-722 without (session 37),
#: at the same update rate (14-18 updates/s).
LEARNER_NICE = 10


class OnlineLearner(LoopSink):
    def __init__(
        self,
        policy: RunPolicy,
        sync_every: int = 20,
        min_rows: int = 64,
        seed: int = 0,
        seed_replay: bool = True,
        cpus: tuple[int, ...] | None = None,
        save_every: int = 500,
        log_every: int = 50,
        nice: int = LEARNER_NICE,
    ) -> None:
        for name, every in (("save_every", save_every), ("log_every", log_every)):
            if isinstance(every, bool) or not isinstance(every, int) or every < 1:
                raise ConfigError(f"{name} must be an int >= 1 update, got {every!r}")
        if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
            raise ConfigError(f"nice must be an int in 0..19 (added to the learner thread's niceness), got {nice!r}")
        self.nice = nice
        self.native_id: int | None = None  # the learner thread's OS id, once it runs
        self.save_every = save_every  # the learner thread saves the run every this many updates (a crash keeps them)
        self.saved_at = 0  # the updates of the run's last checkpoint written by this learner (0: none yet)
        self.policy = policy
        self.log_every = log_every
        self.cpus = cpus  # CPUs for the learner thread (keep it off the loop's), None: any
        self.agent, meta = load_run(policy.run_dir)  # the learner's own copy
        cfg = self.agent.config
        if not cfg.method.learn_residual:
            raise ConfigError(f"{policy.run_dir} is a {meta.get('method')} run: no residual to learn (drop --learn)")
        img = cfg.images
        self.replay = Replay(
            cfg.replay, self.agent.obs_dim, cfg.method.use_interventions, img.shape if img.enabled else None
        )
        # with cameras: the frames each step saw, picked on the loop thread (no decoding there), decoded here
        self.frames = FrameBuffer(img) if img.enabled else None
        if seed_replay:  # the run's demonstrations seed the demo buffer, as offline (paper app:protocol)
            demos = meta.get("demos") or meta.get("sessions") or []
            files = session_files(demos) if demos else []
            if files:  # (the episodes `whirl train` kept: of sessions recorded as demonstrations, the successes)
                batch = load_transitions(files, meta.get("demo_outcomes"))
                if not meta.get("demos"):  # the sessions were the demonstrations: those the operator drove throughout
                    batch = batch_rows(batch, operated_throughout(batch))
                self.replay.add_transitions(
                    batch, demo=True, prior=self.agent.prior,
                    carry=arm_carry(cfg.residual, cfg.method.learn_residual),
                    images=transition_images(batch, img) if img.enabled else None,
                )  # fmt: skip
        self.kept_rows = 0 if img.enabled else load_online_replay(self.replay, policy.run_dir / ONLINE_REPLAY)
        self.sync_every, self.min_rows = sync_every, min_rows
        self.updates = 0
        self.rows = 0
        self._pairer = StepPairer()
        self._pending: list[tuple[Transition, Transition]] = []
        self._pending_frames: list[tuple[Picked, Picked]] = []  # (with cameras) per pending pair
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._gen = torch.Generator().manual_seed(seed)
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.last_metrics: dict[str, float] = {}

    # -- loop side --------------------------------------------------------------------------------
    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self._pairer.reset()
        self.policy.reset()

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        self._pairer.reset()

    def transition(self, tr: Transition) -> None:
        pair = self._pairer.pair(tr)
        if pair is not None:
            picked = None if self.frames is None else (self.frames.pick(pair[0].t), self.frames.pick(pair[1].t))
            with self._lock:
                self._pending.append(pair)
                if picked is not None:
                    self._pending_frames.append(picked)

    def camera(self, frame: CameraFrame) -> None:
        if self.frames is not None:
            self.frames.add(frame.name, frame.t, frame.data)

    # -- learner thread ---------------------------------------------------------------------------
    def start(self) -> OnlineLearner:
        if self._thread is None:
            trim_metrics(self.policy.run_dir / "metrics.jsonl", self.agent.updates)  # (as a resume does)
            self._log = open(self.policy.run_dir / "metrics.jsonl", "a")
            # (past the run's checkpoint: a last session's lines after its last save are dropped, as a resume does)
            self._tb = ScalarWriter(self.policy.run_dir / "tb", flush_every=1, restart_step=self.agent.updates)
            self._t0 = time.perf_counter()
            self._thread = threading.Thread(target=self._run, name="online-learner", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the learner thread. An error that ended it is in `error` (the run's checkpoint is then the last one
        saved before it, `saved_at`: `save` refuses to write a learner an update failed in)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30)
            if not self._thread.is_alive():  # (else it may still write them)
                self._log.close()
                self._tb.close()
            self._thread = None

    def save(self) -> Path:
        if self.error is not None:
            raise RuntimeError(f"the online learner failed ({self.failure_text()}): its weights are not saved")
        path = self.policy.run_dir / "agent.pt"
        self.agent.save(path)  # (first: where it fails, the rows of its updates are not kept without them either)
        if self.replay.image_shape is None:  # (an image replay's rows are 58 kB each: not kept)
            save_online_replay(self.replay, self.policy.run_dir / ONLINE_REPLAY)
        write_text_atomic(self.policy.run_dir / "progress.json", json.dumps({"step": self.agent.updates}))
        self.saved_at = self.updates
        return path

    def failure_text(self) -> str:
        """What ended the learner thread, and what the run folder keeps ("" while it runs or ran to its end)."""
        if self.error is None:
            return ""
        kept = f"update {self.saved_at} of this run" if self.saved_at else "none of this run's updates"
        return (
            f"the online learner stopped at update {self.updates} on {type(self.error).__name__}: {self.error}; "
            f"the run folder keeps {kept}"
        )

    def figures(self) -> dict[str, float]:
        """The last update's losses and the learner's update rate over its run ({} before its first update)."""
        if not self.last_metrics:
            return {}
        return {**self.last_metrics, "updates_per_s": self.updates / (time.perf_counter() - self._t0)}

    def _write_metrics(self) -> None:
        """The last update's figures at the run's update count: a line of metrics.jsonl and TensorBoard scalars."""
        row = self.figures()
        self._log.write(json.dumps({"step": self.agent.updates, "online": True, **row}) + "\n")
        self._log.flush()
        self._tb.add(self.agent.updates, row)

    def _drain(self) -> None:
        with self._lock:
            pairs, self._pending = self._pending, []
            picked, self._pending_frames = self._pending_frames, []
        images = None
        if self.frames is not None:
            images = [(self.frames.images(p), self.frames.images(q)) for p, q in picked]
        self.rows += add_pairs(self.replay, pairs, images)

    def _run(self) -> None:
        torch.set_num_threads(1)  # leave the other core to the loop
        self.native_id = threading.get_native_id()
        if self.nice:
            renice_this_thread(self.nice)
        if self.cpus:
            try:
                os.sched_setaffinity(0, set(self.cpus))
            except (OSError, AttributeError):
                pass
        try:
            while not self._stop.is_set():
                self._drain()
                if sum(self.replay.sizes) < self.min_rows:
                    time.sleep(0.05)
                    continue
                self.last_metrics = self.agent.update(self.replay.sample(generator=self._gen))
                self.updates += 1
                if self.updates % self.sync_every == 0:
                    self.policy.take_weights(self.agent)
                if self.updates % self.log_every == 0:
                    self._write_metrics()
                if self.updates % self.save_every == 0:
                    self.save()
                time.sleep(0)  # let the loop thread take the interpreter lock
        except BaseException as exc:  # (the loop goes on with the last weights handed over: `failure_text`)
            self.error = exc
            _logger.error("%s", self.failure_text())


def transition_rows(pairs: list[tuple[Transition, Transition]]) -> dict[str, NDArray[np.float64]]:
    """Replay rows from consecutive steps (k, k+1) of an episode (see the module docstring)."""
    a, b = [p[0] for p in pairs], [p[1] for p in pairs]

    def prior(tr: Transition) -> NDArray[np.float64]:
        return tr.action if tr.prior_action is None else tr.prior_action

    return {
        "obs": np.stack([x.obs for x in a]),
        "action": np.stack([x.action for x in a]),
        "prior_action": np.stack([prior(x) for x in a]),
        "next_obs": np.stack([y.obs for y in b]),
        "next_prior_action": np.stack([prior(y) for y in b]),
        "reward": np.array([y.reward for y in b]),
        "done": np.array([float(y.done) for y in b]),
        "label": np.array([float(x.label) for x in a]),
        "next_label": np.array([float(y.label) for y in b]),
        "mask": np.array([float(x.label_available and y.label_available) for x, y in zip(a, b, strict=True)]),
    }


#: The run folder's file of the online buffers (autonomous, intervention) a `--learn` session collected
ONLINE_REPLAY = "online_replay.npz"
_ONLINE_BUFFERS = ((1, "autonomous"), (2, "intervention"))


def save_online_replay(replay: Replay, path: Path) -> None:
    """The autonomous and intervention buffers' rows, oldest first, so that the next `--learn` session on the run
    goes on with them (the demonstrations are read again from their sessions)."""
    arrays = {f"{name}__{k}": v for i, name in _ONLINE_BUFFERS for k, v in replay.buffers[i].rows().items()}
    write_atomic(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]


def load_online_replay(replay: Replay, path: Path) -> int:
    """Refill the online buffers from `path` (none: 0) -> the rows taken. A damaged or foreign file is a
    CheckpointError naming it."""
    if not path.is_file():
        return 0
    keys = replay.buffers[1].data.keys()
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            parts = {name: {k: np.asarray(f[f"{name}__{k}"]) for k in keys} for _, name in _ONLINE_BUFFERS}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise CheckpointError(
            f"not the online replay of this run ({type(e).__name__}: {e}); delete it to start the online buffers "
            "afresh",
            str(path),
        ) from e
    taken = 0
    for i, name in _ONLINE_BUFFERS:
        rows, buf = parts[name], replay.buffers[i]
        n = len(rows["reward"])
        shapes = {k: v.shape[1:] for k, v in buf.data.items()}
        if any(v.shape[:1] != (n,) or v.shape[1:] != shapes[k] or not np.isfinite(v).all() for k, v in rows.items()):
            raise CheckpointError(
                f"the {name} rows are not of this run's replay (shapes {[v.shape for v in rows.values()]}) or not "
                "finite; delete the file to start the online buffers afresh",
                str(path),
            )
        buf.add(rows)
        taken += n
    return taken


def add_pairs(
    replay: Replay,
    pairs: list[tuple[Transition, Transition]],
    images: list[tuple[NDArray[np.uint8] | None, NDArray[np.uint8] | None]] | None = None,
) -> int:
    """Route new online transitions: label 0 -> autonomous buffer, label 1 -> intervention buffer (dropped
    when the method uses no interventions: ResFiT never sees them). `images`: per pair the images at o_k and
    o_{k+1} (an image replay's; a pair with None is left out and counted in `replay.dropped_no_image`). A pair
    with a NaN or inf (a device's bad sample reached the observation) is left out and counted in
    `replay.dropped_non_finite`.
    -> rows taken."""
    if not pairs:
        return 0
    rows: dict[str, NDArray[Any]] = transition_rows(pairs)
    keep = finite_rows(rows)
    replay.dropped_non_finite += int((~keep).sum())
    if replay.image_shape is not None:
        if images is None or len(images) != len(pairs):
            raise InvalidInputError(f"an image replay needs the images of each of the {len(pairs)} pairs")
        framed = np.array([p is not None and q is not None for p, q in images], dtype=bool)
        blank = np.zeros(replay.image_shape, dtype=np.uint8)
        rows["images"] = np.stack([blank if p is None else p for p, _ in images])
        rows["next_images"] = np.stack([blank if q is None else q for _, q in images])
        replay.dropped_no_image += int((keep & ~framed).sum())
        keep = keep & framed
    intv = rows["label"] > 0.5
    _demo, auto, intervention = replay.buffers
    auto.add({k: v[~intv & keep] for k, v in rows.items()})
    if replay.use_interventions:
        intervention.add({k: v[intv & keep] for k, v in rows.items()})
    return int(keep.sum())


#: The parts of the residual an `AgentPolicy` can keep: the arm's 6 and the hand's 16 action dimensions.
RESIDUAL_PARTS = ("arm", "hand")


class AgentPolicy(AgentActs):
    """An in-process `WhirlAgent` as the loop's policy (it acts with the learner's own networks, and with the
    camera frames the loop delivers where it sees cameras). Also a sink: each step's executed action reaches the
    agent (`WhirlAgent.observe_executed`).

    `parts` keeps only those parts of the residual (`RESIDUAL_PARTS`) and drops the rest: the action is the base
    plus the kept dimensions of (a - base), for asking which part of a trained residual helps or hurts."""

    def __init__(self, agent: WhirlAgent, deterministic: bool = False, parts: tuple[str, ...] = RESIDUAL_PARTS) -> None:
        bad = [p for p in parts if p not in RESIDUAL_PARTS]
        if bad or len(set(parts)) != len(parts):
            raise ConfigError(f"residual parts must be distinct names from {RESIDUAL_PARTS}, got {parts}")
        super().__init__(agent, deterministic)
        self.parts = tuple(parts)
        keep = np.zeros(ACTION_DIM)
        if "arm" in parts:
            keep[ARM] = 1.0
        if "hand" in parts:
            keep[HAND] = 1.0
        self._keep = None if keep.all() else keep  # (22,) 1 where the residual is kept; None: all of it

    def __call__(self, obs: NDArray[np.float64]) -> PolicyOutput | None:
        out = self._act(obs)
        if out is None:
            return None
        a, a_bc = out
        if self._keep is not None:
            a = a_bc + self._keep * (a - a_bc)
        return PolicyOutput(a, a_bc)


class SyncLearner(LoopSink):
    """Updates inside the loop thread, `updates_per_step` per new transition once `min_rows` rows are in replay.

    It blocks the loop while it learns, so it is for simulated-clock runs only (`whirl experiment`), where
    blocking costs no simulated time and makes the update-to-data ratio exact and the run deterministic. Where the
    agent's encoder sees cameras, each row holds the frames its two steps saw (the replay must hold images)."""

    def __init__(
        self, agent: WhirlAgent, replay: Replay, updates_per_step: int = 1, min_rows: int = 256, seed: int = 0
    ) -> None:
        img = agent.config.images
        if img.enabled != (replay.image_shape is not None):
            raise ConfigError(
                f"the agent's encoder sees {list(img.cameras) or 'no camera'}, the replay holds "
                f"{'images' if replay.image_shape is not None else 'none'}: give Replay(image_shape=...) to match"
            )
        self.frames = FrameBuffer(img) if img.enabled else None
        self.agent, self.replay = agent, replay
        self.updates_per_step, self.min_rows = updates_per_step, min_rows
        self.updates = 0
        self.rows = 0
        self.metrics: list[dict[str, float]] = []
        self._pairer = StepPairer()
        self._gen = torch.Generator().manual_seed(seed)
        self._sum: dict[str, float] = {}
        self._n = 0

    def episode_begin(self, t: float, episode: int, task: str) -> None:
        self._pairer.reset()

    def episode_end(self, t: float, episode: int, outcome: Outcome, steps: int) -> None:
        self._pairer.reset()
        if self._n:
            self.metrics.append({"updates": self.updates, **{k: v / self._n for k, v in self._sum.items()}})
            self._sum, self._n = {}, 0

    def camera(self, frame: CameraFrame) -> None:
        if self.frames is not None:
            self.frames.add(frame.name, frame.t, frame.data)

    def transition(self, tr: Transition) -> None:
        pair = self._pairer.pair(tr)
        if pair is None:
            return
        images = None
        if self.frames is not None:
            images = [
                (self.frames.images(self.frames.pick(pair[0].t)), self.frames.images(self.frames.pick(pair[1].t)))
            ]
        self.rows += add_pairs(self.replay, [pair], images)
        if sum(self.replay.sizes) < self.min_rows:
            return
        for _ in range(self.updates_per_step):
            m = self.agent.update(self.replay.sample(generator=self._gen))
            self.updates += 1
            for k, v in m.items():
                self._sum[k] = self._sum.get(k, 0.0) + float(v)
            self._n += 1
