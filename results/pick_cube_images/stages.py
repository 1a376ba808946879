"""Autonomous rollouts of a run with the stage each reached (far | near | touched | held | lifted, `teleop.sim.stage`):
``python stages.py RUN SEED EPISODES`` prints one JSON line (session 31: `stages/*.json`)."""

from __future__ import annotations

import json
import sys
from collections import Counter

import torch

from learning.online import RunPolicy
from teleop.observation import ROBOT_OBS_DIM
from tools.sim_session import SimSessionConfig, run_sim_session


def main(run: str, seed: int, episodes: int) -> None:
    torch.set_num_threads(1)
    policy = RunPolicy(run)
    cfg = SimSessionConfig(
        task="pick_cube", episodes=episodes, operator=False, seed=seed, method="bc", kind="evaluation",
        cameras=policy.cameras, task_state=policy.obs_dim > ROBOT_OBS_DIM,
    )  # fmt: skip
    rep = run_sim_session(cfg, policy)
    print(json.dumps({
        "run": run, "seed": seed, "outcomes": Counter(e.outcome for e in rep.episodes),
        "stages": Counter(e.stage for e in rep.episodes), "stage_steps": [e.stage_steps for e in rep.episodes],
    }))  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
