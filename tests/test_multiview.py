"""Multi-view self-calibration: real Herz-Jesu views against ground truth (a small fast set and the
issue's targets, slow), known cameras as anchors, and bad input (one image, blank or unrelated
images) reported with a reason instead of an answer."""

from __future__ import annotations

import numpy as np
import pytest

from calib.metrics import intrinsics_errors
from calib.multiview import MultiViewOptions, calibrate_multiview

FAST = MultiViewOptions(max_side=800, max_features=2000)


@pytest.fixture(scope="module")
def herzjesu(shared_datasets):
    from pipelines.datasets import load_herzjesu

    return load_herzjesu()


def test_three_downscaled_views(herzjesu):
    views = herzjesu.views[:3]
    res = calibrate_multiview([v.path for v in views], FAST)
    assert not res.unconstrained
    for k, view in enumerate(views):
        est = res.intrinsics[k]
        assert (est.width, est.height) == (3072, 2048)  # answered in the input frame
        assert intrinsics_errors(est, view.intrinsics).e_f < 0.02
        assert 0.0 < res.confidence[k] <= 1.0 and np.isfinite(res.focal_sigma_rel[k])
        assert res.cam_from_world[k].shape == (4, 4)
    assert res.stats["n_points"] > 200 and res.stats["rms_px"] < 1.0
    assert len(res.pair_focals[0]) >= 1  # the Bougnoux estimates are reported


def test_two_views_suffice(herzjesu):
    views = [herzjesu.views[2], herzjesu.views[5]]
    res = calibrate_multiview([v.path for v in views], MultiViewOptions(max_side=1200, max_features=3000))
    for k, view in enumerate(views):
        assert intrinsics_errors(res.intrinsics[k], view.intrinsics).e_f < 0.03
        assert not res.principal_point_estimated[k]  # fewer than 4 views: the centre is kept


def test_known_camera_anchors_the_others(herzjesu):
    views = herzjesu.views[:3]
    known = {1: views[1].intrinsics}
    res = calibrate_multiview([v.path for v in views], FAST, known=known)
    assert res.intrinsics[1] == views[1].intrinsics and res.confidence[1] == 1.0
    for k in (0, 2):
        assert intrinsics_errors(res.intrinsics[k], views[k].intrinsics).e_f < 0.03


def test_single_image_is_not_constrained(herzjesu):
    res = calibrate_multiview([herzjesu.views[0].path], FAST)
    assert res.intrinsics == [None] and "at least two" in res.unconstrained[0]


def test_blank_and_unrelated_images_get_reasons(herzjesu, shared_datasets):
    blank = np.full((400, 600, 3), 0.4, np.float32)
    res = calibrate_multiview([blank, blank.copy()], FAST)
    assert res.intrinsics == [None, None]
    assert all("features" in res.unconstrained[k] for k in (0, 1))
    board = shared_datasets / "opencv_chessboard_left" / "left01.jpg"
    res = calibrate_multiview([herzjesu.views[0].path, board], FAST)
    assert res.intrinsics == [None, None]
    assert all("verified matches" in res.unconstrained[k] or "features" in res.unconstrained[k] for k in (0, 1))


def test_to_json(herzjesu):
    import json

    res = calibrate_multiview([herzjesu.views[0].path, np.zeros((50, 50))], FAST)
    data = json.loads(json.dumps(res.to_json()))
    assert data["intrinsics"] == [None, None] and set(data["unconstrained"]) == {"0", "1"}


def test_biased_line_terms_do_not_move_centred_principal_points(herzjesu, tmp_path):
    """Views 3-6, centred zoom (seed 3): the facade's line segments alone pull every principal point
    50-90 px down and every focal length 10-11 % short (a common mode the Wald test accepts); the
    tracks explain the images as well with the centre, so the centre is kept and e_f stays small."""
    from pipelines.datasets import zoom_dataset

    ds = zoom_dataset(herzjesu, tmp_path, mode="centre", seed=3, views=[3, 4, 5, 6], max_side=1024)
    res = calibrate_multiview([v.path for v in ds.views])
    errs = _errors(ds, res)
    assert max(e.e_f for e in errs) <= 0.02
    assert not any(res.principal_point_estimated)
    check = res.stats["principal_point_check"]
    assert check["kept_estimated"] is False and check["tracks_cost_centre_px2"] <= check["tracks_cost_estimated_px2"] + check["margin_px2"]


def test_two_view_false_matches_do_not_move_a_principal_point(shared_datasets, tmp_path):
    """Castle-P19 views 3, 5, 7, 9, 11, centred zoom (seed 3; the pose suite's worst centred castle
    run before the fix, 11.6 deg): counted over every track, two-view false matches on the repeated
    windows made a principal point 209 px off centre explain the tracks better than the centre.
    Judged on the tracks a third image checks, the centre holds, and every focal length with it."""
    from pipelines.datasets import load_dataset, zoom_dataset

    ds = zoom_dataset(load_dataset("castle"), tmp_path, mode="centre", seed=3, views=[3, 5, 7, 9, 11], max_side=768)
    res = calibrate_multiview([v.path for v in ds.views])
    check = res.stats["principal_point_check"]
    assert check is not None and check["kept_estimated"] is False and check["tracks_min_views"] == 3
    assert not any(res.principal_point_estimated)
    registered = [k for k in range(len(ds.views)) if res.intrinsics[k] is not None]
    assert len(registered) >= 4
    for k in registered:
        assert intrinsics_errors(res.intrinsics[k], ds.views[k].intrinsics).e_f <= 0.05


# --- the targets (slow) ------------------------------------------------------------------
def _errors(ds, res):
    out = []
    for k, view in enumerate(ds.views):
        assert res.intrinsics[k] is not None, res.unconstrained.get(k)
        out.append(intrinsics_errors(res.intrinsics[k], view.intrinsics))
    return out


@pytest.mark.slow
def test_target_original_eight_views(herzjesu):
    errs = _errors(herzjesu, calibrate_multiview([v.path for v in herzjesu.views]))
    assert max(e.e_f for e in errs) <= 0.01


@pytest.mark.slow
def test_target_centred_zoom_four_views(herzjesu, tmp_path):
    from pipelines.datasets import zoom_dataset

    ds = zoom_dataset(herzjesu, tmp_path, mode="centre", seed=0, views=[0, 1, 2, 3], max_side=1600)
    errs = _errors(ds, calibrate_multiview([v.path for v in ds.views]))
    assert max(e.e_f for e in errs) <= 0.03


@pytest.mark.slow
def test_target_random_point_zoom_four_views(herzjesu, tmp_path):
    from pipelines.datasets import zoom_dataset

    ds = zoom_dataset(herzjesu, tmp_path, mode="random", seed=0, views=[0, 1, 2, 3], max_side=1600)
    res = calibrate_multiview([v.path for v in ds.views])
    errs = _errors(ds, res)
    assert max(e.e_f for e in errs) <= 0.05
    assert max(e.e_b for e in errs) <= 0.05
    assert any(res.principal_point_estimated)
