"""calib.metrics: e_f, e_b, HFoV error against hand-computed numbers."""

from __future__ import annotations

import math

import pytest

from calib.camera import Intrinsics
from calib.metrics import IntrinsicsError, intrinsics_errors, summarize


def test_errors_hand_computed():
    gt = Intrinsics(500.0, 400.0, 320.0, 240.0, 640, 480)
    est = Intrinsics(550.0, 390.0, 336.0, 228.0, 640, 480)
    err = intrinsics_errors(est, gt)
    # e_f = max(50/500, 10/400) = 0.1 ; e_b = max(2*16/640, 2*12/480) = max(0.05, 0.05) = 0.05
    assert err.e_f == pytest.approx(0.1, abs=1e-12)
    assert err.e_b == pytest.approx(0.05, abs=1e-12)
    # HFoV over [-0.5, W-0.5]: gt atan(320.5/500) + atan(319.5/500); est atan(336.5/550) + atan(303.5/550)
    hfov_gt = math.degrees(math.atan(320.5 / 500) + math.atan(319.5 / 500))
    hfov_est = math.degrees(math.atan(336.5 / 550) + math.atan(303.5 / 550))
    assert err.hfov_err_deg == pytest.approx(abs(hfov_est - hfov_gt), abs=1e-9)
    assert err.hfov_err_deg == pytest.approx(4.8887, abs=1e-3)  # 65.24° vs 60.35°
    assert err.to_json() == {"e_f": err.e_f, "e_b": err.e_b, "hfov_err_deg": err.hfov_err_deg}


def test_ground_truth_in_denominator_and_y_axis_dominates():
    gt = Intrinsics(1000.0, 1000.0, 100.0, 50.0, 200, 100)
    est = Intrinsics(1000.0, 800.0, 101.0, 60.0, 200, 100)
    err = intrinsics_errors(est, gt)
    assert err.e_f == pytest.approx(0.2)  # 200/1000, not 200/800
    assert err.e_b == pytest.approx(0.2)  # 2*10/100 > 2*1/200
    assert intrinsics_errors(gt, gt) == IntrinsicsError(0.0, 0.0, 0.0)


def test_frame_mismatch_is_an_error():
    gt = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    with pytest.raises(ValueError, match="same|one image frame"):
        intrinsics_errors(gt.scaled(0.5), gt)


def test_summarize():
    errors = [IntrinsicsError(0.1, 0.02, 1.0), IntrinsicsError(0.3, 0.04, 3.0), IntrinsicsError(0.2, 0.09, 8.0)]
    s = summarize(errors)
    assert s["n"] == 3
    assert s["e_f"] == pytest.approx({"mean": 0.2, "median": 0.2, "max": 0.3})
    assert s["e_b"] == pytest.approx({"mean": 0.05, "median": 0.04, "max": 0.09})
    assert s["hfov_err_deg"] == pytest.approx({"mean": 4.0, "median": 3.0, "max": 8.0})
    assert summarize([]) == {"n": 0}
