"""depth.metrics: exact values on hand-computed examples."""

import math

import numpy as np
import pytest

from depth.metrics import (
    METRIC_KEYS,
    DepthMetrics,
    aggregate,
    depth_metrics,
    evaluation_mask,
)


def test_hand_computed_metric_values():
    gt = np.array([[1.0, 2.0], [4.0, 8.0]])
    pred = np.array([[1.0, 4.0], [2.0, 8.0]])
    m = depth_metrics(pred, gt)
    # diff = 0, 2, -2, 0
    assert m.abs_rel == pytest.approx((0 + 1 + 0.5 + 0) / 4)
    assert m.sq_rel == pytest.approx((0 + 4 / 2 + 4 / 4 + 0) / 4)
    assert m.rmse == pytest.approx(math.sqrt(2.0))
    ln2 = math.log(2.0)
    assert m.rmse_log == pytest.approx(ln2 / math.sqrt(2.0))
    # ratios 1, 2, 2, 1: below 1.25 and 1.5625 and 1.953125 only the exact pixels
    assert (m.delta1, m.delta2, m.delta3) == (0.5, 0.5, 0.5)
    # e = 0, ln2, -ln2, 0: mean 0, mean square ln2²/2
    assert m.silog == pytest.approx(100 * ln2 / math.sqrt(2.0))
    assert m.pixels == 4


def test_scale_alignment_removes_a_global_factor():
    gt = np.array([[1.0, 2.0, 3.0, 5.0]])
    pred = 2.0 * gt
    metric = depth_metrics(pred, gt, alignment="metric")
    assert metric.abs_rel == pytest.approx(1.0)
    assert metric.rmse == pytest.approx(math.sqrt(np.mean(gt**2)))
    assert metric.delta3 == 0.0
    assert metric.silog == pytest.approx(0.0, abs=1e-9)  # scale invariant
    scaled = depth_metrics(pred, gt, alignment="scale")
    for key in METRIC_KEYS:
        expected = 1.0 if key.startswith("delta") else 0.0
        assert getattr(scaled, key) == pytest.approx(expected, abs=1e-12)


def test_median_scaling_uses_the_median_ratio():
    gt = np.array([1.0, 2.0, 4.0])
    pred = np.array([1.0, 1.0, 1.0])  # median(gt)/median(pred) = 2 -> p = 2, 2, 2
    m = depth_metrics(pred, gt, alignment="scale")
    assert m.abs_rel == pytest.approx((1 / 1 + 0 + 2 / 4) / 3)
    assert m.rmse == pytest.approx(math.sqrt((1 + 0 + 4) / 3))


def test_invalid_pixels_and_depth_range_are_excluded():
    gt = np.array([0.0, np.nan, 2.0, 50.0, 3.0])
    pred = np.array([1.0, 1.0, 2.0, 50.0, np.nan])
    mask = evaluation_mask(pred, gt, max_depth=10.0)
    assert mask.tolist() == [False, False, True, False, False]
    m = depth_metrics(pred, gt, max_depth=10.0)
    assert m.pixels == 1 and m.abs_rel == 0.0


def test_prediction_is_clipped_to_the_range():
    gt = np.array([5.0, 5.0])
    pred = np.array([20.0, 5.0])  # clipped to 10
    m = depth_metrics(pred, gt, max_depth=10.0)
    assert m.abs_rel == pytest.approx((5 / 5 + 0) / 2)


def test_errors_and_aggregate():
    with pytest.raises(ValueError, match="no pixel"):
        depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(np.ones((2, 2)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="alignment"):
        depth_metrics(np.ones(2), np.ones(2), alignment="affine")
    a = DepthMetrics(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 10)
    b = DepthMetrics(0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 30)
    agg = aggregate([a, b])
    assert agg.abs_rel == pytest.approx(0.2) and agg.silog == pytest.approx(0.9) and agg.pixels == 40
    assert list(agg.to_json()) == [*METRIC_KEYS, "pixels"]
