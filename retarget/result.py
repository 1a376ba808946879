"""The retargeter's per-frame result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

OK = ""
NON_FINITE = "non_finite_input"
NON_FINITE_OUTPUT = "non_finite_output"  # the solver's result (never passed on; the warm start restarts)
STALE = "stale_input"
OUT_OF_ORDER = "out_of_order_input"
INTERNAL = "internal_error"


@dataclass(frozen=True, slots=True)
class RetargetResult:
    q: NDArray[np.float64]  # (16,) [rad] LEAP motor order, simulator convention; the last good one if not ok
    ok: bool
    reason: str = OK  # empty when ok; else one of the constants above (INTERNAL carries a detail)
    thumb_iters: int = 0
    thumb_err_m: float = float("nan")  # |thumb tip - target| [m]
    opposition_residual: float = float("nan")  # |n_L - R n_G|, 0 aligned .. 2 opposite
