"""Networks of the residual learner: encoder, residual actor, base-aware double-Q critic, world-model ensemble.

Shapes: B batch, D observation, A = 22 action, d_z latent, M dynamics members, K synergies.

- `Encoder`: o (B, D) -> z (B, d_z), tanh-bounded (so the disagreement u and the gate's tau are on a fixed scale);
  optionally also the camera images (`learning.images.ImageEncoder`'s features concatenated to o).
- `ResidualActor` (Section 3.2): tanh-Gaussian over (u (6,), v (K,)); delta_arm = s_arm tanh(u),
  z_hand = s_syn tanh(v), hand residual = s_hand tanh(W^T z_hand / s_hand); a = a_bc + [delta_arm, hand residual].
- `QEnsemble`: clipped double-Q on (z, [a, a_bc]) (the base-aware critic of Section 3.3).
- `WorldModel` (Section 3.3): on the detached latent, M residual dynamics members z' = z + g_m(z, a) and the
  reward / termination / next-step-intervention heads, all 2 x 512 MLPs, computed as ONE batched ensemble
  (M + 3 members sharing the first-layer input, `torch.baddbmm` over the member dimension).

The first layers of the critic and the world model see [z, action features]; they are computed in two parts,
b + z W_z (`latent`) and + feat W_f, so that the calls of one update that meet the same latent with different
actions (the critic's data, proposal and actor rows; the world model's data and actor calls) compute the
256-wide latent part once (`from_latent` / `latent=`): the same values and gradients as one matmul per call.

The critic and the world model see the action through `action_features(a, a_bc)`: the residual `a - a_bc` in
units of the residual scales (clamped to +-10) and the normalised prior action -- an invertible linear map of the
concatenation [a, a_bc] (for unclamped residuals), used because a 1.5 mm arm residual is invisible next to
absolute targets.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from learning.config import ActorCriticConfig, ImageConfig, ResidualConfig, WorldModelConfig
from learning.images import ImageEncoder
from retarget.errors import InvalidInputError

ACTION_DIM = 22
ARM_DIM = 6
HAND_DIM = 16
FEATURE_CLAMP = 10.0  # |residual feature| bound, in residual-scale units


class Normalizer(nn.Module):
    """x -> (x - mean) / std with fixed statistics (buffers, saved with the module)."""

    mean: Tensor
    std: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set(self, mean: Tensor, std: Tensor, min_std: float = 1e-3) -> None:
        self.mean.copy_(torch.nan_to_num(mean.to(self.mean)))
        self.std.copy_(torch.nan_to_num(std.to(self.std), nan=1.0).clamp_min(min_std))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std


class _EnsembleMatmul(torch.autograd.Function):
    """y = c + x @ w member-wise (`torch.baddbmm`), computed with the compute copies (w_c, c_c) of w and of the
    additive term c, whose gradients come out in their own dtypes. c is either the layer's bias b (E, 1, o) (a
    parameter, `c_is_bias`) or a `base` activation (E, rows, o) (the rest of the layer's input, computed apart).

    Row routing (the point of a custom backward): only the first `param_rows` rows of the batch contribute to the
    parameter gradients (None: all rows), while every row gets its input gradient. One call thus evaluates, in one
    matmul per layer, rows that train the layer and rows that see it as a constant (the `detach` of the actor's
    paths), with exactly the gradients of two separate calls: every other op of the MLPs acts row-wise."""

    @staticmethod
    def forward(
        ctx: Any,
        x: Tensor,
        w: Tensor,
        c: Tensor,
        w_c: Tensor,
        c_c: Tensor,
        shared: bool,
        param_rows: int | None,
        c_is_bias: bool,
    ) -> Tensor:
        xe = x.unsqueeze(0).expand(w_c.shape[0], *x.shape) if shared else x
        ctx.save_for_backward(x, w_c)
        ctx.shared, ctx.param_rows, ctx.c_is_bias = shared, param_rows, c_is_bias
        ctx.param_dtype, ctx.c_dtype = w.dtype, c.dtype
        return torch.baddbmm(c_c, xe, w_c)

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:
        x, w_c = ctx.saved_tensors
        shared, n = ctx.shared, ctx.param_rows
        g = g.to(w_c.dtype)
        gx = gw = gc = None
        if ctx.needs_input_grad[0]:
            if w_c.shape[-1] == 1:  # a (member-wise) vector-valued output: an outer product, no matmul
                d = g * w_c.transpose(1, 2)
            else:
                d = torch.bmm(g, w_c.transpose(1, 2))
            gx = d.sum(0) if shared else d
        gp = g if n is None else g[:, :n]
        if ctx.needs_input_grad[1]:
            xp = x if n is None else (x[:n] if shared else x[:, :n])
            xt = xp.t().unsqueeze(0).expand(w_c.shape[0], *xp.t().shape) if shared else xp.transpose(1, 2)
            gw = torch.bmm(xt, gp).to(ctx.param_dtype)
        if ctx.needs_input_grad[2]:
            gc = gp.sum(1, keepdim=True, dtype=ctx.c_dtype) if ctx.c_is_bias else g.to(ctx.c_dtype)
        return gx, gw, gc, None, None, None, None, None


class EnsembleLinear(nn.Module):
    """E independent linear maps applied member-wise: x (E, B, i) -> (E, B, o); `shared_input`: x (B, i)."""

    def __init__(self, members: int, d_in: int, d_out: int, shared_input: bool = False) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.members, self.d_in, self.d_out, self.shared_input = members, d_in, d_out, shared_input
        # shared_input: x (B, i) is fed to every member (expanded with stride 0, no copy of the batch per member)
        self.weight = nn.Parameter(torch.empty(members, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, d_out).uniform_(-bound, bound))
        self.cast: tuple[Tensor, Tensor] | None = None  # the compute copies within `low_precision`
        self._buffers_lp: tuple[Tensor, Tensor] | None = None  # their persistent storage

    def forward(
        self,
        x: Tensor,
        detach: bool = False,
        param_rows: int | None = None,
        in_dims: tuple[int, int] | None = None,
        base: Tensor | None = None,
    ) -> Tensor:
        """`detach`: the parameters as constants (no gradient reaches them; inputs still get one); `param_rows` n:
        only rows [0, n) train the parameters (see `_EnsembleMatmul`).

        A layer whose input is a concatenation can be computed in parts: `in_dims` (lo, hi) says x holds only input
        dims [lo, hi) (weight rows lo..hi), and `base` (E, rows, o), if given, replaces the bias: the bias plus the
        other dims' part, computed once (`QEnsemble.latent`) where several calls share it."""
        w: Tensor = self.weight
        c: Tensor = self.bias if base is None else base
        w_c, b_c = self.cast if self.cast is not None else (w, self.bias)
        c_c = b_c if base is None else base
        if in_dims is not None:
            w, w_c = w[:, in_dims[0] : in_dims[1]], w_c[:, in_dims[0] : in_dims[1]]
        if detach or param_rows == 0:
            w = w.detach()
            if base is None:
                c = c.detach()
        x = x.to(w_c.dtype)
        if not torch.is_grad_enabled() or not (x.requires_grad or w.requires_grad or c.requires_grad):
            xe = x.unsqueeze(0).expand(self.members, *x.shape) if self.shared_input else x
            return torch.baddbmm(c_c.detach(), xe, w_c.detach())
        return _EnsembleMatmul.apply(x, w, c, w_c.detach(), c_c.detach(), self.shared_input, param_rows, base is None)


@contextlib.contextmanager
def low_precision(modules: Iterable[nn.Module], dtype: torch.dtype | None) -> Iterator[None]:
    """Within the block, the `EnsembleLinear` layers of `modules` compute in `dtype` (e.g. bf16 on AMX CPUs).

    Each layer keeps persistent low-precision copies of its weight and bias, refreshed from the fp32 master
    parameters on entry in one fused copy (once per update, however often the layer is used in the block); the
    gradients reach the fp32 parameters directly (`_EnsembleMatmul`). `dtype` None: no change."""
    layers = [m for mod in modules for m in mod.modules() if isinstance(m, EnsembleLinear)]
    if dtype is not None:
        for m in layers:
            if m._buffers_lp is None or m._buffers_lp[0].dtype != dtype:
                m._buffers_lp = (torch.empty_like(m.weight, dtype=dtype), torch.empty_like(m.bias, dtype=dtype))
        with torch.no_grad():
            torch._foreach_copy_(
                [t for m in layers for t in m._buffers_lp],  # type: ignore[union-attr]
                [p for m in layers for p in (m.weight, m.bias)],
            )
        for m in layers:
            m.cast = m._buffers_lp
    try:
        yield
    finally:
        for m in layers:
            m.cast = None


class Encoder(nn.Module):
    """Critic encoder E: normalised o (B, D), and with `images` the camera images (B, C, 3, H, W) uint8
    (`learning.images`), -> z (B, d_z) in (-1, 1)."""

    def __init__(self, obs_dim: int, latent_dim: int, hidden: int, images: ImageConfig | None = None) -> None:
        super().__init__()
        self.images = ImageEncoder(images) if images is not None and images.enabled else None
        self.l1 = nn.Linear(obs_dim + (0 if self.images is None else self.images.out_dim), hidden)
        self.l2 = nn.Linear(hidden, latent_dim)

    def forward(self, o: Tensor, images: Tensor | None = None) -> Tensor:
        if self.images is not None:
            if images is None:
                cams = list(self.images.config.cameras)
                raise InvalidInputError(f"this encoder sees the cameras {cams}: pass their images")
            o = torch.cat([o, self.images(images)], dim=-1)
        h = F.relu(F.layer_norm(self.l1(o), (self.l1.out_features,)), inplace=True)
        return torch.tanh(F.layer_norm(self.l2(h), (self.l2.out_features,)))


def action_features(a: Tensor, a_bc: Tensor, residual_unit: Tensor, bc_norm: Normalizer) -> Tensor:
    """[a, a_bc] (B, 22) x 2 -> (B, 44): [(a - a_bc) / unit clamped, (a_bc - mean) / std]."""
    delta = ((a - a_bc) / residual_unit).clamp(-FEATURE_CLAMP, FEATURE_CLAMP)
    return torch.cat([delta, bc_norm(a_bc)], dim=-1)


class QEnsemble(nn.Module):
    """Two Q MLPs (LayerNorm, 2 hidden layers) on [z, action features]: -> (2, B)."""

    def __init__(self, latent_dim: int, feat_dim: int, hidden: int, members: int = 2) -> None:
        super().__init__()
        self.hidden, self.latent_dim = hidden, latent_dim
        self.l1 = EnsembleLinear(members, latent_dim + feat_dim, hidden, shared_input=True)
        self.l2 = EnsembleLinear(members, hidden, hidden)
        self.out = EnsembleLinear(members, hidden, 1)

    def latent(self, z: Tensor, detach: bool = False, param_rows: int | None = None) -> Tensor:
        """z (B, d_z) -> (2, B, hidden): z's part of the first layer plus its bias, b + z W_z, computed once where
        several action-feature blocks meet the same latent (`from_latent`)."""
        return self.l1(z, detach, param_rows, in_dims=(0, self.latent_dim))

    def forward(self, z: Tensor, feat: Tensor, detach: bool = False, param_rows: int | None = None) -> Tensor:
        """z (B, d_z), feat (B, 44) -> (2, B). `detach`: parameters as constants; `param_rows` n: only rows
        [0, n) train the parameters, the others see them as constants (one batched call for both)."""
        return self.from_latent(self.latent(z, detach, param_rows), feat, detach, param_rows)

    def from_latent(self, pz: Tensor, feat: Tensor, detach: bool = False, param_rows: int | None = None) -> Tensor:
        """`forward` from the first layer's latent part `pz` (2, B, hidden) (`latent`, or blocks of it)."""
        pre = self.l1(feat, detach, param_rows, in_dims=(self.latent_dim, self.l1.d_in), base=pz)
        h = F.relu(F.layer_norm(pre, (self.hidden,)), inplace=True)  # layers' dtype
        h = F.relu(F.layer_norm(self.l2(h, detach, param_rows), (self.hidden,)), inplace=True)
        return self.out(h, detach, param_rows).squeeze(-1).float()


@dataclass(frozen=True)
class WorldModelOutput:
    z_next: Tensor  # (M, B, d_z) per-member next latents z + g_m(z, a)
    reward_logit: Tensor  # (B,) logit of p_r = P(r_{t+1} > 0)
    done_logit: Tensor  # (B,) logit of d_hat_{t+1}
    intervention_logit: Tensor  # (B,) logit of p_intv_{t+1}

    @property
    def z_next_mean(self) -> Tensor:  # (B, d_z)
        return self.z_next.mean(0)

    @property
    def disagreement(self) -> Tensor:
        """u (B,): the members' std of z_hat_{t+1} (population std over m), averaged over the d_z dims."""
        z = self.z_next.float()  # bf16 members can coincide exactly: take the std in fp32 ...
        d = z - z.mean(0, keepdim=True)
        # ... and keep sqrt off 0, where its gradient is infinite (0 * inf = NaN in the actor's backward).
        return d.pow(2).mean(0).clamp_min(1e-12).sqrt().mean(-1)

    def split(self, size: int) -> tuple[WorldModelOutput, ...]:
        """The outputs of consecutive blocks of `size` batch rows (`Tensor.split`: one cat in backward)."""
        parts = zip(
            self.z_next.split(size, dim=1),
            self.reward_logit.split(size),
            self.done_logit.split(size),
            self.intervention_logit.split(size),
            strict=True,
        )
        return tuple(WorldModelOutput(*p) for p in parts)


class WorldModel(nn.Module):
    """1-step deterministic-latent world model (Section 3.3, `app:design-choice`) as one (M + 3)-member ensemble."""

    HEADS = 3  # reward, termination, next-step intervention

    def __init__(self, latent_dim: int, feat_dim: int, config: WorldModelConfig) -> None:
        super().__init__()
        E, h = config.ensemble + self.HEADS, config.hidden
        self.M, self.hidden, self.latent_dim = config.ensemble, h, latent_dim
        self.first = EnsembleLinear(E, latent_dim + feat_dim, h, shared_input=True)
        self.hidden_layers = nn.ModuleList(EnsembleLinear(E, h, h) for _ in range(config.depth - 1))
        self.dyn_out = EnsembleLinear(self.M, h, latent_dim)
        self.head_out = EnsembleLinear(self.HEADS, h, 1)

    def latent(self, z: Tensor, detach: bool = False, param_rows: int | None = None) -> Tensor:
        """z (B, d_z) -> (M + 3, B, hidden): the latent's part of the first layer plus its bias (as `QEnsemble.latent`):
        the data's and the actor's calls of one update share it, since both see the same detached latent."""
        return self.first(z, detach, param_rows, in_dims=(0, self.latent_dim))

    def forward(
        self,
        z: Tensor,
        feat: Tensor,
        detach: bool = False,
        param_rows: int | None = None,
        latent: Tensor | None = None,
    ) -> WorldModelOutput:
        """z (B, d_z) (already detached by the caller), feat (B, 44). `detach`: parameters as constants;
        `param_rows` n: only rows [0, n) train the parameters, the others see them as constants; `latent`: this z's
        `latent(z)`, if already computed (as a constant: detached, where `detach`)."""
        r = dict(param_rows=param_rows)
        pz = self.latent(z, detach, **r) if latent is None else latent
        d = (self.latent_dim, self.first.d_in)
        h = F.relu(self.first(feat, detach, in_dims=d, base=pz, **r), inplace=True)
        for layer in self.hidden_layers:
            h = F.relu(layer(h, detach, **r), inplace=True)
        h_dyn, h_heads = h.split([self.M, self.HEADS])  # (split: its backward is one cat, no zero-filled adds)
        g = self.dyn_out(h_dyn, detach, **r)  # (M, B, d_z)
        heads = self.head_out(h_heads, detach, **r).squeeze(-1).float()  # (3, B)
        reward, done, intervention = heads.unbind(0)
        return WorldModelOutput(z.unsqueeze(0) + g.float(), reward, done, intervention)


@dataclass(frozen=True)
class ActorSample:
    action: Tensor  # (B, 22) a_bc + residual
    delta_arm: Tensor  # (B, 6) [m | rad]
    z_hand: Tensor  # (B, K) synergy coefficients [rad]
    log_prob: Tensor  # (B,) log density of the tanh-squashed (6 + K)-dim sample in [-1, 1]^(6+K)


class ResidualActor(nn.Module):
    """pi_theta(. | z, a_bc): the residual Delta = [delta_arm, W^T z_hand] of Section 3.2 (`eq:actor_loss`)."""

    synergy: Tensor

    def __init__(
        self, latent_dim: int, synergy: Tensor, ac: ActorCriticConfig, res: ResidualConfig, bc_norm: Normalizer
    ) -> None:
        super().__init__()
        self.k = int(synergy.shape[0])
        self.res, self.ac, self.bc_norm = res, ac, bc_norm
        self.register_buffer("synergy", synergy.float().clone())  # W (K, 16)
        n = ARM_DIM + self.k
        self.net = nn.Sequential(
            nn.Linear(latent_dim + ACTION_DIM, ac.actor_hidden),
            nn.ReLU(),
            nn.Linear(ac.actor_hidden, ac.actor_hidden),
            nn.ReLU(),
            nn.Linear(ac.actor_hidden, 2 * n),
        )

    def residual(self, squashed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """tanh outputs (B, 6 + K) -> (delta (B, 22), delta_arm (B, 6), z_hand (B, K))."""
        r = self.res
        delta_arm = r.arm_scale * squashed[:, :ARM_DIM]
        z_hand = r.synergy_scale * squashed[:, ARM_DIM:]
        hand = r.hand_scale * torch.tanh((z_hand @ self.synergy) / r.hand_scale)
        return torch.cat([delta_arm, hand], dim=-1), delta_arm, z_hand

    def forward(self, z: Tensor, a_bc: Tensor, deterministic: bool = False, generator: torch.Generator | None = None):
        """z (B, d_z) detached latent, a_bc (B, 22) -> `ActorSample` (reparameterised)."""
        mu, log_std = self.net(torch.cat([z, self.bc_norm(a_bc)], dim=-1)).chunk(2, dim=-1)
        log_std = log_std.clamp(self.ac.log_std_min, self.ac.log_std_max)
        if deterministic:
            x = mu
            log_prob = torch.zeros(mu.shape[0], device=mu.device)
        else:
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            x = mu + log_std.exp() * eps
            # log N(x; mu, std) - log|d tanh(x)/dx|, the latter as 2 (log 2 - x - softplus(-2x)) (stable)
            normal = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
            log_prob = (normal - 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))).sum(-1)
        delta, delta_arm, z_hand = self.residual(torch.tanh(x))
        return ActorSample(a_bc + delta, delta_arm, z_hand, log_prob)
