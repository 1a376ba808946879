"""Replay D = D_demo u D_auto u D_int (Section 3.2): three preallocated ring buffers and the sampling mix.

Routing from a `TransitionBatch`: transitions of demonstration sessions go to the demo buffer; the others go to
the intervention buffer where the pedal label i_k == 1 (their action is the operator's command) and to the
autonomous buffer otherwise. Each stored row also holds the prior action at the next state, a_bc_{t+1}, that the
TD target needs (`eq:td_critic_appendix`).

Demonstrations carry no takeover supervision: their mask m_t is 0 in replay (the paper's "replay segments without
logged takeover state"). The demonstrator's pedal is down throughout, so its i_{t+1} = 1 says nothing about where
an autonomous policy would be taken over; with m_t = 1 the intervention head learned p_intv ~ 1 on the
demonstrated states (25% of each batch), and the actor's -alpha_i p_intv term pushed it away from them.

With camera images (`learning.images`), each row also holds the uint8 images at o_t and o_{t+1}; `add_transitions`
then takes the batch's `TransitionImages` and leaves out (and counts, `Replay.dropped_no_image`) rows without them.

A row with a NaN or inf in its observations, actions, prior actions or reward never enters a buffer (counted,
`Replay.dropped_non_finite`): sampled, it would make every update that draws it non-finite (and dropped,
`WhirlAgent.update`) for as long as it stays. Recorded sessions are screened already (`load_transitions`); this
catches the live loop's pairs (`learning.online.add_pairs`) and a prior that returned a non-finite action.

Missing prior actions (NaN, e.g. demonstrations recorded without a policy) are filled by running the frozen prior
over each episode in step order (with its temporal ensembling, reset per episode) when a prior is given, and
otherwise by the executed action (a zero residual).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from learning.arm_carry import ArmCarry
from learning.config import ReplayConfig
from learning.images import TransitionImages
from retarget.errors import InvalidInputError
from teleop.record.reader import TransitionBatch

DEMO, AUTO, INTERVENTION = 0, 1, 2
_FINITE = ("obs", "action", "prior_action", "next_obs", "next_prior_action", "reward")  # (labels are 0/1)


def finite_rows(rows: dict[str, NDArray[Any]]) -> NDArray[np.bool_]:
    """(N,) True where each of a row's observations, actions, prior actions and reward is finite."""
    n = len(rows["reward"])
    return np.logical_and.reduce([np.isfinite(rows[k].reshape(n, -1)).all(axis=1) for k in _FINITE])


class PriorPolicy(Protocol):
    def reset(self) -> None: ...

    def act(self, obs: NDArray[np.float64], images: NDArray[np.uint8] | None = None) -> NDArray[np.float64]: ...


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch, float32 tensors."""

    obs: Tensor  # (B, D) o_t
    action: Tensor  # (B, 22) a_t executed
    prior_action: Tensor  # (B, 22) a_bc_t
    next_obs: Tensor  # (B, D) o_{t+1}
    next_prior_action: Tensor  # (B, 22) a_bc_{t+1}
    reward: Tensor  # (B,) r_{t+1}
    done: Tensor  # (B,) d_{t+1}
    label: Tensor  # (B,) i_t
    next_label: Tensor  # (B,) i_{t+1}
    mask: Tensor  # (B,) m_t
    images: Tensor | None = None  # (B, C, 3, H, W) uint8 at o_t, with an image encoder (`learning.images`)
    next_images: Tensor | None = None  # (B, C, 3, H, W) uint8 at o_{t+1}

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @staticmethod
    def cat(parts: Sequence[Batch]) -> Batch:
        def joined(name: str) -> Tensor | None:
            got = [getattr(p, name) for p in parts]
            return None if any(g is None for g in got) else torch.cat(got)

        return Batch(**{f.name: joined(f.name) for f in fields(Batch)})  # type: ignore[arg-type]


def prior_actions(
    batch: TransitionBatch,
    prior: PriorPolicy | None = None,
    carry: ArmCarry | None = None,
    images: TransitionImages | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(a_bc (N, 22), a_bc_next (N, 22)) of a batch, the missing ones filled (see the module docstring).

    A prior that sees cameras acts on the rows' `images`; a row without them breaks the episode there, as a gap
    does (its a_bc, if missing, becomes the executed action; replay leaves such rows out anyway).

    With `carry` (the arm residual as an increment, `learning/arm_carry.py`) the filled rows hold the bases
    b_t = a_bc_t + [o_{t-1}, 0], the offset carried along each stretch of consecutive steps from the executed
    actions (recorded rows already hold the base their policy acted on)."""
    n = len(batch)
    a_bc = np.array(batch.prior_action, dtype=np.float64, copy=True).reshape(n, 22)
    nxt = np.full((n, 22), np.nan)
    key = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(batch.episode, batch.step, strict=True))}
    missing = np.asarray(~np.isfinite(a_bc).all(axis=1), dtype=bool)
    sees = bool(getattr(prior, "cameras", ()))
    seen = images if sees else None  # the images the prior acts on
    if sees and images is None:
        raise InvalidInputError("prior_actions: a prior that sees cameras needs the rows' images")
    if prior is not None and missing.any():
        for ep in np.unique(batch.episode[missing]):
            rows = np.flatnonzero(batch.episode == ep)
            rows = rows[np.argsort(batch.step[rows])]
            prior.reset()
            if carry is not None:
                carry.reset()
            last: int | None = None
            for i in rows:
                if seen is not None and not seen.ok[i]:
                    last = None  # no image: the prior cannot act here; the next row starts afresh
                    continue
                if last is None or batch.step[i] != batch.step[last] + 1:
                    prior.reset()  # a gap in the episode: the ensembling history is broken
                    if carry is not None:
                        carry.reset()  # (and the carried offset)
                pred = prior.act(batch.obs[i]) if seen is None else prior.act(batch.obs[i], seen.images[i])
                if missing[i]:
                    a_bc[i] = pred if carry is None else carry.base(pred)
                if carry is not None:
                    carry.observe(batch.action[i], a_bc[i] if missing[i] else carry.base(pred))
                last = int(i)
            if last is not None and missing[last]:  # the episode's last transition: the prior at o_{T}
                o = batch.next_obs[last]
                pred = prior.act(o) if seen is None else prior.act(o, seen.next_images[last])
                nxt[last] = pred if carry is None else carry.base(pred)
    a_bc = np.where(np.isfinite(a_bc), a_bc, batch.action)
    for r in range(n):
        j = key.get((int(batch.episode[r]), int(batch.step[r]) + 1))
        if j is not None:
            nxt[r] = a_bc[j]
    nxt = np.where(np.isfinite(nxt), nxt, a_bc)  # no next row (the end, a gap): hold a_bc_t
    return a_bc, nxt


class ReplayBuffer:
    """A ring buffer of `capacity` transitions, preallocated float32 tensors (images: uint8 (C, 3, H, W) per row).

    `spread`: an add of more rows than the capacity keeps `capacity` of them evenly spaced over all of them (the
    demonstration buffer: 500 rows of 20 demonstrations of ~90 steps then hold every ~3.5th step of each, where
    keeping the newest held the last 6 demonstrations alone); else the newest."""

    def __init__(
        self, capacity: int, obs_dim: int, image_shape: tuple[int, ...] | None = None, spread: bool = False
    ) -> None:
        self.capacity, self.size, self._next, self.spread = capacity, 0, 0, spread
        c = capacity
        self.data = {
            "obs": torch.zeros(c, obs_dim),
            "action": torch.zeros(c, 22),
            "prior_action": torch.zeros(c, 22),
            "next_obs": torch.zeros(c, obs_dim),
            "next_prior_action": torch.zeros(c, 22),
            "reward": torch.zeros(c),
            "done": torch.zeros(c),
            "label": torch.zeros(c),
            "next_label": torch.zeros(c),
            "mask": torch.zeros(c),
        }
        if image_shape is not None:
            self.data["images"] = torch.zeros(c, *image_shape, dtype=torch.uint8)
            self.data["next_images"] = torch.zeros(c, *image_shape, dtype=torch.uint8)

    def __len__(self) -> int:
        return self.size

    def add(self, rows: dict[str, NDArray[Any]]) -> None:
        n = len(rows["reward"])
        if n == 0:
            return
        if n > self.capacity:
            pick = (
                np.linspace(0, n - 1, self.capacity).round().astype(int) if self.spread else slice(n - self.capacity, n)
            )
            rows = {k: v[pick] for k, v in rows.items()}
            n = self.capacity
        idx = (self._next + torch.arange(n)) % self.capacity
        for k, buf in self.data.items():
            buf[idx] = torch.as_tensor(np.asarray(rows[k]), dtype=buf.dtype)
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Batch:
        idx = torch.randint(0, self.size, (n,), generator=generator)
        return Batch(**{k: v[idx] for k, v in self.data.items()})

    def rows(self) -> dict[str, NDArray[Any]]:
        """The rows held, oldest first (`add` them to an empty buffer to get this one back)."""
        start = self._next if self.size == self.capacity else 0
        order = (start + torch.arange(self.size)) % self.capacity
        return {k: v[order].numpy() for k, v in self.data.items()}


def mix_counts(batch_size: int, mix: Sequence[float], sizes: Sequence[int]) -> list[int]:
    """Rows per buffer: `mix` renormalised over the non-empty buffers, largest-remainder rounding."""
    w = np.array([m if s > 0 else 0.0 for m, s in zip(mix, sizes, strict=True)], dtype=np.float64)
    if w.sum() <= 0:
        raise InvalidInputError("replay: no non-empty buffer with a positive sampling weight")
    exact = batch_size * w / w.sum()
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: batch_size - counts.sum()]:
        counts[i] += 1
    return [int(c) for c in counts]


class Replay:
    """The three buffers (demo, autonomous, intervention) and the sampling mix of `ReplayConfig`."""

    def __init__(
        self,
        config: ReplayConfig,
        obs_dim: int,
        use_interventions: bool = True,
        image_shape: tuple[int, ...] | None = None,
    ) -> None:
        self.config, self.obs_dim, self.use_interventions = config, obs_dim, use_interventions
        self.image_shape = image_shape  # (C, 3, H, W) with an image encoder, else None
        self.buffers = (
            ReplayBuffer(config.demo_capacity, obs_dim, image_shape, spread=True),
            ReplayBuffer(config.auto_capacity, obs_dim, image_shape),
            ReplayBuffer(config.intervention_capacity, obs_dim, image_shape),
        )
        self.dropped_no_image = 0  # rows left out for want of a camera frame (`learning.images`)
        self.dropped_non_finite = 0  # rows left out for a NaN or inf (the module docstring)
        self.mix = (config.mix[0], config.mix[1], config.mix[2] if use_interventions else 0.0)

    @property
    def sizes(self) -> tuple[int, int, int]:
        return len(self.buffers[0]), len(self.buffers[1]), len(self.buffers[2])

    def add_transitions(
        self,
        batch: TransitionBatch,
        demo: bool | NDArray[np.bool_] = False,
        prior: PriorPolicy | None = None,
        carry: ArmCarry | None = None,
        images: TransitionImages | None = None,
    ) -> tuple[int, int, int]:
        """Route a batch into the buffers; `demo`: all rows, or a per-row mask, are demonstrations; `carry`: the
        filled prior actions are the bases of an increment arm residual (`prior_actions`); `images`: the rows'
        camera images, required with (and only with) an image replay; rows without them are left out.

        Without interventions (`use_interventions` False: ResFiT), label == 1 rows of non-demo data are dropped.
        Returns the rows added per buffer."""
        n = len(batch)
        if n == 0:
            return 0, 0, 0
        if batch.obs.shape[1] != self.obs_dim:
            raise InvalidInputError(f"replay holds obs of dim {self.obs_dim}, the batch has {batch.obs.shape[1]}")
        if (images is None) != (self.image_shape is None):
            raise InvalidInputError(
                "replay: images are required by an image replay and refused by a state one "
                f"(this replay's image shape {self.image_shape}, images given: {images is not None})"
            )
        if images is not None and (images.images.shape[1:] != self.image_shape or len(images.ok) != n):
            raise InvalidInputError(
                f"replay: images of shape {images.images.shape} for {n} rows of (C, 3, H, W) {self.image_shape}"
            )
        a_bc, a_bc_next = prior_actions(batch, prior, carry, images)  # (every row: the ensembling runs in order)
        rows: dict[str, NDArray[Any]] = {
            "obs": batch.obs,
            "action": batch.action,
            "prior_action": a_bc,
            "next_obs": batch.next_obs,
            "next_prior_action": a_bc_next,
            "reward": batch.reward,
            "done": batch.done,
            "label": batch.label,
            "next_label": np.nan_to_num(batch.next_label),
            "mask": batch.mask,
        }
        is_demo = np.broadcast_to(np.asarray(demo, dtype=bool), (n,))
        rows["mask"] = np.where(is_demo, 0.0, batch.mask)  # (no takeover supervision from demonstrations)
        keep = finite_rows(rows)
        self.dropped_non_finite += int((~keep).sum())
        if images is not None:
            rows["images"], rows["next_images"] = images.images, images.next_images
            self.dropped_no_image += int((keep & ~images.ok).sum())
            keep = keep & images.ok
        intv = ~is_demo & (batch.label > 0.5)
        where = [is_demo, ~is_demo & ~intv, intv if self.use_interventions else np.zeros(n, bool)]
        added = []
        for buf, sel in zip(self.buffers, where, strict=True):
            sel = sel & keep
            buf.add({k: v[sel] for k, v in rows.items()})
            added.append(int(sel.sum()))
        return added[0], added[1], added[2]

    def sample(self, batch_size: int | None = None, generator: torch.Generator | None = None) -> Batch:
        b = self.config.batch_size if batch_size is None else batch_size
        counts = mix_counts(b, self.mix, self.sizes)
        return Batch.cat([buf.sample(c, generator) for buf, c in zip(self.buffers, counts, strict=True) if c > 0])


def operated_throughout(batch: TransitionBatch) -> NDArray[np.bool_]:
    """Per row: its episode was driven by the operator at every step (label 1 throughout: a demonstration, as a
    person gives one with the pedal held); an episode a policy drove at any step is HIL data."""
    policy_steps = np.bincount(batch.episode, weights=(batch.label < 0.5), minlength=len(batch.episodes))
    return (policy_steps == 0)[batch.episode]


def batch_rows(batch: TransitionBatch, keep: NDArray[np.bool_]) -> TransitionBatch:
    """The rows of `batch` where `keep` (its episode table kept whole: the rows' episode ids still index it)."""
    rows = {
        f.name: getattr(batch, f.name)[keep] for f in fields(batch) if isinstance(getattr(batch, f.name), np.ndarray)
    }
    return replace(batch, **rows)


def demo_mask(batch: TransitionBatch, demo_sessions: Sequence[str]) -> NDArray[np.bool_]:
    """Per-row mask of the transitions recorded in the given session files (the demonstrations)."""
    names = {str(p) for p in demo_sessions}
    ep_is_demo = np.array([path in names for path, _ in batch.episodes], dtype=bool)
    return ep_is_demo[batch.episode] if len(ep_is_demo) else np.zeros(len(batch), bool)
