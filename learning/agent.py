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
import dataclasses
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from learning import losses as L
from learning.arm_carry import arm_carry
from learning.checkpoint import load_torch, save_torch
from learning.config import ImageConfig, LearnerConfig
from learning.images import random_shift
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
from learning.prior import BehaviourPrior, check_vector
from learning.replay import Batch
from learning.synergy import SynergyBasis, components_shape_ok
from retarget.errors import CheckpointError, ConfigError, InvalidInputError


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


def _spare_core() -> bool:
    """Whether a second thread of work can have a core of its own: one torch intra-op thread (with more, each thread
    would bring its own OpenMP team and oversubscribe the cores) and at least two CPUs for this thread."""
    if torch.get_num_threads() != 1:
        return False
    try:
        return len(os.sched_getaffinity(0)) >= 2
    except AttributeError:  # (not on Linux)
        return (os.cpu_count() or 1) >= 2


@dataclass(frozen=True)
class _UpdateInputs:
    """What the losses of one update share (B rows)."""

    z: Tensor  # (B, d_z) the encoder's latent of o_t (gradient to the encoder)
    zd: Tensor  # (B, d_z) the same, detached
    z_next: Tensor  # (B, d_z) the online encoder's latent of o_{t+1} (no grad): the dynamics target
    z_next_tgt: Tensor  # (B, d_z) the target encoder's latent of o_{t+1} (no grad)
    next_log_prob: Tensor  # (B,) log pi(a~_{t+1} | o_{t+1}) (no grad)
    feat_next: Tensor  # (B, 44) features of the next-step proposal (no grad)
    r: Tensor  # (B,) the reward that y_TD uses
    pi: ActorSample  # the reparameterised proposal a~_t (gradient to the actor)
    feat_real: Tensor  # (B, 44) features of the recorded action
    feat_pi: Tensor  # (B, 44) features of the proposal (gradient to the actor)


@dataclass(frozen=True)
class WorldModelTerms:
    """The actor-proposal world-model quantities of one update (for inspection and tests)."""

    gate: Tensor  # (B,) g_u
    r_hat: Tensor  # (B,) calibrated reward
    d_hat: Tensor  # (B,)
    p_intv: Tensor  # (B,)
    u: Tensor  # (B,)


def _check_inputs(obs_dim: int, W: Tensor, prior: BehaviourPrior | None) -> None:
    """The agent's sizes, once (a wrong synergy shape was a torch error at the first act)."""
    if isinstance(obs_dim, bool) or not isinstance(obs_dim, int | np.integer) or obs_dim < 1:
        raise ConfigError(f"obs_dim must be an int >= 1, got {obs_dim!r}")
    if not components_shape_ok(tuple(W.shape)) or not torch.isfinite(W).all():
        raise ConfigError(f"the synergy basis must be finite (K, 16) rows, K 1-16, got {tuple(W.shape)}")
    if prior is not None and prior.obs_dim != obs_dim:
        raise ConfigError(f"the prior sees {prior.obs_dim} observation entries, the agent was given obs_dim {obs_dim}")


class WhirlAgent:
    """Residual actor over a frozen prior, base-aware critic and (method flag) the intervention-aware WM."""

    def __init__(
        self,
        config: LearnerConfig,
        obs_dim: int,
        synergy: SynergyBasis | Tensor | NDArray[np.float64],
        prior: BehaviourPrior | None = None,
    ) -> None:
        W = synergy.components if isinstance(synergy, SynergyBasis) else synergy
        W_t = torch.as_tensor(np.asarray(W), dtype=torch.float32)
        _check_inputs(obs_dim, W_t, prior)
        self.config, self.obs_dim, self.prior = config, obs_dim, prior
        prior_images = ImageConfig() if prior is None else prior.config.images
        both = config.images.enabled and prior_images.enabled
        if both and (config.images.cameras, config.images.shape) != (prior_images.cameras, prior_images.shape):
            raise ConfigError(
                f"the prior and the critic encoder must see the same cameras at one size, got "
                f"{list(prior_images.cameras)} {prior_images.shape} and {list(config.images.cameras)} "
                f"{config.images.shape}"
            )
        #: the images `act` takes: the encoder's and / or the prior's cameras (none: not enabled)
        self.image_config = config.images if config.images.enabled else prior_images
        if config.retain_memory:
            retain_freed_memory()
        ac, res, wm = config.ac, config.residual, config.world_model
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
        self.encoder = Encoder(obs_dim, wm.latent_dim, ac.encoder_hidden, config.images)
        if self.encoder.images is not None:
            self.encoder.images.bf16 = config.bf16  # (its target copy below inherits it)
        self.critic = QEnsemble(wm.latent_dim, feat, ac.critic_hidden)
        self.actor = ResidualActor(wm.latent_dim, W_t, ac, res, self.bc_norm)
        self.world_model = WorldModel(wm.latent_dim, feat, wm)
        self.target_encoder, self.target_critic = copy.deepcopy(self.encoder), copy.deepcopy(self.critic)
        for p in [*self.target_encoder.parameters(), *self.target_critic.parameters()]:
            p.requires_grad_(False)
        self.log_alpha = torch.tensor(float(np.log(ac.init_alpha)), requires_grad=True)
        self.target_entropy = -(ARM_DIM + W_t.shape[0]) if ac.target_entropy is None else ac.target_entropy
        critic_params = [*self.encoder.parameters(), *self.critic.parameters()]
        actor_params = list(self.actor.net.parameters())
        groups = [
            {"params": critic_params, "lr": ac.critic_lr},
            {"params": actor_params, "lr": ac.actor_lr},
            {"params": [self.log_alpha], "lr": ac.alpha_lr},
        ]
        self._ac_params: list[Tensor] = [*critic_params, *actor_params, self.log_alpha]
        self._wm_params: list[Tensor] = list(self.world_model.parameters())
        # two optimisers (Adam is per parameter, so this is the same rule): the world model's step may then run on
        # its own thread (`update`)
        self.optimizer = torch.optim.Adam(groups, fused=True)
        self.wm_optimizer = torch.optim.Adam(self._wm_params, lr=wm.lr, fused=True)
        self._online: list[Tensor] = [*self.encoder.parameters(), *self.critic.parameters()]
        self._target: list[Tensor] = [*self.target_encoder.parameters(), *self.target_critic.parameters()]
        self._pool: ThreadPoolExecutor | None = None  # the world model's worker thread (made on first use)
        self.updates = 0
        # the increment arm residual's carried offset (`learning/arm_carry.py`); bc is the prior alone
        self.carry = arm_carry(res, config.method.learn_residual)
        self.skipped_updates = 0  # actor-critic steps dropped for a non-finite loss or gradient
        self.skipped_wm_updates = 0  # world-model steps dropped likewise

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.image_config.cameras

    # --- pieces -------------------------------------------------------------------------------------------
    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.exp()

    def features(self, a: Tensor, a_bc: Tensor) -> Tensor:
        return action_features(a, a_bc, self.residual_unit, self.bc_norm)

    def encode(self, obs: Tensor, target: bool = False, images: Tensor | None = None) -> Tensor:
        """z = E(o) (B, d_z); with an image encoder E also sees `images` (B, C, 3, H, W) uint8."""
        return (self.target_encoder if target else self.encoder)(self.obs_norm(obs), images)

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
        return self.config.residual.penalty_factor(self.updates)

    def _low_precision(self, world_model: bool = True) -> contextlib.AbstractContextManager[None]:
        """The bf16 compute copies (if `bf16`) of the critics and, with `world_model`, of the world model."""
        dtype = torch.bfloat16 if self.config.bf16 else None
        mods: list[torch.nn.Module] = [self.critic, self.target_critic]
        if world_model and self.config.method.use_world_model:  # (no cast of a model the update does not use)
            mods.append(self.world_model)
        return low_precision(mods, dtype)

    # --- the losses of one update ---------------------------------------------------------------------------
    def _inputs(self, b: Batch) -> _UpdateInputs:
        """The latents, next-step targets and the actor's proposal that every loss of the update shares."""
        c, wmc = self.config.ac, self.config.world_model
        img, img_next = b.images, b.next_images
        if self.encoder.images is not None:
            if img is None or img_next is None:
                raise InvalidInputError("this agent's encoder sees camera images: the batch has none (image replay)")
            pad = self.config.images.shift_px  # DrQ: each image of o_t and o_{t+1} shifted on its own
            img, img_next = random_shift(img, pad, self.generator), random_shift(img_next, pad, self.generator)
        z = self.encode(b.obs, images=img)  # (B, d_z), gradient to the encoder (critic losses only)
        zd = z.detach()
        with torch.no_grad():
            z_next = self.encode(b.next_obs, images=img_next)
            z_next_tgt = self.encode(b.next_obs, target=True, images=img_next)
            nxt = self.actor(z_next, b.next_prior_action, generator=self.generator)
            feat_next = self.features(nxt.action, b.next_prior_action)
            r = L.calibrate_real_reward(b.reward, wmc.r_succ, wmc.r_step) if c.calibrate_td_reward else b.reward
        pi = self.actor(zd, b.prior_action, generator=self.generator)
        feat_pi = self.features(pi.action, b.prior_action)  # gradient to the actor
        return _UpdateInputs(
            z, zd, z_next, z_next_tgt, nxt.log_prob, feat_next, r, pi, self.features(b.action, b.prior_action), feat_pi
        )

    def _world_model_loss(self, x: _UpdateInputs, b: Batch, latent: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """L_WM on the data (the only loss that trains the world model), and its parts; `latent`: the world model's
        `latent(x.zd)`, shared with the actor's path (through it L_WM trains the first layer's latent rows and bias)."""
        out = self.world_model(x.zd, x.feat_real, latent=latent)
        return L.world_model_loss(
            out.z_next, x.z_next, out.reward_logit, b.reward, out.done_logit, b.done,
            out.intervention_logit, b.next_label, b.mask,
        )  # fmt: skip

    def _wm_latent(self, x: _UpdateInputs) -> Tensor | None:
        """The world model's `latent(x.zd)`, shared by its loss and the actor's path (None without a world model)."""
        return self.world_model.latent(x.zd) if self.config.method.use_world_model else None

    def _actor_critic_terms(
        self, x: _UpdateInputs, b: Batch, wm_latent: Callable[[], Tensor] | None = None
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The critic, actor and temperature losses (with the world model, where used, as a constant).

        `wm_latent`: returns the world model's `latent(x.zd)` of this update, which `_world_model_loss` computes too
        (the actor's path takes it as a constant); required where the method uses the world model."""
        c, res = self.config.ac, self.config.residual
        alpha = self.alpha.detach()
        B = len(b)
        feat_pi_d = x.feat_pi.detach()
        extra: dict[str, Tensor] = {}
        l_wmc: Tensor | None = None
        l_wma: Tensor | None = None
        pz = self.critic.latent(x.z)  # (2, B, h): z's part of the critic's first layer, once for every block below
        if self.config.method.use_world_model:
            # ONE critic call: rows [0, 2B) train the critic and encoder (data, detached proposal), rows [2B, 3B)
            # the actor's Q (critic as a constant on the detached latent, gradient to the action)
            q_all = self.critic.from_latent(
                torch.cat([pz, pz, pz.detach()], dim=1),
                torch.cat([x.feat_real, feat_pi_d, x.feat_pi]),
                param_rows=2 * B,
            )
            q_data, q_prop, q_pi = q_all.split(B, dim=1)
            if wm_latent is None:
                raise ValueError("a world-model method's actor-critic terms need the world model's latent part")
            latent = wm_latent().detach()
            out = self.world_model(x.zd, x.feat_pi, detach=True, latent=latent)  # gradient to the action only
            t = self.wm_terms(out)
            with torch.no_grad():  # ONE target-critic call: the real next state and the imagined one
                q_tgt = self.target_critic(
                    torch.cat([x.z_next_tgt, out.z_next_mean]), torch.cat([x.feat_next, feat_pi_d])
                )
                q_next, q_imag = q_tgt.split(B, dim=1)
                y_imag = L.imagined_target(t.r_hat.detach(), t.d_hat.detach(), q_imag, c.gamma)
            l_wmc = L.critic_wm_loss(q_prop, y_imag, t.gate.detach())
            J = L.wm_utility(t.r_hat, t.d_hat, t.p_intv, t.u, c.alpha_d, self.config.alpha_i, c.alpha_u)
            l_wma = L.actor_wm_loss(t.gate, J)
            extra = {
                "critic_imag": l_wmc, "actor_wm": l_wma, "y_imag": y_imag,
                "gate": t.gate.mean(), "u": t.u.mean(), "p_intv": t.p_intv.mean(),
            }  # fmt: skip
        else:
            with torch.no_grad():
                q_next = self.target_critic(x.z_next_tgt, x.feat_next)
            q_data, q_pi = self.critic.from_latent(
                torch.cat([pz, pz.detach()], dim=1), torch.cat([x.feat_real, x.feat_pi]), param_rows=B
            ).split(B, dim=1)
        with torch.no_grad():
            y_td = L.td_target(x.r, b.done, q_next, x.next_log_prob, alpha, c.gamma)
        l_td = L.critic_td_loss(q_data, y_td)
        l_critic = L.critic_loss(l_td, l_wmc, c.lambda_c)
        k = self._penalty_scale()
        pi = x.pi
        l_actor = L.actor_loss(q_pi, pi.log_prob, alpha, pi.delta_arm, pi.z_hand, k * res.alpha_arm, k * res.alpha_hand)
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
        if extra:
            terms |= {k2: extra[k2] for k2 in ("critic_imag", "actor_wm", "y_imag")}
            metrics |= {
                "critic_imag": extra["critic_imag"].detach(),
                "actor_wm": extra["actor_wm"].detach(),
                **{k2: extra[k2].detach() for k2 in ("gate", "u", "p_intv")},
            }
        return terms, metrics

    def losses(self, b: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """(the summed loss of one update, detached metrics); see the module docstring for the gradient rules."""
        terms, metrics = self.loss_terms(b)
        total = terms["critic"] + terms["actor"] + terms["temperature"]
        if "world_model" in terms:
            total = total + terms["world_model"]
        return total, metrics

    def loss_terms(self, b: Batch) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """(the undetached losses "critic", "actor", "temperature" [, "world_model", "critic_imag", "actor_wm"]
        and the targets "y_td" [, "y_imag"], detached metrics) of one update, all from the pre-update weights."""
        with self._low_precision():
            x = self._inputs(b)
            pz = self._wm_latent(x)
            terms, metrics = self._actor_critic_terms(x, b, None if pz is None else lambda: pz)
            if pz is not None:
                l_wm, parts = self._world_model_loss(x, b, pz)
                terms["world_model"] = l_wm
                metrics |= {"wm": l_wm.detach()} | {k: v.detach() for k, v in parts.items()}
        return terms, metrics

    # --- the update -----------------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of every learned part (nothing for `bc`); -> the losses as floats.

        Two independent steps, each from the pre-update weights: the world model's (L_WM alone) and the actor-
        critic's (critic, actor, temperature; the world model a constant). With `parallel_world_model` (and one
        torch thread, two CPUs) the first runs on a worker thread while the second runs here; the results are
        bit-identical to running them one after the other. A step whose loss or gradient is not finite is dropped
        and counted (`skipped_updates`, `skipped_wm_updates`); the other step still goes ahead."""
        if not self.config.method.learn_residual:
            return {}
        use_wm = self.config.method.use_world_model
        threaded = use_wm and self.config.parallel_world_model and _spare_core()
        wm_ok, wm_metrics = True, dict[str, Tensor]()
        if not threaded:
            with self._low_precision():
                x = self._inputs(batch)
                pz = self._wm_latent(x)
                if pz is not None:
                    wm_ok, wm_metrics = self._world_model_backward(x, batch, pz)
                metrics = self._actor_critic_step(batch, x, wm_latent=None if pz is None else lambda: pz)
                if use_wm:  # (after the actor-critic backward, which read the pre-update world model)
                    self._world_model_apply(wm_ok)
        else:
            inputs: Future[_UpdateInputs] = Future()
            latent: Future[Tensor] = Future()  # the world model's `latent(x.zd)`, from the worker
            cast_ready, ac_done = threading.Event(), threading.Event()
            job = self._worker().submit(self._world_model_job, batch, inputs, latent, cast_ready, ac_done)
            try:
                with self._low_precision(world_model=False):  # (the worker casts the world model meanwhile)
                    try:
                        x = self._inputs(batch)
                    except BaseException as e:
                        inputs.set_exception(e)
                        raise
                    inputs.set_result(x)
                    cast_ready.wait()
                    metrics = self._actor_critic_step(batch, x, ac_done, latent.result)
            finally:
                ac_done.set()
                wm_ok, wm_metrics = job.result()  # (re-raises the worker's error)
        self.updates += 1
        metrics |= wm_metrics
        metrics["skipped_updates"] = torch.tensor(float(self.skipped_updates))
        if use_wm:
            metrics["skipped_wm_updates"] = torch.tensor(float(self.skipped_wm_updates))
        names = list(metrics)
        values = torch.stack([metrics[n].float() for n in names]).tolist()
        return dict(zip(names, values, strict=True))

    def _actor_critic_step(
        self,
        b: Batch,
        x: _UpdateInputs,
        backward_done: threading.Event | None = None,
        wm_latent: Callable[[], Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """The critic, actor and temperature step (dropped and counted if not finite); -> its metrics."""
        try:
            terms, metrics = self._actor_critic_terms(x, b, wm_latent)
            self.optimizer.zero_grad(set_to_none=True)
            ok = self._backward_finite(terms["critic"] + terms["actor"] + terms["temperature"], self._ac_params)
        finally:
            if backward_done is not None:
                backward_done.set()
        if ok:
            self.optimizer.step()
            self.target_update()
        else:  # a non-finite loss or gradient: drop the step (counted), the networks stay as they were
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_updates += 1
        return metrics

    def _world_model_job(
        self,
        b: Batch,
        inputs: Future[_UpdateInputs],
        latent: Future[Tensor],
        cast_ready: threading.Event,
        ac_done: threading.Event,
    ) -> tuple[bool, dict[str, Tensor]]:
        """The worker thread's part of an update: the world model's compute copies, the latent part of its first
        layer (handed to the actor-critic step, which needs it too), its backward and its step.

        The actor-critic step (main thread) reads the world model as a constant: in bf16 through the compute copies,
        so the parameters may step as soon as their gradient is in; in fp32 the parameters themselves, so the step
        waits for that backward (`ac_done`). The copies stay until then in either case."""
        try:
            with low_precision([self.world_model], torch.bfloat16 if self.config.bf16 else None):
                cast_ready.set()
                x = inputs.result()
                pz = self.world_model.latent(x.zd)
                latent.set_result(pz)
                ok, metrics = self._world_model_backward(x, b, pz)
                if not self.config.bf16:
                    ac_done.wait()
                self._world_model_apply(ok)
                ac_done.wait()
        finally:
            cast_ready.set()
            if not latent.done():  # (the main thread must not wait forever on a worker that failed)
                latent.set_exception(RuntimeError("the world model's worker stopped before its first layer"))
        return ok, metrics

    def _world_model_backward(self, x: _UpdateInputs, b: Batch, latent: Tensor) -> tuple[bool, dict[str, Tensor]]:
        """L_WM's gradient into the world model's parameters: (finite, metrics)."""
        l_wm, parts = self._world_model_loss(x, b, latent)
        self.wm_optimizer.zero_grad(set_to_none=True)
        ok = self._backward_finite(l_wm, self._wm_params)
        return ok, {"wm": l_wm.detach()} | {k: v.detach() for k, v in parts.items()}

    def _world_model_apply(self, ok: bool) -> None:
        if ok:
            self.wm_optimizer.step()
        else:
            self.wm_optimizer.zero_grad(set_to_none=True)
            self.skipped_wm_updates += 1

    def _worker(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="whirl-world-model")
        return self._pool

    @staticmethod
    def _backward_finite(loss: Tensor, params: list[Tensor]) -> bool:
        """loss.backward() if the loss is finite; -> whether loss and gradients are finite."""
        if not bool(torch.isfinite(loss)):
            return False
        loss.backward()
        grads = [p.grad for p in params if p.grad is not None]
        return not grads or bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())

    def target_update(self) -> None:
        """Polyak: target <- target + tau (online - target), critic and encoder."""
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, self.config.ac.target_tau)

    # --- acting ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start of an episode: clears the prior's temporal-ensembling buffer (and the carried arm offset)."""
        if self.prior is not None:
            self.prior.reset()
        if self.carry is not None:
            self.carry.reset()

    def observe_executed(self, action: NDArray[np.float64], base: NDArray[np.float64]) -> None:
        """The action the robot was sent this step (the operator's during a takeover) and the base `act` built it
        on: the offset the arm carries into the next step (increment arm residual; a no-op otherwise)."""
        if self.carry is not None:
            self.carry.observe(action, base)

    def residual_action(
        self,
        obs: NDArray[np.float64],
        a_bc: NDArray[np.float64],
        deterministic: bool = False,
        images: NDArray[np.uint8] | None = None,
    ) -> NDArray[np.float64]:
        """a = a_bc + Delta_theta(o) for one observation (22,) given the prior's action; `images` (C, 3, H, W)
        uint8 where the encoder sees cameras."""
        check_vector("obs", obs, self.obs_dim)
        check_vector("a_bc", a_bc, ACTION_DIM)
        if not self.config.method.learn_residual:
            return np.asarray(a_bc, dtype=np.float64)
        with torch.no_grad():
            o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, -1)
            p = torch.as_tensor(np.asarray(a_bc, dtype=np.float32)).view(1, -1)
            img = None if images is None else torch.from_numpy(np.asarray(images, dtype=np.uint8)).unsqueeze(0)
            z = self.encode(o, images=img)
            s = self.actor(z, p, deterministic=deterministic, generator=self.generator)
            delta = (s.action - p)[0].double().numpy()
        return np.asarray(a_bc, dtype=np.float64) + delta

    def act(
        self, obs: NDArray[np.float64], deterministic: bool = False, images: NDArray[np.uint8] | None = None
    ) -> tuple[NDArray[np.float64], NDArray]:
        """(a (22,), b (22,)) for one step: the prior's (ensembled) action plus the residual, and the base it was
        added to (the prior's action; with the increment arm residual, plus the carried arm offset). `images`
        (C, 3, H, W) uint8: the cameras' frames where the encoder sees them."""
        if self.prior is None:
            raise RuntimeError("WhirlAgent.act needs a behaviour prior (use residual_action with a_bc)")
        a_bc = self.prior.act(obs, images if self.prior.cameras else None)
        if self.carry is None:
            return self.residual_action(obs, a_bc, deterministic, images), a_bc
        base = self.carry.base(a_bc)
        a = self.residual_action(obs, base, deterministic, images)
        self.carry.observe(a, base)  # (until `observe_executed` says what was executed)
        return a, base

    def act_prior(self, obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray]:
        """`act` with a zero residual: (b, b), the base alone (where a step has no camera image, `RunPolicy`; a
        state prior only)."""
        if self.prior is None or self.prior.cameras:
            raise RuntimeError("WhirlAgent.act_prior needs a behaviour prior that sees no camera")
        a_bc = self.prior.act(obs)
        if self.carry is None:
            return a_bc, a_bc
        base = self.carry.base(a_bc)
        self.carry.observe(base, base)
        return base, base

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
            "wm_optimizer": self.wm_optimizer.state_dict(),
            "updates": self.updates,
            "method": dataclasses.asdict(self.config.method),  # (checked on load: another method's is refused)
        }

    def _checked_tensors(self) -> list[tuple[str, Tensor]]:
        """The weights and statistics a loaded checkpoint must hold finite."""
        out: list[tuple[str, Tensor]] = [("log_alpha", self.log_alpha)]
        for name in ("encoder", "critic", "target_encoder", "target_critic", "actor", "world_model", "obs_norm",
                     "bc_norm"):  # fmt: skip
            out += [(f"{name}.{k}", t) for k, t in getattr(self, name).state_dict().items()]
        return out

    def load_state_dict(self, state: dict) -> None:
        held = state.get("method")  # (checkpoints from before it was recorded: not checked)
        if held is not None and held != dataclasses.asdict(self.config.method):
            raise ValueError(f"a checkpoint of method flags {held}, this agent's are {self.config.method}")
        for name in ("encoder", "critic", "target_encoder", "target_critic", "actor", "world_model"):
            getattr(self, name).load_state_dict(state[name])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.bc_norm.load_state_dict(state["bc_norm"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        if "wm_optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
            self.wm_optimizer.load_state_dict(state["wm_optimizer"])
        else:  # a checkpoint of one optimiser for everything (the world model, when trained, its 4th group)
            self._load_single_optimizer(state["optimizer"])
        self.updates = int(state["updates"])

    def _load_single_optimizer(self, opt: dict) -> None:
        groups = opt["param_groups"]
        ac, wm = groups[:3], groups[3:]
        ac_ids = {i for g in ac for i in g["params"]}
        self.optimizer.load_state_dict(
            {"state": {i: v for i, v in opt["state"].items() if i in ac_ids}, "param_groups": ac}
        )
        if wm:  # renumber the world model's parameters from 0
            ids = wm[0]["params"]
            self.wm_optimizer.load_state_dict(
                {
                    "state": {k: opt["state"][i] for k, i in enumerate(ids) if i in opt["state"]},
                    "param_groups": [wm[0] | {"params": list(range(len(ids)))}],
                }
            )

    def save(self, path: str | Path) -> None:
        """The whole learner state (networks, normalisers, optimisers, update count), written atomically."""
        save_torch(self.state_dict(), path)

    def load(self, path: str | Path) -> None:
        """Restore `save`'s state; a missing, truncated or mismatched file -> `CheckpointError`."""
        state = load_torch(path, "agent checkpoint")
        backup = copy.deepcopy(self.state_dict())  # (a file that fails halfway must not leave a mixed agent)
        try:
            if not isinstance(state, dict):
                raise TypeError(f"a {type(state).__name__}, not the dict of an agent's state")
            self.load_state_dict(state)
            bad = [n for n, t in self._checked_tensors() if not bool(torch.isfinite(t).all())]
            if bad or self.updates < 0:
                raise ValueError(f"non-finite {', '.join(bad[:4])}" if bad else f"updates {self.updates}")
        except (KeyError, RuntimeError, TypeError, ValueError, IndexError, AttributeError) as e:
            self.load_state_dict(backup)
            raise CheckpointError(
                f"not a checkpoint of this agent (obs_dim {self.obs_dim}, "
                f"world model {self.config.method.use_world_model}): "
                f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}",
                str(path),
            ) from e
