"""recon.pose_reliability: the status of a reconstruction's poses from the pipeline's own checks."""

from __future__ import annotations

import math

import pytest

from calib.camera import Intrinsics
from recon.metrics import AMBIGUOUS_POSES_DEG
from recon.pose_reliability import STATUSES, assess_pose_reliability, principal_point_angle_deg

SOURCES = {"a.png": "multiview", "b.png": "multiview+refined"}


def _pd(deg: float, ambiguous: bool) -> dict:
    return {"max_rel_rot_deg": deg, "ambiguous": ambiguous}


def _kept(**extra) -> dict:
    return {"decision": "kept", "reason": "the cue explains the tracks as well", **extra}


def test_compared_without_ambiguity_is_checked():
    rel = assess_pose_reliability(SOURCES, {"pose_disagreement": _pd(0.3, False)}, _kept(pose_disagreement=_pd(0.4, False)))
    assert rel.status == "checked" and rel.disagreement_deg is None and rel.guessed_views == []
    assert "kept" in rel.reasons[0]
    assert assess_pose_reliability(SOURCES, None, {"decision": "replaced"}).status == "checked"


def test_a_guessed_view_makes_the_poses_uncertain():
    rel = assess_pose_reliability({**SOURCES, "c.png": "prior+refined"}, None, _kept())
    assert rel.status == "uncertain" and rel.guessed_views == ["c.png"]
    assert "c.png" in rel.reasons[0] and "field-of-view prior" in rel.reasons[0]


def test_ambiguities_give_the_largest_gap_as_lower_bound():
    rel = assess_pose_reliability(SOURCES, {"pose_disagreement": _pd(2.5, True)}, _kept(pose_disagreement=_pd(4.0, True)))
    assert rel.status == "uncertain" and rel.disagreement_deg == 4.0 and len(rel.reasons) == 2
    only_selection = assess_pose_reliability(SOURCES, {"pose_disagreement": _pd(2.5, True)}, None)
    assert only_selection.status == "uncertain" and only_selection.disagreement_deg == 2.5
    # a gap the test did not call ambiguous (one model clearly better) is no reason
    assert assess_pose_reliability(SOURCES, None, _kept(pose_disagreement=_pd(30.0, False))).status == "checked"


def test_a_replaced_cue_takes_its_selection_ambiguity_with_it():
    rel = assess_pose_reliability(SOURCES, {"pose_disagreement": _pd(3.0, True)},
                                  {"decision": "replaced", "pose_disagreement": _pd(6.0, False)})
    assert rel.status == "checked" and rel.disagreement_deg is None


def test_unchecked_says_why():
    not_run = {"decision": "not run", "reason": "the self-calibrating SfM did not register views [0, 1]"}
    assert assess_pose_reliability(SOURCES, None, not_run).reasons == [not_run["reason"]]
    off = assess_pose_reliability(SOURCES, None, None, self_calibration_enabled=False)
    assert off.status == "unchecked" and "off" in off.reasons[0]
    given = assess_pose_reliability({"a.png": "given (ground truth)", "b.png": "file"}, None, None)
    assert given.status == "unchecked" and "given" in given.reasons[0]
    assert assess_pose_reliability(SOURCES, None, None).status == "unchecked"
    assert set(STATUSES) == {"checked", "unchecked", "uncertain"}


def test_principal_point_angle_is_exact():
    cam = Intrinsics(fx=500.0, fy=500.0, cx=319.5 + 300.0, cy=239.5 + 400.0, width=640, height=480)
    assert principal_point_angle_deg(cam) == pytest.approx(math.degrees(math.atan(500.0 / 500.0)), abs=1e-12)
    assert principal_point_angle_deg(Intrinsics.centred(500.0, 640, 480)) == 0.0


def test_a_principal_point_far_off_centre_makes_the_poses_uncertain():
    f = 800.0
    just_below = f * math.tan(math.radians(0.99 * AMBIGUOUS_POSES_DEG))
    just_above = f * math.tan(math.radians(1.01 * AMBIGUOUS_POSES_DEG))
    near = Intrinsics(fx=f, fy=f, cx=319.5 + just_below, cy=239.5, width=640, height=480)
    far = Intrinsics(fx=f, fy=f, cx=319.5, cy=239.5 - just_above, width=640, height=480)
    centred = Intrinsics.centred(f, 640, 480)
    assert assess_pose_reliability(SOURCES, None, _kept(), intrinsics={"a.png": near, "b.png": centred}).status == "checked"
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics={"a.png": centred, "b.png": far})
    assert rel.status == "uncertain" and "b.png: 1.0 deg" in rel.reasons[0]
    # a principal point that was given is not questioned
    given = {"a.png": "given", "b.png": "file"}
    assert assess_pose_reliability(given, None, None, intrinsics={"a.png": far, "b.png": far}).status == "unchecked"


def test_checked_poses_say_when_they_rest_on_centred_principal_points():
    f = 800.0
    centred = Intrinsics.centred(f, 640, 480)
    off = Intrinsics(fx=f, fy=f, cx=319.5 + 3.0, cy=239.5, width=640, height=480)  # within AMBIGUOUS_POSES_DEG
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics={"a.png": centred, "b.png": centred})
    assert rel.status == "checked" and len(rel.reasons) == 2 and "(every view)" in rel.reasons[1]
    rel = assess_pose_reliability(SOURCES, None, {"decision": "replaced"}, intrinsics={"a.png": centred, "b.png": off})
    assert rel.status == "checked" and "(a.png)" in rel.reasons[1] and "does not test" in rel.reasons[1]
    assert len(assess_pose_reliability(SOURCES, None, _kept(), intrinsics={"a.png": off, "b.png": off}).reasons) == 1
    assert len(assess_pose_reliability(SOURCES, None, _kept()).reasons) == 1  # no intrinsics: nothing to say
    # a given principal point at the centre is not an assumption of the comparison
    given = {"a.png": "given", "b.png": "multiview"}
    rel = assess_pose_reliability(given, None, _kept(), intrinsics={"a.png": centred, "b.png": centred})
    assert "(b.png)" in rel.reasons[1]


def test_a_skipped_bundle_adjustment_makes_the_poses_uncertain():
    why = "too few consistent tracks to refine (3)"
    rel = assess_pose_reliability(SOURCES, None, None, refinement_failure=why)
    assert rel.status == "uncertain" and why in rel.reasons[0] and "not refined" in rel.reasons[0]
    assert assess_pose_reliability(SOURCES, None, None, refinement_failure=None).status == "unchecked"


def _pp_test(view: str, rejected: bool, gap_deg: float, shift_px: float = 40.0) -> dict:
    return {"view": view, "statistic": 120.0 if rejected else 3.0, "chi2_threshold": 18.0, "df": 3,
            "rejected": rejected, "shift_px": shift_px, "focal_change": 0.01, "pose_gap_deg": gap_deg}


def test_a_held_principal_point_the_tracks_reject_makes_the_poses_uncertain_where_it_moves_them():
    centred = Intrinsics.centred(800.0, 640, 480)
    cams = {"a.png": centred, "b.png": centred}
    disputed = {"tests": [_pp_test("a.png", True, 3.2), _pp_test("b.png", False, 0.2)]}
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams, principal_points=disputed)
    assert rel.status == "uncertain" and rel.disagreement_deg == 3.2
    assert len(rel.reasons) == 1 and "a.png: freed, it moves 40 px and the poses by 3.2 deg" in rel.reasons[0]
    # the larger of the gaps is reported, whichever check found it
    both = assess_pose_reliability(SOURCES, {"pose_disagreement": _pd(2.5, True)}, _kept(), intrinsics=cams,
                                   principal_points=disputed)
    assert both.disagreement_deg == 3.2 and len(both.reasons) == 2
    # rejected, or not, but freed the poses barely move: nothing the poses rest on
    for tests in ([_pp_test("a.png", True, 0.6)], [_pp_test("a.png", False, 0.9)]):
        rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams, principal_points={"tests": tests})
        assert rel.status == "checked"


def test_a_principal_point_the_tracks_do_not_determine_makes_the_poses_uncertain_where_it_moves_them():
    """Not rejected, but freed it fits as well with poses 5 deg apart: the same tie as in the two
    comparisons, whose disagreement is the scale of what the tracks leave open."""
    centred = Intrinsics.centred(800.0, 640, 480)
    cams = {"a.png": centred, "b.png": centred}
    tied = {"tests": [_pp_test("a.png", False, 5.0, shift_px=120.0), _pp_test("b.png", False, 0.3)]}
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams, principal_points=tied)
    assert rel.status == "uncertain" and rel.disagreement_deg == 5.0 and len(rel.reasons) == 1
    assert "fit a freed principal point as well as the held one" in rel.reasons[0]
    assert "a.png: it moves 120 px and the poses by 5.0 deg" in rel.reasons[0] and "b.png" not in rel.reasons[0]
    # beside a rejected one, each is named under its own reason; the larger gap is reported
    both = {"tests": [_pp_test("a.png", False, 5.0), _pp_test("b.png", True, 2.0)]}
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams, principal_points=both)
    assert rel.status == "uncertain" and rel.disagreement_deg == 5.0 and len(rel.reasons) == 2
    assert "b.png: freed" in rel.reasons[0] and "a.png: it moves" in rel.reasons[1]


def test_checked_poses_name_the_principal_points_tested_and_those_left_untested():
    centred = Intrinsics.centred(800.0, 640, 480)
    cams = {"a.png": centred, "b.png": centred}
    rel = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams,
                                  principal_points={"tests": [_pp_test("a.png", False, 0.3)]})
    assert rel.status == "checked" and len(rel.reasons) == 3
    assert "principal points of a.png were tested on the tracks" in rel.reasons[1]
    assert "(b.png)" in rel.reasons[2] and "does not test" in rel.reasons[2]
    every = assess_pose_reliability(SOURCES, None, _kept(), intrinsics=cams,
                                    principal_points={"tests": [_pp_test("a.png", False, 0.3),
                                                                _pp_test("b.png", True, 0.4)]})
    assert len(every.reasons) == 2 and "a.png, b.png" in every.reasons[1]
