"""Pose and distance error measures of recon.metrics, with exact numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.metrics import (
    align_cameras_sim3,
    camera_centre_errors,
    pair_indices,
    pose_error_report,
    relative_distance_error,
    relative_distance_report,
    relative_rotation_errors,
    relative_translation_angle_errors,
    scene_extent,
)


def pose(R=np.eye(3), C=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = C
    return T


def rig(n=4, seed=0):
    rng = np.random.default_rng(seed)
    return [pose(Rotation.random(random_state=seed + k).as_matrix(), rng.normal(size=3) * 3) for k in range(n)]


def apply_sim3(poses, s, R, t):
    """The same rig in another world: X' = s R X + t (camera axes rotate with R)."""
    return [pose(R @ T[:3, :3], s * R @ T[:3, 3] + t) for T in poses]


def test_relative_rotation_errors_exact():
    gt = rig(3)
    assert np.allclose(relative_rotation_errors(gt, gt), 0, atol=1e-6)
    # invariant to a global similarity
    moved = apply_sim3(gt, 3.0, Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), np.ones(3))
    assert np.allclose(relative_rotation_errors(moved, gt), 0, atol=1e-6)
    # rotate camera 2 by 1 degree (in its own frame): pairs (0,2) and (1,2) err by exactly 1 degree
    est = [T.copy() for T in gt]
    est[2][:3, :3] = est[2][:3, :3] @ Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
    err = relative_rotation_errors(est, gt)
    assert pair_indices(3) == [(0, 1), (0, 2), (1, 2)]
    np.testing.assert_allclose(err, [0.0, 1.0, 1.0], atol=1e-9)


def test_relative_translation_angles():
    gt = [pose(C=(0, 0, 0)), pose(C=(1, 0, 0))]
    est = [pose(C=(0, 0, 0)), pose(C=(1, 1, 0))]
    np.testing.assert_allclose(relative_translation_angle_errors(est, gt), [45.0])


def test_align_cameras_sim3_recovers_transform():
    gt = rig(4)
    R = Rotation.from_euler("zyx", [40, -10, 5], degrees=True).as_matrix()
    est = apply_sim3(gt, 0.5, R, np.array([1.0, 2.0, 3.0]))  # est = S(gt)
    s, R2, t = align_cameras_sim3(est, gt)  # gt = s R2 est + t -> the inverse
    assert s == pytest.approx(2.0)
    np.testing.assert_allclose(R2, R.T, atol=1e-9)
    np.testing.assert_allclose(camera_centre_errors(est, gt), 0, atol=1e-9)


def test_two_views_use_camera_axes():
    gt = [pose(C=(0, 0, 0)), pose(Rotation.from_euler("y", 20, degrees=True).as_matrix(), (2, 0, 0.5))]
    R = Rotation.from_euler("x", 70, degrees=True).as_matrix()  # a rotation about an axis
    est = apply_sim3(gt, 3.0, R, np.zeros(3))
    s, R2, _ = align_cameras_sim3(est, gt)
    assert s == pytest.approx(1 / 3)
    np.testing.assert_allclose(R2, R.T, atol=1e-9)  # roll about the baseline is fixed too
    rep = pose_error_report(est, gt)
    assert rep.max_centre_err_pct < 1e-7 and rep.extent == pytest.approx(math.hypot(2, 0.5))


def test_centre_errors_exact_numbers():
    # a square of cameras; the estimate stretches x by 1.1 and squeezes y by 0.9
    gt = [pose(C=c) for c in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]]
    est = [pose(C=c) for c in [(1.1, 0, 0), (-1.1, 0, 0), (0, 0.9, 0), (0, -0.9, 0)]]
    assert scene_extent(gt) == pytest.approx(2.0)
    s = 2.0 / 2.02  # least squares scale (1.1 + 0.9) / (1.21 + 0.81); R = I, t = 0 by symmetry
    expected = np.array([abs(1.1 * s - 1), abs(1.1 * s - 1), abs(0.9 * s - 1), abs(0.9 * s - 1)])
    np.testing.assert_allclose(camera_centre_errors(est, gt, normalise=False), expected, atol=1e-12)
    np.testing.assert_allclose(camera_centre_errors(est, gt), expected / 2.0, atol=1e-12)
    np.testing.assert_allclose(camera_centre_errors(est, gt, extent=4.0), expected / 4.0, atol=1e-12)
    rep = pose_error_report(est, gt, ["a", "b", "c", "d"])
    assert rep.max_centre_err_pct == pytest.approx(100 * (1 - 0.9 * s) / 2.0)
    js = rep.to_json()
    assert js["per_view"]["c"]["centre_err_pct"] == pytest.approx(100 * (1 - 0.9 * s) / 2.0)
    assert js["max_rel_rot_deg"] == pytest.approx(0.0, abs=1e-6)
    assert len(js["per_pair"]) == 6 and js["extent_definition"].startswith("max distance")


def test_pose_error_report_from_mappings():
    gt = rig(3, seed=5)
    est = [T.copy() for T in gt]
    est[1][:3, :3] = est[1][:3, :3] @ Rotation.from_euler("x", 0.5, degrees=True).as_matrix()
    rep = pose_error_report({"b": est[1], "a": est[0], "c": est[2], "x": est[0]}, {"a": gt[0], "b": gt[1], "c": gt[2]})
    assert rep.view_names == ["b", "a", "c"]
    assert rep.max_rel_rot_deg == pytest.approx(0.5, abs=1e-9)
    assert rep.median_rel_rot_deg == pytest.approx(0.5, abs=1e-9)
    assert rep.mean_rel_rot_deg == pytest.approx(1 / 3, abs=1e-9)
    with pytest.raises(ValueError, match="4x4"):
        pose_error_report([np.eye(3)] * 2, [np.eye(3)] * 2)
    with pytest.raises(ValueError, match="poses"):
        relative_rotation_errors(rig(3), rig(2))


def test_relative_distance_error_exact():
    gt = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], dtype=float)
    assert relative_distance_error(2 * gt + 5, gt, n_pairs=None) == 0.0
    est = np.array([[0, 0, 0], [1, 0, 0], [0, 3, 0]], dtype=float)
    # distance ratios gt/est: 1, 2/3, sqrt(5/10) -> s = 1/sqrt(2); pair errors 1 - s, 3s/2 - 1, 0
    rep = relative_distance_report(est, gt, n_pairs=None)
    assert rep.scale == pytest.approx(1 / math.sqrt(2))
    assert rep.median == pytest.approx(3 / (2 * math.sqrt(2)) - 1)
    assert rep.mean == pytest.approx((1 - 1 / math.sqrt(2) + 3 / (2 * math.sqrt(2)) - 1) / 3)
    assert rep.n_pairs == 3 and rep.to_json()["definition"].startswith("median")
    # non-finite rows are dropped; random pairs are reproducible by seed
    pts = np.random.default_rng(0).normal(size=(500, 3))
    noisy = pts * 3 + np.random.default_rng(1).normal(scale=0.01, size=pts.shape)
    noisy[0] = np.nan
    a = relative_distance_error(noisy, pts, n_pairs=2000, seed=3)
    assert a == relative_distance_error(noisy, pts, n_pairs=2000, seed=3)
    assert 0 < a < 0.01
    with pytest.raises(ValueError, match="at least 2"):
        relative_distance_error(np.zeros((1, 3)), np.zeros((1, 3)))
