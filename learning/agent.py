"""The residual learner: one update of critic, world model, actor and temperature (Sections 3.2-3.3).

Gradient rules (each loss reaches only its own parameters; one backward of the summed losses):
- critic + encoder: L_TD + lambda_c L_WM_critic (`eq:td_critic_appendix`, Section 3.3); targets under no_grad;
  the imagined target uses only the dynamics, reward and termination heads (p_intv never enters it);
- world model: L_WM only, on the detached latent (its next-latent target is the online encoder's, no_grad);
- actor: `eq:actor_loss` (+ SAC entropy) + lambda_a L_WM_actor (`eq:actor_wm_loss`); the critic and the world
  model are evaluated with their parameters as constants (`detach=True`), so gradient reaches the actor's
  action through both but no critic / world-model parameter;
- temperature: the SAC loss on log(alpha).
The same reparameterised proposal a~_t serves the actor path and (detached) the imagined critic target.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from learning import losses as L
from learning.config import LearnerConfig
from learning.networks import (
    ACTION_DIM,
    ARM_DIM,
    ActorSample,
    Encoder,
    Normalizer,
    QEnsemble,
    ResidualActor,
    WorldModel,
    WorldModelOutput,
    action_features,
    low_precision,
)
from learning.prior import BehaviourPrior
from learning.replay import Batch
from learning.synergy import SynergyBasis


def retain_freed_memory() -> bool:
    """glibc only: serve every tensor of the update from the heap and stop returning freed memory to the OS.

    By default glibc maps each allocation above a (dynamic) threshold with mmap and unmaps it on free, and trims
    the heap top, so each update's multi-MB gradients and activations arrive as fresh pages (thousands of page
    faults an update, costly on VMs). Raising the mmap threshold to its 32 MiB maximum and the trim threshold to
    1 GiB keeps the memory of one update for the next. Process-wide and idempotent; False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(M_TRIM_THRESHOLD, 1 << 30))


@dataclass(frozen=True)
class WorldModelTerms:
    """The actor-proposal world-model quantities of one update (for inspection and tests)."""

    gate: Tensor  # (B,) g_u
    r_hat: Tensor  # (B,) calibrated reward
    d_hat: Tensor  # (B,)
    p_intv: Tensor  # (B,)
    u: Tensor  # (B,)


class WhirlAgent:
    """Residual actor over a frozen prior, base-aware critic and (method flag) the intervention-aware WM."""

    def __init__(
        self,
        config: LearnerConfig,
        obs_dim: int,
        synergy: SynergyBasis | Tensor | NDArray[np.float64],
        prior: BehaviourPrior | None = None,
    ) -> None:
        self.config, self.obs_dim, self.prior = config, obs_dim, prior
        if config.retain_memory:
            retain_freed_memory()
        ac, res, wm = config.ac, config.residual, config.world_model
        W = synergy.components if isinstance(synergy, SynergyBasis) else synergy
        W_t = torch.as_tensor(np.asarray(W), dtype=torch.float32)
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.obs_norm, self.bc_norm = Normalizer(obs_dim), Normalizer(ACTION_DIM)
        if prior is not None:  # the prior's demonstration statistics
            self.obs_norm.load_state_dict(prior.policy.obs_norm.state_dict())
            self.bc_norm.load_state_dict(prior.policy.act_norm.state_dict())
        self.residual_unit = torch.cat(
            [torch.full((ARM_DIM,), res.arm_scale), torch.full((ACTION_DIM - ARM_DIM,), res.hand_scale)]
        )  # (22,) [m | rad] per unit of residual feature
        feat = 2 * ACTION_DIM
        self.encoder = Encoder(obs_dim, wm.latent_dim, ac.encoder_hidden)
        self.critic = QEnsemble(wm.latent_dim, feat, ac.critic_hidden)
        self.actor = ResidualActor(wm.latent_dim, W_t, ac, res, self.bc_norm)
        self.world_model = WorldModel(wm.latent_dim, feat, wm)
        self.target_encoder, self.target_critic = copy.deepcopy(self.encoder), copy.deepcopy(self.critic)
        for p in [*self.target_encoder.parameters(), *self.target_critic.parameters()]:
            p.requires_grad_(False)
        self.log_alpha = torch.tensor(float(np.log(ac.init_alpha)), requires_grad=True)
        self.target_entropy = -(ARM_DIM + W_t.shape[0]) if ac.target_entropy is None else ac.target_entropy
        groups = [
            {"params": [*self.encoder.parameters(), *self.critic.parameters()], "lr": ac.critic_lr},
            {"params": list(self.actor.net.parameters()), "lr": ac.actor_lr},
            {"params": [self.log_alpha], "lr": ac.alpha_lr},
        ]
        if config.method.use_world_model:
            groups.append({"params": list(self.world_model.parameters()), "lr": wm.lr})
        self.optimizer = torch.optim.Adam(groups, fused=True)
        self._online: list[Tensor] = [*self.encoder.parameters(), *self.critic.parameters()]
        self._target: list[Tensor] = [*self.target_encoder.parameters(), *self.target_critic.parameters()]
        self.updates = 0
        self.skipped_updates = 0  # steps dropped for a non-finite loss or gradient

    # --- pieces -------------------------------------------------------------------------------------------
    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.exp()

    def features(self, a: Tensor, a_bc: Tensor) -> Tensor:
        return action_features(a, a_bc, self.residual_unit, self.bc_norm)

    def encode(self, obs: Tensor, target: bool = False) -> Tensor:
        return (self.target_encoder if target else self.encoder)(self.obs_norm(obs))

    def wm_terms(self, out: WorldModelOutput) -> WorldModelTerms:
        c, wm = self.config.ac, self.config.world_model
        u = out.disagreement
        return WorldModelTerms(
            gate=L.uncertainty_gate(u, c.gate_tau, c.gate_beta),
            r_hat=L.calibrated_reward(torch.sigmoid(out.reward_logit), wm.r_succ, wm.r_step),
            d_hat=torch.sigmoid(out.done_logit),
            p_intv=torch.sigmoid(out.intervention_logit),
            u=u,
        )

    def _penalty_scale(self) -> float:
        n = self.config.residual.penalty_anneal_updates
        return 1.0 if n <= 0 else max(0.0, 1.0 - self.updates / n)

    def _low_precision(self) -> contextlib.AbstractContextManager[None]:
        dtype = torch.bfloat16 if self.config.bf16 else None
        mods: list[torch.nn.Module] = [self.critic, self.target_critic]
        if self.config.method.use_world_model:  # (no cast of a model that the update does not use)
            mods.append(self.world_model)
        return low_precision(mods, dtype)

    # --- the losses of one update ---------------------------------------------------------------------------
    def losses(self, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """(the summed loss of one update, detached metrics); see the module docstring for the gradient rules."""
        terms, metrics = self.loss_terms(b)
        total = terms["critic"] + terms["actor"] + terms["temperature"]
        if "world_model" in terms:
            total = total + terms["world_model"]
        return total, metrics

    def loss_terms(self, b: Batch) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """(the undetached losses "critic", "actor", "temperature" [, "world_model", "critic_imag", "actor_wm"]
        and the targets "y_td" [, "y_imag"], detached metrics)."""
        c, wmc, res = self.config.ac, self.config.world_model, self.config.residual
        use_wm = self.config.method.use_world_model
        alpha = self.alpha.detach()
        B = len(b)
        with self._low_precision():
            z = self.encode(b.obs)  # (B, d_z), gradient to the encoder (critic losses only)
            zd = z.detach()
            with torch.no_grad():
                z_next = self.encode(b.next_obs)
                z_next_tgt = self.encode(b.next_obs, target=True)
                nxt = self.actor(z_next, b.next_prior_action, generator=self.generator)
                feat_next = self.features(nxt.action, b.next_prior_action)
                r = L.calibrate_real_reward(b.reward, wmc.r_succ, wmc.r_step) if c.calibrate_td_reward else b.reward
            pi: ActorSample = self.actor(zd, b.prior_action, generator=self.generator)
            feat_real = self.features(b.action, b.prior_action)
            feat_pi = self.features(pi.action, b.prior_action)  # gradient to the actor
            feat_pi_d = feat_pi.detach()
            parts: dict[str, Tensor] = {}
            l_wm: Tensor | None = None
            l_wmc: Tensor | None = None
            l_wma: Tensor | None = None
            if use_wm:
                # ONE world-model call: rows [0, B) the data (trains the model), rows [B, 2B) the actor's
                # proposal (the model as a constant, gradient to the action only)
                out = self.world_model(
                    torch.cat([zd, zd]), torch.cat([feat_real, feat_pi]), param_rows=B, input_rows_from=B
                )
                out_real, out_pi = out.split(B)
                l_wm, parts = L.world_model_loss(
                    out_real.z_next, z_next, out_real.reward_logit, b.reward, out_real.done_logit, b.done,
                    out_real.intervention_logit, b.next_label, b.mask,
                )  # fmt: skip
                t = self.wm_terms(out_pi)
                with torch.no_grad():  # ONE target-critic call: the real next state and the imagined one
                    q_tgt = self.target_critic(
                        torch.cat([z_next_tgt, out_pi.z_next_mean.detach()]), torch.cat([feat_next, feat_pi_d])
                    )
                    q_next, q_imag = q_tgt.split(B, dim=1)
                    y_imag = L.imagined_target(t.r_hat.detach(), t.d_hat.detach(), q_imag, c.gamma)
                # ONE critic call: rows [0, 2B) train the critic and encoder (data, detached proposal), rows
                # [2B, 3B) the actor's Q (critic as a constant on the detached latent, gradient to the action)
                q_all = self.critic(torch.cat([z, z, zd]), torch.cat([feat_real, feat_pi_d, feat_pi]), param_rows=2 * B)
                q_data, q_prop, q_pi = q_all.split(B, dim=1)
                l_wmc = L.critic_wm_loss(q_prop, y_imag, t.gate.detach())
                alpha_i = self.config.alpha_i
                J = L.wm_utility(t.r_hat, t.d_hat, t.p_intv, t.u, c.alpha_d, alpha_i, c.alpha_u)
                l_wma = L.actor_wm_loss(t.gate, J)
            else:
                with torch.no_grad():
                    q_next = self.target_critic(z_next_tgt, feat_next)
                q_all = self.critic(torch.cat([z, zd]), torch.cat([feat_real, feat_pi]), param_rows=B)
                q_data, q_pi = q_all.split(B, dim=1)
            with torch.no_grad():
                y_td = L.td_target(r, b.done, q_next, nxt.log_prob, alpha, c.gamma)
            l_td = L.critic_td_loss(q_data, y_td)
            l_critic = L.critic_loss(l_td, l_wmc, c.lambda_c)
            k = self._penalty_scale()
            l_actor = L.actor_loss(
                q_pi, pi.log_prob, alpha, pi.delta_arm, pi.z_hand, k * res.alpha_arm, k * res.alpha_hand
            )
            l_actor_total = L.actor_total_loss(l_actor, l_wma, c.lambda_a)
            l_alpha = L.temperature_loss(self.log_alpha, pi.log_prob, self.target_entropy)
        terms = {"critic": l_critic, "actor": l_actor_total, "temperature": l_alpha, "y_td": y_td}
        metrics = {
            "critic": l_critic.detach(),
            "critic_td": l_td.detach(),
            "actor": l_actor_total.detach(),
            "alpha": alpha,
            "q": q_data.mean().detach(),
            "entropy": -pi.log_prob.mean().detach(),
        }
        if use_wm:
            assert l_wm is not None and l_wmc is not None and l_wma is not None
            metrics |= {
                "wm": l_wm.detach(),
                "critic_imag": l_wmc.detach(),
                "actor_wm": l_wma.detach(),
                "gate": t.gate.mean().detach(),
                "u": t.u.mean().detach(),
                "p_intv": t.p_intv.mean().detach(),
            }
            metrics |= {k2: v.detach() for k2, v in parts.items()}
            terms |= {"world_model": l_wm, "critic_imag": l_wmc, "actor_wm": l_wma, "y_imag": y_imag}
        return terms, metrics

    # --- the update -----------------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of every learned part (nothing for `bc`); -> the losses as floats."""
        if not self.config.method.learn_residual:
            return {}
        total, metrics = self.losses(batch)
        self.optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(total):
            self.backward(total)
            grads = [p.grad for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
            finite = bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())
        else:
            finite = False
        if finite:
            self.optimizer.step()
            self.target_update()
        else:  # a non-finite loss or gradient: drop the step (counted), the networks stay as they were
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_updates += 1
        self.updates += 1
        metrics["skipped_updates"] = torch.tensor(float(self.skipped_updates))
        names = list(metrics)
        values = torch.stack([metrics[n].float() for n in names]).tolist()
        return dict(zip(names, values, strict=True))

    def backward(self, total: Tensor) -> None:
        """total.backward() (the low-precision layers deliver their gradients to the fp32 parameters)."""
        total.backward()

    def target_update(self) -> None:
        """Polyak: target <- target + tau (online - target), critic and encoder."""
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, self.config.ac.target_tau)

    # --- acting ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start of an episode: clears the prior's temporal-ensembling buffer."""
        if self.prior is not None:
            self.prior.reset()

    def residual_action(
        self, obs: NDArray[np.float64], a_bc: NDArray[np.float64], deterministic: bool = False
    ) -> NDArray[np.float64]:
        """a = a_bc + Delta_theta(o) for one observation (22,) given the prior's action."""
        if not self.config.method.learn_residual:
            return np.asarray(a_bc, dtype=np.float64)
        with torch.no_grad():
            o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, -1)
            p = torch.as_tensor(np.asarray(a_bc, dtype=np.float32)).view(1, -1)
            s = self.actor(self.encode(o), p, deterministic=deterministic, generator=self.generator)
            delta = (s.action - p)[0].double().numpy()
        return np.asarray(a_bc, dtype=np.float64) + delta

    def act(self, obs: NDArray[np.float64], deterministic: bool = False) -> tuple[NDArray[np.float64], NDArray]:
        """(a (22,), a_bc (22,)) for one step: the prior's (ensembled) action plus the residual."""
        if self.prior is None:
            raise RuntimeError("WhirlAgent.act needs a behaviour prior (use residual_action with a_bc)")
        a_bc = self.prior.act(obs)
        return self.residual_action(obs, a_bc, deterministic), a_bc

    # --- persistence ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        return {
            "encoder": self.encoder.state_dict(),
            "critic": self.critic.state_dict(),
            "target_encoder": self.target_encoder.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "actor": self.actor.state_dict(),
            "world_model": self.world_model.state_dict(),
            "obs_norm": self.obs_norm.state_dict(),
            "bc_norm": self.bc_norm.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("encoder", "critic", "target_encoder", "target_critic", "actor", "world_model"):
            getattr(self, name).load_state_dict(state[name])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.bc_norm.load_state_dict(state["bc_norm"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), path)

    def load(self, path: str | Path) -> None:
        self.load_state_dict(torch.load(path, weights_only=True))
