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


def test_the_sample_scene_finds_the_principal_point_its_cue_held_at_the_centre():
    """End to end on four views of the sample scene, with the true focal lengths as an estimated cue
    whose principal points are all at the centre: view_03's true one is 5.8 px off (164.5, 116.5).
    The check on the final model asks for it back, and the report carries the test."""
    import json
    from pathlib import Path

    from calib.auto import CalibrationResult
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
    tests = {t["view"]: t for t in rec.info["principal_point_check"]["tests"]}
    assert "view_03.png" in tests and "view_05.png" in tests
    t3 = tests["view_03.png"]
    true_pp = np.array([gt["view_03.png"]["intrinsics"]["cx"], gt["view_03.png"]["intrinsics"]["cy"]])
    freed = np.array([t3["freed_intrinsics"]["cx"], t3["freed_intrinsics"]["cy"]])
    assert t3["rejected"] and t3["statistic"] > 2 * t3["chi2_threshold"]
    assert np.linalg.norm(freed - true_pp) < 2.0 < 5.0 < np.linalg.norm(true_pp - [159.5, 119.5])
    # view_05's principal point is at the centre, as held: not rejected, barely moved
    assert not tests["view_05.png"]["rejected"] and tests["view_05.png"]["shift_px"] < 2.0
    assert "principal_point_check_s" in rec.timings
