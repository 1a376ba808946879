"""The LEAP Hand's reference postures for calibration (simulator convention, motor order).

The operator holds fully open, half-closed and fully closed; the LEAP Hand's counterparts are
these joint vectors. Finger flexion follows the human postures joint for joint; the thumb
values put the LEAP thumb where a human thumb sits in each posture.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

CALIBRATION_POSTURES: tuple[str, ...] = ("open", "half", "closed")


def _q(flex: tuple[float, float, float], thumb: tuple[float, float, float, float]) -> NDArray[np.float64]:
    q = np.zeros(16)
    for f in range(3):
        q[4 * f + 1 : 4 * f + 4] = flex  # side joints stay at 0
    q[12:16] = thumb
    q.flags.writeable = False
    return q


REFERENCE_Q: dict[str, NDArray[np.float64]] = {
    "open": _q((0.0, 0.0, 0.0), (0.2, 0.0, 0.9, 0.05)),
    "half": _q((0.70, 0.79, 0.44), (0.75, 0.15, 0.75, 0.2)),
    "closed": _q((1.40, 1.66, 0.96), (0.85, 0.7, 0.8, 0.75)),
}
