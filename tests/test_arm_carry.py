"""The increment arm residual (`learning/arm_carry.py`): the carried offset, the bases replay rebuilds for
demonstrations, and the live agent's bases, against hand-computed values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learning.agent import WhirlAgent
from learning.arm_carry import ArmCarry, arm_carry, carry_bases
from learning.config import ActorCriticConfig, LearnerConfig, PriorConfig, ResidualConfig, WorldModelConfig
from learning.config import method_config as mc
from learning.online import AgentPolicy
from learning.prior import fit_prior
from learning.replay import prior_actions
from learning.synergy import fit_synergies
from learning.synthetic import OBS_DIM, synthetic_batch
from retarget.errors import ConfigError
from teleop.mux import Transition
from tools.experiment import LadderConfig


def test_carry_follows_the_executed_action_within_its_bounds() -> None:
    c = ArmCarry(0.05, 0.1)
    a_bc = np.zeros(22)
    b = c.base(a_bc)
    assert np.array_equal(b, a_bc) and b is not a_bc  # o_{-1} = 0
    a = np.zeros(22)
    a[0], a[3], a[10] = 0.001, -0.002, 0.3  # the residual: 1 mm in x, -2 mrad; the hand's does not carry
    c.observe(a, b)
    b = c.base(np.full(22, 0.5))
    assert np.allclose(b[:6], 0.5 + np.array([0.001, 0, 0, -0.002, 0, 0])) and np.allclose(b[6:], 0.5)
    # the executed action overrides the policy's own guess: a takeover moved the arm 4 cm in y
    c.observe(b + 0.0, b)
    exe = b.copy()
    exe[1] += 0.04
    c.observe(exe, b)
    assert np.allclose(c.offset, [0.001, 0.04, 0, -0.002, 0, 0])
    exe = c.base(np.zeros(22))
    exe[1] += 0.04  # another 4 cm: the carried offset stops at 5 cm; rotations at 0.1 rad
    exe[5] += 0.3
    c.observe(exe, c.base(np.zeros(22)))
    assert np.allclose(c.offset, [0.001, 0.05, 0, -0.002, 0, 0.1])
    bad = np.full(22, np.nan)
    c.observe(bad, np.zeros(22))  # a non-finite action is not carried
    assert np.allclose(c.offset, [0.001, 0.05, 0, -0.002, 0, 0.1])
    c.reset()
    assert not c.offset.any()


def test_a_kept_share_below_one_settles_at_delta_over_one_minus_keep() -> None:
    c = ArmCarry(0.05, 0.1, keep=0.9)
    for _ in range(200):  # a steady 1 mm increment in x: o -> 1 mm / (1 - 0.9) = 10 mm
        b = c.base(np.zeros(22))
        a = b.copy()
        a[0] += 0.001
        c.observe(a, b)
    assert c.offset[0] == pytest.approx(0.01, rel=1e-6)
    assert c.base(np.zeros(22))[0] == pytest.approx(0.009, rel=1e-6)  # the base holds lambda o
    with pytest.raises(ConfigError, match=r"carry_keep must be in \[0, 1\]"):
        ResidualConfig(carry_keep=1.5)


def test_demonstration_bases_carry_the_demonstrators_correction() -> None:
    """A demonstrator 1 cm beside the prior throughout: the bases hold that 1 cm from the second step on, so
    the demonstrated residual is 1 cm at the first step and 0 after; a 10 cm correction carries 5 cm."""
    rng = np.random.default_rng(0)
    a_bc = rng.normal(size=(6, 22))
    for shift, carried in ((0.01, 0.01), (0.10, 0.05)):
        a = a_bc.copy()
        a[:, 0] += shift
        b, last = carry_bases(a, a_bc, ArmCarry(0.05, 0.1))
        assert np.allclose(b[0], a_bc[0])
        assert np.allclose(b[1:, 0], a_bc[1:, 0] + carried) and np.allclose(b[:, 1:], a_bc[:, 1:])
        assert last[0] == pytest.approx(carried)


class _ReplayPrior:
    """A prior that replays fixed actions, one per `act` (reset rewinds)."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions, self.i = actions, 0

    def reset(self) -> None:
        self.i = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.i += 1
        return self.actions[self.i - 1]


def test_prior_actions_with_a_carry_fill_demonstration_bases() -> None:
    batch = synthetic_batch(episodes=1, steps=5, seed=0)
    n = len(batch)
    rng = np.random.default_rng(1)
    pri = batch.action + rng.normal(scale=0.004, size=batch.action.shape)  # the prior: ~4 mm beside the demos
    batch = dataclasses.replace(batch, prior_action=np.full((n, 22), np.nan))
    plain, _ = prior_actions(batch, _ReplayPrior(np.vstack([pri, pri[-1:]])))
    assert np.allclose(plain, pri)
    b, b_next = prior_actions(batch, _ReplayPrior(np.vstack([pri, pri[-1:] + 1.0])), ArmCarry(0.05, 0.1))
    want, last = carry_bases(batch.action, pri, ArmCarry(0.05, 0.1))
    assert np.allclose(b, want)
    assert np.allclose(b_next[:-1], want[1:])  # a_bc_{t+1} is the next row's base
    assert np.allclose(b_next[-1][:6], pri[-1, :6] + 1.0 + last) and np.allclose(b_next[-1][6:], pri[-1, 6:] + 1.0)


def _agent(arm_mode: str, method: str = "whirl") -> WhirlAgent:
    base = LearnerConfig(
        world_model=WorldModelConfig(latent_dim=16, hidden=32, ensemble=2),
        ac=ActorCriticConfig(encoder_hidden=32, critic_hidden=32, actor_hidden=16),
        prior=PriorConfig(chunk=2, hidden=32, depth=2, steps=5, batch_size=16),
        residual=ResidualConfig(arm_mode=arm_mode),
        bf16=False,
    )
    cfg = mc(method, base)
    data = synthetic_batch(episodes=2, steps=10, seed=2)
    torch.manual_seed(0)
    prior, _ = fit_prior(data, cfg.prior, seed=0)
    return WhirlAgent(cfg, OBS_DIM, fit_synergies(data, 3), prior)


def test_agent_acts_on_the_carried_base_and_follows_the_executed_action() -> None:
    agent = _agent("increment")
    twin = _agent("offset")  # the same prior weights: its bases are the prior's own actions
    obs = synthetic_batch(episodes=1, steps=4, seed=5).obs
    agent.reset()
    twin.reset()
    a0, b0 = agent.act(obs[0], deterministic=True)
    _, p0 = twin.act(obs[0], deterministic=True)
    assert np.allclose(b0, p0)  # nothing carried at the start of an episode
    assert np.all(np.abs(a0[:6] - b0[:6]) <= 1.5e-3 + 1e-9)  # the arm residual: one increment
    a1, b1 = agent.act(obs[1], deterministic=True)
    _, p1 = twin.act(obs[1], deterministic=True)
    assert np.allclose(b1[:6] - p1[:6], a0[:6] - b0[:6]) and np.allclose(b1[6:], p1[6:])
    # A takeover: the loop reports the operator's command as executed; the next base starts from it.
    operator = a1.copy()
    operator[2] += 0.02
    AgentPolicy(agent).transition(_transition(operator, b1))
    _, b2 = agent.act(obs[2], deterministic=True)
    _, p2 = twin.act(obs[2], deterministic=True)
    assert np.allclose(b2[:6] - p2[:6], operator[:6] - p1[:6], atol=1e-9)
    agent.reset()
    _, b0_again = agent.act(obs[0], deterministic=True)
    assert np.allclose(b0_again, b0)
    assert _agent("increment", method="bc").carry is None  # bc is the prior alone
    assert arm_carry(ResidualConfig()) is None


def _transition(action: np.ndarray, prior: np.ndarray) -> Transition:
    fields = {f.name: None for f in dataclasses.fields(Transition)}
    return Transition(**(fields | {"action": action, "prior_action": prior}))  # type: ignore[arg-type]


def test_arm_mode_errors() -> None:
    with pytest.raises(ConfigError, match=r"arm_mode must be one of \('offset', 'increment'\)"):
        ResidualConfig(arm_mode="delta")
    with pytest.raises(ConfigError, match="carry_max_m must be in"):
        ResidualConfig(carry_max_m=0.0)
    with pytest.raises(ConfigError, match="arm_mode must be one of"):
        LadderConfig(arm_mode="delta")


def test_agent_policy_keeps_only_the_asked_parts_of_the_residual() -> None:
    from learning.online import RESIDUAL_PARTS
    from teleop.action import ARM, HAND

    agent = _agent("offset")
    with torch.no_grad():  # a residual far from zero on every dimension, so dropping a part shows
        agent.actor.net[-1].bias[:9].fill_(0.8)
    obs = synthetic_batch(episodes=1, steps=2, seed=5).obs[0]
    outs = {}
    for parts in ((), ("arm",), ("hand",), RESIDUAL_PARTS):
        agent.reset()
        outs[parts] = AgentPolicy(agent, deterministic=True, parts=parts)(obs)
    full, base = outs[RESIDUAL_PARTS].action, outs[RESIDUAL_PARTS].prior_action
    assert np.abs(full - base)[ARM].min() > 1e-4 and np.abs(full - base)[HAND].max() > 1e-3
    for parts, out in outs.items():
        assert np.array_equal(out.prior_action, base)
        assert np.allclose(out.action[ARM], (full if "arm" in parts else base)[ARM], atol=1e-12)
        assert np.allclose(out.action[HAND], (full if "hand" in parts else base)[HAND], atol=1e-12)
    with pytest.raises(ConfigError, match=r"residual parts must be distinct names from \('arm', 'hand'\)"):
        AgentPolicy(agent, parts=("wrist",))
    with pytest.raises(ConfigError, match="distinct"):
        AgentPolicy(agent, parts=("arm", "arm"))
