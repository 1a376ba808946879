"""Baseline: direct joint-space map of all 16 joints (per-joint affine, zero latency)."""

from __future__ import annotations

import numpy as np

from retarget.base import Retargeter
from retarget.glove import GloveSample
from retarget.result import RetargetResult


class DirectRetargeter(Retargeter):
    name = "direct"

    def _compute(self, sample: GloveSample) -> RetargetResult:
        return RetargetResult(self.affine(sample.ergonomics, np.empty(16)), True)
