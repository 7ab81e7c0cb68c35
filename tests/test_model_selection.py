"""recon.model_selection: a wrong intrinsic cue is detected and freed, a right one is kept."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon.features import Features, TwoViewGeometry
from recon.metrics import pose_disagreement, pose_error_report
from recon.model_selection import chi2_threshold, cue_suspects, intrinsics_identifiable, select_intrinsics
from recon.refine import refine_poses
from tests.recon_synthetic import look_at


def _scene(n_views=5, n_points=500, noise_px=0.3, seed=0):
    """Square-pixel cameras (different focal lengths, off-centre principal points) on an arc
    observing random points; features are the noisy projections, every pair matched."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2.5, -1.5, 4], [2.5, 1.5, 8], (n_points, 3))
    cams, poses, feats = [], [], []
    for k in range(n_views):
        f = 300.0 + 35 * k
        cams.append(Intrinsics(f, f, 159.5 + 5 * (k % 2), 119.5 - 4 * (k % 3), 320, 240))
        poses.append(look_at([-1.2 + 0.6 * k, 0.15 * k, 0.25 * (k % 2)], [0, 0, 6]))
        Pc = (X - poses[k][:3, 3]) @ poses[k][:3, :3]
        uv = cams[k].project(Pc) + rng.normal(0, noise_px, (n_points, 2))
        feats.append(Features(uv, np.zeros((n_points, 128), np.float32), np.ones(n_points, np.float32), (320, 240)))
    idx = np.arange(n_points)
    geos = {}
    for a in range(n_views):
        for b in range(a + 1, n_views):
            m = np.stack([idx, idx], 1)[rng.random(n_points) < 0.85]
            geos[(a, b)] = TwoViewGeometry(True, matches=m, num_matches=len(m), num_inliers=len(m))
    return cams, poses, feats, geos


def _with_focal(cam: Intrinsics, factor: float) -> Intrinsics:
    return Intrinsics(cam.fx * factor, cam.fy * factor, cam.cx, cam.cy, cam.width, cam.height)


def _select(cue, poses, feats, geos, suspects=None, **kw):
    from recon.refine import build_tracks

    fixed = refine_poses(poses, cue, feats, geos)
    assert fixed.ok
    return fixed, select_intrinsics(fixed, cue, feats, list(range(len(cue))), suspects=suspects,
                                    all_tracks=build_tracks(len(cue), geos), **kw)


def test_chi2_threshold_matches_tables():
    assert chi2_threshold(1) == pytest.approx(10.828, abs=1e-3)
    assert chi2_threshold(5) == pytest.approx(20.515, abs=1e-3)


def test_chi2_threshold_is_scipy_stats_quantile_to_the_bit():
    from scipy.stats import chi2

    for level in (0.95, 0.99, 0.999):
        for df in range(1, 41):
            assert chi2_threshold(df, level) == float(chi2.ppf(level, df))
    assert chi2_threshold(0) == chi2_threshold(1)  # df floored at 1


@pytest.mark.parametrize("seed", [0, 1])
def test_correct_intrinsics_are_kept(seed):
    cams, poses, feats, geos = _scene(seed=seed)
    _, sel = _select(cams, poses, feats, geos)
    assert sel.model == "cue fixed"
    assert set(sel.decisions.values()) == {"kept"}
    freeing = [t for t in sel.tests if not t.smaller.startswith("principal points centred")]
    assert freeing and all(not t.accepted and t.statistic < t.threshold for t in freeing)
    # view 2's principal point is 8 px (6.7 %) off centre: the tracks support it against the centre
    assert all(t.accepted for t in sel.tests if t.smaller.startswith("principal points centred"))
    assert [sel.intrinsics[k].fx for k in range(5)] == [c.fx for c in cams]
    assert sel.sigma_px == pytest.approx(0.3, rel=0.15)  # the synthetic noise per coordinate
    # the cue's poses and those with every focal length free: the same up to what the common drift
    # of five free focal lengths along focal/depth turns them (0.33 deg in seed 0), not ambiguous
    assert sel.pose_disagreement.max_rel_rot_deg < 0.5 and not sel.pose_disagreement.ambiguous
    assert set(sel.pose_disagreement.per_view_deg) == set(range(5))
    assert sel.to_json()["pose_disagreement"]["max_rel_rot_deg"] == sel.pose_disagreement.max_rel_rot_deg


def test_a_15_percent_wrong_focal_is_detected_and_fixed():
    cams, poses, feats, geos = _scene()
    cue = list(cams)
    cue[2] = _with_focal(cams[2], 0.85)
    fixed, sel = _select(cue, poses, feats, geos)
    focal_test = sel.tests[0]
    assert focal_test.accepted and focal_test.statistic > 10 * focal_test.threshold
    assert max(focal_test.per_view_statistic, key=focal_test.per_view_statistic.get) == 2
    assert sel.decisions[2].startswith("refined")
    assert [sel.decisions[k] for k in (0, 1, 3, 4)] == ["kept"] * 4  # forward selection frees view 2 only
    assert sel.intrinsics[2].fx == pytest.approx(cams[2].fx, rel=0.01)
    for k in (0, 1, 3, 4):  # correct views stay at the truth (noise level)
        assert sel.intrinsics[k].fx == pytest.approx(cams[k].fx, rel=0.01)
    before = pose_error_report(fixed.cam_to_world, poses)
    after = pose_error_report(sel.cam_to_world, poses)
    assert after.max_rel_rot_deg < 0.12 and after.max_rel_rot_deg < 0.3 * before.max_rel_rot_deg
    assert sel.per_view[2]["focal_change"] == pytest.approx(1 / 0.85 - 1, abs=0.015)
    # the wrong focal bends the cue's poses away from the freed model's, but the joint test rejected
    # the cue: a detected error, not an ambiguity
    assert sel.pose_disagreement.max_rel_rot_deg > 0.2 and not sel.pose_disagreement.ambiguous
    # the joint test's two models, kept for the benchmarks: the cue held (view 2 at its wrong focal)
    # and every focal freed (view 2 back near the truth); their poses are the ones compared above
    held, free = sel.joint_models["cue fixed"], sel.joint_models["focal free"]
    assert [c.fx for c in held[0]] == [c.fx for c in cue]
    assert free[0][2].fx == pytest.approx(cams[2].fx, rel=0.03)
    assert pose_disagreement(dict(enumerate(held[1])), dict(enumerate(free[1]))).max_rel_rot_deg == pytest.approx(
        sel.pose_disagreement.max_rel_rot_deg, abs=1e-9)


def test_suspect_views_are_tested_on_their_own():
    cams, poses, feats, geos = _scene(seed=2)
    cue = list(cams)
    cue[4] = _with_focal(cams[4], 0.98)  # 2 %: below what the joint test over 5 views sees?
    _, sel = _select(cue, poses, feats, geos, suspects={4: "vanishing focal differs by +2.0 %"})
    joint = sel.tests[0]
    assert joint.views == [0, 1, 2, 3, 4]
    if not joint.accepted:  # then the suspect view alone is tested with df = 1
        assert sel.tests[1].views == [4] and sel.tests[1].df == 1
    assert sel.decisions[4].startswith("refined")
    assert sel.intrinsics[4].fx == pytest.approx(cams[4].fx, rel=0.01)
    assert sel.per_view[4]["suspect"].startswith("vanishing")


def test_cue_suspects_from_estimator_disagreement_and_confidence():
    cand = {0: {"multiview": {"intrinsics": {"fx": 1000.0}, "confidence": 0.8},
                "vanishing": {"intrinsics": {"fx": 1150.0}, "confidence": 0.6},
                "prior": {"intrinsics": {"fx": 700.0}, "confidence": 0.05}},
            1: {"multiview": {"intrinsics": {"fx": 900.0}, "confidence": 0.9},
                "vanishing": {"intrinsics": {"fx": 910.0}, "confidence": 0.6}},
            2: {"multiview": {"intrinsics": {"fx": 900.0}, "confidence": 0.3}}}
    s = cue_suspects(cand, {0: "multiview", 1: "multiview", 2: "multiview"}, {0: 0.8, 1: 0.9, 2: 0.3})
    assert set(s) == {0, 2}
    assert "+15.0 %" in s[0] and "confidence 0.30" in s[2]


def test_a_cue_within_its_claimed_sigma_is_kept_and_a_far_one_is_not():
    from recon.model_selection import cue_focal_sigma

    assert cue_focal_sigma("given (ground truth)", 1.0) == 0.0
    assert cue_focal_sigma("multiview", 0.9) == 0.0
    assert cue_focal_sigma("multiview", 0.4) == pytest.approx(0.02 * np.sqrt((0.9 / 0.4) ** 2 - 1))
    cams, poses, feats, geos = _scene(seed=1)
    cue = list(cams)
    cue[3] = _with_focal(cams[3], 0.97)  # 3 % off, the cue claims 4 %
    fixed = refine_poses(poses, cue, feats, geos)
    plain = select_intrinsics(fixed, cue, feats, list(range(5)))
    assert plain.decisions[3].startswith("refined")  # the tracks alone reject an exact 3 % error
    aware = select_intrinsics(fixed, cue, feats, list(range(5)), cue_sigma={k: 0.04 for k in range(5)})
    assert aware.decisions[3] == "kept"
    step = aware.tests[1]
    assert step.cue_sigma == 0.04 and step.statistic < step.threshold < step.statistic_tracks_only
    cue[3] = _with_focal(cams[3], 0.85)  # 15 % off, claims 1 %
    fixed = refine_poses(poses, cue, feats, geos)
    far = select_intrinsics(fixed, cue, feats, list(range(5)), cue_sigma={k: 0.01 for k in range(5)})
    assert [k for k, d in far.decisions.items() if d != "kept"] == [3]
    assert far.intrinsics[3].fx == pytest.approx(cams[3].fx, rel=0.01)


def _shift_pp(cam: Intrinsics, dx: float, dy: float) -> Intrinsics:
    return Intrinsics(cam.fx, cam.fy, cam.cx + dx, cam.cy + dy, cam.width, cam.height)


def test_a_wrong_principal_point_is_freed_and_a_true_off_centre_one_kept():
    cams, poses, feats, geos = _scene(seed=3)
    cue = list(cams)
    cue[1] = _shift_pp(_with_focal(cams[1], 0.93), 30.0, -20.0)  # the castle failure: pp far off, focal short
    fixed, sel = _select(cue, poses, feats, geos)
    assert sel.decisions[1].startswith(("replaced", "refined"))
    assert abs(sel.intrinsics[1].cx - cams[1].cx) < 8 and abs(sel.intrinsics[1].cy - cams[1].cy) < 8
    assert sel.intrinsics[1].fx == pytest.approx(cams[1].fx, rel=0.02)
    assert pose_error_report(sel.cam_to_world, poses).max_rel_rot_deg < pose_error_report(fixed.cam_to_world,
                                                                                          poses).max_rel_rot_deg
    # a principal point that really is off centre (a cropped photo) and given right is kept
    truth = list(cams)
    truth[1] = _shift_pp(cams[1], 45.0, -30.0)
    _, poses2, feats2, geos2 = _scene(seed=3)
    rng = np.random.default_rng(5)
    X = rng.uniform([-2.5, -1.5, 4], [2.5, 1.5, 8], (500, 3))
    for k in range(5):
        Pc = (X - poses2[k][:3, 3]) @ poses2[k][:3, :3]
        feats2[k].keypoints[:] = truth[k].project(Pc) + rng.normal(0, 0.3, (500, 2))
    _, kept = _select(truth, poses2, feats2, geos2)
    assert kept.decisions[1] == "kept"
    centring = [t for t in kept.tests if t.smaller.startswith("principal points centred")]
    assert centring and centring[0].accepted  # the tracks support the off-centre principal point


def test_the_selection_tests_against_the_cue_precision_not_its_corroborated_confidence():
    """calib.auto reports an uncorroborated multi-view estimate at 0.6 of its precision's
    confidence; the selection's claimed sigma comes from that precision (precision_confidence)."""
    from recon.pipeline import InputView
    from recon.refinement_stage import _precision_confidence

    view = InputView("a.png", None, np.zeros((4, 4, 3)), source="multiview+refined", confidence=0.51,
                     candidates={"multiview": {"intrinsics": {"fx": 900.0}, "confidence": 0.51,
                                               "precision_confidence": 0.85}})
    assert _precision_confidence(view) == pytest.approx(0.85)
    plain = InputView("b.png", None, np.zeros((4, 4, 3)), source="vanishing", confidence=0.6,
                      candidates={"vanishing": {"intrinsics": {"fx": 900.0}, "confidence": 0.6}})
    assert _precision_confidence(plain) == pytest.approx(0.6)


def test_identifiability_counts_the_known_intrinsics_against_the_metric_upgrade():
    # self-calibration counting: sum of known parameters >= 8 (5 held, 4 focal free, 2 all free)
    assert intrinsics_identifiable(2, [0, 1], [])  # Bougnoux: two focal lengths from two views (8)
    assert not intrinsics_identifiable(2, [], [1])  # one held + one with its principal point free: 7
    assert intrinsics_identifiable(3, [], [1])  # 5 + 5 + 2
    assert not intrinsics_identifiable(3, [], [0, 1, 2])  # every view free: 6, four views are needed
    assert intrinsics_identifiable(4, [], [0, 1, 2, 3])
    assert intrinsics_identifiable(3, [0, 2], [1])  # 4 + 2 + 4


def test_two_views_never_free_a_principal_point():
    """With two views the tracks cannot determine a principal point (a one-parameter family fits
    as well): even where they reject the cue, the principal points are not tested, and held."""
    cams, poses, feats, geos = _scene(n_views=2, n_points=600, seed=4)
    cue = list(cams)
    cue[1] = _shift_pp(_with_focal(cams[1], 0.9), 12.0, -9.0)
    _, sel = _select(cue, poses, feats, geos)
    assert sel.tests[0].accepted and sel.tests[0].statistic > 10 * sel.tests[0].threshold
    assert not any(t.larger.startswith("focal + principal point") for t in sel.tests)
    assert all("principal point" not in d for d in sel.decisions.values())
    assert [(c.cx, c.cy) for c in sel.intrinsics] == [(c.cx, c.cy) for c in cue]
    freed = [v for v, d in sel.decisions.items() if d.startswith("refined")]
    assert freed and all(sel.per_view[v]["principal_point"].startswith("not tested: 2 views") for v in freed)
    # three views: 5 + 5 + 2 known parameters, the principal point of a rejected view is tested
    cams3, poses3, feats3, geos3 = _scene(n_views=3, n_points=600, seed=4)
    cue3 = list(cams3)
    cue3[1] = _shift_pp(_with_focal(cams3[1], 0.9), 12.0, -9.0)
    _, sel3 = _select(cue3, poses3, feats3, geos3)
    assert any(t.larger.startswith("focal + principal point") for t in sel3.tests)


def test_a_freed_focal_length_has_run_off_when_it_leaves_the_range_of_the_cue():
    """Each model starts from the one chosen before it, but run-off is judged against the cue:
    a fit that lands 20x from the cue is no fit, even if its own start was already far off."""
    from recon.model_selection import FOCAL_RANGE, _fit
    from recon.refine import build_tracks, triangulate_tracks

    cams, poses, feats, geos = _scene(n_views=3, seed=6)
    fixed = refine_poses(poses, cams, feats, geos)
    tracks = build_tracks(3, geos)
    kept, _ = triangulate_tracks(tracks, feats, cams, fixed.cam_to_world, max_error_px=4.0)
    assert FOCAL_RANGE < 20
    far_cue = list(cams)
    far_cue[1] = _with_focal(cams[1], 1 / 20)  # the cue 20x short; the start (the truth) is not
    args = ("focal free (views [1])", kept, fixed, feats, list(cams), [1], True, False, 1)
    assert _fit(*args) is not None  # judged against its own start: a fit
    assert _fit(*args, reference=far_cue) is None  # judged against the cue: run off
    assert _fit(*args, reference=list(cams)) is not None
