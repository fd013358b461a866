"""ADE / LTDR over moving (point, step) pairs and over all pairs; best-of-N."""

from __future__ import annotations

import math

import pytest
import torch

from flip_rl.metrics.flow import (
    ade,
    best_of_n,
    best_of_n_metrics,
    flow_metrics,
    ltdr,
    moving_mask,
    point_errors,
    step_lengths,
)


def _track() -> torch.Tensor:
    """1 element, L=3, K=2: point 0 moves 3 px per step along u, point 1 stays (0.5 px wobble at step 2)."""
    gt = torch.zeros(1, 3, 2, 2)
    gt[0, :, 0, 0] = torch.tensor([10.0, 13.0, 16.0])
    gt[0, :, 1] = torch.tensor([[20.0, 20.0], [20.0, 20.0], [20.5, 20.0]])
    return gt


def test_perfect_prediction() -> None:
    gt = _track()
    m = flow_metrics(gt.clone(), gt)
    assert m["ade_moving"] == 0 and m["ade_all"] == 0 and m["ltdr_moving"] == 1


def test_moving_pairs_are_per_step_scales_of_at_least_threshold() -> None:
    gt = _track()
    torch.testing.assert_close(step_lengths(gt), torch.tensor([[[3.0, 0.0], [3.0, 0.5]]]))
    assert moving_mask(gt).tolist() == [[[True, False], [True, False]]]
    assert moving_mask(gt, threshold_px=0.5).tolist() == [[[True, False], [True, True]]]


def test_ade_and_ltdr_by_hand() -> None:
    gt = _track()
    pred = gt.clone()
    pred[0, 1, 0, 1] += 1.5  # moving point, step 1: error 1.5
    pred[0, 2, 0, 0] += 6.0  # moving point, step 2: error 6
    pred[0, 2, 1, 0] += 10.0  # static point: error 10, excluded from the moving metrics
    m = flow_metrics(pred, gt)
    assert m["ade_moving"] == pytest.approx((1.5 + 6.0) / 2)
    assert m["ade_all"] == pytest.approx((1.5 + 6.0 + 10.0) / 4)
    # thresholds 1, 2, 4, 8 px: fractions 0, 1/2, 1/2, 1 of the two moving pairs
    assert m["ltdr_moving"] == pytest.approx((0 + 0.5 + 0.5 + 1.0) / 4)
    assert m["moving_fraction"] == pytest.approx(0.5)
    assert float(ltdr(pred, gt)) == pytest.approx((0.25 + 0.5 + 0.5 + 0.75) / 4)  # all pairs, step 0 excluded


def test_step_zero_is_never_scored() -> None:
    gt = _track()
    pred = gt.clone()
    pred[:, 0] += 100.0
    assert point_errors(pred, gt).shape == (1, 2, 2)
    assert float(ade(pred, gt)) == 0


def test_valid_mask_restricts_pairs() -> None:
    gt = _track()
    pred = gt.clone()
    pred[0, 2, 0, 0] += 4.0
    valid = torch.ones(1, 3, 2, dtype=torch.bool)
    assert flow_metrics(pred, gt)["ade_moving"] == pytest.approx(2.0)
    valid[0, 2, 0] = False
    assert flow_metrics(pred, gt, valid=valid)["ade_moving"] == 0


def test_no_moving_pair_gives_nan() -> None:
    gt = torch.zeros(2, 4, 3, 2)
    m = flow_metrics(gt + 0.1, gt)
    assert math.isnan(m["ade_moving"]) and math.isnan(m["ltdr_moving"])
    assert m["ade_all"] == pytest.approx(0.1 * math.sqrt(2), rel=1e-5)


def test_best_of_n_picks_the_closest_sample() -> None:
    gt = _track().expand(2, 3, 2, 2).clone()  # B=2
    samples = gt.unsqueeze(1).repeat(1, 3, 1, 1, 1)  # B×N=3
    samples[0, 0] += 5.0
    samples[0, 2] += 1.0
    samples[0, 1] += 3.0  # element 0: sample 2 is best
    samples[1, :2] += 2.0  # element 1: sample 2 is exact
    best = best_of_n(samples, gt)
    torch.testing.assert_close(best[0], samples[0, 2])
    torch.testing.assert_close(best[1], gt[1])
    m = best_of_n_metrics(samples, gt)
    assert set(m) == {"ade_moving_best", "ltdr_moving_best", "ade_all_best"}


def test_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="L×K×2"):
        flow_metrics(torch.zeros(1, 3, 2, 2), torch.zeros(1, 4, 2, 2))


def test_static_baseline_scores_the_no_motion_prediction():
    from flip_rl.metrics.flow import static_flow, static_metrics

    gt = torch.zeros(1, 3, 2, 2)
    gt[0, 1:, 0, 0] = torch.tensor([2.0, 4.0])  # point 0 moves 2 px per step along u, point 1 stays
    assert torch.equal(static_flow(gt), gt[:, :1].expand_as(gt))
    m = static_metrics(gt)
    assert m["ade_moving_static"] == pytest.approx(3.0)  # errors 2 and 4 px at the two moving steps
    assert m["ade_all_static"] == pytest.approx(1.5) and "moving_fraction_static" not in m


def test_best_of_n_is_at_most_the_mean_sample_and_equal_for_identical_samples():
    from flip_rl.metrics.flow import mean_sample_metrics

    g = torch.Generator().manual_seed(0)
    gt = torch.randn(5, 4, 3, 2, generator=g).cumsum(1) * 3
    samples = gt[:, None] + torch.randn(5, 6, 4, 3, 2, generator=g) * 2
    best = best_of_n_metrics(samples, gt)["ade_all_best"]
    mean = mean_sample_metrics(samples, gt)
    assert best < mean["ade_all_mean_sample"] and set(mean) == {
        "ade_moving_mean_sample",
        "ade_all_mean_sample",
    }
    same = samples[:, :1].expand_as(samples)
    assert best_of_n_metrics(same, gt)["ade_all_best"] == pytest.approx(
        mean_sample_metrics(same, gt)["ade_all_mean_sample"]
    )
