"""whirl.retarget: Manus glove -> LEAP Hand retargeting (hybrid, direct and full-IK methods)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from retarget.errors import ConfigError

if TYPE_CHECKING:
    from retarget.base import Retargeter

METHODS = ("hybrid", "direct", "fullik")


def make_retargeter(method: str, calibration: Any = None, hand: Any = None) -> Retargeter:
    """Build a retargeter by name: hybrid, direct or fullik."""
    if method == "hybrid":
        from retarget.hybrid import HybridRetargeter

        return HybridRetargeter(calibration, hand)
    if method == "direct":
        from retarget.direct import DirectRetargeter

        return DirectRetargeter(calibration, hand)
    if method == "fullik":
        from retarget.fullik import FullIKRetargeter

        return FullIKRetargeter(calibration, hand)
    raise ConfigError(f"unknown retargeting method {method!r}; valid: {list(METHODS)}")
