"""Vanishing-point calibration: exact formulas, synthetic line drawings with known cameras, failure
modes (too few directions -> low confidence, no answer), and Herz-Jesu (slow)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.bundle import so3_exp
from calib.camera import Intrinsics
from calib.vanishing import (
    calibrate_vanishing,
    calibration_from_triplet,
    detect_segments,
    find_vanishing_points,
    focal_from_pair,
)


def _vps(cam: Intrinsics, R: np.ndarray) -> list[np.ndarray]:
    return [cam.K @ R[:, k] for k in range(3)]


def render_manhattan(cam: Intrinsics, R: np.ndarray, seed: int = 0, n: int = 150, axes=(0, 1, 2)) -> np.ndarray:
    """Gray image of random 3D segments along the given world axes, seen by `cam` with rotation R
    (camera-from-world) from 8 units away; anti-aliased lines on a gray background."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.full((cam.height, cam.width), 0.5, np.float32)
    t = np.array([0.0, 0.0, 8.0])
    for k in range(n):
        axis = axes[k % len(axes)]
        p = rng.uniform(-4, 4, 3)
        d = np.zeros(3)
        d[axis] = rng.uniform(0.5, 2.0)
        Xc = np.stack([p, p + d]) @ R.T + t
        if np.any(Xc[:, 2] < 1):
            continue
        uv = cam.project(Xc)
        cv2.line(img, tuple(int(x) for x in uv[0] * 16), tuple(int(x) for x in uv[1] * 16),
                 float(rng.choice([0.1, 0.9])), 2, cv2.LINE_AA, shift=4)
    return img


def test_focal_from_orthogonal_pair_is_exact():
    cam = Intrinsics(812.0, 812.0, 300.0, 220.0, 640, 480)
    R = so3_exp(np.array([0.3, -0.4, 0.2]))
    v = _vps(cam, R)
    assert focal_from_pair(v[0], v[1], cam.cx, cam.cy) == pytest.approx(812.0, rel=1e-9)
    assert focal_from_pair(v[0], v[2], cam.cx, cam.cy) == pytest.approx(812.0, rel=1e-9)


def test_triplet_gives_focal_and_principal_point():
    cam = Intrinsics(650.0, 650.0, 350.0, 210.0, 640, 480)
    R = so3_exp(np.array([0.5, 0.6, -0.1]))
    f, cx, cy = calibration_from_triplet(*_vps(cam, R))
    assert (f, cx, cy) == pytest.approx((650.0, 350.0, 210.0), rel=1e-8)


def test_non_orthogonal_pair_has_no_focal():
    # two vanishing points on the same side of the principal point cannot be orthogonal
    assert focal_from_pair(np.array([900.0, 240.0, 1.0]), np.array([1200.0, 260.0, 1.0]), 320.0, 240.0) is None


def test_synthetic_drawing_within_one_percent():
    cam = Intrinsics(700.0, 700.0, 330.0, 250.0, 640, 480)
    R = so3_exp(np.array([0.35, 0.5, 0.1]))
    res = calibrate_vanishing(render_manhattan(cam, R))
    assert res.intrinsics is not None and res.n_orthogonal == 3
    assert abs(res.intrinsics.fx - 700.0) / 700.0 < 0.01
    assert res.principal_point_estimated
    assert abs(res.intrinsics.cx - 330.0) < 6 and abs(res.intrinsics.cy - 250.0) < 6
    assert res.confidence > 0.5
    # the vanishing points reported are those of the true directions
    for vp in res.vanishing_points:
        dists = [np.linalg.norm(vp[:2] / vp[2] - t[:2] / t[2]) / max(1.0, np.linalg.norm(t[:2] / t[2])) for t in _vps(cam, R)]
        assert min(dists) < 0.05


def test_two_directions_keep_the_centre_and_scale_back():
    cam = Intrinsics(900.0, 900.0, 399.5, 299.5, 800, 600)
    R = so3_exp(np.array([0.25, 0.6, 0.05]))
    img = render_manhattan(cam, R, axes=(0, 2), n=120)
    res = calibrate_vanishing(img, max_side=400)  # works at half size, answers at full size
    assert res.intrinsics is not None and (res.intrinsics.width, res.intrinsics.height) == (800, 600)
    assert not res.principal_point_estimated and res.n_orthogonal == 2
    assert abs(res.intrinsics.fx - 900.0) / 900.0 < 0.03
    assert res.intrinsics.cx == pytest.approx(399.5) and res.intrinsics.cy == pytest.approx(299.5)


def test_one_direction_or_blank_gives_low_confidence():
    cam = Intrinsics(700.0, 700.0, 319.5, 239.5, 640, 480)
    one = render_manhattan(cam, so3_exp(np.array([0.3, 0.4, 0.0])), axes=(1,), n=80)
    res = calibrate_vanishing(one)
    assert res.intrinsics is None and res.confidence < 0.2 and res.notes
    blank = calibrate_vanishing(np.full((240, 320), 0.5, np.float32))
    assert blank.intrinsics is None and blank.confidence == 0.0 and "segments" in blank.notes[0]


def test_segments_and_ransac_on_drawing():
    cam = Intrinsics(700.0, 700.0, 330.0, 250.0, 640, 480)
    R = so3_exp(np.array([0.35, 0.5, 0.1]))
    img = render_manhattan(cam, R)
    seg = detect_segments(img, 0.02)
    assert len(seg) > 60 and seg.shape[1] == 4
    found = find_vanishing_points(seg, 640, 480)
    assert len(found) >= 3
    truth = _vps(cam, R)
    for v, inliers in found[:3]:
        # each of the three strongest is one of the true directions (angle of back-projected rays)
        ray = cam.K_inv @ v
        ray /= np.linalg.norm(ray)
        best = max(abs(ray @ (cam.K_inv @ t) / np.linalg.norm(cam.K_inv @ t)) for t in truth)
        assert best > math.cos(math.radians(1.0)) and inliers.sum() >= 20


def test_to_json_is_serialisable():
    import json

    cam = Intrinsics(700.0, 700.0, 330.0, 250.0, 640, 480)
    res = calibrate_vanishing(render_manhattan(cam, so3_exp(np.array([0.35, 0.5, 0.1]))))
    data = json.loads(json.dumps(res.to_json()))
    assert data["n_orthogonal"] == 3 and data["intrinsics"]["width"] == 640


@pytest.mark.slow
def test_herzjesu_median_focal_error(shared_datasets):
    from calib.metrics import intrinsics_errors
    from pipelines.datasets import load_herzjesu

    ds = load_herzjesu()
    errors = []
    for view in ds.views:
        res = calibrate_vanishing(view.path)
        assert res.intrinsics is not None
        errors.append(intrinsics_errors(res.intrinsics, view.intrinsics).e_f)
    assert np.median(errors) <= 0.10


def test_repeat_on_the_same_image_reuses_the_result():
    """The multi-view calibration and calib.auto's cross-check run the same fit on the same
    working image: the second call is a copy of the first (identical numbers, independent
    objects), a different image or option is computed afresh."""
    import time

    from calib import vanishing

    cam = Intrinsics(900.0, 900.0, 399.5, 299.5, 800, 600)
    img = render_manhattan(cam, so3_exp(np.array([0.25, 0.6, 0.05])), axes=(0, 2), n=120)
    vanishing._RESULT_CACHE.clear()
    t0 = time.perf_counter()
    first = calibrate_vanishing(img, max_side=400)
    t1 = time.perf_counter()
    again = calibrate_vanishing(img, max_side=400)
    t2 = time.perf_counter()
    assert again.intrinsics == first.intrinsics and again.confidence == first.confidence
    assert np.array_equal(again.vanishing_points, first.vanishing_points)
    assert again is not first and again.vanishing_points is not first.vanishing_points
    assert t2 - t1 < 0.5 * (t1 - t0)
    # full-size answers are rescaled on each call, from an untouched cached working result
    assert again.intrinsics.width == 800
    other = calibrate_vanishing(img, max_side=400, estimate_principal_point=False)
    assert len(vanishing._RESULT_CACHE) == 2 and other.intrinsics is not None


def test_far_out_solver_steps_do_not_abort_the_fit(shared_datasets, tmp_path):
    """castle-P19 view 6 zoomed as in bench_pose_error's centred protocol, seed 4: the robust
    refinement tries a log-focal step past exp's range. That step must be rejected (inf residuals),
    not abort the image's calibration (it once raised OverflowError and took the whole multi-view
    calibration of the set with it)."""
    from calib import vanishing
    from pipelines.bench_common import make_bench_scene
    from pipelines.datasets import load_castle

    assert vanishing._exp_or_inf(710.0) == math.inf and vanishing._exp_or_inf(1.5) == math.exp(1.5)
    scene_dir, zds = make_bench_scene(load_castle(shared_datasets), [4, 6, 8, 10, 12], tmp_path, "centre",
                                      1.0, 2.5, 4, 1024)
    view = next(v for v in zds.views if v.name.startswith("0006"))
    vanishing._RESULT_CACHE.clear()
    with np.errstate(over="raise"):  # the guard keeps numpy quiet too
        res = calibrate_vanishing(view.path)
    assert res.intrinsics is None or abs(res.intrinsics.fx / view.intrinsics.fx - 1) < 1.0
