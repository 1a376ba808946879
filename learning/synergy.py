"""Postural synergy basis W (K x 16) of the LEAP hand, by PCA of demonstrated hand postures (Section 3.2).

The hand residual of the actor is `W^T z_hand` (16,) [rad] for synergy coefficients `z_hand` (K,) [rad]; the
rows of W are orthonormal principal directions of `a[6:22]` over the demonstrations (largest variance first),
each signed so that its largest-magnitude entry is positive (a deterministic sign).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from learning.checkpoint import write_atomic
from retarget.errors import CheckpointError, InvalidInputError
from teleop.action import HAND
from teleop.record.reader import TransitionBatch

HAND_DOF = 16


def components_shape_ok(shape: tuple[int, ...]) -> bool:
    """`shape` is a synergy basis W's: (K, 16), K from 1 to 16."""
    return len(shape) == 2 and shape[1] == HAND_DOF and 1 <= shape[0] <= HAND_DOF


@dataclass(frozen=True)
class SynergyBasis:
    components: NDArray[np.float64]  # W (K, 16), orthonormal rows
    mean: NDArray[np.float64]  # (16,) mean posture [rad]
    explained_variance: NDArray[np.float64]  # (K,) [rad^2] variance along each row of W
    explained_ratio: NDArray[np.float64]  # (K,) share of the total posture variance

    @property
    def k(self) -> int:
        return int(self.components.shape[0])

    def to_joints(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """`W^T z`: synergy coefficients (..., K) -> joint offsets (..., 16) [rad]."""
        return np.asarray(z) @ self.components

    def project(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Coefficients (..., K) of postures (..., 16) about the mean."""
        return (np.asarray(q) - self.mean) @ self.components.T

    def save(self, path: str | Path) -> None:
        """An ``.npz`` of the basis, written atomically (to exactly `path`: numpy adds no suffix to a file)."""

        def write(f: IO[bytes]) -> None:
            np.savez(
                f,
                components=self.components,
                mean=self.mean,
                explained_variance=self.explained_variance,
                explained_ratio=self.explained_ratio,
            )

        write_atomic(path, write)

    @classmethod
    def load(cls, path: str | Path) -> SynergyBasis:
        """A saved basis; a missing, truncated or foreign file -> `CheckpointError`."""
        if not Path(path).is_file():
            raise CheckpointError("no synergy basis file here", str(path))
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:  # (fh: closed on a failed load too)
                W = np.asarray(f["components"])
                arrays = [np.asarray(f[k]) for k in ("mean", "explained_variance", "explained_ratio")]
        except (OSError, EOFError, ValueError, KeyError, TypeError, AttributeError, zipfile.BadZipFile) as e:
            raise CheckpointError(
                f"not a synergy basis .npz (truncated or foreign): {type(e).__name__}: {e}", str(path)
            ) from e
        if not components_shape_ok(W.shape):
            raise CheckpointError(f"synergy components must be (K, {HAND_DOF}), K 1-16, got {W.shape}", str(path))
        k = W.shape[0]
        mean, var, ratio = arrays
        if mean.shape != (HAND_DOF,) or var.shape != (k,) or ratio.shape != (k,):
            raise CheckpointError(
                f"mean (16,), explained_variance and explained_ratio ({k},) expected, got {mean.shape}, "
                f"{var.shape}, {ratio.shape}",
                str(path),
            )
        if any(a.dtype.kind not in "iuf" for a in (W, mean, var, ratio)) or not all(
            np.isfinite(a).all() for a in (W, mean, var, ratio)
        ):
            raise CheckpointError("the basis holds non-numbers or a NaN/inf", str(path))
        if np.abs(W @ W.T - np.eye(k)).max() > 1e-6:
            raise CheckpointError("the synergy components are not orthonormal rows (W W^T != I)", str(path))
        return cls(W.astype(np.float64), *(a.astype(np.float64) for a in arrays))


def fit_synergies_from_postures(q: NDArray[np.float64], k: int = 3) -> SynergyBasis:
    """PCA of hand postures q (N, 16) [rad] (non-finite rows dropped) -> the first k principal directions."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != HAND_DOF:
        raise InvalidInputError(f"hand postures must be (N, {HAND_DOF}), got {q.shape}")
    q = q[np.isfinite(q).all(axis=1)]
    if not 1 <= k <= HAND_DOF:
        raise InvalidInputError(f"synergy count k must be in 1..{HAND_DOF}, got {k}")
    if len(q) < 2:
        raise InvalidInputError(f"need at least 2 finite hand postures to fit synergies, got {len(q)}")
    mean = q.mean(axis=0)
    _, s, vt = np.linalg.svd(q - mean, full_matrices=False)
    var = s**2 / (len(q) - 1)  # (min(N, 16),)
    W = vt[:k].copy()
    if W.shape[0] < k:  # fewer postures than k: complete with orthonormal directions of zero variance
        extra = np.linalg.qr(np.concatenate([W.T, np.eye(HAND_DOF)], axis=1))[0][:, W.shape[0] : k].T
        W = np.concatenate([W, extra])
        var = np.concatenate([var, np.zeros(k - len(var))])
    idx = np.argmax(np.abs(W), axis=1)
    W *= np.sign(W[np.arange(k), idx])[:, None]
    total = float(var.sum())
    ev = var[:k].copy()
    return SynergyBasis(W, mean, ev, ev / total if total > 0 else np.zeros(k))


def fit_synergies(batch: TransitionBatch, k: int = 3) -> SynergyBasis:
    """Synergies of the hand postures `a[6:22]` of a batch of demonstration transitions (`whirl synergies fit`)."""
    return fit_synergies_from_postures(np.asarray(batch.action)[:, HAND], k)
