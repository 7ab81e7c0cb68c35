"""Two-view building blocks: Bougnoux focal lengths from F (exact on synthetic data), the
essential-matrix cost, and SIFT matching + MAGSAC F on a real Herz-Jesu pair against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from calib.bundle import so3_exp
from calib.twoview import bougnoux_focals, essential_cost, estimate_fundamental


def _two_views(K1, K2, R, C, n=200, seed=1):
    """3D points in front of camera 1 (at the origin) and camera 2 (rotation R, centre C)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -2, 8], [2, 2, 12], (n, 3))
    t = -R @ C
    x1 = (K1 @ X.T).T
    x2 = (K2 @ (R @ X.T + t[:, None])).T
    return x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:], t


def _K(f, cx, cy):
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def test_bougnoux_is_exact_for_different_focals():
    K1, K2 = _K(1000.0, 640.0, 480.0), _K(1800.0, 600.0, 500.0)
    R = so3_exp(np.array([0.1, -0.3, 0.05]))
    x1, x2, t = _two_views(K1, K2, R, np.array([2.0, 0.5, 0.3]))
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K2).T @ tx @ R @ np.linalg.inv(K1)
    f1, f2 = bougnoux_focals(F, (640.0, 480.0), (600.0, 500.0))
    assert f1 == pytest.approx(1000.0, rel=1e-9) and f2 == pytest.approx(1800.0, rel=1e-9)
    # from F estimated on the exact correspondences (8-point through MAGSAC's final fit)
    F_est, inliers = estimate_fundamental(x1, x2, threshold_px=0.5)
    assert inliers.mean() > 0.95
    f1, f2 = bougnoux_focals(F_est, (640.0, 480.0), (600.0, 500.0))
    assert f1 == pytest.approx(1000.0, rel=1e-3) and f2 == pytest.approx(1800.0, rel=1e-3)


def test_essential_cost_vanishes_only_for_the_true_intrinsics():
    K1, K2 = _K(900.0, 320.0, 240.0), _K(1300.0, 330.0, 250.0)
    R = so3_exp(np.array([0.05, 0.4, -0.1]))
    _, _, t = _two_views(K1, K2, R, np.array([1.5, -0.2, 0.4]))
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K2).T @ tx @ R @ np.linalg.inv(K1)
    assert essential_cost(F, K1, K2) < 1e-9
    assert essential_cost(F, _K(1200.0, 320.0, 240.0), K2) > 1e-3


def test_real_pair_matches_ground_truth_geometry(shared_datasets):
    from calib.image_io import working_gray
    from calib.twoview import extract_features, verify_pair
    from pipelines.datasets import load_herzjesu

    ds = load_herzjesu()
    grays = [working_gray(v.path, 800)[0] for v in ds.views[:2]]
    feats = [extract_features(g, 2000) for g in grays]
    pair = verify_pair(0, 1, feats[0], feats[1])
    assert pair is not None and pair.n_inliers > 200 and pair.h_ratio < 0.95
    # ground-truth F at 800 px: x2^T F x1 = 0 for the inlier matches (Sampson error < 1.5 px)
    cams = [v.intrinsics.resized_to(grays[0].shape[1], grays[0].shape[0]) for v in ds.views[:2]]
    T = [np.linalg.inv(v.cam_to_world) for v in ds.views[:2]]
    rel = T[1] @ np.linalg.inv(T[0])
    R, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = cams[1].K_inv.T @ tx @ R @ cams[0].K_inv
    x1 = np.column_stack([feats[0].keypoints[pair.matches[:, 0]], np.ones(pair.n_inliers)])
    x2 = np.column_stack([feats[1].keypoints[pair.matches[:, 1]], np.ones(pair.n_inliers)])
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.einsum("ij,ij->i", x2, Fx1)
    sampson = np.abs(num) / np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    assert np.median(sampson) < 1.5
