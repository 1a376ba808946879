"""The frozen chunk-based behaviour prior pi_BC (Section 3.2; ACT-style, Zhao et al. 2023).

Choice: an MLP over the chunk (no transformer, no CVAE): normalised o_t (D,) -> H future normalised actions
(H, 22), fit to demonstrations with a masked L1 loss (ACT's reconstruction loss; chunk steps past the episode
end are padding and masked out). At run time `act` keeps the chunks of the last H steps and executes ACT's
temporal ensemble: the H predictions for the current step, oldest first, weighted w_i = exp(-m i) (i = 0 the
oldest, m = `PriorConfig.ensemble_m` = 0.01), normalised. `reset()` per episode.

`PriorConfig.relative` (flange-relative arm targets): the net predicts each chunk step's flange position as an
offset from the flange position at issue time (`obs[14:17]`, `teleop.observation`) and sees, as more inputs,
each task-state position's offset from the flange (`PriorConfig.objects`: the object's `obs[36:39]` minus
`obs[14:17]`; the long-horizon task's handle and cube), when the observation has a task state. A grasp then
reads "go to the object plus a fixed offset" wherever the object was placed, which a net fit to a few
demonstrations learns more easily than the absolute map object pose -> flange target. Orientation and hand
targets stay absolute; `actions` returns absolute targets either way (the offsets plus the issuing
flange position), so the temporal ensemble and everything downstream see the same action space.

`PriorConfig.hide` (`whirl train --prior-hide arm_dq`): observation groups the net does not see (their columns
are left out of its input; a hidden task state also drops the object offsets).

`PriorConfig.images` (`learning.images`; `whirl train --cameras`): the net also sees the camera images through its
own conv trunks (`ImageEncoder`, fit with the L1 loss, DrQ's random shift in fitting), as a real rig without an
object pose needs; `act(obs, images)` then takes the step's images (C, 3, H, W) uint8.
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
from learning.images import ImageEncoder, TransitionImages, random_shift
from learning.networks import ACTION_DIM, Normalizer
from retarget.errors import CheckpointError, ConfigError, InvalidInputError
from teleop.observation import FLANGE_POS, OBS_GROUPS, ROBOT_OBS_DIM
from teleop.record.reader import TransitionBatch


def seen_columns(obs_dim: int, hide: tuple[str, ...]) -> list[int]:
    """The observation columns a prior with `hide` sees (`PriorConfig.hide`, groups of `OBS_GROUPS`)."""
    hidden = {i for name in hide for i in range(obs_dim)[OBS_GROUPS[name]]}
    return [i for i in range(obs_dim) if i not in hidden]


class ChunkPolicy(nn.Module):
    """o (B, D) -> normalised target chunk (B, H, 22); `actions` -> absolute action chunk (B, H, 22)."""

    def __init__(self, obs_dim: int, config: PriorConfig) -> None:
        super().__init__()
        self.obs_dim, self.chunk, self.relative = obs_dim, config.chunk, config.relative
        # the task-state positions it measures from the flange: none without a task state (a robot-only obs)
        self.objects = (
            config.objects if config.relative and obs_dim > ROBOT_OBS_DIM and "task_state" not in config.hide else ()
        )
        beyond = [i for i in self.objects if ROBOT_OBS_DIM + i + 3 > obs_dim]
        if beyond:
            raise ConfigError(
                f"prior objects {beyond} reach past the task state ({obs_dim - ROBOT_OBS_DIM} entries); "
                f"valid starts: 0..{obs_dim - ROBOT_OBS_DIM - 3}"
            )
        self._object_idx = torch.tensor([[ROBOT_OBS_DIM + i + j for j in range(3)] for i in self.objects]).view(-1)
        seen = seen_columns(obs_dim, config.hide)
        self._seen = torch.tensor(seen) if len(seen) < obs_dim else None  # None: every column (no gather)
        self.obs_norm = Normalizer(obs_dim)
        self.act_norm = Normalizer(ACTION_DIM)  # the demonstrations' absolute actions (the agent's a_bc scale)
        self.target_norm = Normalizer(ACTION_DIM)  # what the net predicts (= act_norm unless relative)
        # positions minus flange (with `objects`); 3 entries when unused, the size absolute priors were saved with
        self.object_norm = Normalizer(3 * max(1, len(self.objects)))
        self.images = ImageEncoder(config.images) if config.images.enabled else None
        layers: list[nn.Module] = []
        d = len(seen) + 3 * len(self.objects) + (0 if self.images is None else self.images.out_dim)
        for _ in range(config.depth):
            layers += [nn.Linear(d, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU()]
            d = config.hidden
        layers.append(nn.Linear(d, config.chunk * ACTION_DIM))
        self.net = nn.Sequential(*layers)

    @property
    def sees_object(self) -> bool:
        return bool(self.objects)

    def object_offsets(self, obs: Tensor) -> Tensor:
        """(B, 3 n): each of the n task-state positions minus the flange position [m]."""
        flange = obs[:, FLANGE_POS].repeat(1, len(self.objects))
        return obs[:, self._object_idx] - flange

    def features(self, obs: Tensor, images: Tensor | None = None) -> Tensor:
        x = self.obs_norm(obs)
        if self._seen is not None:
            x = x[:, self._seen]
        if self.objects:
            x = torch.cat([x, self.object_norm(self.object_offsets(obs))], dim=1)
        if self.images is not None:
            if images is None:
                cams = list(self.images.config.cameras)
                raise InvalidInputError(f"this prior sees the cameras {cams}: pass their images")
            x = torch.cat([x, self.images(images)], dim=1)
        return x

    def forward(self, obs: Tensor, images: Tensor | None = None) -> Tensor:
        return self.net(self.features(obs, images)).view(-1, self.chunk, ACTION_DIM)

    def actions(self, obs: Tensor, images: Tensor | None = None) -> Tensor:
        """Denormalised absolute chunk (B, H, 22)."""
        out = self(obs, images) * self.target_norm.std + self.target_norm.mean
        if self.relative:
            out = torch.cat([out[..., :3] + obs[:, None, FLANGE_POS], out[..., 3:]], dim=-1)
        return out

    def to_targets(self, obs: Tensor, chunk: Tensor) -> Tensor:
        """Absolute action chunks (N, H, 22) -> what the net predicts (flange offsets when relative), unnormalised."""
        if not self.relative:
            return chunk
        return torch.cat([chunk[..., :3] - obs[:, None, FLANGE_POS], chunk[..., 3:]], dim=-1)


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

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.config.images.cameras

    def predict_chunk(self, obs: NDArray[np.float64], images: NDArray[np.uint8] | None = None) -> NDArray[np.float64]:
        """The chunk (H, 22) predicted from one observation (obs_dim,); a wrong size or a NaN -> InvalidInputError."""
        check_vector("obs", obs, self.obs_dim)
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, -1)
            img = None if images is None else torch.from_numpy(np.asarray(images, dtype=np.uint8)).unsqueeze(0)
            return self.policy.actions(x, img)[0].double().numpy()

    def act(self, obs: NDArray[np.float64], images: NDArray[np.uint8] | None = None) -> NDArray[np.float64]:
        """a_bc for this step: the temporal ensemble of every buffered chunk's prediction for it; `images`
        (C, 3, H, W) uint8 where the prior sees cameras."""
        self._chunks.append(self.predict_chunk(obs, images))
        n = len(self._chunks)
        # chunk issued j steps ago predicts this step at its index j; oldest (j = n-1) first, weight exp(-m i)
        preds = np.stack([c[n - 1 - i] for i, c in enumerate(self._chunks)])  # (n, 22), oldest first
        w = np.exp(-self.config.ensemble_m * np.arange(n))
        return (w[:, None] * preds).sum(0) / w.sum()

    def save(self, path: str | Path) -> None:
        """Config, observation size and weights, written atomically."""
        config = asdict(self.config)
        if not self.config.images.enabled:  # (the file a state prior has always had)
            del config["images"]
        save_torch({"config": config, "obs_dim": self.obs_dim, "state_dict": self.policy.state_dict()}, path)

    @classmethod
    def load(cls, path: str | Path) -> BehaviourPrior:
        """A saved prior; a missing, truncated or foreign file -> `CheckpointError`."""
        blob = load_torch(path, "behaviour prior")
        if not isinstance(blob, dict):
            raise CheckpointError(f"not a behaviour prior file: a {type(blob).__name__}, not a prior's dict", str(path))
        try:
            config = PriorConfig(**{"relative": False, **blob["config"]})  # (files from before `relative`)
            policy = ChunkPolicy(int(blob["obs_dim"]), config)
            state = dict(blob["state_dict"])
            for k in ("mean", "std"):  # (files from before `relative`: the targets were the absolute actions)
                state.setdefault(f"target_norm.{k}", state[f"act_norm.{k}"])
                state.setdefault(f"object_norm.{k}", getattr(policy.object_norm, k))
            policy.load_state_dict(state)
            bad = [k for k, t in policy.state_dict().items() if t.is_floating_point() and not bool(t.isfinite().all())]
            if bad:
                raise ValueError(f"non-finite {', '.join(bad[:4])}")
        except (KeyError, RuntimeError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise CheckpointError(f"not a behaviour prior file: {type(e).__name__}: {e}", str(path)) from e
        return cls(policy, config)


def check_vector(name: str, x: NDArray[np.float64], n: int) -> None:
    """InvalidInputError unless `x` is a finite vector of `n` numbers (what a network's input row must be)."""
    a = np.asarray(x)
    if a.shape != (n,) or a.dtype.kind not in "iuf":
        raise InvalidInputError(f"{name} must be a ({n},) vector of numbers, got shape {a.shape} dtype {a.dtype}")
    if not np.isfinite(a).all():
        raise InvalidInputError(f"{name} has a NaN or inf (at {np.flatnonzero(~np.isfinite(a)).tolist()[:5]})")


def fit_prior(
    batch: TransitionBatch,
    config: PriorConfig | None = None,
    seed: int = 0,
    images: TransitionImages | None = None,
) -> tuple[BehaviourPrior, list[float]]:
    """Fit the chunk policy to demonstration transitions (masked L1 on normalised actions); -> (prior, losses).
    `images`: the rows' camera images, required by (and only by) a prior that sees cameras; rows without them
    are left out of the minibatches (their actions still complete the chunks of the rows before them)."""
    config = config or PriorConfig()
    if len(batch) == 0:
        raise InvalidInputError("fit_prior: no demonstration transitions")
    bad = ~(np.isfinite(batch.obs).all(axis=1) & np.isfinite(batch.action).all(axis=1))
    if bad.any():  # (one NaN makes every loss and weight NaN; `load_transitions` leaves such pairs out)
        raise InvalidInputError(f"fit_prior: {int(bad.sum())} of {len(batch)} transitions hold a NaN or inf")
    if (images is None) == config.images.enabled:
        raise InvalidInputError(
            f"fit_prior: images are required by a prior that sees cameras and refused by a state one "
            f"(cameras {list(config.images.cameras)}, images given: {images is not None})"
        )
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = ChunkPolicy(batch.obs.shape[1], config)
    obs = torch.as_tensor(batch.obs, dtype=torch.float32)
    act = torch.as_tensor(batch.action, dtype=torch.float32)
    policy.obs_norm.set(obs.mean(0), obs.std(0, correction=0))
    policy.act_norm.set(act.mean(0), act.std(0, correction=0))
    if policy.objects:
        rel = policy.object_offsets(obs)
        policy.object_norm.set(rel.mean(0), rel.std(0, correction=0))
    tgt_np, valid_np = chunk_targets(batch, config.chunk)
    valid = torch.as_tensor(valid_np, dtype=torch.float32).unsqueeze(-1)  # (N, H, 1)
    tgt = policy.to_targets(obs, torch.as_tensor(tgt_np, dtype=torch.float32))  # (N, H, 22)
    if config.relative:  # the statistics of the valid offsets
        n_valid = valid.sum().clamp_min(1.0)
        t_mean = (tgt * valid).sum((0, 1)) / n_valid
        policy.target_norm.set(t_mean, (((tgt - t_mean) ** 2 * valid).sum((0, 1)) / n_valid).sqrt())
    else:
        policy.target_norm.load_state_dict(policy.act_norm.state_dict())
    tgt = policy.target_norm(tgt)
    rows = torch.arange(len(batch))
    pix: Tensor | None = None
    if images is not None:
        rows = torch.as_tensor(np.flatnonzero(images.ok))
        if not len(rows):
            raise InvalidInputError(f"fit_prior: none of the {len(batch)} transitions has a frame of every camera")
        pix = torch.from_numpy(images.images)
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    losses: list[float] = []
    policy.train()
    for _ in range(config.steps):
        idx = rows[torch.randint(0, len(rows), (min(config.batch_size, len(rows)),), generator=gen)]
        img = None if pix is None else random_shift(pix[idx], config.images.shift_px, gen)
        err = F.l1_loss(policy(obs[idx], img), tgt[idx], reduction="none") * valid[idx]
        loss = err.sum() / (valid[idx].sum() * ACTION_DIM).clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return BehaviourPrior(policy, config), losses
