"""Teacher-forced, on the demonstrations' own frames: how far each prior's chunk, issued at demonstration step k,
puts the flange 10 steps later (x, y) from where the expert did; and how much that target spreads over the
placements. ``python early_steps.py DEMOS_DIR NAME=RUN [NAME=RUN ...]`` (session 31 ran it on `demos_cam` and the
runs named in the README)."""

from __future__ import annotations

import glob
import sys

import numpy as np
import torch

from learning.images import TransitionImages, transition_images
from learning.prior import BehaviourPrior
from teleop.record.reader import load_transitions

AHEAD = 10  # chunk step compared (0.5 s at 20 Hz)
STEPS = (0, 1, 2, 5)  # demonstration steps at which the chunks are issued


def main(demos: str, runs: dict[str, str]) -> None:
    torch.set_num_threads(2)
    b = load_transitions(glob.glob(f"{demos}/*.mcap"), outcomes=("success",))
    obs = torch.as_tensor(b.obs, dtype=torch.float32)
    idx = {k: np.flatnonzero(b.step == k) for k in STEPS}
    spread = {
        k: round(1e3 * float(np.linalg.norm(np.std([b.action[i + AHEAD, :2] - b.obs[i, 14:16] for i in idx[k]], 0))), 2)
        for k in STEPS
    }
    print(f"expert: spread over placements of the flange target {AHEAD} steps ahead minus the flange [mm]: {spread}")
    images: TransitionImages | None = None
    for name, run in runs.items():
        p = BehaviourPrior.load(f"{run}/prior.pt")
        img = None
        if p.cameras:
            images = images or transition_images(b, p.config.images)
            img = torch.from_numpy(images.images)
        err = {}
        with torch.no_grad():
            for k, i in idx.items():
                chunk = p.policy.actions(obs[i], None if img is None else img[i]).numpy()  # (n, H, 22)
                h = min(AHEAD, chunk.shape[1] - 1)
                want = np.stack([b.action[j + h, :2] for j in i])
                err[k] = round(1e3 * float(np.linalg.norm(chunk[:, h, :2] - want, axis=1).mean()), 2)
        print(f"{name}: error of the chunk's step-{AHEAD} x, y [mm] by demonstration step {err}")


if __name__ == "__main__":
    main(sys.argv[1], dict(a.split("=", 1) for a in sys.argv[2:]))
