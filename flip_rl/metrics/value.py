"""Value-curve metrics: does a value rise with progress, how jagged is it, does it tell success from failure.

On a successful demo a good value increases with time. Per curve ``v`` (``T`` values, one per step):

- ``spearman``: Spearman rank correlation of v with time (1 = monotone increasing);
- ``drop_fraction``: fraction of the T-1 steps where v decreases (0 for a monotone curve);
- ``tv_over_range``: total variation ``sum |v[t+1] - v[t]|`` over the range ``max v - min v``
  (1 for a monotone curve, larger when jagged; NaN for a constant curve).

``success_auc`` is the ROC AUC of final-state values of successful (positive) vs failed episodes;
``rollout_auc`` the same of closed-loop rollouts, refused with fewer than 10 of either.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from scipy.stats import rankdata

from flip_rl.errors import InputError


def _as_curve(values: torch.Tensor | Sequence[float]) -> torch.Tensor:
    v = torch.as_tensor(values, dtype=torch.float64).flatten()
    if v.numel() < 2:
        raise InputError(f"value curve: expected at least 2 values, got {v.numel()}")
    return v


def spearman_with_time(values: torch.Tensor | Sequence[float]) -> float:
    """Spearman correlation of a curve ``T`` with its time index (ties averaged); 0.0 for a constant curve."""
    v = _as_curve(values)
    ranks = torch.as_tensor(rankdata(v.numpy()), dtype=torch.float64)
    time = torch.arange(v.numel(), dtype=torch.float64)
    ranks, time = ranks - ranks.mean(), time - time.mean()
    denom = ranks.norm() * time.norm()
    return float((ranks * time).sum() / denom) if denom > 0 else 0.0


def drop_fraction(values: torch.Tensor | Sequence[float]) -> float:
    """Fraction of steps ``t → t+1`` where the value decreases."""
    v = _as_curve(values)
    return float((v.diff() < 0).double().mean())


def tv_over_range(values: torch.Tensor | Sequence[float]) -> float:
    """Total variation over range (1 = monotone, larger = jagged); NaN when the curve is constant."""
    v = _as_curve(values)
    span = float(v.max() - v.min())
    return float(v.diff().abs().sum()) / span if span > 0 else math.nan


def curve_metrics(curves: Sequence[torch.Tensor]) -> dict[str, float]:
    """Mean of the per-curve metrics over held-out successful demos (NaN tv ignored), plus ``n_curves``."""
    if not curves:
        raise InputError("curve_metrics: no value curves (no held-out successful episode?)")
    rho = [spearman_with_time(c) for c in curves]
    drops = [drop_fraction(c) for c in curves]
    tv = [t for t in (tv_over_range(c) for c in curves) if not math.isnan(t)]
    return {
        "spearman": sum(rho) / len(rho),
        "drop_fraction": sum(drops) / len(drops),
        "tv_over_range": sum(tv) / len(tv) if tv else math.nan,
        "n_curves": float(len(curves)),
    }


def success_auc(success_scores: Sequence[float], failure_scores: Sequence[float]) -> float:
    """ROC AUC (Mann-Whitney, ties count ½) that a successful episode's score exceeds a failed one's."""
    pos = torch.as_tensor(success_scores, dtype=torch.float64).flatten()
    neg = torch.as_tensor(failure_scores, dtype=torch.float64).flatten()
    if pos.numel() == 0 or neg.numel() == 0:
        raise InputError(
            f"success_auc: needs successful and failed episodes, got {pos.numel()} and {neg.numel()}"
        )
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0).double() + 0.5 * (diff == 0).double()).mean())


MIN_ROLLOUTS_PER_CLASS = 10


def rollout_auc(
    success_scores: Sequence[float],
    failure_scores: Sequence[float],
    min_per_class: int = MIN_ROLLOUTS_PER_CLASS,
) -> float:
    """:func:`success_auc` of closed-loop rollouts' scores, refused (InputError naming both counts) with
    fewer than ``min_per_class`` successful or failed rollouts."""
    n_pos, n_neg = len(success_scores), len(failure_scores)
    if n_pos < min_per_class or n_neg < min_per_class:
        raise InputError(
            f"rollout ROC-AUC needs at least {min_per_class} successful and {min_per_class} failed rollouts, "
            f"got {n_pos} successful and {n_neg} failed"
        )
    return success_auc(success_scores, failure_scores)
