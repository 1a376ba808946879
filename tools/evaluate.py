"""`whirl experiment evaluate --policy RUN`: a trained run alone in the simulator, autonomous, pedal off.

The run's policy (`learning.online.RunPolicy`, deterministic) drives `episodes` rollouts of the task it was trained
on, on a simulated clock; it sees what it was trained on: the task state or not (a run trained on the robot's 36
entries alone gets no task state) and, where it sees cameras, the simulator's cameras rendered in lockstep. The
result: successes / N with the Wilson 95% interval, the steps without a camera frame and the held steps, and the
session's summary. Rollout placements follow `seed` (the same seed, the same placements for every run).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from learning.metrics import wilson_interval
from retarget.errors import ConfigError
from teleop.observation import ROBOT_OBS_DIM


def evaluate_run(
    run: str | Path, episodes: int | None = None, seed: int = 0, task: str | None = None, horizon: int | None = None
) -> dict[str, Any]:
    """`horizon`: episode length in 20 Hz steps (None: the task's)."""
    from learning.online import RunPolicy, run_task
    from tools.sim_session import SIMULATED_TASKS, SimSessionConfig, run_sim_session

    policy = RunPolicy(run)
    task = task or run_task(run)
    if task is None:
        raise ConfigError(f"{run} does not name its task (config.json): give --task, one of {SIMULATED_TASKS}")
    n = episodes if episodes is not None else (20 if task in ("pull_drawer", "long_horizon") else 30)
    if n < 1:
        raise ConfigError(f"episodes must be >= 1, got {n}")
    cfg = SimSessionConfig(
        task=task, episodes=n, operator=False, seed=seed, method=str(policy.meta.get("method")), kind="evaluation",
        cameras=policy.cameras, task_state=policy.obs_dim > ROBOT_OBS_DIM, horizon=horizon,
    )  # fmt: skip
    rep = run_sim_session(cfg, policy)
    lo, hi = wilson_interval(rep.successes, n)
    return {
        "run": str(run),
        "task": task,
        "seed": seed,
        "method": policy.meta.get("method"),
        "cameras": list(policy.cameras),
        "task_state": cfg.task_state,
        "horizon": horizon,
        "successes": rep.successes,
        "episodes": n,
        "success_rate": rep.successes / n,
        "wilson95": [lo, hi],
        "steps_without_image": policy.steps_without_image,
        "policy_no_action": rep.counters.get("policy_no_action", 0),
        "session": rep.summary(),
    }


__all__ = ["evaluate_run"]
