"""Weighted Umeyama and RANSAC similarity against known transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.metrics import rotation_angle_deg
from recon.procrustes import SimilarityFit, ransac_umeyama, umeyama


def known_sim3(seed=0, n=200):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * [2.0, 1.0, 0.5]
    R = Rotation.random(random_state=seed).as_matrix()
    s, t = 2.5, np.array([0.3, -1.0, 4.0])
    return src, s * src @ R.T + t, s, R, t, rng


def test_exact_recovery():
    src, dst, s, R, t, _ = known_sim3()
    s2, R2, t2 = umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-11)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    # (H, W, 3) arrays are flattened; weights of any shape with the same count
    s3, _, _ = umeyama(src.reshape(10, 20, 3), dst.reshape(10, 20, 3), np.ones((10, 20)))
    assert s3 == pytest.approx(s)


def test_rigid_mode_and_noise():
    src, dst, s, R, t, rng = known_sim3(1)
    rigid = dst / s  # a rigid transform of src, translation t / s
    s2, R2, t2 = umeyama(src, rigid, with_scale=False)
    assert s2 == 1.0
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t / s, atol=1e-11)
    noisy = dst + rng.normal(scale=0.01, size=dst.shape)
    s3, R3, _ = umeyama(src, noisy)
    assert abs(s3 - s) / s < 2e-3
    assert rotation_angle_deg(R3.T @ R) < 0.1


def test_weights_ignore_zero_weight_outliers():
    src, dst, s, R, t, _ = known_sim3(2, n=50)
    bad = dst.copy()
    bad[:5] += 10.0
    w = np.ones(50)
    w[:5] = 0.0
    s2, R2, t2 = umeyama(src, bad, w)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    s3, _, _ = umeyama(src, bad)  # unweighted is pulled off
    assert abs(s3 - s) > 0.01


def test_reflection_gives_proper_rotation():
    # box corners with spreads 2 > 1 > 0.5: the best proper rotation onto the z-mirror is the identity
    src = np.array([[x, y, z] for x in (-2, 2) for y in (-1, 1) for z in (-0.5, 0.5)], dtype=float)
    mirrored = src * [1.0, 1.0, -1.0]
    s, R, t = umeyama(src, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert s == pytest.approx((4 + 1 - 0.25) / (4 + 1 + 0.25))  # trace(DS) / var


def test_degenerate_inputs_raise():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="degenerate|coincide"):
        umeyama(line, line + 1)
    with pytest.raises(ValueError, match="coincide"):
        umeyama(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.eye(3)[:2], np.eye(3)[:2])
    with pytest.raises(ValueError, match="same shape"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        umeyama(np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        umeyama(np.eye(3), np.eye(3), [1, -1, 1])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        umeyama(np.zeros((4, 2)), np.zeros((4, 2)))


@pytest.mark.parametrize("threshold", [None, 0.05])
def test_ransac_with_outliers(threshold):
    src, dst, s, R, t, rng = known_sim3(4, n=400)
    noisy = dst + rng.normal(scale=0.005, size=dst.shape)
    out = rng.random(400) < 0.35
    noisy[out] = rng.uniform(-10, 10, size=(int(out.sum()), 3))
    fit = ransac_umeyama(src, noisy, threshold=threshold, seed=1)
    assert isinstance(fit, SimilarityFit)
    assert abs(fit.scale - s) / s < 2e-3
    assert rotation_angle_deg(fit.R.T @ R) < 0.1
    np.testing.assert_allclose(fit.t, t, atol=0.02)
    assert (fit.inliers & out).sum() <= 2
    assert (fit.inliers & ~out).sum() >= 0.97 * (~out).sum()
    assert fit.rmse < 0.02
    np.testing.assert_allclose(fit.apply(src[:3]), src[:3] @ fit.matrix[:3, :3].T + fit.matrix[:3, 3])
    js = fit.to_json()
    assert js["n_inliers"] == fit.n_inliers and 0.6 < js["inlier_ratio"] < 0.7
    # same seed -> same answer
    again = ransac_umeyama(src, noisy, threshold=threshold, seed=1)
    assert again.scale == fit.scale and np.array_equal(again.inliers, fit.inliers)


def test_ransac_rigid_and_errors():
    src, dst, s, R, t, _ = known_sim3(5, n=60)
    fit = ransac_umeyama(src, dst / s, with_scale=False, seed=0)
    assert fit.scale == 1.0 and rotation_angle_deg(fit.R.T @ R) < 1e-6
    with pytest.raises(ValueError, match="positive"):
        ransac_umeyama(src, dst, threshold=0.0)
    with pytest.raises(ValueError, match="at least 3"):
        ransac_umeyama(src[:2], dst[:2])
