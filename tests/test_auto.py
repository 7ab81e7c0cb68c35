"""The automatic calibration chain: order of sources, candidates, fallbacks and errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calib import calibrate
from calib.auto import (
    PRIOR_CONFIDENCE,
    UNCORROBORATED_FACTOR,
    CalibrationError,
    prior_intrinsics,
    read_intrinsics_file,
)
from calib.camera import Intrinsics


def test_prior_is_documented_guess():
    cam = prior_intrinsics(640, 480)
    assert cam.fx == pytest.approx(320 / math.tan(math.radians(30)))
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    assert cam.hfov_deg == pytest.approx(60.0)


def test_blank_images_fall_back_to_flagged_prior():
    blank = np.full((96, 128, 3), 0.5, np.float32)
    results = calibrate([blank, blank.copy()], method="auto")
    assert [r.image for r in results] == ["image_000", "image_001"]
    for r in results:
        assert r.source == "prior" and r.is_guess and r.confidence == PRIOR_CONFIDENCE
        assert r.candidates["multiview"]["intrinsics"] is None  # tried, reason recorded
        assert "prior" in r.candidates


def test_given_file_wins_and_is_rescaled(tmp_path):
    import cv2

    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((50, 80, 3), np.uint8))
    given = {"a.png": dict(Intrinsics(200.0, 200.0, 79.5, 49.5, 160, 100).to_dict(), source="given", confidence=1.0)}
    (tmp_path / "intrinsics.json").write_text(json.dumps(given))
    [r] = calibrate([img], intrinsics_file=tmp_path / "intrinsics.json")
    assert r.source == "file" and r.intrinsics == Intrinsics(100.0, 100.0, 39.5, 24.5, 80, 50)
    assert any("rescaled" in note for note in r.notes)


def test_single_image_multiview_falls_back_with_a_reason():
    blank = np.full((96, 128, 3), 0.5, np.float32)
    [r] = calibrate([blank], method="multiview")
    assert r.source == "prior" and "two overlapping images" in r.candidates["multiview"]["note"]
    assert any("could not calibrate" in note for note in r.notes)


def test_vanishing_method_on_a_line_drawing():
    from calib.bundle import so3_exp
    from calib.camera import Intrinsics as K
    from tests.test_vanishing import render_manhattan

    cam = K(700.0, 700.0, 330.0, 250.0, 640, 480)
    img = render_manhattan(cam, so3_exp(np.array([0.35, 0.5, 0.1])))
    [r] = calibrate([img], method="vanishing")
    assert r.source == "vanishing" and abs(r.intrinsics.fx - 700) / 700 < 0.01 and r.confidence > 0.5
    assert set(r.candidates) == {"vanishing", "prior"}


def test_multiview_chain_records_candidates(shared_datasets):
    from calib.multiview import MultiViewOptions
    from pipelines.datasets import load_herzjesu

    views = load_herzjesu().views[:3]
    results = calibrate([v.path for v in views], multiview_options=MultiViewOptions(max_side=800, max_features=2000),
                        max_side=800)
    for r, v in zip(results, views):
        assert r.source == "multiview" and abs(r.intrinsics.fx - v.intrinsics.fx) / v.intrinsics.fx < 0.02
        assert {"multiview", "vanishing", "prior"} <= set(r.candidates)
        assert r.candidates["multiview"]["intrinsics"]["fx"] == r.intrinsics.fx


def test_exif_before_geometry(shared_datasets):
    path = shared_datasets / "exif_samples" / "sceaux_castle" / "images" / "100_7100.JPG"
    [r] = calibrate([path])
    assert r.source == "exif" and abs(r.intrinsics.fx - 2905.88) / 2905.88 < 0.02


def test_errors():
    with pytest.raises(CalibrationError, match="unknown calibration method"):
        calibrate([np.zeros((8, 8))], method="magic")
    with pytest.raises(CalibrationError, match="DM-Calib weights folder does not exist.*juneyoung9/DM-Calib"):
        calibrate([np.zeros((8, 8))], dmcalib_weights="/nonexistent")
    with pytest.raises(CalibrationError, match="no images"):
        calibrate([])


def test_intrinsics_file_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_intrinsics_file(bad)
    bad.write_text(json.dumps({"a.png": {"fx": 1}}))
    with pytest.raises(ValueError, match="lacks keys"):
        read_intrinsics_file(bad)


@pytest.mark.slow
def test_multiview_on_sample_scene():
    from pipelines.datasets import load_toy_room

    ds = load_toy_room()
    results = calibrate([v.path for v in ds.views], method="auto")
    for r, v in zip(results, ds.views):
        assert r.source == "multiview"
        assert abs(r.intrinsics.fx - v.intrinsics.fx) / v.intrinsics.fx < 0.03


def test_low_confidence_multiview_goes_before_the_prior(monkeypatch):
    """A multi-view focal whose sigma is 4-15 % (confidence < 0.2) is still taken before the
    field-of-view prior when no vanishing-point estimate is confident, with a note saying so."""
    import calib.multiview as mv_mod
    import calib.vanishing as vp_mod
    from calib.multiview import MultiViewResult

    cams = [Intrinsics.centred(900.0, 640, 480), Intrinsics.centred(1500.0, 640, 480)]

    def fake_multiview(inputs, options=None, known=None):
        return MultiViewResult(intrinsics=list(cams), confidence=[0.15, 0.5], principal_point_estimated=[False, False],
                               focal_sigma_rel=[0.1, 0.02], pp_sigma_px=[math.inf] * 2, pair_focals=[[], []],
                               unconstrained={}, cam_from_world=[np.eye(4)] * 2)

    class NoVP:
        intrinsics, confidence, n_orthogonal, principal_point_estimated = None, 0.0, 0, False

    monkeypatch.setattr(mv_mod, "calibrate_multiview", fake_multiview)
    monkeypatch.setattr(vp_mod, "calibrate_vanishing", lambda *a, **k: NoVP())
    results = calibrate([np.zeros((480, 640, 3)), np.zeros((480, 640, 3))])
    assert [r.source for r in results] == ["multiview", "multiview"]
    # nothing corroborates them (no vanishing points): reported at 0.6 of their precision
    assert results[0].intrinsics == cams[0] and results[0].confidence == pytest.approx(0.15 * UNCORROBORATED_FACTOR)
    assert results[1].intrinsics == cams[1] and results[1].confidence == pytest.approx(0.5 * UNCORROBORATED_FACTOR)
    assert results[1].candidates["multiview"]["precision_confidence"] == pytest.approx(0.5)
    assert any("not corroborated" in note for note in results[1].notes)


@pytest.mark.parametrize("vp_focal, other_pp_ratio, corroborated", [
    (1030.0, None, True),    # the vanishing points agree (3 %), no other principal-point model
    (1030.0, 1.04, True),    # both agree within 5 %
    (1080.0, None, False),   # the vanishing points differ by 8 %
    (1030.0, 1.10, False),   # the focal hangs on the principal-point model (10 %)
])
def test_confidence_is_the_precision_only_when_corroborated(monkeypatch, vp_focal, other_pp_ratio, corroborated):
    """A precise multi-view focal (0.85) keeps that confidence only when the image's vanishing points
    and the other principal-point model confirm it within 5 %; otherwise 0.6 of it (< 0.7)."""
    import calib.multiview as mv_mod
    import calib.vanishing as vp_mod
    from calib.multiview import MultiViewResult

    cams = [Intrinsics(1000.0, 1000.0, 330.0, 250.0, 640, 480), Intrinsics(1000.0, 1000.0, 310.0, 230.0, 640, 480)]
    check = None if other_pp_ratio is None else {"kept_estimated": True,
                                                 "other_over_kept_focal": [other_pp_ratio, 1.0]}

    def fake_multiview(inputs, options=None, known=None, initial=None):
        return MultiViewResult(intrinsics=list(cams), confidence=[0.85, 0.85], principal_point_estimated=[True, True],
                               focal_sigma_rel=[0.008] * 2, pp_sigma_px=[5.0] * 2, pair_focals=[[], []],
                               unconstrained={}, cam_from_world=[np.eye(4)] * 2,
                               stats={"principal_point_check": check})

    class VP:
        n_orthogonal, principal_point_estimated, confidence = 3, False, 0.5

        def __init__(self, f):
            self.intrinsics = Intrinsics.centred(f, 640, 480)

    monkeypatch.setattr(mv_mod, "calibrate_multiview", fake_multiview)
    monkeypatch.setattr(vp_mod, "calibrate_vanishing", lambda *a, **k: VP(vp_focal))
    r0, _ = calibrate([np.zeros((480, 640, 3)), np.zeros((480, 640, 3))])
    assert r0.source == "multiview" and r0.intrinsics == cams[0]
    assert r0.candidates["multiview"]["precision_confidence"] == pytest.approx(0.85)
    expected = 0.85 if corroborated else 0.85 * UNCORROBORATED_FACTOR
    assert r0.confidence == pytest.approx(expected) and r0.candidates["multiview"]["confidence"] == pytest.approx(expected)
    assert any(("multiview focal corroborated" if corroborated else "not corroborated") in n for n in r0.notes)


def test_vanishing_points_confirm_a_low_confidence_multiview_focal(monkeypatch):
    """A confident vanishing-point focal within 5 % of a low-confidence multi-view focal: the
    multi-view result (with its jointly estimated principal point) is taken, not the vanishing one."""
    import calib.multiview as mv_mod
    import calib.vanishing as vp_mod
    from calib.auto import MIN_MULTIVIEW_CONFIDENCE
    from calib.multiview import MultiViewResult

    cams = [Intrinsics(1000.0, 1000.0, 250.0, 300.0, 640, 480), Intrinsics(1000.0, 1000.0, 400.0, 200.0, 640, 480)]

    def fake_multiview(inputs, options=None, known=None):
        return MultiViewResult(intrinsics=list(cams), confidence=[0.15, 0.15], principal_point_estimated=[True, True],
                               focal_sigma_rel=[0.1, 0.1], pp_sigma_px=[20.0] * 2, pair_focals=[[], []],
                               unconstrained={}, cam_from_world=[np.eye(4)] * 2)

    class VP:
        n_orthogonal, principal_point_estimated, confidence = 3, False, 0.5

        def __init__(self, f):
            self.intrinsics = Intrinsics.centred(f, 640, 480)

    focals = iter([1030.0, 1500.0])  # image 0 agrees (3 %), image 1 does not (50 %)
    monkeypatch.setattr(mv_mod, "calibrate_multiview", fake_multiview)
    monkeypatch.setattr(vp_mod, "calibrate_vanishing", lambda *a, **k: VP(next(focals)))
    r0, r1 = calibrate([np.zeros((480, 640, 3)), np.zeros((480, 640, 3))])
    assert r0.source == "multiview" and r0.intrinsics == cams[0]
    assert r0.confidence == pytest.approx(MIN_MULTIVIEW_CONFIDENCE)
    assert r1.source == "vanishing" and r1.intrinsics.fx == 1500.0


def test_learned_estimate_in_the_auto_chain(monkeypatch):
    """With DM-Calib weights configured: a single image takes the learned estimate; with several
    images it starts the multi-view bundle adjustment (passed as `initial`), both candidates are
    recorded, and per image the more confident of the two is taken."""
    pytest.importorskip("diffusers")
    import calib.dmcalib as dm_mod
    import calib.multiview as mv_mod
    import calib.vanishing as vp_mod
    from calib.multiview import MultiViewResult
    from calib.registry import Estimate

    learned = [Intrinsics.centred(1010.0, 640, 480), Intrinsics.centred(1480.0, 640, 480)]
    geometric = [Intrinsics.centred(1000.0, 640, 480), Intrinsics.centred(1500.0, 640, 480)]
    seen = {}

    def fake_dmcalib(request):
        seen["options"] = request.options
        return [Estimate(cam, conf) for cam, conf in zip(learned[: len(request)], (0.6, 0.6))]

    def fake_multiview(inputs, options=None, known=None, initial=None):
        seen["initial"] = initial
        return MultiViewResult(intrinsics=list(geometric), confidence=[0.9, 0.3], principal_point_estimated=[False] * 2,
                               focal_sigma_rel=[0.01, 0.05], pp_sigma_px=[math.inf] * 2, pair_focals=[[], []],
                               unconstrained={}, cam_from_world=[np.eye(4)] * 2)

    class NoVP:
        intrinsics, confidence, n_orthogonal, principal_point_estimated = None, 0.0, 0, False

    monkeypatch.setattr(dm_mod, "estimate_dmcalib", fake_dmcalib)
    monkeypatch.setattr(mv_mod, "calibrate_multiview", fake_multiview)
    monkeypatch.setattr(vp_mod, "calibrate_vanishing", lambda *a, **k: NoVP())
    [single] = calibrate([np.zeros((480, 640, 3))], dmcalib_weights="/weights", dmcalib_base="/base")
    assert single.source == "dmcalib" and single.intrinsics == learned[0] and single.confidence == 0.6
    assert seen["options"]["dmcalib_weights"] == "/weights" and seen["options"]["dmcalib_base"] == "/base"
    r0, r1 = calibrate([np.zeros((480, 640, 3)), np.zeros((480, 640, 3))], dmcalib_weights="/weights")
    assert seen["initial"] == {0: learned[0], 1: learned[1]}
    assert (r0.source, r0.intrinsics) == ("multiview", geometric[0])  # 0.9 > 0.6
    assert (r1.source, r1.intrinsics) == ("dmcalib", learned[1])  # 0.6 > 0.3
    for r in (r0, r1):
        assert {"dmcalib", "multiview", "prior"} <= set(r.candidates)


def test_confidence_on_castle_where_the_precision_alone_was_confidently_wrong(shared_datasets, tmp_path):
    """Castle-P19, 5 views two apart, centred zoom, seed 4 (the default suite's setting): two
    images' multi-view focal lengths are 12-13 % short at a precision worth 0.8; nothing
    corroborates them, so they report < 0.7, while the corroborated images at >= 0.7 are within 5 %.
    (The multi-view estimate is not bit-identical across hosts: on another 2-core host one image
    was 10.7 % short at precision 0.81 and no image was corroborated; the claims hold there too.)"""
    from pipelines.bench_common import select_views
    from pipelines.datasets import load_dataset, zoom_dataset

    base = load_dataset("castle")
    idx = select_views(len(base.views), 5, None, 4, 2)
    ds = zoom_dataset(base, tmp_path / "zoomed", mode="centre", seed=4, views=idx, max_side=768)
    results = calibrate([v.path for v in ds.views], max_side=768)
    e_f = [abs(r.intrinsics.fx / v.intrinsics.fx - 1.0) for r, v in zip(results, ds.views)]
    precision = [r.candidates.get("multiview", {}).get("precision_confidence", r.confidence) for r in results]
    assert any(p >= 0.7 and e > 0.05 for p, e in zip(precision, e_f))  # what the precision alone claimed
    assert all(r.confidence < 0.7 for r, e in zip(results, e_f) if e > 0.05)
    assert all(e <= 0.05 for r, e in zip(results, e_f) if r.confidence >= 0.7)
