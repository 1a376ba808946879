"""`whirl synergies fit`, `whirl train prior`, `whirl train` (offline) and `whirl bench learner`.

A run folder holds `config.json` (the resolved learner config), `synergy.npz`, `prior.pt`, `agent.pt`
(the latest checkpoint; `--resume` continues from it; every load uses `weights_only=True`) and
`metrics.jsonl` (one JSON line per logged step) and the same figures as TensorBoard scalars under `tb/`
(`tensorboard --logdir RUN/tb`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learning.agent import WhirlAgent
from learning.arm_carry import arm_carry
from learning.checkpoint import trim_metrics, write_text_atomic
from learning.config import DEMO_OUTCOMES, ImageConfig, LearnerConfig, PriorConfig, method_config
from learning.images import transition_images
from learning.online import run_images
from learning.precision import resolve_bf16
from learning.prior import BehaviourPrior, fit_prior
from learning.replay import Replay, batch_rows, operated_throughout
from learning.synergy import SynergyBasis, fit_synergies, fit_synergies_from_postures
from learning.tensorboard import ScalarWriter
from retarget.atomic import check_output_file
from retarget.errors import CheckpointError, ConfigError, InvalidInputError
from teleop.action import HAND
from teleop.observation import TASK_STATE_POSITIONS
from teleop.record.reader import TransitionBatch, load_transitions, session_files, session_metadata


def _load(paths: list[str], outcomes: tuple[str, ...] | None = None, warned: set[str] | None = None) -> TransitionBatch:
    """The transitions of the sessions under `paths`; a file read in part is warned about (once: `warned`)."""
    files = session_files(paths)
    if not files:
        raise InvalidInputError(f"no session files (*.mcap) in {paths}")
    batch = load_transitions(files, outcomes)
    _warn_incomplete(batch, set() if warned is None else warned)
    if len(batch) == 0:
        kept = "" if outcomes is None else f" of episodes that ended in {'/'.join(outcomes)} (demonstrations)"
        raise InvalidInputError(f"no transitions{kept} in {len(files)} session file(s) under {paths}")
    return batch


def _recorded_as_demonstrations(metadata: Iterable[dict[str, Any]]) -> bool:
    """Every one of these sessions' metadata is a `whirl demos` recording's (none given: False)."""
    kinds = [m.get("kind") for m in metadata]
    return bool(kinds) and all(k == "demonstration" for k in kinds)


def _kept_outcomes(demo_outcomes: str, recorded_as_demonstrations: bool) -> tuple[str, ...] | None:
    """The outcomes of the demonstration episodes fit (None: every episode), by `DEMO_OUTCOMES` ("auto": the
    successes of `whirl demos` recordings)."""
    if demo_outcomes == "auto":
        return ("success",) if recorded_as_demonstrations else None
    return ("success",) if demo_outcomes == "success" else None


def _note_unsuccessful(demos: TransitionBatch) -> None:
    """A note where demonstrations not recorded as such (`whirl demos`) hold episodes that did not end in success:
    they are all fit (a person's sessions may have no outcome marked), which a user should know."""
    held = [demos.outcomes[e] for e in np.unique(demos.episode)] if demos.outcomes else []
    counts = Counter("no end recorded" if o is None else o for o in held)
    if set(counts) - {"success"}:
        told = ", ".join(f"{o} {n}" for o, n in sorted(counts.items()))
        print(
            f"note: the demonstrations hold {len(held)} episodes ({told}); every one is fit "
            "(--demo-outcomes success keeps the successful ones)",
            file=sys.stderr,
        )


def _warn_incomplete(batch: TransitionBatch, warned: set[str]) -> None:
    """A warning for each file of `batch` read in part and not in `warned` (then added to it)."""
    for f in batch.incomplete:  # (what they hold is used: a recording cut short is still a recording)
        if f not in warned:
            print(
                f"warning: {f} is truncated or damaged; its readable part is used (see: whirl sessions verify)",
                file=sys.stderr,
            )
            warned.add(f)


def _not_an_input(output: str | Path, sessions: Iterable[str | Path]) -> Path:
    """`output` as a file to write that is none of the session files read (it would replace a recording)."""
    out = check_output_file(Path(output))
    if any(out.resolve() == Path(f).resolve() for f in session_files(list(sessions))):
        raise InvalidInputError(f"--output {out} is one of the sessions read: give another file (it would be replaced)")
    return out


def _sessions_task(metadata: dict[Path, dict[str, Any]]) -> str | None:
    """The one task the sessions (file -> `session_metadata`) were recorded on, None where none is known; sessions of
    several tasks -> ConfigError naming them (their observations mean different things)."""
    by_task: dict[str, list[str]] = {}
    for f, m in metadata.items():
        if isinstance(m.get("task"), str):
            by_task.setdefault(m["task"], []).append(f.name)
    if len(by_task) > 1:
        listed = "; ".join(f"{t}: {', '.join(fs[:3])}{' ...' if len(fs) > 3 else ''}" for t, fs in by_task.items())
        raise ConfigError(f"the sessions were recorded on several tasks ({listed}): train on one task's sessions")
    task = next(iter(by_task), None)
    return task if task in TASK_STATE_POSITIONS else None


def _metadata(paths: Iterable[str | Path]) -> dict[Path, dict[str, Any]]:
    return {Path(f): session_metadata(f) for f in session_files(list(paths))}


def _task_objects(task: str | None, prior: PriorConfig) -> PriorConfig:
    """`prior` measuring the positions of `task` (`TASK_STATE_POSITIONS`) from the flange; unchanged for None."""
    return prior if task is None else dataclasses.replace(prior, objects=TASK_STATE_POSITIONS[task])


def synergies_fit(sessions: list[str], k: int, output: str) -> SynergyBasis:
    """The basis of the hand postures of every session, of any task (the basis is shared across tasks: each file
    is read on its own, so sessions whose observations differ still pool their postures)."""
    _not_an_input(output, sessions)
    files = session_files(sessions)
    if not files:
        raise InvalidInputError(f"no session files (*.mcap) in {sessions}")
    batches = [load_transitions(f) for f in files]
    warned: set[str] = set()
    for b in batches:
        _warn_incomplete(b, warned)
    actions = [b.action for b in batches if len(b)]
    if not actions:
        raise InvalidInputError(f"no transitions in {len(files)} session file(s) under {sessions}")
    basis = fit_synergies_from_postures(np.concatenate(actions)[:, HAND], k)
    basis.save(output)
    return basis


def train_prior(
    sessions: list[str],
    output: str,
    steps: int | None,
    seed: int,
    cameras: tuple[str, ...] = (),
    hide: tuple[str, ...] = (),
    chunk: int | None = None,
    demo_outcomes: str = "auto",
) -> tuple[BehaviourPrior, list[float]]:
    """`cameras`: the prior also sees these recorded camera streams (`learning.images`); `hide`: observation groups
    it does not see (`PriorConfig.hide`); `chunk`: its chunk length H (None: 10); `demo_outcomes`: the episodes fit,
    as `train`'s (auto: the successes where every session is recorded as a demonstration, else every episode)."""
    if demo_outcomes not in DEMO_OUTCOMES:
        raise ConfigError(f"demo_outcomes must be one of {DEMO_OUTCOMES}, got {demo_outcomes!r}")
    _not_an_input(output, sessions)
    meta = _metadata(sessions)
    cfg = _task_objects(_sessions_task(meta), LearnerConfig().prior)
    cfg = dataclasses.replace(
        cfg, images=ImageConfig(cameras=tuple(cameras)), hide=tuple(hide),
        steps=cfg.steps if steps is None else steps, chunk=cfg.chunk if chunk is None else chunk,
    )  # fmt: skip
    kept = _kept_outcomes(demo_outcomes, _recorded_as_demonstrations(meta.values()))
    batch = _load(sessions, kept)
    if demo_outcomes == "auto" and kept is None:
        _note_unsuccessful(batch)
    prior, losses = fit_prior(batch, cfg, seed, transition_images(batch, cfg.images) if cameras else None)
    prior.save(output)
    return prior, losses


def _held_run(run: Path, method: str, resume: bool) -> dict[str, Any] | None:
    """The config.json of the run `run` holds (None: none, or a start that failed before its prior was fitted). A run
    is continued (`resume`, the same method) and never overwritten."""
    if run.exists() and not run.is_dir():
        raise ConfigError(f"--output {run} is a file: a run is a folder; give another --output")
    if any(p.exists() and not p.is_dir() for p in run.parents):
        raise ConfigError(f"--output {run}: a file is in the way of the folder (a run is a folder)")
    path = run / "config.json"
    trained = [n for n in ("agent.pt", "prior.pt") if (run / n).is_file()]
    if not path.is_file() and trained:
        raise ConfigError(
            f"{run} holds a run's {' and '.join(trained)} but no config.json: it cannot be continued or overwritten; "
            "restore config.json, or give another --output"
        )
    if not path.is_file():
        if resume:
            print(f"note: {run} holds no run to resume: a new one starts there", file=sys.stderr)
        return None
    try:
        held = json.loads(path.read_text())
        held_method = held["method"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(f"{path} is unreadable: not a `whirl train` run to continue; give another --output") from None
    if not trained:
        return None  # (nothing was trained: config.json of a start that failed; started again from nothing)
    if not resume:
        raise ConfigError(
            f"{run} already holds a {held_method} run: --resume continues it, another --output starts a new one "
            "(a run is never overwritten)"
        )
    if held_method != method:
        raise ConfigError(
            f"{run} holds a {held_method} run: --resume continues it as --method {held_method}, not {method}"
        )
    for name in ("prior.pt", "synergy.npz"):
        if (run / "agent.pt").is_file() and not (run / name).is_file():
            raise ConfigError(
                f"{run} has agent.pt but no {name}: the checkpoint's residual was trained on the run's own; restore "
                "it, or train a new run in another --output"
            )
    return held


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}.{k}" if prefix else str(k))
    return out


def _check_resumed_settings(run: Path, held: dict[str, Any], resolved: dict[str, Any]) -> None:
    """A resumed run keeps what it was trained with: the task and every learner setting but the precision (which
    changes the arithmetic, not the model; "auto" resolves per CPU) and the prior's fitting steps (it is loaded);
    the sessions may be others (more data)."""
    was = _flat({"task": held.get("task"), "learner": held.get("learner")})
    now = _flat(json.loads(json.dumps({"task": resolved["task"], "learner": resolved["learner"]})))  # (as stored)
    ignored = ("learner.bf16", "learner.prior.steps")  # (the prior is loaded, not fitted again, on a resume)
    # (a key the run's config lacks is a setting added since it was trained: it had that setting's default then)
    diff = [k for k in sorted(was) if k not in ignored and k in now and was[k] != now[k]]
    if diff:
        shown = ", ".join(f"{k} {was.get(k)!r} -> {now.get(k)!r}" for k in diff[:6]) + (" ..." if len(diff) > 6 else "")
        raise ConfigError(
            f"{run} was trained with other settings than this resume gives ({shown}): resume it with the same "
            "sessions' task and flags, or train a new run in another --output"
        )


def train(
    sessions: list[str],
    demos: list[str] | None,
    method: str,
    steps: int,
    output: str,
    seed: int = 0,
    resume: bool = False,
    log_every: int = 50,
    checkpoint_every: int = 500,
    prior_steps: int | None = None,
    precision: str = "auto",
    cameras: tuple[str, ...] = (),
    image_pool: str = "flatten",
    prior_hide: tuple[str, ...] = (),
    prior_chunk: int | None = None,
    demo_outcomes: str = "auto",
) -> dict[str, Any]:
    """Offline training on recorded sessions; demonstrations fit the prior and the synergy basis and seed the
    demo buffer. Demonstrations: `demos`; else the sessions recorded as such (`whirl demos`, metadata
    kind "demonstration"); else the sessions themselves. `demo_outcomes` (`DEMO_OUTCOMES`): "auto" keeps the
    successful episodes where the demonstrations are all sessions recorded as such (given as `demos` or found among
    `sessions`), and every episode otherwise, of a `demos` that mixes them too (a note counts those that did not end
    in success); "success" or "all" say so for every demonstration.
    `precision`: the learner's matmuls ("auto": bf16 compute copies only with hardware bf16, `learning.precision`).
    `cameras`: the prior and the critic encoder also see these recorded camera streams (`learning.images`; every
    session, demonstrations included, must hold them); a resumed run keeps the cameras it was started with.
    `prior_hide`: observation groups the prior does not see (`PriorConfig.hide`); `prior_chunk`: its chunk length H
    (None: 10)."""
    if steps < 1:
        raise ConfigError(f"steps must be >= 1 update, got {steps}")
    if not (log_every >= 1 and checkpoint_every >= 1):
        raise ConfigError(f"log_every and checkpoint_every must be >= 1 update, got {log_every}, {checkpoint_every}")
    if demo_outcomes not in DEMO_OUTCOMES:
        raise ConfigError(f"demo_outcomes must be one of {DEMO_OUTCOMES}, got {demo_outcomes!r}")
    if prior_steps is not None and prior_steps < 1:
        raise ConfigError(f"--prior-steps must be >= 1, got {prior_steps}")
    run = Path(output)
    held = _held_run(run, method, resume)
    torch.manual_seed(seed)
    config = dataclasses.replace(
        method_config(method), seed=seed, bf16=resolve_bf16(precision),
        images=ImageConfig(cameras=tuple(cameras), pool=image_pool),
    )  # fmt: skip
    if held is not None:
        config = dataclasses.replace(config, images=_run_images(run, config.images))
    meta = {f.resolve(): m for f, m in _metadata(sessions).items()}  # (each file's metadata read once)
    if not meta:
        raise InvalidInputError(f"no session files (*.mcap) in {sessions}")
    session_list = [str(f) for f in meta]  # (absolute: the run is read from other folders, `whirl teleop --learn`)
    demo_meta = {f.resolve(): m for f, m in _metadata(demos).items()} if demos else {}
    demo_list = [str(f) for f in demo_meta] if demos else None
    marked = [] if demos else [f for f in session_list if _recorded_as_demonstrations([meta[Path(f)]])]
    if marked:
        demo_list = marked
        session_list = [f for f in session_list if f not in marked] or marked
    # (`whirl demos` recordings keep their successes, however they are given)
    only_successes = _kept_outcomes(demo_outcomes, bool(marked) or _recorded_as_demonstrations(demo_meta.values()))
    if demo_outcomes != "auto":
        demo_list = demo_list or session_list
    task = _sessions_task(meta | demo_meta)
    prior_cfg = _task_objects(task, config.prior)
    prior_cfg = dataclasses.replace(
        prior_cfg, images=config.images, hide=tuple(prior_hide),
        chunk=prior_cfg.chunk if prior_chunk is None else prior_chunk,
        steps=prior_cfg.steps if prior_steps is None else prior_steps,
    )  # fmt: skip
    config = dataclasses.replace(config, prior=prior_cfg)
    warned: set[str] = set()
    data = _load(session_list, warned=warned)
    demo_batch = _load(demo_list, only_successes, warned) if demo_list else data
    thru = operated_throughout(data) if demo_list is None else None  # (none told apart: by who drove each episode)
    if thru is not None:  # the episodes the operator drove throughout, where there are some
        demo_batch = data if thru.all() or not thru.any() else batch_rows(data, thru)
    if demo_outcomes == "auto" and only_successes is None:
        _note_unsuccessful(demo_batch)
    if demo_batch.obs.shape[1] != data.obs.shape[1]:
        raise InvalidInputError(
            f"the demonstrations' observations have {demo_batch.obs.shape[1]} entries, the sessions' "
            f"{data.obs.shape[1]}: give demonstrations of the same task, alike with or without the task state"
        )
    img = config.images
    data_images = transition_images(data, img) if img.enabled else None  # (the prior's and the encoder's)
    demo_images = data_images if demo_batch is data or not img.enabled else transition_images(demo_batch, img)
    learner = dataclasses.asdict(config)
    resolved = {
        "method": method, "task": task, "sessions": session_list, "demos": demo_list,
        "demo_outcomes": list(only_successes) if only_successes else None, "learner": learner,
    }  # fmt: skip
    syn_path, prior_path, ckpt = run / "synergy.npz", run / "prior.pt", run / "agent.pt"
    if held is not None:
        _check_resumed_settings(run, held, resolved)
    if held is not None and syn_path.is_file() and prior_path.is_file():
        synergy, prior = SynergyBasis.load(syn_path), BehaviourPrior.load(prior_path)
        held_steps = ((held.get("learner") or {}).get("prior") or {}).get("steps")
        if held_steps is not None:
            learner["prior"]["steps"] = held_steps  # (the loaded prior's, not this call's --prior-steps)
        if prior.obs_dim != data.obs.shape[1]:
            raise ConfigError(
                f"{run}'s prior sees {prior.obs_dim} observation entries, these sessions give {data.obs.shape[1]}: "
                "resume it with sessions like the ones it was trained on"
            )
    else:
        run.mkdir(parents=True, exist_ok=True)  # (`_held_run` checked that nothing is in its way)
        synergy = fit_synergies(demo_batch, config.residual.synergies)
        prior = fit_prior(demo_batch, config.prior, seed, demo_images)[0]
        synergy.save(syn_path)  # (the prior last: a run is a folder with one, `_held_run`)
        prior.save(prior_path)
    agent = WhirlAgent(config, data.obs.shape[1], synergy, prior)
    start = 0
    if held is not None and ckpt.is_file():
        try:
            agent.load(ckpt)  # (saves are atomic: only outside hands truncate one)
        except CheckpointError as e:
            raise e.with_hint("delete it to train the run afresh, or resume from a copy of it") from e
        start = agent.updates  # the checkpoint is the one record of progress (progress.json is for people)
        if start >= steps:
            print(f"note: {run} has {start} updates already (--steps {steps}): nothing to train", file=sys.stderr)
            return {"run": str(run), "steps": start, "trained": 0, "transitions": len(data)}
    write_text_atomic(run / "config.json", json.dumps(resolved, indent=2))
    trim_metrics(run / "metrics.jsonl", start)
    replay = Replay(
        config.replay, data.obs.shape[1], config.method.use_interventions, img.shape if img.enabled else None
    )
    carry = arm_carry(config.residual, config.method.learn_residual)  # (bases of an increment arm residual)
    # demonstrations apart from the sessions (given, or recorded as such beside others): each to its buffers; sessions
    # recorded as demonstrations alone: those kept of them; else (none told apart) the episodes the operator drove
    # throughout are the demonstrations, and those a policy drove in part are HIL data (their takeovers by label)
    if thru is not None:
        replay.add_transitions(data, demo=thru, prior=prior, carry=carry, images=data_images)
    else:
        replay.add_transitions(demo_batch, demo=True, prior=prior, carry=carry, images=demo_images)
        if demo_list is not None and set(demo_list) != set(session_list):
            replay.add_transitions(data, demo=False, prior=prior, carry=carry, images=data_images)
    if sum(replay.sizes) == 0:
        raise InvalidInputError(
            f"no transition of {len(data)} has a frame of every camera {list(img.cameras)} within "
            f"{img.max_age_s} s before it: nothing to train on"
        )
    gen = torch.Generator().manual_seed(seed + start)
    t0 = time.perf_counter()
    last: dict[str, float] = {}
    # the bar: redrawn in place on a terminal; in a log (not a terminal), a line per tenth of the run and the last
    tty, shown = sys.stderr.isatty(), start
    # (the scalars flushed with each metrics line: a buffer of 20 lost up to 20 logged steps for good when the run
    # was killed; a resume drops what was logged past its checkpoint: `trim_metrics`, TensorBoard's restart purge)
    tb_writer = ScalarWriter(run / "tb", flush_every=1, restart_step=start or None)
    with open(run / "metrics.jsonl", "a") as log, tb_writer as tb:
        for step in range(start, steps):
            last = agent.update(replay.sample(generator=gen))
            if (step + 1) % log_every == 0 or step + 1 == steps:
                rate = (step + 1 - start) / (time.perf_counter() - t0)
                log.write(json.dumps({"step": step + 1, "updates_per_s": rate, **last}) + "\n")
                log.flush()
                tb.add(step + 1, {"updates_per_s": rate, **last})
                keys = [k for k in ("critic", "actor", "wm", "wm_intv") if k in last]
                figures = " ".join(f"{k} {last[k]:.4g}" for k in keys)
                bar = f"[{'#' * int(30 * (step + 1) / steps):<30}] {step + 1}/{steps} {rate:.1f} upd/s {figures}"
                if tty:
                    print("\r" + bar, end="", file=sys.stderr, flush=True)
                elif step + 1 == steps or step + 1 - shown >= steps / 10:
                    print(bar, file=sys.stderr, flush=True)
                    shown = step + 1
            if (step + 1) % checkpoint_every == 0 and step + 1 < steps:  # (a 65 MB file: every log line cost 6%)
                agent.save(ckpt)
                write_text_atomic(run / "progress.json", json.dumps({"step": step + 1}))
    if tty:
        print(file=sys.stderr)
    agent.save(ckpt)
    write_text_atomic(run / "progress.json", json.dumps({"step": steps}))
    # (per read: the demonstrations may be files the sessions hold too, so their counts do not add up)
    dropped = {"sessions": data.non_finite, "replay": replay.dropped_non_finite}
    if demo_batch is not data:
        dropped["demonstrations"] = demo_batch.non_finite
    out: dict[str, Any] = {
        "run": str(run), "steps": steps, "trained": steps - start, "transitions": len(data), "last": last,
        "dropped_non_finite": dropped,
        "replay_rows": dict(zip(("demonstrations", "autonomous", "intervention"), replay.sizes, strict=True)),
        "incomplete_sessions": sorted(set(data.incomplete) | set(demo_batch.incomplete)),
    }  # fmt: skip
    if img.enabled:
        out |= {"cameras": list(img.cameras), "dropped_no_image": replay.dropped_no_image}
    return out


def _run_images(run: Path, given: ImageConfig) -> ImageConfig:
    """The image config a run folder was started with (a resumed run keeps it); `given` where it has none."""
    try:
        meta = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return given
    held = run_images(meta, run) if isinstance(meta, dict) else None
    if held is None:
        return given
    if given.enabled and held.cameras != given.cameras:
        raise ConfigError(
            f"{run} was trained with cameras {list(held.cameras)}: resume it with those, not {list(given.cameras)}"
        )
    return held


def bench_learner(steps: int = 100, precision: str = "auto", cameras: int = 0) -> dict[str, Any]:
    """`precision` "auto": the precisions this CPU computes natively (fp32; bf16 too with AMX / AVX-512 BF16);
    "both", "bf16" or "fp32" to choose. `cameras`: the critic encoder also sees that many camera images."""
    from learning.bench import run_bench

    choices = {"auto": None, "both": (True, False), "bf16": (True,), "fp32": (False,)}
    if precision not in choices:
        raise ConfigError(f"precision must be one of {tuple(choices)}, got {precision!r}")
    precisions = choices[precision]
    return run_bench(steps=steps, precisions=precisions, cameras=cameras)


def legacy_bench_settings(result: dict[str, Any]) -> dict[str, Any]:
    """The settings a `bench_learner` result from before they were recorded tells of (no cameras before they were)."""
    return {"steps": int(result["steps"]), "cameras": int(result.get("cameras", 0))}


def compare_bench(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    """Current / baseline per (threads, precision) run and method: updates/s and the p50 / p99 update times."""
    from tools.baseline import ratios

    def key(run: dict[str, Any]) -> tuple[int, str]:
        return int(run["threads"]), str(run.get("precision", "bf16" if run.get("bf16") else "fp32"))

    cams, base_cams = current.get("cameras", 0), baseline.get("cameras", 0)
    if cams != base_cams:
        return f"comparison with baseline: not comparable (cameras {cams} here, {base_cams} in the baseline)"
    base = {key(r): r for r in baseline["runs"] if isinstance(r, dict) and isinstance(r.get("threads"), int)}
    lines = ["comparison with baseline (current / baseline):"]
    for run in current["runs"]:
        threads, precision = key(run)
        old = base.get((threads, precision))
        for m in ("whirl", "residual_rl"):
            if m not in run:
                continue
            head = f"  threads {threads} {precision} {m}: "
            if old is None or not isinstance(old.get(m), dict):
                lines.append(head + "not in baseline")
            else:
                lines.append(head + ratios(run[m], old[m], ("updates_per_s", "p50_ms", "p99_ms")))
    return "\n".join(lines)


def format_bench(r: dict[str, Any]) -> str:
    lines = [f"cpu {r.get('cpu', '?')} ({r.get('cpu_capability', '?')}), hardware bf16: {r.get('native_bf16', '?')}"]
    if r.get("cameras"):
        h, w = r["image_size"]
        lines.append(f"the critic encoder sees {r['cameras']} camera image(s) of {w} x {h} px")
    for run in r["runs"]:
        parts = []
        for m in ("whirl", "residual_rl"):
            if m in run:
                x = run[m]
                parts.append(f"{m} {x['updates_per_s']:.1f} upd/s (p50 {x['p50_ms']:.1f} ms, p99 {x['p99_ms']:.1f} ms)")
        lines.append(f"threads {run['threads']} bf16 {run['bf16']}: " + "; ".join(parts))
    b = r["best"]
    if b is not None:
        sh = b["whirl"]["share"]
        lines.append(
            f"best whirl: {b['whirl']['updates_per_s']:.1f} upd/s (threads {b['threads']}, bf16 {b['bf16']}); "
            f"forward {100 * sh['forward']:.0f}%, backward {100 * sh['backward']:.0f}%, optimizer "
            f"{100 * sh['optimizer']:.0f}%; world model {100 * b.get('wm_share', float('nan')):.0f}% of an update"
            + (f"; encoder forwards {100 * b['whirl']['parts']['encoder']:.0f}%" if r.get("cameras") else "")
        )
    return "\n".join(lines)
