"""recon.pointmaps: stereo and depth PairPredictions against exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon.pointmaps import (
    StereoOptions,
    align_intrinsics,
    compute_pointmaps,
    prepare_view,
    resize_to_side,
)
from tests.recon_synthetic import default_rig, look_at, make_planes, render


@pytest.fixture(scope="module")
def scene3():
    planes = make_planes(0)
    rig = default_rig(3)
    rendered = [render(planes, cam, T) for cam, T in rig]
    views = [prepare_view(f"v{k}", rgb, cam, 1024, depth=d) for k, ((cam, T), (rgb, d)) in
             enumerate(zip(rig, rendered))]
    return rig, rendered, views


@pytest.fixture(scope="module")
def stereo_set(scene3):
    _, _, views = scene3
    pairs = [(0, 1), (1, 2), (0, 2), (1, 0), (2, 1), (2, 0)]
    return compute_pointmaps(views, pairs, method="stereo", align_side=160)


def _gt_T_ji(rig, i, j):
    """4x4 camera j -> camera i."""
    return np.linalg.inv(rig[i][1]) @ rig[j][1]


def test_resize_and_align_intrinsics_are_exact():
    cam = Intrinsics(500.0, 502.0, 319.5, 239.5, 640, 480)
    img = np.zeros((480, 640, 3), np.float32)
    small, k = resize_to_side(img, cam, 320)
    assert small.shape == (240, 320, 3)
    assert (k.fx, k.cx) == pytest.approx((250.0, 159.5))
    a = align_intrinsics(cam, 160)
    assert (a.width, a.height) == (160, 120)
    assert a.cy == pytest.approx((239.5 + 0.5) / 4 - 0.5)
    with pytest.raises(ValueError, match="intrinsics are for"):
        resize_to_side(img[:100], cam, 320)


def test_stereo_pairs_all_kept_with_relative_pose(stereo_set, scene3):
    rig = scene3[0]
    assert stereo_set.dropped == {}
    assert [(p.i, p.j) for p in stereo_set.pairs] == [(0, 1), (1, 2), (0, 2), (1, 0), (2, 1), (2, 0)]
    for p in stereo_set.pairs:
        assert not p.metric
        T = p.cam_j_to_cam_i
        G = _gt_T_ji(rig, p.i, p.j)
        cosang = (np.trace(T[:3, :3].T @ G[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cosang, -1, 1))) < 0.1
        d = G[:3, 3] / np.linalg.norm(G[:3, 3])
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(1.0)  # unit baseline
        assert np.degrees(np.arccos(np.clip(T[:3, 3] @ d, -1, 1))) < 1.0
        assert p.points_i_in_i.shape == (120, 160, 3) and p.conf_i.shape == (120, 160)
        assert p.valid_i.mean() > 0.4 and p.valid_j.mean() > 0.4


def test_stereo_points_lie_on_the_pixel_rays_and_match_gt_depth(stereo_set, scene3):
    rig, rendered, _ = scene3
    import cv2

    for p in stereo_set.pairs[:3]:
        cam = p.intrinsics_i
        # X_i is on view i's pixel rays: it projects back onto its own pixel
        X = p.points_i_in_i[p.valid_i].astype(np.float64)
        vv, uu = np.nonzero(p.valid_i)
        uv = cam.project(X)
        assert np.abs(uv - np.stack([uu, vv], 1)).max() < 1e-2
        # depth with the true baseline length vs the rendered depth: the scale is right to the
        # accuracy of the two-view translation direction (~0.3 deg on these short baselines gives
        # up to ~2 %); the shape (after the median ratio) to well under 1 %
        B = np.linalg.norm(_gt_T_ji(rig, p.i, p.j)[:3, 3])
        gt = cv2.resize(rendered[p.i][1], (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        ratio = gt[vv, uu] / (X[:, 2] * B)
        assert abs(np.median(ratio) - 1) < 0.03
        rel = np.abs(X[:, 2] * B * np.median(ratio) - gt[vv, uu]) / gt[vv, uu]
        assert np.median(rel) < 0.006
        assert np.mean(rel < 0.05) > 0.9
        # X_j (in frame i) lies on view j's own pixel rays under the pair's relative pose
        Xj = p.points_j_in_i[p.valid_j].astype(np.float64)
        G = np.linalg.inv(p.cam_j_to_cam_i)
        vj, uj = np.nonzero(p.valid_j)
        uvj = p.intrinsics_j.project(Xj @ G[:3, :3].T + G[:3, 3])
        assert np.abs(uvj - np.stack([uj, vj], 1)).max() < 1e-2


def test_confidence_is_dust3r_like(stereo_set):
    for p in stereo_set.pairs:
        c = p.conf_i
        assert np.all(c[~p.valid_i] == 0)
        assert c[p.valid_i].min() >= 1.0 and c[p.valid_i].max() <= 10.0


def test_reversed_pair_is_the_swapped_prediction(stereo_set):
    by = {(p.i, p.j): p for p in stereo_set.pairs}
    a, b = by[(0, 1)], by[(1, 0)]
    T = a.cam_j_to_cam_i
    back = (b.points_i_in_i.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]).reshape(b.points_i_in_i.shape)
    np.testing.assert_allclose(back[b.valid_i], a.points_j_in_i[a.valid_j], atol=1e-4)
    assert np.allclose(b.cam_j_to_cam_i, np.linalg.inv(T))


def test_depth_generator_is_metric_and_exact(scene3):
    rig, rendered, views = scene3
    ps = compute_pointmaps(views, [(0, 1), (1, 0), (0, 2)], method="depth", align_side=160)
    assert ps.dropped == {}
    for p in ps.pairs:
        assert p.metric
        G = _gt_T_ji(rig, p.i, p.j)
        assert np.abs(p.cam_j_to_cam_i[:3, 3] - G[:3, 3]).max() < 0.01  # metres
        cosang = (np.trace(p.cam_j_to_cam_i[:3, :3].T @ G[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cosang, -1, 1))) < 0.2


def test_dropped_pairs_carry_a_reason():
    planes = make_planes(0)
    cam, _ = default_rig(1)[0]
    Ts = [look_at([0, 0, 0], [0.0, 0.3, 4.0]), look_at([0, 0, 0], [0.5, 0.3, 4.0])]  # pure rotation
    views = [prepare_view(f"r{k}", render(planes, cam, T)[0], cam) for k, T in enumerate(Ts)]
    ps = compute_pointmaps(views, [(0, 1), (1, 0)], align_side=160)
    assert ps.pairs == []
    assert "degenerate baseline" in ps.dropped["0_1"]


def test_forward_motion_falls_back_to_sparse_points():
    planes = make_planes(0)
    cam, _ = default_rig(1)[0]
    Ts = [look_at([0, 0, 0.0], [0.1, 0.3, 4.0]), look_at([0.05, 0.02, 0.9], [0.15, 0.32, 4.9])]
    views = [prepare_view(f"f{k}", render(planes, cam, T)[0], cam) for k, T in enumerate(Ts)]
    ps = compute_pointmaps(views, [(0, 1)], align_side=160, options=StereoOptions(min_tri_angle_deg=0.5))
    assert len(ps.pairs) == 1
    p = ps.pairs[0]
    assert p.info["generator"] == "stereo-sparse"
    assert "forward motion" in p.info["dense_failed"]
    assert 50 < p.valid_i.sum() < 0.5 * p.valid_i.size


def test_unknown_and_unavailable_methods(scene3):
    views = scene3[2]
    with pytest.raises(ValueError, match="dust3r generator needs a checkpoint.*dust3r_pointmaps"):
        compute_pointmaps(views, [(0, 1)], method="dust3r")
    with pytest.raises(ValueError, match="unknown pointmap method"):
        compute_pointmaps(views, [(0, 1)], method="magic")
    nodepth = [prepare_view(v.name, v.image, v.intrinsics) for v in views]
    with pytest.raises(ValueError, match="needs a depth map"):
        compute_pointmaps(nodepth, [(0, 1)], method="depth")


def test_select_dense_pairs_keeps_strong_partners_and_connectivity():
    from recon.features import TwoViewGeometry
    from recon.pointmaps import select_dense_pairs

    g = lambda n, ok=True: TwoViewGeometry(ok, num_inliers=n)  # noqa: E731
    geos = {(0, 1): g(500), (0, 2): g(400), (0, 3): g(50), (1, 2): g(300), (1, 3): g(40), (2, 3): g(30),
            (3, 4): g(35), (2, 4): g(10, ok=False)}
    chosen = select_dense_pairs(5, geos, 1)
    assert (0, 1) in chosen and (3, 4) in chosen  # each view's best partner
    assert (2, 4) not in chosen  # unverified pairs never
    # spanning tree: every view reachable
    assert {(0, 1), (0, 2), (0, 3), (3, 4)} <= chosen


def test_max_pairs_per_view_marks_the_rest_sparse_only(scene3):
    views = scene3[2]
    ps = compute_pointmaps(views, [(0, 1), (0, 2), (1, 2)], align_side=96, max_pairs_per_view=1)
    kept = {(p.i, p.j) for p in ps.pairs}
    assert len(kept) + len(ps.sparse_only) == 3 and ps.sparse_only
    assert all(ps.geometries[k].ok for k in ps.sparse_only)


def test_canvas_narrower_than_the_disparity_range_is_a_reason_not_a_crash():
    """A pair whose matches span more disparity than the rectified canvas is wide (two views that
    barely overlap, seen on Herz-Jesu views 1, 4, 7): OpenCV's SGBM would fail allocating a negative
    size; the rectification refuses it with a reason instead (the pair then falls back to sparse
    points)."""
    from recon.features import TwoViewGeometry
    from recon.pointmaps import plan_rectification

    cam = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)
    rng = np.random.default_rng(0)
    p1 = np.column_stack([rng.uniform(40, 79, 200), rng.uniform(0, 59, 200)])
    p2 = p1 - np.column_stack([rng.uniform(5, 160, 200), np.zeros(200)])  # camera 2 to the right
    geo = TwoViewGeometry(True, R=np.eye(3), t=np.array([-1.0, 0.0, 0.0]), matches=np.zeros((200, 2), np.int64),
                          num_matches=200)
    with pytest.raises(ValueError, match="overlap too little"):
        plan_rectification(cam, cam, geo, p1, p2, StereoOptions())
    narrow = p1 - np.column_stack([rng.uniform(5, 20, 200), np.zeros(200)])
    rect = plan_rectification(cam, cam, geo, p1, narrow, StereoOptions())  # a usual pair still plans
    assert rect.width > rect.num_disp
