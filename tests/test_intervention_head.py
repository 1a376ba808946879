"""The intervention-head check's scores: ROC AUC and the takeover-ahead labels against hand-computed values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from retarget.errors import ConfigError
from tools.intervention_head import intervention_head, roc_auc, takeover_within


class FixedPrior:
    """A prior that always proposes the same action."""

    def __init__(self, a_bc: np.ndarray) -> None:
        self.a_bc = a_bc

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.a_bc

    def reset(self) -> None:
        pass


def _untrained_whirl(seed: int, episodes: int, steps: int):  # type: ignore[no-untyped-def]
    """(a freshly initialised whirl agent over a synthetic batch's synergies, the batch)."""
    import torch

    from learning.agent import WhirlAgent
    from learning.config import LearnerConfig, method_config
    from learning.synergy import fit_synergies
    from learning.synthetic import OBS_DIM, synthetic_batch

    torch.manual_seed(seed)
    data = synthetic_batch(episodes=episodes, steps=steps, seed=seed)
    cfg = method_config("whirl", LearnerConfig(bf16=False, seed=seed))
    return WhirlAgent(cfg, OBS_DIM, fit_synergies(data, cfg.residual.synergies)), data


def test_roc_auc_against_hand_counted_pairs() -> None:
    # positives 0.35, 0.8 against negatives 0.1, 0.4: of the 4 pairs, 3 ranked right
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True])) == pytest.approx(0.75)
    # a tie counts half: positive 0.5 against negatives 0.5 and 0.2 -> (0.5 + 1) / 2
    assert roc_auc(np.array([0.5, 0.5, 0.2]), np.array([True, False, False])) == pytest.approx(0.75)
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([True, False, False])) == 1.0
    assert roc_auc(np.array([1.0, 2.0, 3.0]), np.array([True, False, False])) == 0.0
    assert roc_auc(np.array([1.0, 2.0]), np.array([False, False])) is None  # one class: no ranking to score


def test_takeover_within_looks_ahead_inside_each_episode_only() -> None:
    label = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 1], dtype=float)
    episode = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 1])
    got = takeover_within(label, episode, horizon=2)
    # episode 0: rows 1 and 2 see the press at row 3 within 2 steps; row 3 sees row 4; row 5 is its episode's end
    # episode 1: rows 7 and 8 see row 9; row 6 is 3 steps before it
    assert got.tolist() == [False, True, True, True, False, False, False, True, True, False]
    assert takeover_within(label, episode, horizon=1).tolist() == [
        False, False, True, True, False, False, False, False, True, False
    ]  # fmt: skip


def test_bad_arguments_and_folders_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(
        ConfigError, match="episodes, horizon, jobs and steer_steps must be >= 1 and steer >= 0, got 0, 10, 2, 15 and 0"
    ):
        intervention_head(tmp_path, episodes=0)
    from tools.cli import main

    assert main(["experiment", "intervention-head", "--output", str(tmp_path), "--steer-steps", "5"]) == 2
    assert "--steer-steps sets the steered rollouts' Adam steps: give it with --steer N" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="not a ladder's output folder"):
        intervention_head(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / "residual_rl_seed0.pt").write_bytes(b"")
    with pytest.raises(ConfigError, match=r"no trained agent with a world model \(whirl, whirl_ai0; \*\.pt\)"):
        intervention_head(tmp_path)


def test_the_residual_reach_brackets_the_zero_residual() -> None:
    import torch

    from tools.intervention_head import residual_reach

    agent, data = _untrained_whirl(seed=0, episodes=3, steps=20)
    base = np.nan_to_num(data.prior_action[:40], nan=0.0)
    with torch.no_grad():
        z = agent.encode(torch.as_tensor(data.obs[:40], dtype=torch.float32))
    reach = residual_reach(agent, z, base, steps=30)
    assert 0.0 < reach["min"] < reach["zero"] < reach["max"] < 1.0  # the search moved it both ways
    # and it only moves the residual inside its range: the action never leaves base +- the residual's scales
    res = agent.config.residual
    delta, arm, z = agent.actor.residual(torch.tanh(torch.full((1, 6 + agent.actor.k), 50.0)))
    assert float(arm.abs().max()) <= res.arm_scale + 1e-9 and float(delta[:, 6:].abs().max()) <= res.hand_scale + 1e-6


def test_the_head_greedy_policy_lowers_p_intv_within_the_residual_range() -> None:
    import torch

    from tools.intervention_head import HeadGreedyPolicy

    agent, data = _untrained_whirl(seed=0, episodes=2, steps=10)
    a_bc = np.nan_to_num(data.prior_action[0], nan=0.0)
    agent.prior = FixedPrior(a_bc)  # type: ignore[assignment]
    policy = HeadGreedyPolicy(agent)
    policy.reset()
    obs = data.obs[3]
    out = policy(obs)
    assert np.array_equal(out.prior_action, a_bc)
    res = agent.config.residual
    assert np.abs(out.action[:6] - a_bc[:6]).max() <= res.arm_scale + 1e-7
    assert np.abs(out.action[6:] - a_bc[6:]).max() <= res.hand_scale + 1e-6

    def p_intv(a: np.ndarray) -> float:
        with torch.no_grad():
            z = agent.encode(torch.as_tensor(obs, dtype=torch.float32).view(1, -1))
            b = torch.as_tensor(a_bc, dtype=torch.float32).view(1, -1)
            f = agent.features(torch.as_tensor(a, dtype=torch.float32).view(1, -1), b)
            return float(torch.sigmoid(agent.world_model(z, f).intervention_logit))

    assert p_intv(out.action) < p_intv(a_bc)  # lower than the prior's own action


def test_the_greedy_policy_on_the_actors_own_world_model_loss() -> None:
    import torch

    from learning import losses as L
    from tools.intervention_head import HeadGreedyPolicy

    agent, data = _untrained_whirl(seed=1, episodes=2, steps=10)
    a_bc = np.nan_to_num(data.prior_action[0], nan=0.0)
    with pytest.raises(ConfigError, match=r"needs the agent's prior"):
        HeadGreedyPolicy(agent, objective="actor_wm")
    agent.prior = FixedPrior(a_bc)  # type: ignore[assignment]
    with pytest.raises(ConfigError, match=r"objective must be one of \('p_intv', 'actor_wm'\), got 'q'"):
        HeadGreedyPolicy(agent, objective="q")
    obs = data.obs[5]
    out = HeadGreedyPolicy(agent, objective="actor_wm")(obs)

    def loss(a: np.ndarray) -> float:  # the actor's world-model loss at this one state and action
        with torch.no_grad():
            z = agent.encode(torch.as_tensor(obs, dtype=torch.float32).view(1, -1))
            b = torch.as_tensor(a_bc, dtype=torch.float32).view(1, -1)
            t = agent.wm_terms(
                agent.world_model(z, agent.features(torch.as_tensor(a, dtype=torch.float32).view(1, -1), b))
            )
            c = agent.config.ac
            return float(L.actor_wm_loss(t.gate, L.wm_utility(t.r_hat, t.d_hat, t.p_intv, t.u, c.alpha_d,
                                                                agent.config.alpha_i, c.alpha_u)))  # fmt: skip

    assert loss(out.action) <= loss(a_bc)  # (its best iterate, the zero residual included: never worse)
