"""Per-task workspace, reset pose and horizon: the paper's `tab:workspace` (appendix `app:hardware`).

Bounds are boxes on the FR3 `link8` (flange) position in the arm base frame [m], taken by the paper
from raw teleop episodes (p01-p99 plus a 2 cm margin). Reset orientations are end-effector down:
RPY about (180, -2, 89) deg for the pick family, (-179, 3, 19) deg for the drawer family.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.action import rpy_deg_to_matrix


@dataclass(frozen=True)
class WorkspaceBox:
    lo: tuple[float, float, float]  # [m] base frame
    hi: tuple[float, float, float]  # [m]

    def __post_init__(self) -> None:
        if not all(a < b for a, b in zip(self.lo, self.hi, strict=True)):
            raise ConfigError(f"workspace box needs lo < hi on every axis, got lo={self.lo} hi={self.hi}")

    def contains(self, p: NDArray[np.float64], margin_m: float = 0.0) -> bool:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return bool(np.all(p >= lo - margin_m) and np.all(p <= hi + margin_m))

    def clamp(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """(clamped copy, whether anything was clamped)."""
        q = np.clip(p, self.lo, self.hi)
        return q, bool(np.any(q != p))

    def distance_outside(self, p: NDArray[np.float64]) -> float:
        """How far `p` is outside the box [m] (0 inside)."""
        q = np.clip(p, self.lo, self.hi)
        return float(np.linalg.norm(p - q))


@dataclass(frozen=True)
class TaskSpec:
    name: str
    workspace: WorkspaceBox
    reset_ee_m: tuple[float, float, float]
    reset_rpy_deg: tuple[float, float, float]
    horizon: int  # 20 Hz steps
    object_randomization_m: float  # half-width of the object (or handle) placement range

    @property
    def R_reset(self) -> NDArray[np.float64]:
        return rpy_deg_to_matrix(self.reset_rpy_deg)

    @property
    def T_reset(self) -> NDArray[np.float64]:
        T = np.eye(4)
        T[:3, :3] = self.R_reset
        T[:3, 3] = self.reset_ee_m
        return T


_PICK = (180.0, -2.0, 89.0)
_DRAWER = (-179.0, 3.0, 19.0)

_B = WorkspaceBox
TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        # name, workspace box [m], reset flange position [m], reset RPY [deg], horizon, object randomisation [m]
        TaskSpec("pick_cube", _B((0.32, -0.08, 0.19), (0.62, 0.16, 0.48)), (0.34, 0.09, 0.46), _PICK, 300, 0.15),
        TaskSpec("pick_lego", _B((0.31, -0.02, 0.19), (0.58, 0.12, 0.48)), (0.34, 0.09, 0.46), _PICK, 300, 0.15),
        TaskSpec("pick_place", _B((0.32, -0.03, 0.19), (0.60, 0.31, 0.48)), (0.34, 0.09, 0.46), _PICK, 600, 0.15),
        TaskSpec("pull_drawer", _B((0.39, -0.03, 0.38), (0.51, 0.18, 0.57)), (0.42, 0.16, 0.55), _DRAWER, 450, 0.05),
        TaskSpec("long_horizon", _B((0.35, -0.12, 0.21), (0.58, 0.26, 0.64)), (0.42, 0.16, 0.54), _DRAWER, 2100, 0.05),
    )
}  # fmt: skip


#: Tasks with a simulated counterpart (scene objects, success check, scripted expert): teleop/sim/registry.py.
SIMULATED_TASKS: tuple[str, ...] = ("pick_cube", "pick_lego", "pick_place", "pull_drawer", "long_horizon")


def task_spec(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task {name!r}; valid: {', '.join(TASKS)}") from None
