"""The arm residual read as a per-step increment: the offset from the prior that the arm carries over.

With `ResidualConfig.arm_mode = "increment"` the arm part of the residual adds to a *base* that already holds
the offset the arm had from the prior at the last step, rather than to the prior's target alone:

    b_t   = a_bc_t + [lambda o_{t-1}, 0]                   (the base the residual acts on, (22,))
    a_t   = b_t + Delta_theta(o_t)                         (arm: b + delta_arm, hand: b + W^T z_hand)
    o_t   = clip(lambda o_{t-1} + (a_t - b_t)[0:6], -o_max, o_max) = clip((a_t - a_bc_t)[0:6])

with o_{-1} = 0 at the start of an episode, lambda = `carry_keep` and a_t the *executed* action: after a
takeover, the operator's command, so the policy resumes from where the operator left the arm instead of
jumping back to the prior's target. Read as an offset of an absolute target (`arm_mode = "offset"`), the
arm residual's 1.5 mm full scale (`tab:wm-hp`) bounds how far the arm may leave the prior's path, an order
below the demonstrator's own correction of the prior in these tasks (about 13 mm at its median on
pick_cube); carried, it bounds how fast (1.5 mm per 50 ms step), as a residual on a delta command would.

lambda is how much of the offset survives a step. A delta command on a prior that steers back toward its
own path with gain k per step is lambda = 1 - k: a steady residual delta then holds the arm delta / k from
the prior's path. lambda = 1 (nothing pulls back) lets any steady bias of the residual's mean integrate
until the bound: on pick_cube the trained residuals' mean increments were 0.05-0.3 mm per step (3-19% of
full scale per axis), centimetres over a 300-step episode, and every evaluation rollout timed out
(`results/pick_cube_increment`).

The base b_t is what such a policy records as its prior action (`PolicyOutput.prior_action`), so replay,
critic features (a - b, b) and the residual's L2 penalty need nothing else; demonstration rows, recorded
without a policy, get theirs from the prior and the demonstrator's own executed actions (`carry_bases`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from learning.config import ResidualConfig
from teleop.action import ARM, ARM_POS, ARM_ROT


class ArmCarry:
    """The carried offset o (6,) of one running episode: `base` before acting, `observe` the executed action."""

    def __init__(self, max_m: float, max_rad: float, keep: float = 1.0) -> None:
        self.keep = keep  # lambda
        self.bound = np.empty(6)
        self.bound[ARM_POS], self.bound[ARM_ROT] = max_m, max_rad  # o_max [m, m, m, rad, rad, rad]
        self.offset = np.zeros(6)  # o_{t-1}
        self._used = np.zeros(6)  # the offset inside the last base handed out

    def reset(self) -> None:
        self.offset[:] = 0.0
        self._used[:] = 0.0

    def base(self, a_bc: NDArray[np.float64]) -> NDArray[np.float64]:
        """b_t = a_bc_t + [lambda o_{t-1}, 0] (a new array)."""
        b = np.array(a_bc, dtype=np.float64, copy=True)
        np.multiply(self.offset, self.keep, out=self._used)
        b[ARM] += self._used
        return b

    def observe(self, action: NDArray[np.float64], base: NDArray[np.float64]) -> None:
        """o_t from the executed action and the base it was built on (may be called again with the executed
        action after the policy's own guess: each call starts from the offset inside that base)."""
        step = np.asarray(action, dtype=np.float64)[ARM] - np.asarray(base, dtype=np.float64)[ARM]
        if np.all(np.isfinite(step)):
            np.clip(self._used + step, -self.bound, self.bound, out=self.offset)


def arm_carry(residual: ResidualConfig, learn_residual: bool = True) -> ArmCarry | None:
    """A fresh carry for the configuration's increment arm residual; None for the offset one (or no residual)."""
    if residual.arm_mode != "increment" or not learn_residual:
        return None
    return ArmCarry(residual.carry_max_m, residual.carry_max_rad, residual.carry_keep)


def carry_bases(
    action: NDArray[np.float64], a_bc: NDArray[np.float64], carry: ArmCarry
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bases (N, 22) of one episode's rows in step order from the prior's actions and the executed ones, and
    the offset o_{N-1} (6,) the step after the last carries (for its next base)."""
    carry.reset()
    b = np.empty_like(np.asarray(a_bc, dtype=np.float64))
    for i in range(len(b)):
        b[i] = carry.base(a_bc[i])
        carry.observe(action[i], b[i])
    return b, carry.offset.copy()


__all__ = ["ArmCarry", "arm_carry", "carry_bases"]
