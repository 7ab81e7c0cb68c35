"""calib.features (re-exported by recon.features): SIFT, the exact and the FLANN matcher; recon.features:
calibrated two-view geometry against exact synthetic cameras."""

from __future__ import annotations

import numpy as np
import pytest

from recon.features import (
    Features,
    estimate_two_view,
    extract_features,
    match_features,
    triangulate_rays,
)
from tests.recon_synthetic import default_rig, look_at, make_planes, render


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def two_views():
    planes = make_planes(0)
    rig = default_rig(2)
    imgs = [render(planes, cam, T) for cam, T in rig]
    feats = [extract_features(rgb, 4000) for rgb, _ in imgs]
    return rig, imgs, feats


def _permuted_pair(n: int, seed: int, size: tuple[int, int]) -> tuple[Features, Features, np.ndarray]:
    """n random unit descriptors, and a noisy permuted copy: f2[k] matches f1[perm[k]]."""
    rng = np.random.default_rng(seed)
    d = rng.random((n, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = rng.permutation(n)
    noisy = d[perm] + rng.normal(0, 0.002, d.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    f1 = Features(np.zeros((n, 2)), d, np.ones(n, np.float32), size)
    f2 = Features(np.zeros((n, 2)), noisy, np.ones(n, np.float32), size)
    return f1, f2, perm


def test_match_features_ratio_and_mutual():
    f1, f2, perm = _permuted_pair(300, 0, (10, 10))
    noisy = f2.descriptors
    m = match_features(f1, f2, block=64)  # several blocks exercise the running column top-2
    assert len(m) >= 295
    # every match is the true correspondence: f2[k] = f1[perm[k]]
    assert np.all(perm[m[:, 1]] == m[:, 0])
    # a duplicated descriptor makes the ratio test fail for that row
    f3 = Features(np.zeros((301, 2)), np.concatenate([noisy, noisy[:1]]), np.ones(301, np.float32), (10, 10))
    m3 = match_features(f1, f3)
    assert perm[0] not in set(m3[:, 0].tolist())


def test_flann_and_exact_are_two_options_of_one_matcher():
    import calib.twoview
    from calib.features import DescriptorIndex

    f1, f2, perm = _permuted_pair(400, 1, (40, 30))
    d = f1.descriptors
    assert (f1.width, f1.height) == (40, 30)
    exact = match_features(f1, f2)
    flann = match_features(f1, f2, method="flann")
    for m in (exact, flann):
        assert m.dtype == np.int64 and len(m) >= 390
        assert np.all(perm[m[:, 1]] == m[:, 0])
    # prebuilt indices give the same answer; the calibration's facade is the FLANN option
    idx = (DescriptorIndex(f1), DescriptorIndex(f2))
    assert np.array_equal(match_features(f1, f2, method="flann", index_1=idx[0], index_2=idx[1]), flann)
    assert np.array_equal(calib.twoview.match_features(f1, f2, 0.8, *idx), flann)
    # without the mutual check a query may take a target that is already taken
    f3 = Features(np.zeros((401, 2)), np.concatenate([d, d[:1]]), np.ones(401, np.float32), (40, 30))
    for method in ("exact", "flann"):
        one_way = match_features(f3, f1, ratio=1.01, mutual=False, method=method)
        both = match_features(f3, f1, ratio=1.01, method=method)
        pairs_one_way = set(map(tuple, one_way.tolist()))
        assert {(0, 0), (400, 0)} <= pairs_one_way  # both copies take f1[0]
        assert set(map(tuple, both.tolist())) <= pairs_one_way and len(set(both[:, 1].tolist())) == len(both)
    with pytest.raises(ValueError, match="unknown matching method"):
        match_features(f1, f2, method="brute")


def test_keypoints_follow_the_true_geometry(two_views):
    (c1, T1), (c2, T2) = two_views[0]
    (_, d1), _ = two_views[1]
    f1, f2 = two_views[2]
    m = match_features(f1, f2)
    assert len(m) > 150
    # transfer view-1 keypoints with the true depth into view 2
    p1 = f1.keypoints[m[:, 0]]
    z = d1[np.round(p1[:, 1]).astype(int), np.round(p1[:, 0]).astype(int)]
    X1 = c1.unproject(p1, z)
    T21 = np.linalg.inv(T2) @ T1
    p2 = c2.project(X1 @ T21[:3, :3].T + T21[:3, 3])
    err = np.linalg.norm(p2 - f2.keypoints[m[:, 1]], axis=1)
    assert np.median(err) < 0.6  # px (rounding of the depth lookup dominates)
    assert np.mean(err < 3) > 0.9


def test_two_view_pose_with_different_focal_lengths(two_views):
    (c1, T1), (c2, T2) = two_views[0]
    f1, f2 = two_views[2]
    assert c1.fx != c2.fx
    geo = estimate_two_view(f1, f2, c1, c2, match_features(f1, f2))
    assert geo.ok, geo.reason
    T21 = np.linalg.inv(T2) @ T1  # camera 1 -> camera 2
    assert _rot_err_deg(geo.R, T21[:3, :3]) < 0.1
    t_true = T21[:3, 3] / np.linalg.norm(T21[:3, 3])
    assert np.degrees(np.arccos(np.clip(geo.t @ t_true, -1, 1))) < 1.0
    assert geo.num_inliers > 0.9 * geo.num_matches
    assert geo.median_error_px < 0.5
    # cam2_to_cam1 is the inverse with a unit baseline
    assert np.allclose(geo.cam2_to_cam1[:3, :3], T21[:3, :3].T @ np.eye(3), atol=5e-3)
    assert np.linalg.norm(geo.cam2_to_cam1[:3, 3]) == pytest.approx(1.0)


def test_pure_rotation_is_rejected_as_degenerate():
    planes = make_planes(0)
    cam, _ = default_rig(1)[0]
    T1 = look_at([0.0, 0.0, 0.0], [0.0, 0.3, 4.0])
    T2 = look_at([0.0, 0.0, 0.0], [0.6, 0.3, 4.0])
    rgb1, _ = render(planes, cam, T1)
    rgb2, _ = render(planes, cam, T2)
    f1, f2 = extract_features(rgb1, 3000), extract_features(rgb2, 3000)
    geo = estimate_two_view(f1, f2, cam, cam, match_features(f1, f2))
    assert not geo.ok
    assert "degenerate baseline" in geo.reason


def test_unrelated_images_give_too_few_matches():
    rng = np.random.default_rng(3)
    import cv2

    a = cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 1.5)
    b = cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 1.5)
    f1, f2 = extract_features(a / a.max(), 2000), extract_features(b / b.max(), 2000)
    cam, _ = default_rig(1)[0]
    geo = estimate_two_view(f1, f2, cam, cam, match_features(f1, f2))
    assert not geo.ok
    assert "too few" in geo.reason or "no essential" in geo.reason


def test_triangulate_rays_exact():
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, 3], [1, 1, 6], (50, 3))
    R = np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    t = np.array([-1.0, 0.1, 0.2])
    X2 = X @ R.T + t
    r1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    r2 = X2 / np.linalg.norm(X2, axis=1, keepdims=True)
    P, ang = triangulate_rays(r1, r2, R, t)
    assert np.allclose(P, X, atol=1e-9)
    assert np.all(ang > 0)
