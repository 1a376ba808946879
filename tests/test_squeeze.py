"""The squeeze residual (`whirl experiment squeeze`): the prior's arm, a hand residual along the prior's own
closing direction within the actor's scales, only near the object."""

from __future__ import annotations

import numpy as np
import pytest

from retarget.errors import ConfigError
from teleop.action import ARM, HAND
from teleop.observation import FLANGE_POS, HAND_Q, ROBOT_OBS_DIM
from tools.squeeze import SqueezePolicy, squeeze


class _Prior:
    def __init__(self, hand: np.ndarray) -> None:
        self.hand, self.resets = hand, 0

    def reset(self) -> None:
        self.resets += 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.seen = obs.copy()
        return np.concatenate([[0.4, 0.0, 0.3, 0.0, 0.0, 0.0], self.hand])


def _obs(gap_m: float) -> np.ndarray:
    o = np.zeros(ROBOT_OBS_DIM + 7)
    o[FLANGE_POS] = (0.4, 0.0, 0.3)
    o[ROBOT_OBS_DIM : ROBOT_OBS_DIM + 3] = (0.4, 0.0, 0.3 - gap_m)
    return o


def test_squeeze_closes_along_the_priors_direction_near_the_object_only() -> None:
    rng = np.random.default_rng(0)
    W = np.linalg.qr(rng.normal(size=(16, 3)))[0].T  # (3, 16), orthonormal rows like a PCA basis
    q_open = np.zeros(16)
    grasp = 1.2 * W[0] + 0.3 * W[1]  # a closing posture inside the basis' span
    policy = SqueezePolicy(_Prior(grasp), W, 1.0, 0.25, 0.15, q_open, near_m=0.2)
    far = policy(_obs(0.3))
    assert np.array_equal(far.action, far.prior_action)  # away from the object: the prior
    near = policy(_obs(0.19))
    d = near.action - near.prior_action
    assert np.all(d[ARM] == 0.0) and np.abs(d[HAND]).max() <= 0.15  # the arm untouched, the hand within scale
    z = W @ np.arctanh(d[HAND] / 0.15) * 0.15  # back to synergy coefficients
    assert np.abs(z).max() == pytest.approx(0.25)  # the largest at the synergy scale (level 1)
    assert z @ (W @ grasp) > 0.99 * np.linalg.norm(z) * np.linalg.norm(W @ grasp)  # along the prior's closing
    loosen = SqueezePolicy(_Prior(grasp), W, -0.5, 0.25, 0.15, q_open)(_obs(0.19))
    assert np.allclose(loosen.action - loosen.prior_action, -0.15 * np.tanh(0.5 * np.arctanh(d / 0.15)), atol=1e-9)
    assert policy.squeezed == 1 and policy.steps == 2
    policy.reset()
    assert policy.prior.resets == 1
    # hidden: the prior sees the observed hand less the last squeeze, and its own observation otherwise
    hidden = SqueezePolicy(_Prior(grasp), W, 1.0, 0.25, 0.15, q_open, hidden=True)
    o = _obs(0.19)
    o[HAND_Q] = 0.5
    first = hidden(o)
    assert np.array_equal(hidden.prior.seen, o)  # nothing squeezed yet
    hidden(o)
    assert np.allclose(hidden.prior.seen[HAND_Q], 0.5 - (first.action - first.prior_action)[HAND])
    assert np.array_equal(np.delete(hidden.prior.seen, np.r_[HAND_Q]), np.delete(o, np.r_[HAND_Q]))
    hidden.reset()
    hidden(o)
    assert np.array_equal(hidden.prior.seen, o)  # a new episode: nothing carried over
    with pytest.raises(ConfigError, match=r"fraction of the synergy scale in \[-1, 1\]"):
        SqueezePolicy(_Prior(grasp), W, 1.5, 0.25, 0.15, q_open)


def test_squeeze_refuses_what_it_cannot_run(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not a ladder's output folder"):
        squeeze(tmp_path)
    with pytest.raises(ConfigError, match="need levels and jobs >= 1"):
        squeeze(tmp_path, levels=())
    with pytest.raises(ConfigError, match=r"shares of the synergy scale in \[0, 1\] \(0: the prior\), got \(-1.0,\)"):
        squeeze(tmp_path, levels=(-1.0,))


def test_squeeze_table_reads_the_rows(tmp_path) -> None:
    import json

    from tools.squeeze import squeeze_table

    assert squeeze_table(tmp_path) == []
    rows = [{"seed": 1, "level": 1.0, "successes": 3, "episodes": 30}, {"seed": 0, "level": -1.0, "successes": 21,
            "episodes": 30}, {"seed": 0, "level": 1.0, "successes": 26, "episodes": 30},
            {"seed": 0, "level": 1.0, "hidden": True, "successes": 28, "episodes": 30}]  # fmt: skip
    (tmp_path / "squeeze.json").write_text(json.dumps({"rows": rows}))
    assert squeeze_table(tmp_path) == [
        {"seed": 0, "episodes": 30, "levels": {"-1.0": 21, "1.0": 26, "1.0 hidden": 28}},
        {"seed": 1, "episodes": 30, "levels": {"1.0": 3}},
    ]
