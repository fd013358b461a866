"""Value-curve metrics: Spearman with time, drop fraction, total variation over range, success AUC."""

from __future__ import annotations

import math

import pytest
import torch

from flip_rl.errors import InputError
from flip_rl.metrics.value import curve_metrics, drop_fraction, spearman_with_time, success_auc, tv_over_range


def test_monotone_curves():
    up = torch.tensor([0.0, 0.1, 0.5, 0.7, 2.0])
    assert spearman_with_time(up) == pytest.approx(1.0)
    assert spearman_with_time(up.flip(0)) == pytest.approx(-1.0)
    assert drop_fraction(up) == 0.0 and drop_fraction(up.flip(0)) == 1.0
    assert tv_over_range(up) == pytest.approx(1.0) and tv_over_range(up.flip(0)) == pytest.approx(1.0)


def test_jagged_curve():
    v = [0.0, 2.0, 1.0, 3.0, 2.0, 4.0]  # rising with a drop every other step
    assert drop_fraction(v) == pytest.approx(2 / 5)
    assert tv_over_range(v) == pytest.approx((2 + 1 + 2 + 1 + 2) / 4)
    assert 0.5 < spearman_with_time(v) < 1.0


def test_constant_curve_and_ties():
    assert spearman_with_time([1.0, 1.0, 1.0]) == 0.0
    assert math.isnan(tv_over_range([1.0, 1.0]))
    assert spearman_with_time([0.0, 0.0, 1.0, 1.0]) == pytest.approx(0.8944, abs=1e-3)  # ties averaged


def test_curve_metrics_average_over_episodes():
    m = curve_metrics([torch.arange(5.0), torch.tensor([0.0, 2.0, 1.0, 3.0]), torch.ones(3)])
    assert m["n_curves"] == 3
    assert m["drop_fraction"] == pytest.approx((0 + 1 / 3 + 0) / 3)
    assert m["tv_over_range"] == pytest.approx((1.0 + 5 / 3) / 2)  # the constant curve is left out
    with pytest.raises(InputError, match="no value curves"):
        curve_metrics([])
    with pytest.raises(InputError, match="at least 2"):
        drop_fraction([1.0])


def test_success_auc():
    assert success_auc([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert success_auc([1.0], [2.0, 3.0]) == 0.0
    assert success_auc([1.0, 2.0], [1.0, 0.0]) == pytest.approx(0.875)  # a tie counts one half
    with pytest.raises(InputError, match="failed"):
        success_auc([1.0], [])


def test_rollout_auc_on_toy_scores_and_its_refusal():
    from flip_rl.metrics.value import rollout_auc

    high, low = [float(x) for x in range(10, 20)], [float(x) for x in range(10)]
    assert rollout_auc(high, low) == 1.0  # perfect separation
    assert rollout_auc(low, high) == 0.0  # reversed
    assert rollout_auc([1.0] * 10, [1.0] * 12) == 0.5  # all tied
    with pytest.raises(InputError, match="got 9 successful and 12 failed"):
        rollout_auc(high[:9], low + [0.5, 0.7])
    with pytest.raises(InputError, match="got 10 successful and 3 failed"):
        rollout_auc(high, low[:3])
