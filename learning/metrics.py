"""Evaluation metrics of Section `sec:exp-metrics` and the statistics of Appendix `app:table1-stats`.

- per-episode intervention fraction u_i / T_i (u_i operator-controlled steps, T_i episode length);
- step-weighted rolling-5 fraction rho_k = sum_{i=k-4..k} u_i / sum_{i=k-4..k} T_i; for k < 4 the window holds
  the episodes 0..k available so far;
- Wilson score 95% interval of a success rate; one-sided Fisher exact p (method A succeeds more often than B);
- for two policies run on the same rollouts (the same placements): the one-sided exact McNemar p, from the
  discordant pairs only (A succeeded where B failed, and the reverse).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from retarget.errors import InvalidInputError
from teleop.record.reader import TransitionBatch


def _counts(**named: object) -> None:
    """Each value is a whole count >= 0 (an int, or a float or numpy number with an integral value)."""
    for name, v in named.items():
        ok = not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)
        if not (ok and math.isfinite(float(v)) and float(v) >= 0 and float(v).is_integer()):  # type: ignore[arg-type]
            raise InvalidInputError(f"{name} must be a count (a whole number >= 0), got {v!r}")


def _step_counts(u: NDArray[np.float64], T: NDArray[np.float64]) -> None:
    """Per-episode operator steps u_i and steps T_i: finite, whole, 0 <= u_i <= T_i."""
    both = np.concatenate([u.ravel(), T.ravel()])
    if not (np.isfinite(both).all() and (both >= 0).all() and (both == np.round(both)).all() and (u <= T).all()):
        raise InvalidInputError("u and T must be whole step counts with 0 <= u_i <= T_i per episode")


def episode_counts(batch: TransitionBatch) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(u (E,), T (E,)) per episode id of a batch: labelled (operator) transitions and transitions.

    A batch holds the transitions (k, k+1) of an episode, so T counts its steps with a successor; use the
    reader's `Episode.steps` / `Episode.human_steps` for the logged totals."""
    n_ep = len(batch.episodes)
    T = np.bincount(batch.episode, minlength=n_ep).astype(np.int64)
    u = np.bincount(batch.episode, weights=(batch.label > 0.5).astype(float), minlength=n_ep).astype(np.int64)
    return u, T


def intervention_fraction(u: ArrayLike, T: ArrayLike) -> NDArray[np.float64]:
    """u_i / T_i per episode (NaN for an empty episode)."""
    u_a, T_a = np.asarray(u, dtype=np.float64), np.asarray(T, dtype=np.float64)
    if u_a.shape != T_a.shape:
        raise InvalidInputError(f"u and T must have one shape, got {u_a.shape} and {T_a.shape}")
    _step_counts(u_a, T_a)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(T_a > 0, u_a / np.where(T_a > 0, T_a, 1.0), np.nan)


def rolling_intervention_fraction(u: ArrayLike, T: ArrayLike, window: int = 5) -> NDArray[np.float64]:
    """rho_k = sum_{i=k-w+1..k} u_i / sum_{i=k-w+1..k} T_i (step-weighted), k = 0..E-1."""
    u_a, T_a = np.asarray(u, dtype=np.float64), np.asarray(T, dtype=np.float64)
    if u_a.shape != T_a.shape or u_a.ndim != 1:
        raise InvalidInputError(f"u and T must be equal-length 1-D arrays, got {u_a.shape} and {T_a.shape}")
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
        raise InvalidInputError(f"window must be an int >= 1, got {window!r}")
    _step_counts(u_a, T_a)
    cu, cT = np.concatenate([[0.0], np.cumsum(u_a)]), np.concatenate([[0.0], np.cumsum(T_a)])
    k = np.arange(len(u_a))
    lo = np.maximum(k - window + 1, 0)
    su, sT = cu[k + 1] - cu[lo], cT[k + 1] - cT[lo]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sT > 0, su / np.where(sT > 0, sT, 1.0), np.nan)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    _counts(successes=successes, n=n)
    if n <= 0 or not 0 <= successes <= n:
        raise InvalidInputError(f"need 0 <= successes <= n and n > 0, got {successes}/{n}")
    if not 0 < confidence < 1:
        raise InvalidInputError(f"confidence must be in (0, 1), got {confidence!r}")
    zc = float(stats.norm.ppf(0.5 + confidence / 2.0))
    p = successes / n
    denom = 1.0 + zc * zc / n
    centre = (p + zc * zc / (2 * n)) / denom
    half = zc * math.sqrt(p * (1 - p) / n + zc * zc / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_one_sided(success_a: int, n_a: int, success_b: int, n_b: int) -> float:
    """One-sided Fisher exact p that A's success rate exceeds B's (H1: odds ratio > 1), uncorrected."""
    _counts(success_a=success_a, n_a=n_a, success_b=success_b, n_b=n_b)
    if not (success_a <= n_a and success_b <= n_b and n_a > 0 and n_b > 0):
        raise InvalidInputError(f"need 0 <= successes <= n and n > 0, got {success_a}/{n_a} and {success_b}/{n_b}")
    table = [[success_a, n_a - success_a], [success_b, n_b - success_b]]
    return float(stats.fisher_exact(table, alternative="greater").pvalue)


def mcnemar_one_sided(only_a: int, only_b: int) -> float:
    """One-sided exact McNemar p that A succeeds more often than B on paired rollouts: only_a rollouts where A
    succeeded and B failed, only_b the reverse. Under H0 each discordant pair goes either way with probability
    1/2, so p = P(X >= only_a), X ~ Binomial(only_a + only_b, 1/2); 1 with no discordant pair."""
    _counts(only_a=only_a, only_b=only_b)
    n = only_a + only_b
    if n == 0:
        return 1.0
    return float(stats.binom.sf(only_a - 1, n, 0.5))
