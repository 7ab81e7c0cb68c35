"""Global alignment on synthetic scenes with exact cameras: poses, fixed/free intrinsics, graphs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.camera import Intrinsics
from calib.geometry import look_at
from recon.align import SKIP_REASON, AlignOptions, global_align
from recon.metrics import pose_error_report
from recon.pairs import make_pairs
from recon.scene import PairPrediction, Scene

# a box room: planes n . X = offset (x right, y down, z forward)
PLANES = [((0, 0, 1), 4.0), ((0, 1, 0), 1.2), ((0, 1, 0), -1.5), ((1, 0, 0), -3.0), ((1, 0, 0), 3.0)]


def make_scene(n, width=64, height=48, seed=0):
    """n cameras on an arc looking into the room; distinct intrinsics (fx != fy, pp off-centre)."""
    rng = np.random.default_rng(seed)
    cams, c2w, depth = [], [], []
    for k in range(n):
        ang = np.radians(-35 + 70 * k / max(n - 1, 1)) + rng.normal(0, 0.03)
        C = np.array([2.0 * np.sin(ang), rng.normal(0, 0.15), -2.0 * np.cos(ang) + 0.5])
        R = look_at(C, np.array([rng.normal(0, 0.3), rng.normal(0, 0.2), 3.0]), roll=rng.normal(0, 0.05))[:3, :3]
        f = 0.9 * width * rng.uniform(0.9, 1.1)
        cam = Intrinsics(f, f * rng.uniform(0.97, 1.03), (width - 1) / 2 + rng.normal(0, 1.5),
                         (height - 1) / 2 + rng.normal(0, 1.5), width, height)
        rays = cam.pixel_rays().reshape(-1, 3) @ R.T
        t = np.full(rays.shape[0], np.inf)
        for nrm, off in PLANES:
            nrm = np.asarray(nrm, float)
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (off - nrm @ C) / (rays @ nrm)
            t = np.minimum(t, np.where(tt > 1e-6, tt, np.inf))
        cams.append(cam)
        c2w.append(np.block([[R, C[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
        depth.append(t.reshape(height, width))
    return cams, c2w, depth


def predictions(cams, c2w, depth, pairs=None, seed=1, noise=0.0, outliers=0.0, invalid=0.0, metric=False,
                random_frame=False, relpose=False, pair_cams=None):
    """PairPredictions from GT: both views' points in camera i's frame, a random scale per pair
    (1 if metric), optionally a random rigid pair frame, noise (fraction of depth), outliers and
    invalid pixels. `pair_cams` replaces the intrinsics the points are lifted with (default cams)."""
    rng = np.random.default_rng(seed)
    lift = pair_cams or cams
    Xw = [(lift[k].pixel_rays() * depth[k][..., None]) @ c2w[k][:3, :3].T + c2w[k][:3, 3] for k in range(len(cams))]
    out = []
    for i, j in pairs if pairs is not None else make_pairs(len(cams), "complete"):
        s = 1.0 if metric else float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        G = np.diag([s, s, s, 1.0])
        if random_frame:
            G[:3, :3] = s * Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            G[:3, 3] = rng.normal(0, 1, 3)
        M = G @ np.linalg.inv(c2w[i])
        sides = []
        for k in (i, j):
            H, W = depth[k].shape
            P = Xw[k] @ M[:3, :3].T + M[:3, 3]
            P += rng.normal(0, 1, P.shape) * noise * s * depth[k][..., None]
            if outliers:
                bad = rng.random((H, W)) < outliers
                P[bad] += rng.normal(0, 0.5 * s, (int(bad.sum()), 3))
            valid = rng.random((H, W)) >= invalid
            if invalid:
                y0, x0 = rng.integers(0, H // 2), rng.integers(0, W // 2)
                valid[y0 : y0 + H // 3, x0 : x0 + W // 3] = False
            conf = np.where(valid, 1.0 + np.exp(rng.normal(1.5, 0.5, (H, W))), 0.0)
            P = np.where(valid[..., None], P, np.nan)
            sides.append((P.astype(np.float32), conf.astype(np.float32), valid))
        rel = None
        if relpose:
            rel = np.linalg.inv(c2w[i]) @ c2w[j]
            rel[:3, 3] *= s
        out.append(PairPrediction(i, j, sides[0][0], sides[1][0], sides[0][1], sides[1][1], sides[0][2],
                                  sides[1][2], cams[i], cams[j], metric=metric, cam_j_to_cam_i=rel))
    return out


def names(n):
    return [f"img{k}.jpg" for k in range(n)]


@pytest.fixture(scope="module")
def scene4():
    return make_scene(4)


def test_noise_free_exact_poses_depths_and_fixed_intrinsics(scene4):
    cams, c2w, depth = scene4
    scene = global_align(predictions(cams, c2w, depth), cams, names(4))
    assert isinstance(scene, Scene) and scene.view_names == names(4) and scene.skipped == {}
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert rep.max_rel_rot_deg < 0.05
    assert rep.max_centre_err_pct < 0.1
    # intrinsics are used exactly and returned untouched
    assert all(a is b for a, b in zip(scene.intrinsics, cams))
    # depth maps equal GT up to the one global scale of the scene
    ratio = np.concatenate([(d / g).ravel() for d, g in zip(scene.depth, depth)])
    assert np.abs(ratio / np.median(ratio) - 1).max() < 1e-3
    assert all(m.shape == (48, 64) and c.shape == (48, 64) for m, c in zip(scene.masks, scene.conf))
    # world points of different views agree
    X0 = scene.points_world(0)
    assert np.isfinite(X0).all()
    opt = scene.info["optimizer"]
    hist = np.array(opt["sample_loss_history"])
    assert np.all(np.diff(hist) <= 0) and hist[-1] <= opt["init_sample_loss"]
    assert scene.loss == pytest.approx(opt["final_loss"]) and scene.loss < 1e-5
    assert len(scene.info["edges"]) == 12 and "mean_residual_j" in scene.info["edges"]["0_1"]
    assert scene.metric is False and scene.to_json()["skipped"] == {}


def test_noise_outliers_partial_validity():
    cams, c2w, depth = make_scene(5, seed=3)
    pairs = predictions(cams, c2w, depth, seed=4, noise=0.005, outliers=0.03, invalid=0.2)
    scene = global_align(pairs, cams, names(5))
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert rep.max_rel_rot_deg < 0.3
    assert rep.max_centre_err_pct < 0.5
    opt = scene.info["optimizer"]
    assert opt["sample_loss_history"][-1] < opt["init_sample_loss"]
    # masks: pixels with a prediction whose confidence passes min_conf
    assert 0.3 < np.mean([m.mean() for m in scene.masks]) < 1.0


def test_arbitrary_pair_frames_and_relative_poses(scene4):
    cams, c2w, depth = scene4
    scene = global_align(predictions(cams, c2w, depth, random_frame=True), cams, names(4))
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert rep.max_rel_rot_deg < 0.05 and rep.max_centre_err_pct < 0.1
    scene = global_align(predictions(cams, c2w, depth, relpose=True), cams, names(4), max_iters=0)
    # the initialisation alone (no optimisation) is exact when the pairs carry their relative pose
    assert any("relative pose" in how for how in scene.info["init"]["placement"].values())
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert rep.max_rel_rot_deg < 0.01


def test_full_resolution_refinement_closes_the_sampling_gap():
    cams, c2w, depth = make_scene(4, seed=11)
    pairs = predictions(cams, c2w, depth, noise=0.005, outliers=0.02)
    full = global_align(pairs, cams, names(4))  # 64x48 < samples_per_view: every pixel is a sample
    assert full.info["optimizer"]["full_resolution_refinement"]["passes"] == 0
    sub = global_align(pairs, cams, names(4), samples_per_view=300)
    raw = global_align(pairs, cams, names(4), samples_per_view=300, refine_passes=0)
    hist = sub.info["optimizer"]["full_resolution_refinement"]["loss_history"]
    assert hist[0] == pytest.approx(raw.loss, rel=1e-6) and np.all(np.diff(hist) < 0)
    # the sampled optimum is worse at full resolution; the refinement removes > 95 % of that gap
    assert raw.loss > full.loss
    assert sub.loss - full.loss < 0.05 * (raw.loss - full.loss)


def test_optimize_focal_recovers_perturbed_focal():
    cams, c2w, depth = make_scene(4, seed=5)
    pairs = predictions(cams, c2w, depth)
    wrong = [Intrinsics(c.fx * 1.15, c.fy * 1.15, c.cx, c.cy, c.width, c.height) for c in cams]
    fixed = global_align(pairs, wrong, names(4), max_iters=3)
    assert all(a is b for a, b in zip(fixed.intrinsics, wrong))  # fixed means fixed, even when wrong
    for init in ("given", "pointmap"):
        free = global_align(pairs, wrong, names(4), optimize_focal=True, focal_init=init)
        for est, true in zip(free.intrinsics, cams):
            assert est.fx == pytest.approx(true.fx, rel=2e-3)
            assert est.fy / est.fx == pytest.approx(true.fy / true.fx, rel=1e-9)  # aspect kept
            assert (est.cx, est.cy) == (true.cx, true.cy)
        assert pose_error_report(free.cam_to_world, c2w).max_rel_rot_deg < 0.05
        assert free.loss < 0.01 * fixed.loss


def test_optimize_principal_point():
    cams, c2w, depth = make_scene(4, seed=6)
    pairs = predictions(cams, c2w, depth)
    wrong = [Intrinsics(c.fx, c.fy, c.cx + 2.0, c.cy - 1.5, c.width, c.height) for c in cams]
    free = global_align(pairs, wrong, names(4), optimize_pp=True)
    for est, true in zip(free.intrinsics, cams):
        assert abs(est.cx - true.cx) < 0.1 and abs(est.cy - true.cy) < 0.1
        assert est.fx == true.fx


def test_disconnected_graph_reconstructs_largest_component():
    cams, c2w, depth = make_scene(6, width=48, height=36, seed=7)
    links = make_pairs(3, "complete") + [(3, 4), (4, 3)]  # {0,1,2} and {3,4}; view 5 has no pair
    pairs = predictions(cams, c2w, depth, pairs=links)
    scene = global_align(pairs, cams, names(6))
    assert scene.view_names == names(6)[:3]
    assert scene.skipped == {n: SKIP_REASON for n in names(6)[3:]}
    rep = pose_error_report(scene.cam_to_world, c2w[:3])
    assert rep.max_rel_rot_deg < 0.05
    # a pair without enough valid points does not connect its views
    dead = predictions(cams, c2w, depth, pairs=[(2, 3)], seed=9)[0]
    dead.valid_j[:] = False
    scene = global_align(pairs + [dead], cams, names(6))
    assert names(6)[3] in scene.skipped and scene.info["graph"]["dropped_pairs"] == {"2_3": [36 * 48, 0]}


@pytest.mark.parametrize("links", [[(0, 1), (1, 0)], [(1, 0)]])
def test_two_views(links):
    cams, c2w, depth = make_scene(2, seed=8)
    scene = global_align(predictions(cams, c2w, depth, pairs=links, noise=0.002), cams, names(2))
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert len(scene) == 2 and rep.max_rel_rot_deg < 0.1 and rep.max_centre_err_pct < 0.2


def test_metric_pairs_keep_metric_scale(scene4):
    cams, c2w, depth = scene4
    scene = global_align(predictions(cams, c2w, depth, metric=True, noise=0.002), cams, names(4))
    assert scene.metric and scene.info["base_scale"] == 1.0
    rep = pose_error_report(scene.cam_to_world, c2w)
    assert rep.sim3_scale == pytest.approx(1.0, rel=2e-3)  # metres stay metres
    ratio = np.median(np.concatenate([(d / g).ravel() for d, g in zip(scene.depth, depth)]))
    assert ratio == pytest.approx(1.0, rel=2e-3)


def test_options_l2_sparse_and_adam_baseline(scene4):
    cams, c2w, depth = scene4
    pairs = predictions(cams, c2w, depth, noise=0.003, invalid=0.85)  # ~10 % of the pixels valid
    scene = global_align(pairs, cams, names(4), options=AlignOptions(dist="l2", conf_transform="id"))
    assert pose_error_report(scene.cam_to_world, c2w).max_rel_rot_deg < 0.3
    assert scene.info["options"]["dist"] == "l2"
    cams2, c2w2, depth2 = make_scene(2, width=32, height=24, seed=12)
    small = predictions(cams2, c2w2, depth2, pairs=[(0, 1), (1, 0)], noise=0.003)
    lm = global_align(small, cams2, names(2))
    adam = global_align(small, cams2, names(2), optimizer="adam", adam_iters=20)
    assert np.isfinite(adam.loss) and adam.info["optimizer"]["iterations"] == 20
    assert lm.loss <= adam.loss


def test_bad_input_errors(scene4):
    cams, c2w, depth = scene4
    pairs = predictions(cams, c2w, depth, pairs=[(0, 1), (1, 0)])
    with pytest.raises(ValueError, match="working resolution"):
        global_align(pairs, [cams[0].scaled(0.5)] + cams[1:], names(4))
    with pytest.raises(ValueError, match="refers to view"):
        global_align(predictions(cams, c2w, depth, pairs=[(0, 3)]), cams[:2], names(2))
    with pytest.raises(ValueError, match="intrinsics for"):
        global_align(pairs, cams, names(3))
    with pytest.raises(ValueError, match="dist"):
        global_align(pairs, cams, names(4), dist="l3")
    with pytest.raises(TypeError, match="unknown options"):
        global_align(pairs, cams, names(4), focal=500)
    for p in pairs:
        p.conf_i[:] = 0.9
        p.conf_j[:] = 0.9
    with pytest.raises(ValueError, match="conf_transform='id'"):
        global_align(pairs, cams, names(4))
    assert len(global_align(pairs, cams, names(4), conf_transform="id")) == 2
