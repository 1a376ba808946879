"""Update-rate bench: one full update (critic + world model + actor + temperature) at the paper's sizes.

`run_bench(steps)` times `WhirlAgent.update` on replay batches of 128 from a synthetic `TransitionBatch`, for
`whirl` and the model-free `residual_rl`, per thread count and precision (bf16 compute copies or fp32). Per method
it reports updates/s (from the median), p50 / p99 per-update wall times [ms] (and the rates they mean) and the
process-CPU-time rate of the update as training runs it (whirl: the world model's step on its worker thread,
concurrent with the actor-critic step). A second pass runs the same gradients serially on one Python thread
(`serial_p50_ms`) and times the shares of one update -- forward (all losses), backward, optimiser step + target
update -- and a third, instrumented serial pass each part's share: the low-precision weight casts, encoder
(3 calls; with `cameras`, its image trunks included), actor (2), world model, critic, target critic, the loss
arithmetic ("losses"), backward and optimiser. The world model's share of a serial whirl update is also given
as `1 - t(residual_rl) / t(whirl)` (the two differ only by the world model pathway).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from learning.agent import WhirlAgent
from learning.config import ImageConfig, LearnerConfig, method_config
from learning.images import TransitionImages
from learning.precision import cpu_capability, cpu_model, native_bf16
from learning.replay import Batch, Replay
from learning.synergy import fit_synergies
from learning.synthetic import OBS_DIM, synthetic_batch
from retarget.errors import ConfigError


def _step(agent: WhirlAgent, b: Batch) -> tuple[float, float, float]:
    """One update, serially (the same gradients as `WhirlAgent.update`), timed: (forward, backward, optimiser) [s]."""
    t0 = time.perf_counter()
    total, metrics = agent.losses(b)
    t1 = time.perf_counter()
    agent.optimizer.zero_grad(set_to_none=True)
    agent.wm_optimizer.zero_grad(set_to_none=True)
    total.backward()
    t2 = time.perf_counter()
    agent.optimizer.step()
    if agent.config.method.use_world_model:
        agent.wm_optimizer.step()
    agent.target_update()
    agent.updates += 1
    _ = float(metrics["critic"])
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2


@contextlib.contextmanager
def _timed_parts(agent: WhirlAgent, acc: dict[str, float]) -> Iterator[None]:
    """Within the block, the forwards of the agent's networks and its weight casts add their wall time to `acc`."""

    depth: dict[str, int] = {}

    def timed(key: str, f: Callable[..., Any]) -> Callable[..., Any]:
        def g(*args: Any, **kw: Any) -> Any:  # (a call within a timed call of the same part is not counted twice)
            depth[key] = depth.get(key, 0) + 1
            t0 = time.perf_counter()
            try:
                return f(*args, **kw)
            finally:
                depth[key] -= 1
                if depth[key] == 0:
                    acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0

        return g

    mods = {
        "encoder": (agent.encoder, agent.target_encoder),
        "actor": (agent.actor,),
        "world_model": (agent.world_model,),
        "critic": (agent.critic,),
        "target_critic": (agent.target_critic,),
    }
    methods = ("forward", "latent", "from_latent")  # (the update calls the critics' and world model's parts too)
    original_lp = agent._low_precision

    @contextlib.contextmanager
    def lp(world_model: bool = True) -> Iterator[None]:
        t0 = time.perf_counter()
        with original_lp(world_model):
            acc["cast"] = acc.get("cast", 0.0) + time.perf_counter() - t0
            yield

    try:
        for key, ms in mods.items():
            for m in ms:
                for name in methods:
                    if hasattr(m, name):
                        setattr(m, name, timed(key, getattr(m, name)))
        agent._low_precision = lp  # type: ignore[method-assign]
        yield
    finally:
        for ms in mods.values():
            for m in ms:
                for name in methods:
                    m.__dict__.pop(name, None)
        del agent._low_precision


def _time_method(name: str, steps: int, warmup: int, bf16: bool, seed: int, cameras: int = 0) -> dict[str, Any]:
    data = synthetic_batch(episodes=12, steps=50, seed=seed)
    img = ImageConfig(cameras=tuple(f"camera{i}" for i in range(cameras)))
    cfg = method_config(name, LearnerConfig(bf16=bf16, seed=seed, images=img))
    agent = WhirlAgent(cfg, OBS_DIM, fit_synergies(data, cfg.residual.synergies))
    replay = Replay(cfg.replay, OBS_DIM, cfg.method.use_interventions, img.shape if cameras else None)
    images = None
    if cameras:  # noise images: the encoder's cost does not depend on what they show
        rng = np.random.default_rng(seed)
        pix = lambda: rng.integers(0, 256, (len(data), *img.shape), dtype=np.uint8)  # noqa: E731
        images = TransitionImages(pix(), pix(), np.ones(len(data), dtype=bool))
    replay.add_transitions(data, demo=data.episode < 3, images=images)
    gen = torch.Generator().manual_seed(seed)
    batches = [replay.sample(generator=gen) for _ in range(8)]
    for i in range(warmup):
        agent.update(batches[i % len(batches)])
    # the update as training runs it (`WhirlAgent.update`: the world model's step on its worker thread)
    wall = []
    c0 = time.process_time()
    for i in range(steps):
        t0 = time.perf_counter()
        agent.update(batches[i % len(batches)])
        wall.append(time.perf_counter() - t0)
    cpu = (time.process_time() - c0) / steps  # CPU time of all threads
    # the same gradients one after the other, timed in parts: forward, backward, optimiser
    serial, fwd, bwd, opt = [], [], [], []
    for i in range(steps):
        f, b, o = _step(agent, batches[i % len(batches)])
        serial.append(f + b + o)
        fwd.append(f)
        bwd.append(b)
        opt.append(o)
    # the instrumented pass (its timers cost a little): each part's share of the update
    acc: dict[str, float] = {}
    n_parts = max(1, min(steps, 20))
    with _timed_parts(agent, acc):
        t_all = 0.0
        for i in range(n_parts):
            f, b, o = _step(agent, batches[i % len(batches)])
            t_all += f + b + o
            acc["forward"] = acc.get("forward", 0.0) + f
            acc["backward"] = acc.get("backward", 0.0) + b
            acc["optimizer"] = acc.get("optimizer", 0.0) + o
    nets = ("cast", "encoder", "actor", "world_model", "critic", "target_critic")
    parts = {k: acc.get(k, 0.0) / t_all for k in nets}
    parts["losses"] = max(0.0, acc["forward"] / t_all - sum(parts.values()))
    parts["backward"] = acc["backward"] / t_all
    parts["optimizer"] = acc["optimizer"] / t_all
    w = np.asarray(wall)
    p50, p99 = float(np.percentile(w, 50)), float(np.percentile(w, 99))
    serial_t = float(np.sum(serial))
    return {
        "parallel_world_model": cfg.parallel_world_model and cfg.method.use_world_model,
        "updates_per_s": 1.0 / p50,
        "updates_per_s_mean": steps / float(np.sum(w)),
        "updates_per_s_p99": 1.0 / p99,  # the rate of the slowest 1 % of updates
        "updates_per_s_cpu": 1.0 / cpu if cpu > 0 else float("inf"),  # per second of CPU, all threads
        "p50_ms": 1e3 * p50,
        "p99_ms": 1e3 * p99,
        "serial_p50_ms": 1e3 * float(np.median(serial)),  # the same update on one thread of Python
        "serial_p99_ms": 1e3 * float(np.percentile(serial, 99)),
        "share": {  # of the serial update
            "forward": float(np.sum(fwd)) / serial_t,
            "backward": float(np.sum(bwd)) / serial_t,
            "optimizer": float(np.sum(opt)) / serial_t,
        },
        "parts": parts,
    }


def run_bench(
    steps: int = 100,
    warmup: int = 10,
    threads: Sequence[int] = (1, 2),
    precisions: Sequence[bool] | None = None,
    methods: Sequence[str] = ("whirl", "residual_rl"),
    seed: int = 0,
    cameras: int = 0,
) -> dict[str, Any]:
    """{"runs": [{threads, bf16, precision, method: {...}, wm_share}], "best": the fastest whirl run, ...}.

    `precisions` (bf16 flags) None: bf16 and fp32 where the CPU has hardware bf16, else fp32 alone (emulated bf16
    is ~60x slower: `learning.precision`). `cameras` > 0: the critic encoder also sees that many camera images
    (`learning.images` at its default size), noise images in replay."""
    if not 0 <= cameras <= 4:
        raise ConfigError(f"cameras must be 0 (the state alone) to 4, got {cameras}")
    if steps < 1 or warmup < 0 or not threads or min(threads) < 1:
        raise ConfigError(f"steps must be >= 1, warmup >= 0 and threads >= 1, got {steps}, {warmup}, {tuple(threads)}")
    if precisions is None:
        precisions = (True, False) if native_bf16() else (False,)
    before = torch.get_num_threads()
    runs: list[dict[str, Any]] = []
    try:
        for n in threads:
            torch.set_num_threads(n)
            for bf16 in precisions:
                run: dict[str, Any] = {"threads": n, "bf16": bf16, "precision": "bf16" if bf16 else "fp32"}
                for m in methods:
                    run[m] = _time_method(m, steps, warmup, bf16, seed, cameras)
                if "whirl" in run and "residual_rl" in run:
                    run["wm_share"] = 1.0 - run["residual_rl"]["serial_p50_ms"] / run["whirl"]["serial_p50_ms"]
                runs.append(run)
    finally:
        torch.set_num_threads(before)
    with_whirl = [r for r in runs if "whirl" in r]
    best = max(with_whirl, key=lambda r: r["whirl"]["updates_per_s"]) if with_whirl else None
    return {
        "runs": runs,
        "best": best,
        "batch_size": LearnerConfig().replay.batch_size,
        "cameras": cameras,
        "image_size": [ImageConfig().height, ImageConfig().width] if cameras else None,
        "steps": steps,
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "cpu": cpu_model(),
        "cpu_capability": cpu_capability(),
        "native_bf16": native_bf16(),
        "load_avg": list(os.getloadavg()),  # other load on the machine while it ran (start)
    }
