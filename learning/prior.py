"""The frozen chunk-based behaviour prior pi_BC (Section 3.2; ACT-style, Zhao et al. 2023).

Choice: an MLP over the chunk (no transformer, no CVAE): normalised o_t (D,) -> H future normalised actions
(H, 22), fit to demonstrations with a masked L1 loss (ACT's reconstruction loss; chunk steps past the episode
end are padding and masked out). At run time `act` keeps the chunks of the last H steps and executes ACT's
temporal ensemble: the H predictions for the current step, oldest first, weighted w_i = exp(-m i) (i = 0 the
oldest, m = `PriorConfig.ensemble_m` = 0.01), normalised. `reset()` per episode.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from learning.checkpoint import load_torch, save_torch
from learning.config import PriorConfig
from learning.networks import ACTION_DIM, Normalizer
from retarget.errors import CheckpointError, InvalidInputError
from teleop.record.reader import TransitionBatch


class ChunkPolicy(nn.Module):
    """o (B, D) -> normalised action chunk (B, H, 22)."""

    def __init__(self, obs_dim: int, config: PriorConfig) -> None:
        super().__init__()
        self.obs_dim, self.chunk = obs_dim, config.chunk
        self.obs_norm = Normalizer(obs_dim)
        self.act_norm = Normalizer(ACTION_DIM)
        layers: list[nn.Module] = []
        d = obs_dim
        for _ in range(config.depth):
            layers += [nn.Linear(d, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU()]
            d = config.hidden
        layers.append(nn.Linear(d, config.chunk * ACTION_DIM))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(self.obs_norm(obs)).view(-1, self.chunk, ACTION_DIM)

    def actions(self, obs: Tensor) -> Tensor:
        """Denormalised chunk (B, H, 22)."""
        return self(obs) * self.act_norm.std + self.act_norm.mean


def chunk_targets(batch: TransitionBatch, chunk: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(targets (N, H, 22), valid (N, H)): a_k .. a_{k+H-1} of the same episode; invalid steps are padding."""
    n = len(batch)
    key = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(batch.episode, batch.step, strict=True))}
    targets = np.zeros((n, chunk, ACTION_DIM))
    valid = np.zeros((n, chunk), dtype=bool)
    for i in range(n):
        e, s = int(batch.episode[i]), int(batch.step[i])
        for h in range(chunk):
            j = key.get((e, s + h))
            if j is None:
                break
            targets[i, h], valid[i, h] = batch.action[j], True
    return targets, valid


class BehaviourPrior:
    """The frozen chunk policy plus its temporal-ensembling buffer: `act(obs) -> a_bc (22,)`."""

    def __init__(self, policy: ChunkPolicy, config: PriorConfig) -> None:
        self.policy, self.config = policy.eval(), config
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self._chunks: deque[NDArray[np.float64]] = deque(maxlen=config.chunk)  # newest last, each (H, 22)

    @property
    def obs_dim(self) -> int:
        return self.policy.obs_dim

    def reset(self) -> None:
        self._chunks.clear()

    def predict_chunk(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, -1)
            return self.policy.actions(x)[0].double().numpy()

    def act(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        """a_bc for this step: the temporal ensemble of every buffered chunk's prediction for it."""
        self._chunks.append(self.predict_chunk(obs))
        n = len(self._chunks)
        # chunk issued j steps ago predicts this step at its index j; oldest (j = n-1) first, weight exp(-m i)
        preds = np.stack([c[n - 1 - i] for i, c in enumerate(self._chunks)])  # (n, 22), oldest first
        w = np.exp(-self.config.ensemble_m * np.arange(n))
        return (w[:, None] * preds).sum(0) / w.sum()

    def save(self, path: str | Path) -> None:
        """Config, observation size and weights, written atomically."""
        save_torch(
            {"config": asdict(self.config), "obs_dim": self.obs_dim, "state_dict": self.policy.state_dict()}, path
        )

    @classmethod
    def load(cls, path: str | Path) -> BehaviourPrior:
        """A saved prior; a missing, truncated or foreign file -> `CheckpointError`."""
        blob = load_torch(path, "behaviour prior")
        try:
            config = PriorConfig(**blob["config"])
            policy = ChunkPolicy(int(blob["obs_dim"]), config)
            policy.load_state_dict(blob["state_dict"])
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            raise CheckpointError(f"not a behaviour prior file: {type(e).__name__}: {e}", str(path)) from e
        return cls(policy, config)


def fit_prior(
    batch: TransitionBatch, config: PriorConfig | None = None, seed: int = 0
) -> tuple[BehaviourPrior, list[float]]:
    """Fit the chunk policy to demonstration transitions (masked L1 on normalised actions); -> (prior, losses)."""
    config = config or PriorConfig()
    if len(batch) == 0:
        raise InvalidInputError("fit_prior: no demonstration transitions")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = ChunkPolicy(batch.obs.shape[1], config)
    obs = torch.as_tensor(batch.obs, dtype=torch.float32)
    act = torch.as_tensor(batch.action, dtype=torch.float32)
    policy.obs_norm.set(obs.mean(0), obs.std(0, correction=0))
    policy.act_norm.set(act.mean(0), act.std(0, correction=0))
    tgt_np, valid_np = chunk_targets(batch, config.chunk)
    tgt = policy.act_norm(torch.as_tensor(tgt_np, dtype=torch.float32))  # (N, H, 22)
    valid = torch.as_tensor(valid_np, dtype=torch.float32).unsqueeze(-1)  # (N, H, 1)
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    losses: list[float] = []
    policy.train()
    for _ in range(config.steps):
        idx = torch.randint(0, len(batch), (min(config.batch_size, len(batch)),), generator=gen)
        err = F.l1_loss(policy(obs[idx]), tgt[idx], reduction="none") * valid[idx]
        loss = err.sum() / (valid[idx].sum() * ACTION_DIM).clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return BehaviourPrior(policy, config), losses
