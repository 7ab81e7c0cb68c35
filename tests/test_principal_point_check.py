"""recon.principal_point_check: held principal points tested on the final model's tracks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.camera import Intrinsics
from recon.principal_point_check import check_held_principal_points
from recon.refine import refine_poses
from tests.test_model_selection import _scene, _shift_pp


def _check(cams_held, poses, feats, geos, views=None, candidates=None):
    views = list(range(len(cams_held))) if views is None else views
    fixed = refine_poses(poses, cams_held, feats, geos, views=views)
    assert fixed.ok
    return check_held_principal_points(fixed, cams_held, feats, views, views if candidates is None else candidates)


def test_right_principal_points_are_not_rejected_and_barely_move_the_poses():
    cams, poses, feats, geos = _scene(seed=1)
    check = _check(list(cams), poses, feats, geos)
    assert [t.view for t in check.tests] == [0, 1, 2, 3, 4]
    assert not check.rejected
    for t in check.tests:
        assert t.test.df == 3
        assert t.test.statistic < t.test.threshold
        assert t.shift_px < 5.0
        assert t.pose_gap_deg < 0.3


def test_a_principal_point_held_40_px_from_the_truth_is_rejected_and_found():
    cams, poses, feats, geos = _scene(seed=2)
    held = list(cams)
    held[2] = _shift_pp(cams[2], -32.0, 24.0)  # the camera's principal point is 40 px from where it is held
    # the camera turned so that its held principal point fits, as the alignment would have placed it
    # (a principal-point shift d is nearly a rotation by d / f)
    f = cams[2].fx
    turn = Rotation.from_rotvec([24.0 / f, 0, 0]).as_matrix() @ Rotation.from_rotvec([0, 32.0 / f, 0]).as_matrix()
    start = [T.copy() for T in poses]
    start[2][:3, :3] = poses[2][:3, :3] @ turn.T
    check = _check(held, start, feats, geos)
    rejected = [t.view for t in check.rejected]
    assert rejected == [2]
    t = next(t for t in check.tests if t.view == 2)
    assert t.shift_px == pytest.approx(40.0, abs=6.0)  # the tracks ask for (most of) the true shift back
    assert t.pose_gap_deg > 3.0  # the poses rest on it: about the 6 deg turn the held point cost view 2
    assert all(u.pose_gap_deg < 0.5 for u in check.tests if u.view != 2)
    # a Bonferroni-corrected level over the five views tested
    assert t.test.threshold > 16.27  # chi2(3, 0.999)


def test_two_views_leave_every_principal_point_untested():
    cams, poses, feats, geos = _scene(n_views=2, seed=0)
    check = _check(list(cams), poses, feats, geos)
    assert not check.tests
    assert set(check.untested) == {0, 1}
    assert all("do not determine" in why for why in check.untested.values())


def test_only_the_candidates_are_tested_and_the_report_names_them():
    cams, poses, feats, geos = _scene(seed=4)
    check = _check(list(cams), poses, feats, geos, candidates=[1, 3])
    assert [t.view for t in check.tests] == [1, 3]
    js = check.to_json({k: f"v{k}.png" for k in range(5)})
    assert [t["view"] for t in js["tests"]] == ["v1.png", "v3.png"]
    assert set(js["tests"][0]) >= {"statistic", "chi2_threshold", "rejected", "shift_px", "pose_gap_deg"}
    assert isinstance(js["tests"][0]["rejected"], bool)


def test_a_bundle_without_tracks_tests_nothing():
    from recon.refine import RefineResult

    cam = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    empty = RefineResult([np.eye(4)] * 3, np.zeros((0, 3)), [])
    check = check_held_principal_points(empty, [cam] * 3, [None] * 3, [0, 1, 2], [0, 1, 2])
    assert not check.tests and check.untested == {0: "too few tracks", 1: "too few tracks", 2: "too few tracks"}


def test_the_sample_scene_frees_the_principal_point_its_cue_held_at_the_centre():
    """End to end on four views of the sample scene, with the true focal lengths as an estimated cue
    whose principal points are all at the centre: view_03's true one is 5.8 px off (164.5, 116.5).
    The tracks reject the held one, the pipeline frees it to within 2 px of the truth, and the views
    whose principal point is at the centre keep theirs."""
    import json
    from pathlib import Path

    from calib.auto import CalibrationResult
    from recon.metrics import pose_error_report
    from recon.pipeline import ReconOptions, reconstruct

    toy = Path(__file__).resolve().parents[1] / "data_samples" / "toy_room"
    if not (toy / "gt" / "cameras.json").is_file():
        pytest.skip("data_samples/toy_room is absent (make_sample_scene)")
    gt = json.loads((toy / "gt" / "cameras.json").read_text())["images"]
    names = ["view_03.png", "view_04.png", "view_05.png", "view_06.png"]
    cue = {}
    for n in names:
        k = Intrinsics.from_dict(gt[n]["intrinsics"])
        cue[n] = CalibrationResult(n, Intrinsics.centred(k.fx, k.width, k.height), "multiview", 0.9)
    rec = reconstruct([toy / "images" / n for n in names], intrinsics=cue, options=ReconOptions(align_side=160))
    decisions = rec.refine.selection["decisions"]
    assert decisions["view_03.png"] == "refined (focal + principal point: the tracks reject the held principal point)"
    assert decisions["view_04.png"] == decisions["view_05.png"] == "kept"
    true_pp = np.array([gt["view_03.png"]["intrinsics"]["cx"], gt["view_03.png"]["intrinsics"]["cy"]])
    got = rec.intrinsics["view_03.png"]
    assert np.linalg.norm([got.cx - true_pp[0], got.cy - true_pp[1]]) < 2.0 < 5.0 < np.linalg.norm(true_pp - [159.5, 119.5])
    steps = rec.refine.selection["principal_point_steps"]
    first = {t["view"]: t for t in steps[0]["tests"]}
    assert first["view_03.png"]["rejected"] and first["view_03.png"]["statistic"] > 2 * first["view_03.png"]["chi2_threshold"]
    assert not steps[-1]["tests"] or not any(t["rejected"] for t in steps[-1]["tests"])
    # the final model's check: the centred views' principal points are not rejected, barely moved
    final = {t["view"]: t for t in rec.info["principal_point_check"]["tests"]}
    assert set(final) == {"view_04.png", "view_05.png"}
    assert not any(t["rejected"] for t in final.values()) and all(t["shift_px"] < 2.0 for t in final.values())
    pe = pose_error_report(rec.poses, {n: np.asarray(gt[n]["cam_to_world"]) for n in names})
    assert pe.max_rel_rot_deg < 0.5
    assert {"principal_point_check_s", "free_principal_points_s"} <= set(rec.timings)


def _turned(poses, cams, view, dx, dy):
    """The poses with `view` turned so that a principal point held (dx, dy) px off its true one fits
    (a shift d is nearly a rotation by d / f), as the alignment would have placed it."""
    f = cams[view].fx
    turn = Rotation.from_rotvec([dy / f, 0, 0]).as_matrix() @ Rotation.from_rotvec([0, -dx / f, 0]).as_matrix()
    out = [T.copy() for T in poses]
    out[view][:3, :3] = poses[view][:3, :3] @ turn.T
    return out


def test_forward_selection_frees_the_wrong_principal_points_worst_first_and_no_other():
    from recon.metrics import pose_error_report
    from recon.principal_point_check import free_rejected_principal_points

    cams, poses, feats, geos = _scene(seed=2)
    held = list(cams)
    held[2] = _shift_pp(cams[2], -32.0, 24.0)  # 40 px off
    held[4] = _shift_pp(cams[4], 15.0, -12.0)  # 19 px off
    start = _turned(_turned(poses, cams, 2, -32.0, 24.0), cams, 4, 15.0, -12.0)
    fixed = refine_poses(start, held, feats, geos)
    assert fixed.ok and min(fixed.per_view_observations) > 100
    freed = free_rejected_principal_points(fixed, held, feats, list(range(5)), list(range(5)))
    assert freed.views == [2, 4]  # the worse one first
    for v in (2, 4):
        got, true = freed.intrinsics[v], cams[v]
        assert np.hypot(got.cx - true.cx, got.cy - true.cy) < 2.0
        assert got.fx == pytest.approx(true.fx, rel=0.01)
    for v in (0, 1, 3):
        assert freed.intrinsics[v] == held[v]
    assert not freed.steps[-1].rejected  # the last step found nothing more to free
    # what the status reads: every view still held, with its latest test, none rejected
    last = freed.last_tests()
    assert [t.view for t in last.tests] == [0, 1, 3] and not last.rejected and not last.untested
    before = pose_error_report(fixed.cam_to_world, poses).max_rel_rot_deg
    after = pose_error_report(freed.cam_to_world, poses).max_rel_rot_deg
    assert after < 0.3 < 2.0 < before


def test_forward_selection_frees_nothing_where_the_held_principal_points_are_right():
    from recon.principal_point_check import free_rejected_principal_points

    cams, poses, feats, geos = _scene(seed=1)
    fixed = refine_poses(poses, cams, feats, geos)
    freed = free_rejected_principal_points(fixed, list(cams), feats, list(range(5)), list(range(5)))
    assert freed.views == [] and len(freed.steps) == 1
    assert freed.intrinsics == list(cams)
