"""Flow-prediction metrics: ADE and LTDR, over moving points (as in FLIP) and over all points.

Layout: any leading dimensions, then ``L×K×2`` — L steps of K tracked points, pixel coordinates
(u right, v down), step 0 being the query points themselves (identical in prediction and truth).

Definitions (all distances in pixels):

- A **(point, step) pair** is a point k at a future step i in 1..L-1. Step 0 is never scored.
- The pair is **moving** when the ground-truth step length ``|gt[i, k] - gt[i-1, k]|`` is
  ``>= threshold_px`` (1 px by default): the point's true per-step *scale* at that step, as in the
  paper. A point may move at some steps and not at others; only its moving steps count.
- The **error** of a pair is ``|pred[i, k] - gt[i, k]|`` (L2, position error, not step error).
- **ADE** = mean error over the selected pairs; **LTDR** = the mean over thresholds 1, 2, 4, 8 px
  of the fraction of selected pairs whose error is ``<`` the threshold.
- ``*_moving`` metrics select the moving pairs; ``ade_all`` selects every pair. An optional
  ``valid`` mask (e.g. visibility, ``...×L×K`` bool; step i uses ``valid[..., i, :]``) further restricts
  both. With no selected pair a metric is NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

LTDR_THRESHOLDS_PX: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)


def _check(pred: torch.Tensor, gt: torch.Tensor) -> None:
    if pred.shape != gt.shape or pred.dim() < 3 or pred.shape[-1] != 2:
        raise ValueError(
            f"flow metrics: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must both be ...×L×K×2"
        )


def step_lengths(points: torch.Tensor) -> torch.Tensor:
    """Per-step displacement length ``|p[i] - p[i-1]|``: ...×L×K×2 → ...×(L-1)×K (pixels)."""
    return (points[..., 1:, :, :] - points[..., :-1, :, :]).norm(dim=-1)


def moving_mask(gt: torch.Tensor, threshold_px: float = 1.0) -> torch.Tensor:
    """True for the moving (point, step) pairs: ...×L×K×2 → ...×(L-1)×K bool (step i ↦ index i-1)."""
    return step_lengths(gt) >= threshold_px


def point_errors(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Position error of every (point, step) pair, steps 1..L-1: ...×L×K×2 → ...×(L-1)×K (pixels)."""
    _check(pred, gt)
    return (pred[..., 1:, :, :] - gt[..., 1:, :, :]).norm(dim=-1)


def _select(errors: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    return errors.flatten() if mask is None else errors[mask]


def ade(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Average displacement error (pixels) over the pairs selected by ``mask`` (...×(L-1)×K), or all."""
    e = _select(point_errors(pred, gt), mask)
    return e.mean() if e.numel() else torch.tensor(float("nan"))


def ltdr(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    thresholds: Sequence[float] = LTDR_THRESHOLDS_PX,
) -> torch.Tensor:
    """Mean over ``thresholds`` (px) of the fraction of selected pairs with error < threshold, in [0, 1]."""
    e = _select(point_errors(pred, gt), mask)
    if not e.numel():
        return torch.tensor(float("nan"))
    return torch.stack([(e < t).float().mean() for t in thresholds]).mean()


def flow_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    threshold_px: float = 1.0,
    valid: torch.Tensor | None = None,
) -> dict[str, float]:
    """``ade_moving``, ``ltdr_moving``, ``ade_all`` (pixels / fraction) and ``moving_fraction`` of pairs."""
    _check(pred, gt)
    select_all = None if valid is None else valid[..., 1:, :].bool()
    moving = moving_mask(gt, threshold_px)
    if select_all is not None:
        moving = moving & select_all
    return {
        "ade_moving": float(ade(pred, gt, moving)),
        "ltdr_moving": float(ltdr(pred, gt, moving)),
        "ade_all": float(ade(pred, gt, select_all)),
        "moving_fraction": float(moving.float().mean()),
    }


def best_of_n(samples: torch.Tensor, gt: torch.Tensor, sample_dim: int = 1) -> torch.Tensor:
    """The sample of lowest all-pairs ADE, per element: samples B×N×...×L×K×2, gt B×...×L×K×2 → like gt.

    The choice uses the ground truth (an oracle), so best-of-N metrics measure whether the truth is
    among the proposals, not what a planner would pick.
    """
    if sample_dim != 1:
        samples = samples.movedim(sample_dim, 1)
    if samples.shape[:1] + samples.shape[2:] != gt.shape:
        raise ValueError(f"best_of_n: samples {tuple(samples.shape)} do not match gt {tuple(gt.shape)}")
    err = point_errors(samples, gt.unsqueeze(1).expand_as(samples))  # B×N×...×(L-1)×K
    per_sample = err.flatten(2).mean(-1)  # B×N
    idx = per_sample.argmin(dim=1)
    return samples[torch.arange(samples.shape[0], device=samples.device), idx]


def best_of_n_metrics(
    samples: torch.Tensor, gt: torch.Tensor, threshold_px: float = 1.0, valid: torch.Tensor | None = None
) -> dict[str, float]:
    """:func:`flow_metrics` of the oracle best of N samples (B×N×...×L×K×2), keys suffixed ``_best``."""
    metrics = flow_metrics(best_of_n(samples, gt), gt, threshold_px, valid)
    return {f"{k}_best": v for k, v in metrics.items() if k != "moving_fraction"}


def static_flow(gt: torch.Tensor) -> torch.Tensor:
    """The no-motion prediction: every point stays at its query point (step 0) — ...×L×K×2 → like ``gt``."""
    return gt[..., :1, :, :].expand_as(gt)


def static_metrics(
    gt: torch.Tensor, threshold_px: float = 1.0, valid: torch.Tensor | None = None
) -> dict[str, float]:
    """:func:`flow_metrics` of :func:`static_flow` (the baseline of predicting no motion), keys suffixed ``_static``."""
    metrics = flow_metrics(static_flow(gt), gt, threshold_px, valid)
    return {f"{k}_static": v for k, v in metrics.items() if k != "moving_fraction"}


def mean_sample_metrics(
    samples: torch.Tensor, gt: torch.Tensor, threshold_px: float = 1.0, valid: torch.Tensor | None = None
) -> dict[str, float]:
    """``ade_moving`` / ``ade_all`` of each of the N samples (B×N×...×L×K×2), averaged over the N; keys
    suffixed ``_mean_sample``. The expected error of one sample drawn at random: with identical samples it
    equals the best-of-N figure, with samples that differ it is higher."""
    n = samples.shape[1]
    per = [flow_metrics(samples[:, i], gt, threshold_px, valid) for i in range(n)]
    return {f"{k}_mean_sample": sum(m[k] for m in per) / n for k in ("ade_moving", "ade_all")}
