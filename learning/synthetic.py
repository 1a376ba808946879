"""A synthetic `TransitionBatch` (a reach-and-grasp toy) for tests and the bench; no robot, no files.

Each episode moves the flange from a random start towards a goal and closes the hand along a fixed posture
direction; the operator "takes over" (label 1) while the flange is far off a nominal corridor, the last step
succeeds (reward 1, done) when the flange ends near the goal. Observation layout of `teleop.observation`
(36 robot dims) plus the 3-D goal as task state.
"""

from __future__ import annotations

import numpy as np

from teleop.record.reader import TransitionBatch

OBS_DIM = 39


def synthetic_batch(episodes: int = 8, steps: int = 40, seed: int = 0, label_available: bool = True) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    close_dir = np.abs(rng.normal(size=16))
    close_dir /= np.linalg.norm(close_dir)
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "prior", "r", "d", "i", "i1", "m", "obs1", "ep", "k")}
    for e in range(episodes):
        goal = np.array([0.45, 0.05, 0.25]) + rng.uniform(-0.1, 0.1, 3)
        x = np.array([0.34, 0.09, 0.46]) + rng.uniform(-0.05, 0.05, 3)
        rot = np.zeros(3)
        q_hand = np.zeros(16)
        obs_seq, act_seq, lab = [], [], []
        for k in range(steps + 1):
            q_arm = np.concatenate([x, rot, [0.0]]) + 0.01 * rng.normal(size=7)
            obs = np.concatenate([q_arm, 0.1 * rng.normal(size=7), x, rot, q_hand, goal])
            frac = min(1.0, (k + 1) / steps)
            target = x + 0.15 * (goal - x) + 0.002 * rng.normal(size=3)
            hand = np.clip(frac * 1.2 * close_dir + 0.02 * rng.normal(size=16), -0.5, 1.5)
            action = np.concatenate([target, rot + 0.001 * rng.normal(size=3), hand])
            off = np.linalg.norm(x - goal) > 0.12 and k < steps // 3
            obs_seq.append(obs)
            act_seq.append(action)
            lab.append(float(off))
            x, q_hand = target, hand
        success = float(np.linalg.norm(x - goal) < 0.05)
        for k in range(steps):
            rows["obs"].append(obs_seq[k])
            rows["action"].append(act_seq[k])
            rows["prior"].append(act_seq[k] + np.concatenate([0.001 * rng.normal(size=6), 0.05 * rng.normal(size=16)]))
            last = k == steps - 1
            rows["r"].append(success if last else 0.0)
            rows["d"].append(float(last))
            rows["i"].append(lab[k])
            rows["i1"].append(lab[k + 1])
            rows["m"].append(float(label_available))
            rows["obs1"].append(obs_seq[k + 1])
            rows["ep"].append(e)
            rows["k"].append(k)
    f = lambda key: np.asarray(rows[key], dtype=np.float64)  # noqa: E731
    return TransitionBatch(
        obs=f("obs"), action=f("action"), prior_action=f("prior"), reward=f("r"), done=f("d"), label=f("i"),
        next_label=f("i1"), mask=f("m"), next_obs=f("obs1"), episode=np.asarray(rows["ep"], dtype=np.int64),
        step=np.asarray(rows["k"], dtype=np.int64), t=0.05 * f("k"), next_t=0.05 * (f("k") + 1),
        episodes=tuple((f"synthetic-{seed}", e) for e in range(episodes)),
    )  # fmt: skip
