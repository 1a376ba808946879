"""learning: the losses against the paper's equations, gradient rules, replay, metrics, prior, synergies, e2e."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from learning import losses as L
from learning.agent import WhirlAgent, _spare_core
from learning.config import (
    METHODS,
    ActorCriticConfig,
    LearnerConfig,
    PriorConfig,
    WorldModelConfig,
    method_config,
)
from learning.metrics import (
    episode_counts,
    fisher_one_sided,
    intervention_fraction,
    mcnemar_one_sided,
    rolling_intervention_fraction,
    wilson_interval,
)
from learning.networks import QEnsemble, WorldModel, WorldModelOutput
from learning.prior import BehaviourPrior, ChunkPolicy, fit_prior
from learning.replay import Replay, mix_counts, prior_actions
from learning.synergy import SynergyBasis, fit_synergies, fit_synergies_from_postures
from learning.synthetic import OBS_DIM, synthetic_batch
from retarget.errors import ConfigError, InvalidInputError

T = torch.tensor


def small_config(method: str = "whirl", **kw) -> LearnerConfig:
    base = LearnerConfig(
        world_model=WorldModelConfig(latent_dim=32, hidden=64, ensemble=3),
        ac=ActorCriticConfig(encoder_hidden=64, critic_hidden=64, actor_hidden=32),
        prior=PriorConfig(chunk=4, hidden=64, depth=2, steps=150, batch_size=64),
        **({"bf16": False} | kw),
    )
    return method_config(method, base)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # small ops: one thread is fastest and immune to a busy second core
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data():
    return synthetic_batch(episodes=6, steps=30, seed=1)


@pytest.fixture(scope="module")
def synergy(data):
    return fit_synergies(data, 3)


def make_agent(data, synergy, method="whirl", **kw):
    cfg = small_config(method, **kw)
    agent = WhirlAgent(cfg, OBS_DIM, synergy)
    replay = Replay(cfg.replay, OBS_DIM, use_interventions=cfg.method.use_interventions)
    replay.add_transitions(data, demo=data.episode < 2)
    return agent, replay


# --- losses against hand-computed values -------------------------------------------------------------------------
def test_gate_limits_and_midpoint():
    u = T([0.0, 0.03, 10.0, -5.0])
    g = L.uncertainty_gate(u, tau=0.03, beta=0.01)
    assert g[0] == pytest.approx(1 / (1 + math.exp(-3.0)))
    assert g[1] == pytest.approx(0.5)
    assert g[2] == pytest.approx(0.0, abs=1e-12)
    assert g[3] == pytest.approx(1.0)


def test_calibrated_reward():
    p = T([0.0, 1.0, 0.5])
    assert torch.allclose(L.calibrated_reward(p, 10.0, -0.01), T([-0.01, 10.0, 4.995]))
    assert torch.equal(L.calibrate_real_reward(T([0.0, 1.0, -1.0]), 10.0, -0.01), T([-0.01, 10.0, -0.01]))


def bce(logit: float, y: float) -> float:
    p = 1 / (1 + math.exp(-logit))
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_world_model_loss_by_hand_with_mask_and_next_label():
    z_pred = T([[[0.0, 1.0], [2.0, 0.0]], [[1.0, 1.0], [2.0, 2.0]]])  # (M=2, B=2, 2)
    z_next = T([[0.0, 0.0], [2.0, 1.0]])
    lr, ld, li = T([0.3, -1.0]), T([2.0, 0.1]), T([0.7, -0.4])
    reward, done = T([0.0, 5.0]), T([1.0, 0.0])
    label_now = T([1.0, 1.0])  # i_t: must NOT be the target
    next_label = T([0.0, float("nan")])  # i_{t+1}: row 1 unlabelled (NaN) and masked out
    mask = T([1.0, 0.0])
    total, parts = L.world_model_loss(z_pred, z_next, lr, reward, ld, done, li, next_label, mask)
    mse = ((0 + 1) + (0 + 1) + (1 + 1) + (0 + 1)) / 8
    r = (bce(0.3, 0) + bce(-1.0, 1)) / 2
    d = (bce(2.0, 1) + bce(0.1, 0)) / 2
    i = (bce(0.7, 0) + 0.0) / 2  # mean over B of m * BCE
    assert parts["wm_dyn"].item() == pytest.approx(mse)
    assert parts["wm_reward"].item() == pytest.approx(r, rel=1e-5)
    assert parts["wm_done"].item() == pytest.approx(d, rel=1e-5)
    assert parts["wm_intv"].item() == pytest.approx(i, rel=1e-5)
    assert total.item() == pytest.approx(mse + r + d + i, rel=1e-5)
    # the target is i_{t+1}: supervising with i_t would differ
    _, wrong = L.world_model_loss(z_pred, z_next, lr, reward, ld, done, li, label_now, mask)
    assert wrong["wm_intv"].item() != pytest.approx(i)
    # mask 0 everywhere: the term vanishes whatever the labels hold
    _, none = L.world_model_loss(z_pred, z_next, lr, reward, ld, done, li, T([1.0, 1.0]), T([0.0, 0.0]))
    assert none["wm_intv"].item() == 0.0


def test_td_target_clipped_double_q_with_entropy():
    y = L.td_target(T([1.0, 0.0]), T([0.0, 1.0]), T([[2.0, 5.0], [3.0, 4.0]]), T([-1.0, 0.5]), 0.2, 0.97)
    assert torch.allclose(y, T([1.0 + 0.97 * (2.0 + 0.2), 0.0]))


def test_imagined_target_and_critic_losses():
    y = L.imagined_target(T([4.995, -0.01]), T([0.5, 0.0]), T([[1.0, 2.0], [3.0, -1.0]]), 0.97)
    assert torch.allclose(y, T([4.995 + 0.97 * 0.5 * 1.0, -0.01 + 0.97 * -1.0]))
    q = T([[1.0, 2.0], [0.0, 4.0]])
    y2 = T([1.0, 1.0])
    assert L.critic_td_loss(q, y2).item() == pytest.approx((0 + 1) / 2 + (1 + 9) / 2)
    g = T([1.0, 0.0])
    assert L.critic_wm_loss(q, y2, g).item() == pytest.approx(0 / 2 + 1 / 2)
    assert L.critic_loss(T(2.0), T(10.0), 0.05).item() == pytest.approx(2.5)
    assert L.critic_loss(T(2.0), None, 0.05).item() == 2.0


def test_actor_loss_eq_actor_loss():
    q = T([[1.0, 3.0], [2.0, 2.0]])  # min over k: [1, 2]
    logp = T([0.5, -0.5])
    d_arm = T([[1e-3, 0, 0, 0, 0, 0], [0, 2e-3, 0, 0, 0, 0]])
    z = T([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    got = L.actor_loss(q, logp, 0.1, d_arm, z, alpha_arm=1e3, alpha_hand=0.1)
    want = ((0.05 - 1) + (-0.05 - 2)) / 2 + 1e3 * (1e-6 + 4e-6) / 2 + 0.1 * (0.01 + 0.04) / 2
    assert got.item() == pytest.approx(want, rel=1e-5)


def test_wm_utility_actor_wm_loss_and_alpha_i_zero():
    r, d, p, u = T([5.0]), T([0.2]), T([0.5]), T([0.01])
    J = L.wm_utility(r, d, p, u, 1.0, 0.4, 1.0)
    assert J.item() == pytest.approx(5.0 - 0.2 - 0.2 - 0.01)
    g = T([0.5], requires_grad=True)
    Jg = J.clone().requires_grad_(True)
    loss = L.actor_wm_loss(g, Jg)
    assert loss.item() == pytest.approx(-0.5 * J.item())
    loss.backward()
    assert g.grad is None  # the gate is a weight, not optimised through
    assert Jg.grad is not None and Jg.grad.item() == pytest.approx(-0.5)
    assert L.actor_total_loss(T(1.0), T(-2.0), 0.4).item() == pytest.approx(1.0 - 0.8)
    # alpha_i = 0 removes the term exactly, even for a non-finite p_intv
    J0 = L.wm_utility(r, d, T([float("nan")]), u, 1.0, 0.0, 1.0)
    assert torch.equal(J0, r - d - u)


def test_temperature_loss():
    la = T(0.0, requires_grad=True)
    L.temperature_loss(la, T([-1.0, -3.0]), -4.0).backward()
    assert la.grad is not None and la.grad.item() == pytest.approx(-((-1 - 4) + (-3 - 4)) / 2)


def test_disagreement_is_population_std_over_members():
    zn = T([[[0.0, 2.0]], [[2.0, 2.0]]])  # (M=2, B=1, 2): stds 1 and 0
    out = WorldModelOutput(zn, T([0.0]), T([0.0]), T([0.0]))
    assert out.disagreement.item() == pytest.approx(0.5)
    assert torch.allclose(out.z_next_mean, T([[1.0, 2.0]]))


def test_disagreement_gradient_is_finite_when_members_coincide():
    # All members equal on one dim (bf16 can round them together): the std's sqrt must not give 0 * inf = NaN.
    zn = T([[[0.0, 2.0]], [[2.0, 2.0]]]).requires_grad_(True)
    out = WorldModelOutput(zn, T([0.0]), T([0.0]), T([0.0]))
    out.disagreement.sum().backward()
    assert zn.grad is not None and torch.isfinite(zn.grad).all()
    assert zn.grad[:, 0, 1].abs().max() == 0.0  # the coinciding dim has no gradient


def test_non_finite_step_is_dropped_and_counted(data, synergy):
    agent, replay = make_agent(data, synergy)
    gen = torch.Generator().manual_seed(0)
    agent.update(replay.sample(64, generator=gen))
    before = [p.detach().clone() for p in agent.critic.parameters()]
    bad = replay.sample(64, generator=gen)
    bad.obs[0, 0] = float("nan")
    m = agent.update(bad)
    assert m["skipped_updates"] == 1.0 and agent.skipped_updates == 1
    assert all(torch.equal(a, b) for a, b in zip(before, agent.critic.parameters(), strict=True))
    m = agent.update(replay.sample(64, generator=gen))  # and it trains on afterwards
    assert m["skipped_updates"] == 1.0 and np.isfinite(m["critic"])


# --- gradient rules --------------------------------------------------------------------------------------------
def grads(loss, params):
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for g, p in zip(gs, params, strict=True)]


@pytest.mark.parametrize("bf16", [False, True])
def test_gradient_rules(data, synergy, bf16):
    agent, replay = make_agent(data, synergy, bf16=bf16)
    b = replay.sample(generator=torch.Generator().manual_seed(0))
    terms, _ = agent.loss_terms(b)
    wm = list(agent.world_model.parameters())
    actor = list(agent.actor.net.parameters())
    critic = [*agent.encoder.parameters(), *agent.critic.parameters()]
    for name in ("actor", "actor_wm", "critic", "critic_imag", "temperature"):
        assert all(float(g.abs().sum()) == 0.0 for g in grads(terms[name], wm)), name
    for name in ("actor", "actor_wm", "world_model"):
        assert all(float(g.abs().sum()) == 0.0 for g in grads(terms[name], critic)), name
    for name in ("critic", "world_model"):
        assert all(float(g.abs().sum()) == 0.0 for g in grads(terms[name], actor)), name
    # the actor does get gradient through the frozen world model (its action enters the WM)
    assert sum(float(g.abs().sum()) for g in grads(terms["actor_wm"], actor)) > 0
    assert sum(float(g.abs().sum()) for g in grads(terms["world_model"], wm)) > 0
    assert sum(float(g.abs().sum()) for g in grads(terms["critic"], critic)) > 0
    assert not terms["y_td"].requires_grad and not terms["y_imag"].requires_grad


def _param_and_input_grads(loss, params, inputs):
    return [g for g in grads(loss, [*params, *inputs])]


def test_row_routed_ensembles_match_separate_calls():
    """One batched call with `param_rows` gives exactly the gradients of a training call plus a detached one."""
    torch.manual_seed(0)
    latent, feat_dim, n = 8, 6, 5
    critic = QEnsemble(latent, feat_dim, 16).double()
    wm = WorldModel(latent, feat_dim, WorldModelConfig(latent_dim=latent, hidden=16, ensemble=3)).double()
    z = torch.randn(n, latent, dtype=torch.float64, requires_grad=True)
    fa = torch.randn(n, feat_dim, dtype=torch.float64, requires_grad=True)
    fb = torch.randn(n, feat_dim, dtype=torch.float64, requires_grad=True)
    w_out = torch.randn(2, 2 * n, dtype=torch.float64)

    def critic_losses(routed: bool):
        if routed:
            q = critic(torch.cat([z, z.detach()]), torch.cat([fa, fb]), param_rows=n)
        else:
            q = torch.cat([critic(z, fa), critic(z.detach(), fb, detach=True)], dim=1)
        return (w_out * q).sum()

    params = list(critic.parameters())
    ref = _param_and_input_grads(critic_losses(False), params, [z, fa, fb])
    got = _param_and_input_grads(critic_losses(True), params, [z, fa, fb])
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(ref, got, strict=True))

    zd = z.detach()

    def wm_losses(routed: bool):
        if routed:
            o_a, o_b = wm(torch.cat([zd, zd]), torch.cat([fa.detach(), fb]), param_rows=n).split(n)
        else:
            o_a, o_b = wm(zd, fa.detach()), wm(zd, fb, detach=True)
        return sum(
            (k + 1) * (x.pow(2).sum() + y.pow(2).sum())
            for k, (x, y) in enumerate(
                [
                    (o_a.z_next, o_b.z_next),
                    (o_a.reward_logit, o_b.done_logit),
                    (o_a.intervention_logit, o_b.reward_logit),
                ]
            )
        )

    params = list(wm.parameters())
    ref = _param_and_input_grads(wm_losses(False), params, [fb])
    got = _param_and_input_grads(wm_losses(True), params, [fb])
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(ref, got, strict=True))
    assert sum(float(g.abs().sum()) for g in got) > 0


def test_first_layers_in_parts_match_one_call_on_the_concatenation():
    """A shared latent part (`latent`, once) plus per-block feature parts gives the values and every gradient of
    one first-layer call per block on [z, feat]: the critic's three blocks and the world model's two calls."""
    torch.manual_seed(1)
    latent, feat_dim, n = 8, 6, 5
    critic = QEnsemble(latent, feat_dim, 16).double()
    wm = WorldModel(latent, feat_dim, WorldModelConfig(latent_dim=latent, hidden=16, ensemble=3)).double()
    z = torch.randn(n, latent, dtype=torch.float64, requires_grad=True)
    f = [torch.randn(n, feat_dim, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    w_out = torch.randn(2, 3 * n, dtype=torch.float64)

    def one_layer(x, detach=False):  # the first layer as one matmul over the concatenated input
        w, b = critic.l1.weight, critic.l1.bias
        w, b = (w.detach(), b.detach()) if detach else (w, b)
        return torch.baddbmm(b, x.unsqueeze(0).expand(2, *x.shape), w)

    def critic_loss(parts: bool):
        if parts:
            pz = critic.latent(z)
            q = critic.from_latent(torch.cat([pz, pz, pz.detach()], dim=1), torch.cat(f), param_rows=2 * n)
        else:  # the reference: l1 on [z, feat] (the detached block on constants), the rest as before
            pre = torch.cat(
                [one_layer(torch.cat([z, f[0]], -1)), one_layer(torch.cat([z, f[1]], -1)),
                 one_layer(torch.cat([z.detach(), f[2]], -1), detach=True)], dim=1,
            )  # fmt: skip
            h = torch.relu(torch.layer_norm(pre, (16,)))
            h = torch.relu(torch.layer_norm(critic.l2(h, param_rows=2 * n), (16,)))
            q = critic.out(h, param_rows=2 * n).squeeze(-1).float()  # (as `QEnsemble`: Q in fp32)
        return (w_out * q).sum()

    params = list(critic.parameters())
    ref = _param_and_input_grads(critic_loss(False), params, [z, *f])
    got = _param_and_input_grads(critic_loss(True), params, [z, *f])
    assert float(critic_loss(False).detach()) == pytest.approx(float(critic_loss(True).detach()), rel=1e-6)
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(ref, got, strict=True))
    assert all(float(g.abs().sum()) > 0 for g in got)

    zd = z.detach()

    def wm_loss(shared: bool):
        if shared:  # the update's way: the data call's latent part, reused (detached) by the actor's call
            pz = wm.latent(zd)
            o_a, o_b = wm(zd, f[0].detach(), latent=pz), wm(zd, f[1], detach=True, latent=pz.detach())
        else:
            o_a, o_b = wm(zd, f[0].detach()), wm(zd, f[1], detach=True)
        return sum((k + 1) * (o.z_next.pow(2).sum() + o.reward_logit.sum() + 3 * o.intervention_logit.sum())
                   for k, o in enumerate([o_a, o_b]))  # fmt: skip

    params = list(wm.parameters())
    ref = _param_and_input_grads(wm_loss(False), params, [f[1]])
    got = _param_and_input_grads(wm_loss(True), params, [f[1]])
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(ref, got, strict=True))
    assert float(got[-1].abs().sum()) > 0  # the actor's features get their gradient


def perturb_intervention_head(agent: WhirlAgent, amount: float) -> None:
    with torch.no_grad():
        agent.world_model.head_out.weight[2] += amount  # member 2 of the heads: p_intv
        agent.world_model.head_out.bias[2] += amount


@pytest.mark.parametrize("bf16", [False, True])
def test_p_intv_never_enters_critic_target(data, synergy, bf16):
    agent, replay = make_agent(data, synergy, bf16=bf16)
    b = replay.sample(generator=torch.Generator().manual_seed(0))
    state = torch.random.get_rng_state()
    agent.generator.manual_seed(5)
    t0, _ = agent.loss_terms(b)
    perturb_intervention_head(agent, 3.0)
    agent.generator.manual_seed(5)
    t1, _ = agent.loss_terms(b)
    torch.random.set_rng_state(state)
    assert torch.equal(t0["y_imag"], t1["y_imag"])
    assert torch.equal(t0["y_td"], t1["y_td"])
    assert torch.equal(t0["critic"], t1["critic"])
    assert not torch.equal(t0["actor_wm"], t1["actor_wm"])  # ... but it does shape the actor


@pytest.mark.parametrize("bf16", [False, True])
def test_alpha_i_zero_removes_actor_intervention_term(data, synergy, bf16):
    agent, replay = make_agent(data, synergy, method="whirl_ai0", bf16=bf16)
    assert agent.config.alpha_i == 0.0
    b = replay.sample(generator=torch.Generator().manual_seed(0))
    agent.generator.manual_seed(5)
    t0, _ = agent.loss_terms(b)
    perturb_intervention_head(agent, 3.0)
    agent.generator.manual_seed(5)
    t1, _ = agent.loss_terms(b)
    assert torch.equal(t0["actor"], t1["actor"])
    assert not torch.equal(t0["world_model"], t1["world_model"])  # the head is still trained


def test_methods_are_flags_of_one_implementation(data, synergy):
    assert set(METHODS) == {"bc", "resfit", "residual_rl", "whirl", "whirl_ai0"}
    agent, replay = make_agent(data, synergy, method="bc")
    assert agent.update(replay.sample()) == {}
    agent, replay = make_agent(data, synergy, method="residual_rl")
    m = agent.update(replay.sample())
    assert "critic" in m and "wm" not in m
    _, replay = make_agent(data, synergy, method="resfit")
    assert replay.sizes[2] == 0  # no intervention transitions without the pedal channel


def test_residual_bounds(data, synergy):
    agent, _ = make_agent(data, synergy)
    z = torch.randn(64, 32) * 10
    with torch.no_grad():
        agent.actor.net[-1].bias.fill_(50.0)  # saturate
        s = agent.actor(z, torch.zeros(64, 22))
    res = agent.config.residual
    assert float(s.delta_arm.abs().max()) <= res.arm_scale + 1e-9
    assert float(s.z_hand.abs().max()) <= res.synergy_scale + 1e-9
    assert float(s.action[:, 6:].abs().max()) <= res.hand_scale + 1e-7
    assert torch.allclose(s.action[:, :6], s.delta_arm)


def test_acting_checks_its_inputs(data, synergy):
    """A wrong size or a NaN is named (not a torch size error, not a NaN action); a NaN demonstration is no fit."""
    import dataclasses

    from learning.prior import fit_prior
    from retarget.errors import InvalidInputError

    agent, _ = make_agent(data, synergy)
    obs, a_bc = data.obs[0], np.zeros(22)
    assert np.isfinite(agent.residual_action(obs, a_bc)).all()
    for o, a, words in (
        (obs[:30], a_bc, rf"obs must be a \({agent.obs_dim},\) vector"),
        (obs, a_bc[:20], r"a_bc must be a \(22,\) vector"),
        (np.full_like(obs, np.nan), a_bc, "obs has a NaN or inf"),
    ):
        with pytest.raises(InvalidInputError, match=words):
            agent.residual_action(o, a)
    nan_obs = data.obs.copy()
    nan_obs[3, 2] = np.nan
    with pytest.raises(InvalidInputError, match="1 of .* transitions hold a NaN or inf"):
        fit_prior(dataclasses.replace(data, obs=nan_obs))


# --- replay ---------------------------------------------------------------------------------------------------
def test_replay_routing_and_next_step_alignment(data, synergy):
    cfg = small_config()
    replay = Replay(cfg.replay, OBS_DIM)
    demo = data.episode < 2
    added = replay.add_transitions(data, demo=demo)
    intv = (~demo) & (data.label > 0.5)
    assert added == (int(demo.sum()), int((~demo & ~intv).sum()), int(intv.sum()))
    ib = replay.buffers[2]
    assert bool((ib.data["label"][: ib.size] == 1).all())
    # demonstrations give the intervention head no supervision; the other rows keep their recorded mask
    db, ab = replay.buffers[0], replay.buffers[1]
    assert db.size > 0 and bool((db.data["mask"][: db.size] == 0).all())
    assert torch.equal(ib.data["mask"][: ib.size], torch.as_tensor(data.mask[intv]).float())
    assert torch.equal(ab.data["mask"][: ab.size], torch.as_tensor(data.mask[~demo & ~intv]).float())
    rows = np.flatnonzero(intv)
    assert torch.allclose(ib.data["next_label"][: ib.size], torch.as_tensor(data.next_label[rows]).float())
    assert torch.allclose(ib.data["next_obs"][: ib.size], torch.as_tensor(data.next_obs[rows]).float())
    # a_bc_{t+1} is the prior action of the next row in the same episode
    a_bc, nxt = prior_actions(data)
    i = 3
    assert np.array_equal(nxt[i], a_bc[i + 1]) and data.step[i + 1] == data.step[i] + 1
    last = np.flatnonzero(data.done > 0)[0]
    assert np.array_equal(nxt[last], a_bc[last])
    assert mix_counts(128, (0.25, 0.5, 0.25), (10, 10, 10)) == [32, 64, 32]
    assert mix_counts(128, (0.25, 0.5, 0.25), (10, 10, 0)) == [43, 85, 0]
    assert len(replay.sample(generator=torch.Generator().manual_seed(0))) == 128


def test_a_non_finite_row_never_enters_replay_offline_or_online():
    """A NaN or inf row would make every update that samples it non-finite for as long as it stays: left out,
    counted (`Replay.dropped_non_finite`), from a batch and from the live loop's pairs alike."""
    from learning.online import add_pairs
    from teleop.mux import Mode, Transition

    b = synthetic_batch(episodes=3, steps=10, seed=1)
    b.obs[2, 4] = np.nan
    b.next_obs[7, 0] = np.inf
    b.reward[12] = np.nan
    replay = Replay(small_config().replay, OBS_DIM)
    assert sum(replay.add_transitions(b)) == len(b) - 3 and replay.dropped_non_finite == 3
    kept = replay.buffers[1].data["obs"][: replay.sizes[1]]
    assert bool(torch.isfinite(kept).all())

    def tr(k: int, bad: str = "") -> Transition:
        obs, act, prior = np.zeros(OBS_DIM), np.zeros(22), np.zeros(22)
        {"obs": obs, "action": act, "prior": prior}.get(bad, np.zeros(1))[0] = np.nan
        return Transition(
            float(k), obs, act, prior, act, 0, Mode.AUTONOMOUS, False, reward=-0.01, episode=0, step=k
        )  # fmt: skip

    pairs = [(tr(0), tr(1)), (tr(1, "obs"), tr(2)), (tr(2), tr(3, "prior")), (tr(3, "action"), tr(4))]
    pairs.append((tr(4), tr(5, "action")))  # (a_{k+1} is no part of the row: kept)
    online = Replay(small_config().replay, OBS_DIM)
    assert add_pairs(online, pairs) == 2 and online.dropped_non_finite == 3 and online.sizes[1] == 2


def test_replay_ring_capacity():
    cfg = replace(small_config().replay, auto_capacity=50)
    replay = Replay(cfg, OBS_DIM)
    b = synthetic_batch(episodes=3, steps=30, seed=2)
    replay.add_transitions(b)
    assert replay.sizes[1] == 50


def test_the_demonstration_buffer_keeps_rows_of_every_demonstration():
    cfg = replace(small_config().replay, demo_capacity=20, auto_capacity=20)
    replay = Replay(cfg, OBS_DIM)
    b = synthetic_batch(episodes=5, steps=30, seed=2)
    replay.add_transitions(b, demo=True)
    replay.add_transitions(b)
    demo, auto = (buf.data["obs"][: buf.size].numpy() for buf in replay.buffers[:2])
    row_of = {tuple(np.float32(o)): i for i, o in enumerate(b.obs)}
    demo_eps = {int(b.episode[row_of[tuple(o)]]) for o in demo}
    auto_eps = {int(b.episode[row_of[tuple(o)]]) for o in auto}
    assert len(demo) == 20 and demo_eps == set(range(5))  # evenly spaced over the five
    assert auto_eps == {int(b.episode[-1])}  # (a ring buffer: the newest rows)


# --- metrics --------------------------------------------------------------------------------------------------
def test_rolling_intervention_fraction():
    u, T_ = [10, 0, 5, 0, 0, 20, 0], [100, 50, 50, 100, 100, 200, 100]
    rho = rolling_intervention_fraction(u, T_)
    assert rho[0] == pytest.approx(0.1)
    assert rho[1] == pytest.approx(10 / 150)
    assert rho[4] == pytest.approx(15 / 400)
    assert rho[5] == pytest.approx(25 / 500)  # episodes 1..5, step-weighted (not the mean of u_i/T_i)
    assert rho[6] == pytest.approx(25 / 550)
    assert np.allclose(intervention_fraction(u, T_)[:3], [0.1, 0.0, 0.1])


def test_episode_counts(data):
    u, T_ = episode_counts(data)
    assert T_.sum() == len(data) and u.sum() == int(data.label.sum())


@pytest.mark.parametrize(
    ("s", "n", "lo", "hi"), [(30, 30, 89, 100), (29, 30, 83, 99), (27, 30, 74, 97), (19, 20, 76, 99), (17, 20, 64, 95)]
)
def test_wilson_matches_paper_table(s, n, lo, hi):
    a, b = wilson_interval(s, n)
    assert (round(100 * a), round(100 * b)) == (lo, hi)


def test_mcnemar_one_sided_against_the_binomial_tail():
    assert mcnemar_one_sided(11, 1) == pytest.approx(13 / 4096)  # (C(12,11) + C(12,12)) / 2^12
    assert mcnemar_one_sided(3, 0) == pytest.approx(1 / 8)
    assert mcnemar_one_sided(2, 2) == pytest.approx(11 / 16)  # P(X >= 2 | 4) = (6 + 4 + 1) / 16
    assert mcnemar_one_sided(0, 5) == 1.0 and mcnemar_one_sided(0, 0) == 1.0
    with pytest.raises(InvalidInputError, match="only_a must be a count"):
        mcnemar_one_sided(-1, 3)


def test_fisher_one_sided():
    assert fisher_one_sided(30, 30, 25, 30) == pytest.approx(0.026, abs=5e-4)  # paper: Pick Cube
    assert fisher_one_sided(19, 20, 15, 20) == pytest.approx(0.091, abs=5e-4)  # paper: Pull Drawer
    assert fisher_one_sided(17, 20, 12, 20) == pytest.approx(0.078, abs=5e-4)  # paper: Long Horizon
    assert fisher_one_sided(1, 2, 1, 2) == pytest.approx(5 / 6)  # hypergeometric by hand


# --- synergies and the prior ------------------------------------------------------------------------------------
def test_synergies_recover_planted_directions(tmp_path):
    rng = np.random.default_rng(0)
    dirs = np.linalg.qr(rng.normal(size=(16, 2)))[0].T  # (2, 16)
    q = 0.3 + (rng.normal(size=(500, 2)) * [1.0, 0.3]) @ dirs + 1e-3 * rng.normal(size=(500, 16))
    s = fit_synergies_from_postures(q, 3)
    assert s.components.shape == (3, 16)
    assert np.allclose(s.components @ s.components.T, np.eye(3), atol=1e-9)
    assert abs(s.components[0] @ dirs[0]) > 0.999 and abs(s.components[1] @ dirs[1]) > 0.999
    assert s.explained_ratio[:2].sum() > 0.99
    s.save(tmp_path / "syn.npz")
    s2 = SynergyBasis.load(tmp_path / "syn.npz")
    assert np.array_equal(s2.components, s.components) and np.array_equal(s2.mean, s.mean)


def test_prior_fits_ensembles_and_round_trips(data, tmp_path):
    cfg = small_config().prior
    prior, losses = fit_prior(data, cfg, seed=0)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    # temporal ensembling: a_t = sum_i w_i A_{t-i'}[i'] / sum w, oldest first, w_i = exp(-m i)
    obs = data.obs[:3]
    chunks = [prior.predict_chunk(o) for o in obs]
    prior.reset()
    outs = [prior.act(o) for o in obs]
    assert np.allclose(outs[0], chunks[0][0])
    w = np.exp(-cfg.ensemble_m * np.arange(3))
    want = (w[0] * chunks[0][2] + w[1] * chunks[1][1] + w[2] * chunks[2][0]) / w.sum()
    assert np.allclose(outs[2], want)
    prior.reset()
    assert np.allclose(prior.act(obs[2]), chunks[2][0])
    prior.save(tmp_path / "prior.pt")
    p2 = BehaviourPrior.load(tmp_path / "prior.pt")
    assert np.allclose(p2.predict_chunk(obs[0]), chunks[0])
    assert not any(p.requires_grad for p in p2.policy.parameters())


def test_relative_prior_predicts_flange_offsets_and_round_trips(data, tmp_path):
    cfg = small_config().prior
    assert cfg.relative  # (the default)
    prior, losses = fit_prior(data, cfg, seed=0)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    net = prior.policy
    assert net.sees_object and net.net[0].in_features == OBS_DIM + 3
    obs = torch.as_tensor(data.obs[:5], dtype=torch.float32)
    with torch.no_grad():
        rel = (obs[:, 36:39] - obs[:, 14:17] - net.object_norm.mean) / net.object_norm.std
        assert torch.allclose(net.features(obs)[:, OBS_DIM:], rel)
        out = net(obs) * net.target_norm.std + net.target_norm.mean  # (5, H, 22): offsets | absolute
        chunk = net.actions(obs)
    assert torch.allclose(chunk[..., :3], out[..., :3] + obs[:, None, 14:17], atol=1e-6)
    assert torch.allclose(chunk[..., 3:], out[..., 3:])
    assert torch.allclose(net.to_targets(obs, chunk), out, atol=1e-6)
    # the target statistics are the offsets': the arm's mean offset is small against the flange position itself
    assert net.target_norm.mean[:3].abs().max() < 0.1 < float(net.act_norm.mean[:3].abs().max())
    prior.save(tmp_path / "prior.pt")
    p2 = BehaviourPrior.load(tmp_path / "prior.pt")
    assert p2.config.relative and np.allclose(p2.predict_chunk(data.obs[0]), prior.predict_chunk(data.obs[0]))


def test_relative_prior_without_a_task_state(data):
    """A robot-only observation (36,): offsets from the flange, no object input."""
    robot_only = replace(data, obs=data.obs[:, :36], next_obs=data.next_obs[:, :36])
    prior, _ = fit_prior(robot_only, replace(small_config().prior, steps=20), seed=0)
    assert not prior.policy.sees_object and prior.policy.net[0].in_features == 36
    chunk = prior.predict_chunk(robot_only.obs[0])
    assert chunk.shape == (prior.config.chunk, 22) and np.isfinite(chunk).all()


def test_relative_prior_sees_several_task_state_positions(data, tmp_path):
    """`PriorConfig.objects` (0, 4): the offsets from the flange of task-state positions [0:3] and [4:7] (the
    long-horizon task's handle and cube), normalised each; kept by save/load; a start past the state is refused."""
    extra = data.obs[:, 36:39] + np.array([0.1, -0.2, 0.05])  # a second "object", at task state [4:7]
    obs7 = np.concatenate([data.obs, np.full((len(data), 1), 0.3), extra], axis=1)  # task state (7,)
    nxt7 = np.concatenate([data.next_obs, np.full((len(data), 1), 0.3), extra], axis=1)
    batch = replace(data, obs=obs7, next_obs=nxt7)
    cfg = replace(small_config().prior, steps=30, objects=(0, 4))
    prior, _ = fit_prior(batch, cfg, seed=0)
    net = prior.policy
    assert net.objects == (0, 4) and net.net[0].in_features == 36 + 7 + 6
    o = torch.as_tensor(obs7[:5], dtype=torch.float32)
    want = torch.cat([o[:, 36:39] - o[:, 14:17], o[:, 40:43] - o[:, 14:17]], dim=1)  # by hand: (5, 6)
    assert torch.allclose(net.object_offsets(o), want)
    with torch.no_grad():
        assert torch.allclose(net.features(o)[:, 43:], (want - net.object_norm.mean) / net.object_norm.std)
    assert torch.allclose(net.object_norm.mean, want.new_tensor((obs7[:, [36, 37, 38, 40, 41, 42]] - np.tile(
        obs7[:, 14:17], 2)).mean(0)), atol=1e-5)  # fmt: skip
    prior.save(tmp_path / "prior.pt")
    p2 = BehaviourPrior.load(tmp_path / "prior.pt")
    assert p2.config.objects == (0, 4) and np.allclose(p2.predict_chunk(obs7[0]), prior.predict_chunk(obs7[0]))
    with pytest.raises(
        ConfigError, match=r"prior objects \[5\] reach past the task state \(7 entries\); valid starts: 0..4"
    ):
        fit_prior(batch, replace(cfg, objects=(0, 5)), seed=0)
    for bad in ((-1,), (0, 0)):
        with pytest.raises(ConfigError, match="objects must be distinct task-state indices >= 0"):
            PriorConfig(objects=bad)


def test_a_prior_does_not_see_what_it_hides(data, tmp_path):
    """`PriorConfig.hide`: the hidden columns are left out of the net's input (its chunk does not move when they
    change; it does when a seen one changes); a hidden task state drops the object offsets too; save/load keeps it."""
    cfg = replace(small_config().prior, steps=30, hide=("arm_dq",))
    prior, _ = fit_prior(data, cfg, seed=0)
    net = prior.policy
    assert net.net[0].in_features == OBS_DIM - 7 + 3  # (and the object offset: the task state is seen)
    o = data.obs[0].copy()
    base = prior.predict_chunk(o)
    moved = o.copy()
    moved[7:14] += 0.5  # the arm's joint velocities
    assert np.array_equal(prior.predict_chunk(moved), base)
    moved = o.copy()
    moved[0] += 0.5  # an arm joint position
    assert not np.allclose(prior.predict_chunk(moved), base)
    prior.save(tmp_path / "prior.pt")
    p2 = BehaviourPrior.load(tmp_path / "prior.pt")
    assert p2.config.hide == ("arm_dq",) and np.array_equal(p2.predict_chunk(o), base)

    xy, _ = fit_prior(data, replace(cfg, hide=("flange_xy",)), seed=0)  # the flange's height alone of its position
    assert xy.policy.net[0].in_features == OBS_DIM - 2 + 3
    moved = o.copy()
    moved[14:16] += 0.05
    net_xy = xy.policy
    with torch.no_grad():
        f0, f1 = (net_xy.features(torch.as_tensor(v[None], dtype=torch.float32)) for v in (o, moved))
    assert torch.equal(f0[:, : OBS_DIM - 2], f1[:, : OBS_DIM - 2])  # the seen columns; the object offset moves
    moved[16] += 0.05
    with torch.no_grad():
        f2 = net_xy.features(torch.as_tensor(moved[None], dtype=torch.float32))
    assert not torch.equal(f0[:, : OBS_DIM - 2], f2[:, : OBS_DIM - 2])  # z is seen

    blind, _ = fit_prior(data, replace(cfg, hide=("arm_dq", "task_state")), seed=0)
    assert not blind.policy.sees_object and blind.policy.net[0].in_features == 36 - 7
    moved = o.copy()
    moved[36:] += 0.2  # the object's pose
    assert np.array_equal(blind.predict_chunk(moved), blind.predict_chunk(o))
    for bad, why in ((("arm_vel",), "unknown"), (("hand_q", "hand_q"), "repeats a group")):
        with pytest.raises(ConfigError, match=f"hide: .* {why}; valid, each once: .*'arm_dq'"):
            PriorConfig(hide=bad)


def test_relative_prior_generalises_a_reach_to_new_goals():
    """The synthetic reach's target is x + 0.15 (goal - x): linear in the object's offset from the flange, which
    the relative prior sees, so on goals it was not fit on it lands closer than the absolute prior."""
    train_set, test_set = synthetic_batch(episodes=4, steps=30, seed=3), synthetic_batch(episodes=8, steps=30, seed=4)
    errs = {}
    for relative in (False, True):
        prior, _ = fit_prior(train_set, replace(small_config().prior, relative=relative, steps=400), seed=0)
        pred = np.stack([prior.predict_chunk(o)[0, :3] for o in test_set.obs])
        errs[relative] = float(np.median(np.linalg.norm(pred - test_set.action[:, :3], axis=1)))
    assert errs[True] < 0.5 * errs[False], errs


def test_prior_file_from_before_relative_loads(data, tmp_path):
    from learning.checkpoint import load_torch, save_torch

    prior, _ = fit_prior(data, replace(small_config().prior, steps=5, relative=False), seed=0)
    assert torch.equal(prior.policy.target_norm.std, prior.policy.act_norm.std)  # absolute: the actions' scale
    prior.save(tmp_path / "new.pt")
    blob = load_torch(tmp_path / "new.pt")
    del blob["config"]["relative"]
    blob["state_dict"] = {k: v for k, v in blob["state_dict"].items() if not k.startswith(("target_", "object_"))}
    save_torch(blob, tmp_path / "old.pt")
    old = BehaviourPrior.load(tmp_path / "old.pt")
    assert not old.config.relative
    assert np.allclose(old.predict_chunk(data.obs[0]), prior.predict_chunk(data.obs[0]))


def test_missing_prior_actions_filled_by_the_prior(data):
    prior, _ = fit_prior(data, replace(small_config().prior, steps=5), seed=0)
    nan_batch = replace(data, prior_action=np.full_like(data.prior_action, np.nan))
    a_bc, nxt = prior_actions(nan_batch, prior)
    prior.reset()
    first = [prior.act(data.obs[i]) for i in range(2)]
    assert np.allclose(a_bc[0], first[0]) and np.allclose(a_bc[1], first[1])
    assert np.isfinite(nxt).all()


# --- end to end ---------------------------------------------------------------------------------------------------
def train(data, synergy, steps: int, seed: int = 0):
    cfg = small_config(seed=seed)
    prior, _ = fit_prior(data, cfg.prior, seed=seed)
    agent = WhirlAgent(cfg, OBS_DIM, synergy, prior)
    replay = Replay(cfg.replay, OBS_DIM)
    replay.add_transitions(data, demo=data.episode < 2, prior=prior)
    gen = torch.Generator().manual_seed(seed)
    return agent, [agent.update(replay.sample(64, generator=gen)) for _ in range(steps)]


def test_end_to_end_lowers_losses_and_is_deterministic(data, synergy, tmp_path):
    agent, hist = train(data, synergy, 200)
    first, last = hist[:10], hist[-10:]
    mean = lambda h, k: float(np.mean([m[k] for m in h]))  # noqa: E731
    assert mean(last, "wm") < 0.75 * mean(first, "wm")
    # (the dynamics MSE chases the critic encoder's moving latent, so it is not asserted to fall)
    assert mean(last, "wm_intv") < mean(first, "wm_intv")
    assert mean(last, "wm_reward") < mean(first, "wm_reward")
    assert all(np.isfinite(v) for m in hist for v in m.values())
    _, hist2 = train(data, synergy, 200)
    assert hist == hist2  # bit-identical for a seed
    agent.reset()
    a, a_bc = agent.act(data.obs[0])
    assert a.shape == (22,) and np.all(np.abs(a[:6] - a_bc[:6]) <= 1.5e-3 + 1e-9)
    agent.save(tmp_path / "agent.pt")
    other = WhirlAgent(agent.config, OBS_DIM, synergy, agent.prior)
    other.load(tmp_path / "agent.pt")
    x = data.obs[:1]
    assert np.allclose(
        other.residual_action(x[0], a_bc, deterministic=True), agent.residual_action(x[0], a_bc, deterministic=True)
    )


def test_bf16_training_is_deterministic(data, synergy):
    def run():
        agent, replay = make_agent(data, synergy, bf16=True)
        gen = torch.Generator().manual_seed(3)
        return [agent.update(replay.sample(64, generator=gen)) for _ in range(15)]

    h1, h2 = run(), run()
    assert h1 == h2  # bit-identical for a seed
    assert all(np.isfinite(v) for m in h1 for v in m.values())


def test_bf16_update_runs_and_stays_close(data, synergy):
    a32, r = make_agent(data, synergy)
    a16, _ = make_agent(data, synergy, bf16=True)
    b = r.sample(generator=torch.Generator().manual_seed(0))
    a32.generator.manual_seed(1)
    a16.generator.manual_seed(1)
    t32, _ = a32.loss_terms(b)
    t16, _ = a16.loss_terms(b)
    for k in ("critic", "world_model", "actor"):
        assert float(t16[k].detach()) == pytest.approx(float(t32[k].detach()), rel=0.05, abs=0.02), k


def test_bench_smoke():
    from learning.bench import run_bench

    r = run_bench(steps=2, warmup=1, threads=(1,), precisions=(False,))
    run = r["best"]
    assert run["whirl"]["updates_per_s"] > 0 and run["residual_rl"]["p99_ms"] > 0
    assert sum(run["whirl"]["share"].values()) == pytest.approx(1.0, abs=1e-6)
    # each part counted once (the critics' and world model's `latent` / `from_latent` too): the shares add up to 1
    parts = run["whirl"]["parts"]
    assert all(parts[k] > 0 for k in ("encoder", "actor", "world_model", "critic", "target_critic", "losses"))
    assert sum(parts.values()) == pytest.approx(1.0, abs=1e-6)


def test_bf16_update_reaches_the_fp32_parameters(data, synergy):
    agent, replay = make_agent(data, synergy, bf16=True)
    before = [p.detach().clone() for p in agent.world_model.parameters()]
    critic_before = [p.detach().clone() for p in agent.critic.parameters()]
    agent.update(replay.sample(generator=torch.Generator().manual_seed(0)))
    assert all(not torch.equal(a, p) for a, p in zip(before, agent.world_model.parameters(), strict=True))
    assert all(not torch.equal(a, p) for a, p in zip(critic_before, agent.critic.parameters(), strict=True))
    assert all(p.dtype == torch.float32 for p in agent.world_model.parameters())


@pytest.mark.parametrize("bf16", [False, True])
def test_threaded_world_model_step_is_bit_identical_to_serial(data, synergy, bf16):
    """The world model's step on its worker thread changes nothing: the same parameters after several updates."""

    def run(parallel: bool) -> tuple[list[dict[str, float]], WhirlAgent]:
        agent, replay = make_agent(data, synergy, bf16=bf16, parallel_world_model=parallel)
        gen = torch.Generator().manual_seed(2)
        return [agent.update(replay.sample(64, generator=gen)) for _ in range(6)], agent

    (h_ser, a_ser), (h_par, a_par) = run(False), run(True)
    assert h_ser == h_par
    for name in ("encoder", "critic", "actor", "world_model", "target_critic"):
        for p, q in zip(getattr(a_ser, name).parameters(), getattr(a_par, name).parameters(), strict=True):
            assert torch.equal(p, q), name
    assert h_par[-1]["skipped_wm_updates"] == 0.0
    assert a_ser._pool is None and (a_par._pool is not None) == _spare_core()  # (the worker did run, given 2 CPUs)


def test_update_steps_from_pre_update_weights(data, synergy):
    """Both steps of an update read the weights from before it: the actor-critic losses of `update` equal the
    serial `loss_terms` of the same batch, and the world model's too."""
    agent, replay = make_agent(data, synergy)
    b = replay.sample(64, generator=torch.Generator().manual_seed(0))
    agent.generator.manual_seed(9)
    _, metrics = agent.loss_terms(b)
    agent.generator.manual_seed(9)
    m = agent.update(b)
    for k in ("critic", "actor", "wm"):
        assert m[k] == pytest.approx(float(metrics[k]), rel=1e-6), k


def test_world_model_terms_need_the_shared_latent_part(data, synergy):
    """The actor's path through the world model takes the first layer's latent part that L_WM computes (it is
    not computed twice); a world-model method's actor-critic terms without it are an error, not a silent extra."""
    agent, replay = make_agent(data, synergy)
    b = replay.sample(32, generator=torch.Generator().manual_seed(0))
    x = agent._inputs(b)
    with pytest.raises(ValueError, match="latent part"):
        agent._actor_critic_terms(x, b)
    pz = agent._wm_latent(x)
    assert pz is not None and pz.shape == (agent.world_model.M + 3, 32, agent.world_model.hidden)
    terms, _ = agent._actor_critic_terms(x, b, lambda: pz)
    assert torch.isfinite(terms["actor_wm"])
    rrl, replay = make_agent(data, synergy, method="residual_rl")
    xr = rrl._inputs(b)
    assert rrl._wm_latent(xr) is None and torch.isfinite(rrl._actor_critic_terms(xr, b)[0]["critic"])


def test_non_finite_world_model_step_is_dropped_alone(data, synergy):
    agent, replay = make_agent(data, synergy)
    gen = torch.Generator().manual_seed(0)
    b = replay.sample(64, generator=gen)
    b.next_obs[0, 0] = float("inf")  # the dynamics target (and the TD target) go non-finite
    wm_before = [p.detach().clone() for p in agent.world_model.parameters()]
    m = agent.update(b)
    assert m["skipped_wm_updates"] == 1.0 and agent.skipped_wm_updates == 1
    assert all(torch.equal(a, p) for a, p in zip(wm_before, agent.world_model.parameters(), strict=True))


def test_loads_a_checkpoint_of_one_optimiser(data, synergy, tmp_path):
    """Checkpoints written before the world model had its own optimiser (its parameters the 4th group) load."""
    agent, replay = make_agent(data, synergy)
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        agent.update(replay.sample(64, generator=gen))
    old_groups = [g["params"] for g in agent.optimizer.param_groups] + [agent._wm_params]
    single = torch.optim.Adam([{"params": ps} for ps in old_groups])  # the old layout: one optimiser, 4 groups
    for opt in (agent.optimizer, agent.wm_optimizer):
        for p, st in opt.state.items():
            single.state[p] = st
    state = agent.state_dict()
    state.pop("wm_optimizer")
    state["optimizer"] = single.state_dict()
    other = WhirlAgent(agent.config, OBS_DIM, synergy)
    other.load_state_dict(state)
    for p, q in zip(agent._wm_params, other._wm_params, strict=True):
        assert torch.equal(agent.wm_optimizer.state[p]["exp_avg"], other.wm_optimizer.state[q]["exp_avg"])
    for p, q in zip(agent._ac_params, other._ac_params, strict=True):
        assert torch.equal(agent.optimizer.state[p]["exp_avg_sq"], other.optimizer.state[q]["exp_avg_sq"])


@pytest.mark.parametrize("bf16", [False, True])
def test_an_error_on_either_thread_of_an_update_is_raised_and_the_next_update_works(data, synergy, bf16):
    from dataclasses import replace as dc_replace

    agent, replay = make_agent(data, synergy, bf16=bf16)
    gen = torch.Generator().manual_seed(0)
    good = replay.sample(64, generator=gen)
    # the world model's loss fails (on the worker when threaded): labels of the wrong length
    with pytest.raises(RuntimeError):
        agent.update(dc_replace(good, next_label=good.next_label[:10]))
    # the shared inputs fail (on the main thread, before the worker has them): observations of the wrong width
    with pytest.raises(RuntimeError):
        agent.update(dc_replace(good, obs=good.obs[:, :5]))

    # the worker fails before its handover to the actor-critic step (the latent part of the world model's layer)
    def broken(*args, **kw):
        raise ValueError("broken first layer")

    agent.world_model.latent = broken
    with pytest.raises(ValueError, match="broken first layer"):
        agent.update(good)
    del agent.world_model.latent
    m = agent.update(replay.sample(64, generator=gen))  # nothing hangs, and training goes on
    assert np.isfinite(m["critic"]) and np.isfinite(m["wm"])
    assert all(p.dtype == torch.float32 for p in agent.world_model.parameters())


# --- residual usage -------------------------------------------------------------------------------------------
def test_residual_usage_recovers_the_actors_residual_from_executed_actions(data, synergy):
    from learning.residual_usage import ResidualUsage
    from teleop.mux import Mode, Transition

    cfg = small_config()
    agent = WhirlAgent(cfg, OBS_DIM, synergy)
    r = cfg.residual
    usage = ResidualUsage(synergy.components, r.arm_scale, r.synergy_scale, r.hand_scale)
    obs = torch.as_tensor(data.obs[:40], dtype=torch.float32)
    a_bc = torch.as_tensor(data.action[:40], dtype=torch.float32)
    with torch.no_grad():
        s = agent.actor(agent.encode(obs), a_bc, generator=torch.Generator().manual_seed(1))
    for i in range(40):
        a, p = s.action[i].double().numpy(), a_bc[i].double().numpy()
        usage.transition(Transition(0.05 * i, data.obs[i], a, p, a, 0, Mode.AUTONOMOUS, False))
    # the operator's steps and steps without a prior are not the residual's
    usage.transition(Transition(9.0, data.obs[0], a + 1.0, p, a + 1.0, 1, Mode.HUMAN, False))
    usage.transition(Transition(9.1, data.obs[0], a + 1.0, None, a + 1.0, 0, Mode.AUTONOMOUS, False))
    bad = a.copy()
    bad[3] = np.nan  # a non-finite request is dropped, not averaged in
    usage.transition(Transition(9.2, data.obs[0], bad, p, bad, 0, Mode.AUTONOMOUS, False))
    out = usage.summary()
    assert out["steps"] == 40
    want_arm = (s.delta_arm.abs() / r.arm_scale).double().numpy()
    want_syn = (s.z_hand.abs() / r.synergy_scale).double().numpy()
    assert out["arm_mean"] == pytest.approx(float(want_arm.mean()), rel=1e-3)
    assert out["synergy_mean"] == pytest.approx(float(want_syn.mean()), rel=1e-2, abs=1e-4)
    np.testing.assert_allclose(out["synergy_mean_per_dim"], want_syn.mean(0), rtol=1e-2, atol=1e-4)
    assert 0.0 < out["arm_mean"] <= 1.0 and out["arm_p95"] <= 1.0 + 1e-6
    assert ResidualUsage(synergy.components, 1.0, 1.0, 1.0).summary() == {"steps": 0}
    with pytest.raises(Exception, match="synergy basis must be"):
        ResidualUsage(np.zeros((3, 15)), 1.0, 1.0, 1.0)


def test_the_agent_refuses_sizes_that_cannot_work_at_construction(synergy) -> None:
    cfg = small_config()
    W = synergy.components
    with pytest.raises(ConfigError, match=r"synergy basis must be finite \(K, 16\) rows, K 1-16, got \(3, 15\)"):
        WhirlAgent(cfg, OBS_DIM, W[:, :15])
    with pytest.raises(ConfigError, match="synergy basis must be finite"):
        WhirlAgent(cfg, OBS_DIM, np.where(np.arange(16) == 0, np.nan, W))
    with pytest.raises(ConfigError, match="obs_dim must be an int >= 1, got 0"):
        WhirlAgent(cfg, 0, synergy)
    with pytest.raises(ConfigError, match="obs_dim must be an int >= 1"):
        WhirlAgent(cfg, 12.0, synergy)  # type: ignore[arg-type]
    prior = BehaviourPrior(ChunkPolicy(OBS_DIM, cfg.prior), cfg.prior)
    with pytest.raises(ConfigError, match=f"the prior sees {OBS_DIM} observation entries, the agent was given"):
        WhirlAgent(cfg, OBS_DIM + 1, synergy, prior)


def test_the_metrics_refuse_what_no_count_can_be():
    with pytest.raises(InvalidInputError, match="success_a must be a count"):
        fisher_one_sided(-1, 30, 5, 30)
    with pytest.raises(InvalidInputError, match="need 0 <= successes <= n"):
        fisher_one_sided(31, 30, 5, 30)  # (scipy took the negative cell and gave a p)
    with pytest.raises(InvalidInputError, match="successes must be a count"):
        wilson_interval(2.5, 30)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="confidence must be in"):
        wilson_interval(3, 30, confidence=95)
    with pytest.raises(InvalidInputError, match="0 <= u_i <= T_i"):
        rolling_intervention_fraction([5, 1], [3, 10])  # more operator steps than steps
    with pytest.raises(InvalidInputError, match="0 <= u_i <= T_i"):
        intervention_fraction([np.nan], [10])
    with pytest.raises(InvalidInputError, match="window must be an int"):
        rolling_intervention_fraction([1], [2], window=2.5)  # type: ignore[arg-type]
    assert wilson_interval(np.int64(3), 30.0) == wilson_interval(3, 30)  # type: ignore[arg-type]
