"""Damped Gauss-Newton fingertip IK of the LEAP thumb with the opposition-direction term
(paper `eq:thumb_residuals`, `eq:thumb_ik`, `eq:thumb_gn`).

Minimises ||r_x||^2 + lambda_o ||r_o||^2 + lambda_smooth ||r_s||^2 over the 4 thumb joints with
  r_x = x_th(q) - target,  r_o = n(q) - m,  r_s = q - q_prev,
n(q) = (x_idx - x_th(q)) / |.| the thumb->index unit vector (x_idx held fixed during the solve),
m the glove's opposition direction rotated into the LEAP palm frame. Each iteration solves
  (J'J + lambda_o/|v|^2 J'PJ + (lambda_smooth + mu^2) I) dq = J'e - lambda_o/|v| J'Pm + lambda_smooth (q_prev - q)
with P = I - n n' and takes q += s * dq, clipped to the joint limits, s = `step` at first. A step that
raises the objective is undone and s halved (it doubles back to `step` after each step that lowers it):
without that, an out-of-reach target (an open hand's thumb is about 9 mm beyond the LEAP thumb's reach)
left the warm-started solve cycling by tenths of a radian on a constant target (Method notes, README).

Units: the position residual is measured in `length_unit_m` (default 1 cm). The paper gives the
weights but not the unit; in metres lambda_smooth = 0.05 outweighs J'J (~3e-3 for a 5 cm lever)
twentyfold and the thumb trails the glove by tens of frames, so whirl reads them with positions in
centimetres (set `length_unit_m=1.0` for the metre reading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from retarget import kernels
from retarget.errors import ConfigError, InvalidInputError
from retarget.leap_model import FingerChain


@dataclass(frozen=True)
class ThumbIKConfig:
    lambda_o: float = 0.2
    lambda_smooth: float = 0.05
    mu: float = 0.02
    max_iters: int = 40
    step: float = 0.3
    tol_m: float = 1e-3  # early stop on the fingertip error |e|
    step_tol_rad: float = 1e-5  # also stop once an applied step is this small (the optimum is not within tol_m)
    length_unit_m: float = 0.01
    # The memoryless solve (the rebase anchor): from `cold_start`, and where that leaves the tip more than
    # `cold_reach_m` off (an out-of-reach target, e.g. an open hand's thumb), from a grid of `cold_grid`^4
    # postures over the joint ranges, keeping the lowest objective plus `cold_rest_weight` |q - cold_start|^2
    # [1/rad^2] (the tie-break among equally good solves).
    cold_start: tuple[float, float, float, float] = (0.5, 0.2, 0.6, 0.3)
    cold_reach_m: float = 2e-3
    cold_grid: int = 3
    cold_rest_weight: float = 0.01

    def __post_init__(self) -> None:
        for name in ("lambda_o", "lambda_smooth", "mu", "tol_m", "step_tol_rad", "cold_reach_m", "cold_rest_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"ThumbIKConfig.{name} must be finite and >= 0, got {v}")
        if not (0 < self.step <= 1):
            raise ConfigError(f"ThumbIKConfig.step must be in (0, 1], got {self.step}")
        if self.max_iters < 1:
            raise ConfigError(f"ThumbIKConfig.max_iters must be >= 1, got {self.max_iters}")
        if self.cold_grid < 1:
            raise ConfigError(f"ThumbIKConfig.cold_grid must be >= 1, got {self.cold_grid}")
        if len(self.cold_start) != 4 or not all(math.isfinite(v) for v in self.cold_start):
            raise ConfigError(f"ThumbIKConfig.cold_start must be 4 finite joint angles [rad], got {self.cold_start}")
        if not self.length_unit_m > 0:
            raise ConfigError(f"ThumbIKConfig.length_unit_m must be > 0, got {self.length_unit_m}")


@dataclass(frozen=True)
class ThumbSolution:
    q: NDArray[np.float64]  # (4,) [rad]
    iters: int
    err_m: float  # |target - x_th(q)| at the returned q
    opposition: float  # |n(q) - m| at the returned q (0 = aligned, 2 = opposite)


class ThumbIK:
    """Reusable solver around the compiled kernel; all buffers are allocated here, once."""

    def __init__(self, chain: FingerChain, config: ThumbIKConfig | None = None) -> None:
        self.chain = chain
        self.config = c = config or ThumbIKConfig()
        k = chain.constants
        self._consts = (k.R_fixed, k.t_fixed, k.axes, k.tip_local, chain.q_min, chain.q_max)
        base = [
            c.lambda_o,
            c.lambda_smooth,
            c.lambda_smooth + c.mu**2,
            c.step,
            c.tol_m,
            c.step_tol_rad,
            float(c.max_iters),
            1.0 / c.length_unit_m,
        ]
        self._params_smooth = np.array(base)
        # The memoryless solve (rebase anchor): no smoothing term, only the LM damping.
        base[kernels.P_LAMBDA_S], base[kernels.P_DAMP] = 0.0, c.mu**2
        self._params_cold = np.array(base)
        self._scratch = (kernels.workspace(), np.zeros(3), np.zeros((3, 4)), np.zeros((4, 4)), np.zeros(4), np.zeros(4))
        self.cold_start = np.clip(np.asarray(c.cold_start, dtype=np.float64), chain.q_min, chain.q_max)
        # The fallback's starts: the cold start, then 10/50/90% (cold_grid 3) of each joint's range, all combinations.
        levels = np.linspace(0.1, 0.9, c.cold_grid) if c.cold_grid > 1 else np.array([0.5])
        per_joint = [chain.q_min[i] + levels * (chain.q_max[i] - chain.q_min[i]) for i in range(4)]
        grid = np.array(np.meshgrid(*per_joint, indexing="ij")).reshape(4, -1).T
        self._cold_grid = np.vstack([self.cold_start, grid])  # (the cold start too: never worse than it alone)
        self._q_try, self._stats_try = np.zeros(4), np.zeros(3)
        self.q = np.zeros(4)  # last solution (overwritten by each solve)
        self.stats = np.zeros(3)  # iterations, |e| [m], |n - m| of the last solve
        if not chain._identity:
            raise ConfigError("ThumbIK needs a chain whose joints are in motor order (the thumb)")

    def solve_into(
        self,
        target_m: NDArray[np.float64],  # (3,) [m] thumb tip target, LEAP palm frame
        m_dir: NDArray[np.float64],  # (3,) unit opposition direction, LEAP palm frame
        x_idx_m: NDArray[np.float64],  # (3,) [m] LEAP index tip of this frame's affine command
        q_start: NDArray[np.float64],  # (4,) warm start, and the smoothing anchor when smooth=True
        smooth: bool = True,
    ) -> NDArray[np.float64]:
        """Solve into `self.q` / `self.stats` (no allocation); returns `self.q`. Arrays of other shapes are refused:
        the compiled kernel reads them without bounds checks."""
        if not (target_m.shape == m_dir.shape == x_idx_m.shape == (3,) and q_start.shape == (4,)):
            raise InvalidInputError(
                f"thumb IK takes (3,) target, direction and index tip and a (4,) start, got {target_m.shape}, "
                f"{m_dir.shape}, {x_idx_m.shape}, {q_start.shape}"
            )
        kernels.thumb_gn(
            *self._consts,
            self._params_smooth if smooth else self._params_cold,
            target_m,
            m_dir,
            x_idx_m,
            q_start,
            *self._scratch,
            self.q,
            self.stats,
        )
        return self.q

    def solve_cold_into(
        self,
        target_m: NDArray[np.float64],  # (3,) [m] thumb tip target, LEAP palm frame
        m_dir: NDArray[np.float64],  # (3,) unit opposition direction, LEAP palm frame
        x_idx_m: NDArray[np.float64],  # (3,) [m] LEAP index tip of this frame's affine command
    ) -> NDArray[np.float64]:
        """The memoryless solve (no smoothing; a deterministic function of its inputs) into `self.q` /
        `self.stats`. From `cold_start` alone an out-of-reach target leaves the solve wherever its iterations
        ran out, which a 0.5 deg tremor moves by radians; then the grid's starts pick the best basin."""
        self.solve_into(target_m, m_dir, x_idx_m, self.cold_start, smooth=False)
        if self.stats[1] <= self.config.cold_reach_m:
            return self.q
        first_iters = self.stats[0]
        kernels.thumb_gn_multistart(
            *self._consts, self._params_cold, target_m, m_dir, x_idx_m, self._cold_grid, self.cold_start,
            self.config.cold_rest_weight, *self._scratch, self._q_try, self._stats_try, self.q, self.stats,
        )  # fmt: skip
        self.stats[0] += first_iters
        return self.q

    def warm_up(self) -> None:
        """Run both kernels once (numba loads or compiles them on first use, which a real-time loop must not
        meet at its first takeover): a cold solve of a target 1 m away takes the fallback."""
        far = np.array([1.0, 0.0, 0.0])
        self.solve_cold_into(far, np.array([0.0, 0.0, 1.0]), np.zeros(3))
        self.q[:] = 0.0
        self.stats[:] = 0.0

    def solve(
        self,
        target_m: NDArray[np.float64],
        m_dir: NDArray[np.float64],
        x_idx_m: NDArray[np.float64],
        q_start: NDArray[np.float64],
        smooth: bool = True,
    ) -> ThumbSolution:
        self.solve_into(target_m, m_dir, x_idx_m, q_start, smooth)
        return ThumbSolution(self.q.copy(), int(self.stats[0]), float(self.stats[1]), float(self.stats[2]))
