"""recon.self_calibration: tracks verified without intrinsics, and the choice between the cue's
reconstruction and a self-calibrated one by their residuals on those tracks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon import metrics
from recon import self_calibration as sc
from recon.features import Features
from recon.metrics import pose_error_report
from tests.recon_synthetic import look_at


def _scene(n_views=4, n_points=500, noise_px=0.3, outliers=0.2, seed=0):
    """Square-pixel, centred cameras on an arc around random points; raw matches (every pair)
    with a share of random false matches."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2.5, -1.5, 4], [2.5, 1.5, 8], (n_points, 3))
    cams, poses, feats = [], [], []
    for k in range(n_views):
        f = 300.0 + 40 * k
        cams.append(Intrinsics(f, f, 159.5, 119.5, 320, 240))
        poses.append(look_at([-1.2 + 0.8 * k, 0.15 * k, 0.2 * (k % 2)], [0, 0, 6]))
        uv = cams[k].project((X - poses[k][:3, 3]) @ poses[k][:3, :3]) + rng.normal(0, noise_px, (n_points, 2))
        feats.append(Features(uv, np.zeros((n_points, 128), np.float32), np.ones(n_points, np.float32), (320, 240)))
    idx = np.arange(n_points)
    raw, false = {}, {}
    for a in range(n_views):
        for b in range(a + 1, n_views):
            m = np.stack([idx, idx], 1)[rng.random(n_points) < 0.85]
            bad = rng.random(len(m)) < outliers
            m[bad, 1] = rng.integers(0, n_points, int(bad.sum()))
            raw[(a, b)] = m
            false[(a, b)] = {(int(i), int(j)) for i, j in m[bad] if i != j}
    return cams, poses, feats, raw, false


def test_fundamental_tracks_drop_false_matches_without_intrinsics():
    cams, poses, feats, raw, false = _scene()
    tracks = sc.fundamental_tracks(feats, raw, range(4))
    assert len(tracks) > 400
    # every track joins one scene point (the synthetic keypoint index) in all its views
    mixed = sum(len(set(t[:, 1].tolist())) > 1 for t in tracks)
    assert mixed <= 0.01 * len(tracks)
    n_false = sum(len(v) for v in false.values())
    assert n_false > 300  # there were plenty to reject


def _compare(cue, cams, poses, feats, raw, monkeypatch, peer_noise_deg=0.5, seed=1):
    """compare_with_self_calibration with the pycolmap peer replaced by the true poses perturbed
    and every focal length 10 % off (a plausible self-calibrated start, centred principal points)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    start_poses, start_cams = {}, {}
    for k, T in enumerate(poses):
        P = np.array(T, float)
        P[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(peer_noise_deg), 3)).as_matrix() @ P[:3, :3]
        start_poses[k] = P
        c = cams[k]
        start_cams[k] = Intrinsics(c.fx * 1.1, c.fy * 1.1, c.cx, c.cy, c.width, c.height)
    monkeypatch.setattr(sc, "self_calibrated_peer", lambda images, seed=0: (start_poses, start_cams, 0.0))
    images = [np.zeros((240, 320, 3), np.float32)] * len(cams)
    return sc.compare_with_self_calibration(feats, raw, list(range(len(cams))), cue, poses, images,
                                            tested=list(range(len(cams))))


def test_a_right_cue_is_kept(monkeypatch):
    cams, poses, feats, raw, _ = _scene()
    check = _compare(list(cams), cams, poses, feats, raw, monkeypatch)
    assert check.decision == "kept"
    assert check.statistic < check.threshold
    assert check.df == 4 and check.threshold == pytest.approx(18.467, abs=1e-3)  # chi2(4, 0.999)
    assert not check.intrinsics  # nothing to replace
    # both models agree, up to the common drift of four free focal lengths along focal/depth (~2 %)
    assert all(abs(r - 1.0) < 0.03 for r in check.focal_ratio.values())
    # ... and so do their poses, up to what that drift turns them (0.35 deg; the noise ~0.05)
    assert check.poses.max_rel_rot_deg < 0.5 and not check.poses.ambiguous
    assert set(check.poses.per_view_deg) == {0, 1, 2, 3}


def test_a_far_cue_is_replaced_by_the_self_calibrated_model(monkeypatch):
    """One view's cue focal length 2x too short: its reconstruction cannot explain the tracks; the
    self-calibrated one, adjusted on the same tracks, recovers the focal lengths and poses."""
    cams, poses, feats, raw, _ = _scene()
    cue = list(cams)
    cue[1] = Intrinsics(cams[1].fx * 0.5, cams[1].fy * 0.5, cams[1].cx, cams[1].cy, 320, 240)
    check = _compare(cue, cams, poses, feats, raw, monkeypatch)
    assert check.replaced and check.statistic > 10 * check.threshold
    for k in range(4):
        assert check.intrinsics[k].fx == pytest.approx(cams[k].fx, rel=0.03)
    est = [check.cam_to_world[k] for k in range(4)]
    # four free focal lengths leave a little focal/depth drift: 0.3 deg here (the noise alone ~0.05)
    assert pose_error_report(est, poses).max_rel_rot_deg < 0.5
    doc = check.to_json({k: f"v{k}" for k in range(4)})
    assert doc["decision"] == "replaced" and set(doc["intrinsics"]) == {"v0", "v1", "v2", "v3"}
    # the cue's model is bent by the wrong focal length (all of it, not only view 1: 2.4 deg at
    # most), so the poses disagree - but the test separated the models: not ambiguous
    assert check.poses.max_rel_rot_deg > 1.0 and not check.poses.ambiguous
    assert doc["pose_disagreement"]["max_rel_rot_deg"] == pytest.approx(check.poses.max_rel_rot_deg)
    assert set(doc["pose_disagreement"]["per_view_deg"]) == {"v0", "v1", "v2", "v3"}


def test_the_compared_pose_sets_are_the_ones_behind_the_decision(monkeypatch):
    """compared_poses: the cue's and the self-calibrated model as adjusted on the judged tracks (the
    latter is what replaces the cue), and the peer's poses as it returned them."""
    cams, poses, feats, raw, _ = _scene()
    cue = list(cams)
    cue[1] = Intrinsics(cams[1].fx * 0.5, cams[1].fy * 0.5, cams[1].cx, cams[1].cy, 320, 240)
    check = _compare(cue, cams, poses, feats, raw, monkeypatch)
    got = check.compared_poses
    assert set(got) == {"cue", "self-calibrated", "peer"} and all(set(p) == {0, 1, 2, 3} for p in got.values())
    assert all(np.array_equal(got["self-calibrated"][k], check.cam_to_world[k]) for k in range(4))
    # the peer's start: the true poses turned by 0.5 deg noise, not adjusted
    assert 0.05 < pose_error_report([got["peer"][k] for k in range(4)], poses).max_rel_rot_deg < 3.0
    # the disagreement is between the two adjusted models
    dis = metrics.pose_disagreement(got["cue"], got["self-calibrated"])
    assert dis.max_rel_rot_deg == pytest.approx(check.poses.max_rel_rot_deg)


def test_pose_disagreement_is_the_worst_relative_rotation_difference():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    a = {}
    for k in range(4):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 1, 3)
        a[k] = T
    G = np.eye(4)  # a change of world frame (gauge) changes nothing
    G[:3, :3] = Rotation.from_rotvec([0.3, -1.0, 0.2]).as_matrix()
    G[:3, 3] = [5.0, 1.0, -2.0]
    b = {k: G @ T for k, T in a.items()}
    same = metrics.pose_disagreement(a, b)
    assert same.max_rel_rot_deg == pytest.approx(0.0, abs=1e-6)
    # view 2 turned by 3 deg in its own frame: every pair with view 2 is 3 deg off, the others 0
    b[2] = b[2].copy()
    b[2][:3, :3] = b[2][:3, :3] @ Rotation.from_rotvec(np.radians(3.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
    d = metrics.pose_disagreement(a, {**b, 7: np.eye(4)})  # a view in one set only is ignored
    assert d.max_rel_rot_deg == pytest.approx(3.0, abs=1e-9)
    # median over each view's pairs: view 2's three pairs are 3 deg off, the others' one of three
    assert d.per_view_deg == pytest.approx({0: 0.0, 1: 0.0, 2: 3.0, 3: 0.0}, abs=1e-9)
    assert d.most_disagreeing(1) == [2]
    assert metrics.pose_disagreement({0: a[0]}, b).per_view_deg == {}


def test_poses_are_ambiguous_only_where_the_test_separates_neither_model():
    thr = 16.27
    assert metrics.poses_ambiguous(0.8, thr, 4.5)  # equal fit, 4.5 deg apart
    assert metrics.poses_ambiguous(-thr, thr, 1.01)
    assert not metrics.poses_ambiguous(0.8, thr, metrics.AMBIGUOUS_POSES_DEG)  # close enough
    assert not metrics.poses_ambiguous(thr + 0.1, thr, 20.0)  # the alternative is clearly better (replaced)
    assert not metrics.poses_ambiguous(-900.0, thr, 14.0)  # the cue is clearly better: the alternative is wrong


def test_the_check_is_not_run_without_a_questioned_view_or_a_full_peer(monkeypatch):
    cams, poses, feats, raw, _ = _scene()
    images = [np.zeros((240, 320, 3), np.float32)] * 4
    none = sc.compare_with_self_calibration(feats, raw, [0, 1, 2, 3], cams, poses, images, tested=[])
    assert none.decision == "not run" and "given" in none.reason
    monkeypatch.setattr(sc, "self_calibrated_peer", lambda images, seed=0: ({0: poses[0]}, {0: cams[0]}, 0.0))
    single = sc.compare_with_self_calibration(feats, raw, [0, 1, 2, 3], cams, poses, images, tested=[0, 1, 2, 3])
    assert single.decision == "not run" and "did not register views [1, 2, 3]" in single.reason


def test_the_views_the_peer_registered_are_compared(monkeypatch):
    """A peer that registers three of four views: the cue of those three is judged on their tracks;
    the fourth keeps its cue."""
    cams, poses, feats, raw, _ = _scene()
    cue = list(cams)
    cue[1] = Intrinsics(cams[1].fx * 0.5, cams[1].fy * 0.5, cams[1].cx, cams[1].cy, 320, 240)
    peer = ({k: poses[k] for k in (0, 1, 2)}, {k: cams[k] for k in (0, 1, 2)}, 0.0)
    monkeypatch.setattr(sc, "self_calibrated_peer", lambda images, seed=0: peer)
    images = [np.zeros((240, 320, 3), np.float32)] * 4
    check = sc.compare_with_self_calibration(feats, raw, [0, 1, 2, 3], cue, poses, images, tested=[0, 1, 2, 3])
    assert check.replaced and check.df == 3 and sorted(check.intrinsics) == [0, 1, 2]
    assert "did not register views [3]" in check.reason
    assert check.intrinsics[1].fx == pytest.approx(cams[1].fx, rel=0.03)


#: the calibrate chain's cue on the sample scene's views 4-6, centred zoom x1-2.5, seed 4 (the
#: default pose suite): the vanishing points of view 4 were misread, fx 83 px instead of 727 px, at
#: confidence 0.69; the freed focal length of the model selection then runs off (to 0.1 px)
_TOY_ROOM_CUE = {"view_04.png": (83.36953224514045, "vanishing", 0.692),
                 "view_05.png": (450.7604338662137, "multiview", 0.253),
                 "view_06.png": (566.04020498585, "multiview", 0.272)}


@pytest.fixture(scope="module")
def toy_room_zoomed(tmp_path_factory):
    from pipelines.bench_common import make_bench_scene
    from pipelines.datasets import load_dataset

    work = tmp_path_factory.mktemp("toy_room_v3_s4")
    scene_dir, zds = make_bench_scene(load_dataset("toy_room"), [4, 5, 6], work, "centre", 1.0, 2.5, seed=4,
                                      max_side=768)
    cue = {n: {"fx": f, "fy": f, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240, "source": src,
               "confidence": conf} for n, (f, src, conf) in _TOY_ROOM_CUE.items()}
    (work / "cue.json").write_text(json.dumps(cue))
    return scene_dir, work / "cue.json", zds


def _pose_error(res, zds) -> float:
    gt = {v.name: v.cam_to_world for v in zds.views}
    return pose_error_report(list(res.cam_to_world), [gt[n] for n in res.names]).max_rel_rot_deg


def test_pipeline_replaces_a_far_cue_the_model_selection_cannot_free(toy_room_zoomed):
    """End to end, with pycolmap's real self-calibrating SfM: the cue's reconstruction is 19 deg
    off and freeing view 4's focal length from there runs off; the self-calibrated alternative
    explains the verified tracks far better, and the rebuilt reconstruction is within ~1 deg (the
    peer alone: 1.27 deg). The report keeps the cue and says what replaced it and why."""
    from dataclasses import replace

    from recon.pipeline import ReconOptions, reconstruct_dir

    scene_dir, cue_file, zds = toy_room_zoomed
    opts = ReconOptions(mesh="none", progress=False, max_side=768, intrinsics_file=cue_file)
    held, _ = reconstruct_dir(scene_dir, replace(opts, self_calibration=False))
    assert _pose_error(held, zds) > 10.0
    res, _ = reconstruct_dir(scene_dir, opts)
    check = res.info["self_calibration"]
    assert check["decision"] == "replaced" and check["statistic"] > 10 * check["chi2_threshold"]
    assert check["focal_ratio_alternative_to_cue"]["view_04.png"] > 5  # 83 px -> ~700 px
    assert _pose_error(res, zds) < 2.0
    assert set(res.sources.values()) <= {"self-calibration", "self-calibration+refined"}
    assert set(res.refine.selection["decisions"].values()) == {"replaced (self-calibration)"}
    assert res.info["cue_intrinsics"]["view_04.png"]["source"] == "vanishing"  # the cue stays on record
    f_gt = {v.name: v.intrinsics.fx for v in zds.views}
    assert res.intrinsics["view_04.png"].fx == pytest.approx(f_gt["view_04.png"], rel=0.1)


def test_judged_tracks_prefer_tracks_a_third_view_checks():
    two = [np.array([[0, k], [1, k]]) for k in range(100)]
    three = [np.array([[0, k], [1, k], [2, k]]) for k in range(100, 100 + sc.MIN_MULTI_VIEW_TRACKS)]
    used, why = sc.judged_tracks(two + three)
    assert len(used) == sc.MIN_MULTI_VIEW_TRACKS and all(len(t) == 3 for t in used) and "3+ views" in why
    used, why = sc.judged_tracks(two + three[:-1])  # too few: every track
    assert len(used) == 100 + sc.MIN_MULTI_VIEW_TRACKS - 1 and "too few" in why


def test_given_intrinsics_are_held_in_the_alternative(monkeypatch):
    """Views whose intrinsics were given (tested excludes them) keep them in the self-calibrated
    model too, and are not among the replaced ones; the df counts the questioned views only."""
    cams, poses, feats, raw, _ = _scene()
    cue = list(cams)
    cue[1] = Intrinsics(cams[1].fx * 0.5, cams[1].fy * 0.5, cams[1].cx, cams[1].cy, 320, 240)
    peer = ({k: poses[k] for k in range(4)}, {k: Intrinsics(c.fx * 1.1, c.fy * 1.1, c.cx, c.cy, 320, 240)
                                               for k, c in enumerate(cams)}, 0.0)
    monkeypatch.setattr(sc, "self_calibrated_peer", lambda images, seed=0: peer)
    images = [np.zeros((240, 320, 3), np.float32)] * 4
    check = sc.compare_with_self_calibration(feats, raw, [0, 1, 2, 3], cue, poses, images, tested=[1, 2])
    assert check.replaced and check.df == 2 and sorted(check.intrinsics) == [1, 2]
    assert check.focal_ratio[0] == pytest.approx(1.0) and check.focal_ratio[3] == pytest.approx(1.0)
    assert check.intrinsics[1].fx == pytest.approx(cams[1].fx, rel=0.01)  # anchored by the given views


def test_a_multiview_cue_falls_with_the_replaced_views_of_the_same_estimate():
    """calib's multi-view estimate is one joint adjustment: when the comparison replaces it on the
    views it could test, a view it could not test (the self-calibrating SfM missed it) is left
    with a guess; a view whose cue came from another estimator keeps it."""
    from recon.pipeline import InputView
    from recon.refinement_stage import _discredited_with_replaced

    rgb = np.zeros((240, 320, 3), np.float32)
    cam = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    views = [InputView(f"v{k}", None, rgb, cam, source) for k, source in
             enumerate(["multiview", "multiview+refined", "multiview", "vanishing", "given (file)"])]
    check = sc.SelfCalibrationCheck("replaced", intrinsics={0: cam, 2: cam})
    assert _discredited_with_replaced(views, [0, 1, 2, 3, 4], check) == [1]
    assert _discredited_with_replaced(views, [0, 2, 3, 4], check) == []  # v1 not reconstructed
    only_vanishing = sc.SelfCalibrationCheck("replaced", intrinsics={3: cam})
    assert _discredited_with_replaced(views, [0, 1, 2, 3, 4], only_vanishing) == []


def test_the_report_says_when_the_poses_are_ambiguous():
    from pipelines.report import _intrinsics_lines

    check = {"decision": "kept", "reason": "the cue explains the tracks as well", "statistic": 0.8,
             "df": 3, "chi2_threshold": 16.27,
             "pose_disagreement": {"max_rel_rot_deg": 4.52, "ambiguous": True, "per_view_deg": {}}}
    lines = _intrinsics_lines({"self_calibration": check})
    assert lines[-1].startswith("- poses of the two models differ by up to 4.52 deg") and "AMBIGUOUS" in lines[-1]
    check["pose_disagreement"] = {"max_rel_rot_deg": 0.12, "ambiguous": False, "per_view_deg": {}}
    assert "AMBIGUOUS" not in _intrinsics_lines({"self_calibration": check})[-1]
    check["pose_disagreement"] = None  # the comparison did not get as far as both adjustments
    assert not any("differ" in line for line in _intrinsics_lines({"self_calibration": check}))
    # the model selection's joint test: said only when ambiguous
    sel = {"decisions": {"a.png": "kept"}, "pose_disagreement": {"max_rel_rot_deg": 5.4, "ambiguous": True}}
    lines = _intrinsics_lines({"refinement": {"intrinsics_selection": sel}})
    assert lines[1].startswith("- AMBIGUOUS poses") and "5.40 deg" in lines[1]
    sel["pose_disagreement"]["ambiguous"] = False
    assert len(_intrinsics_lines({"refinement": {"intrinsics_selection": sel}})) == 1
