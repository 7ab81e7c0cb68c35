"""run_sparse_recon end to end: the toy room (accuracy against its exact ground truth), every output
file, and bad input (clear one-line errors, skipped views, no partial output)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipelines.run_sparse_recon import main
from tests.recon_synthetic import default_rig, look_at, write_scene

TOY = Path(__file__).resolve().parents[1] / "data_samples" / "toy_room"
TOY_VIEWS = ["view_00.png", "view_01.png", "view_02.png", "view_03.png"]


def _toy_subset(dst: Path, names=TOY_VIEWS, with_intrinsics=True) -> Path:
    if not (TOY / "gt" / "cameras.json").is_file():
        pytest.skip("data_samples/toy_room is absent (make_sample_scene)")
    (dst / "images").mkdir(parents=True)
    (dst / "gt" / "depth").mkdir(parents=True)
    gt = json.loads((TOY / "gt" / "cameras.json").read_text())
    for n in names:
        shutil.copy(TOY / "images" / n, dst / "images" / n)
        shutil.copy(TOY / "gt" / "depth" / f"{Path(n).stem}.npy", dst / "gt" / "depth")
    gt["images"] = {n: gt["images"][n] for n in names}
    (dst / "gt" / "cameras.json").write_text(json.dumps(gt))
    if with_intrinsics:
        intr = {n: dict(gt["images"][n]["intrinsics"], source="given", confidence=1.0) for n in names}
        (dst / "intrinsics.json").write_text(json.dumps(intr))
    return dst


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """One reconstruction of 4 toy-room views plus junk: a corrupt image, a duplicate, a text file."""
    base = tmp_path_factory.mktemp("toy")
    scene = _toy_subset(base / "scene")
    (scene / "images" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    shutil.copy(scene / "images" / "view_01.png", scene / "images" / "view_01_copy.png")
    (scene / "images" / "notes.txt").write_text("not an image")
    out = base / "out"
    rc = main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160"])
    return rc, scene, out


def test_toy_room_accuracy(toy_run):
    rc, scene, out = toy_run
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    pe = rep["ground_truth"]["poses"]
    assert pe["n_views"] == 4
    assert pe["max_rel_rot_deg"] <= 1.0  # the target; measured ~0.05
    assert pe["max_centre_err_pct"] <= 1.0
    assert rep["ground_truth"]["relative_distance"]["median_rel_dist_err"] < 0.02


def test_bad_files_are_skipped_and_listed(toy_run):
    rc, scene, out = toy_run
    rep = json.loads((out / "report.json").read_text())
    assert "unreadable" in rep["skipped"]["broken.png"]
    assert "duplicate of view_01.png" in rep["skipped"]["view_01_copy.png"]
    assert rep["ignored_files"] == ["notes.txt"]
    assert rep["num_images"] == 6 and rep["num_reconstructed"] == 4
    md = (out / "report.md").read_text()
    assert "broken.png" in md and "notes.txt" in md


def test_output_files(toy_run):
    import pycolmap

    from calib.camera import Intrinsics
    from recon.io import read_ply

    rc, scene, out = toy_run
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["pose_convention"].startswith("camera-to-world 4x4, OpenCV")
    assert sorted(cams["images"]) == TOY_VIEWS
    gt = json.loads((scene / "gt" / "cameras.json").read_text())["images"]
    for n, e in cams["images"].items():
        assert e["source"] == "given"
        assert Intrinsics.from_dict(e["intrinsics"]) == Intrinsics.from_dict(gt[n]["intrinsics"])  # used exactly
        assert np.allclose(np.array(e["cam_to_world"])[3], [0, 0, 0, 1])
    assert set(cams["skipped"]) == {"broken.png", "view_01_copy.png"}
    # COLMAP model with every reconstructed image, PINHOLE with the +0.5 principal point
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert sorted(im.name for im in rec.images.values()) == TOY_VIEWS
    assert rec.num_points3D() > 1000
    for im in rec.images.values():
        cam = rec.camera(im.camera_id)
        k = Intrinsics.from_dict(cams["images"][im.name]["intrinsics"])
        assert cam.model.name == "PINHOLE"
        assert np.allclose(cam.params, [k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        M = np.eye(4)
        M[:3] = np.asarray(cfw.matrix())
        assert np.allclose(np.linalg.inv(M), cams["images"][im.name]["cam_to_world"], atol=1e-8)
    assert rec.compute_mean_reprojection_error() < 2.0
    # coloured points
    ply = read_ply(out / "points.ply")
    assert len(ply["points"]) > 10000 and ply["colors"].std() > 10
    # depth maps at the alignment resolution
    for n in TOY_VIEWS:
        d = np.load(out / "depth" / f"{Path(n).stem}.npy")
        assert d.dtype == np.float32 and d.shape == (120, 160)
        assert (out / "depth" / f"{Path(n).stem}.png").is_file()
    for f in ("report.md", "cameras.png", "errors.png", "scene.glb"):
        assert (out / f).is_file(), f
    rep = json.loads((out / "report.json").read_text())
    assert {"pointmaps_s", "align_s", "refine_s", "total_s"} <= set(rep["timings"])
    assert len(rep["pair_graph"]["pairs"]) == 6
    assert rep["refinement"]["ok"] and rep["refinement"]["intrinsics"].startswith("fixed")
    assert all(v["intrinsics_source"] == "given" for v in rep["images"].values())
    # given intrinsics are held and not compared: the poses are reported unchecked, and why
    assert rep["poses"]["status"] == "unchecked" and "given" in rep["poses"]["reasons"][0]
    assert "Poses **unchecked**" in (out / "report.md").read_text()
    # how far the poses rest on the (given) principal points, at the final model itself
    pps = rep["poses"]["principal_point_sensitivity"]
    assert pps["principal_points_determined"] and 0.0 < pps["deg_per_px"] < 1.0 and pps["view"] in TOY_VIEWS
    assert "off by 1 px turns the poses by up to" in (out / "report.md").read_text()
    assert rep["alternative_cameras"] is None and not (out / "alternative_cameras.json").exists()
    # no temporary folders left beside the output
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []


def test_single_image_is_refused(tmp_path, capsys):
    scene = write_scene(tmp_path / "one", n=1, with_gt=False)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "need at least two usable images" in err and err.count("\n") == 1
    assert not out.exists()


def test_empty_and_missing_folders(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.md").write_text("x")
    assert main([str(tmp_path / "empty"), "-o", str(tmp_path / "o1"), "-q"]) == 2
    assert "no image files" in capsys.readouterr().err
    assert main([str(tmp_path / "nope"), "-o", str(tmp_path / "o2"), "-q"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_no_overlap_is_refused(tmp_path, capsys):
    import cv2

    scene = tmp_path / "noise"
    (scene / "images").mkdir(parents=True)
    rng = np.random.default_rng(5)
    intr = {}
    for k in range(2):
        img = cv2.GaussianBlur((rng.random((240, 320, 3)) * 255).astype(np.uint8), (0, 0), 1.2)
        cv2.imwrite(str(scene / "images" / f"n{k}.png"), img)
        intr[f"n{k}.png"] = {"fx": 300, "fy": 300, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}
    (scene / "intrinsics.json").write_text(json.dumps(intr))
    assert main([str(scene), "-o", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "no reconstruction possible" in err and "n0.png-n1.png" in err
    assert not (tmp_path / "out").exists()


def test_pure_rotation_is_refused(tmp_path, capsys):
    cam = default_rig(1)[0][0]
    rig = [(cam, look_at([0, 0, 0], [0.0, 0.3, 4.0])), (cam, look_at([0, 0, 0], [0.5, 0.3, 4.0]))]
    scene = write_scene(tmp_path / "rot", rig=rig, with_gt=False)
    assert main([str(scene), "-o", str(tmp_path / "out"), "-q"]) == 2
    assert "degenerate baseline" in capsys.readouterr().err


def test_existing_output_and_unavailable_generator(tmp_path, capsys):
    scene = write_scene(tmp_path / "s", n=2, with_gt=False)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main([str(scene), "-o", str(out), "-q"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    assert main([str(scene), "-o", str(tmp_path / "o2"), "-q", "--pointmaps", "dust3r"]) == 2
    err = capsys.readouterr().err
    assert "needs its checkpoint" in err and "--dust3r-weights" in err
    assert main([str(scene), "-o", str(tmp_path / "o3"), "-q", "--pointmaps", "depth"]) == 2
    assert "--depth-dir" in capsys.readouterr().err


def test_intrinsics_file_problems(tmp_path, capsys):
    scene = write_scene(tmp_path / "s", n=2, with_gt=False)
    bad = {"view_0.png": {"fx": 300, "fy": 300, "cx": 100, "cy": 100, "width": 200, "height": 200}}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main([str(scene), "-o", str(tmp_path / "o"), "-q", "--intrinsics", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "view_0.png" in err and "200x200" in err
    (tmp_path / "broken.json").write_text("{not json")
    assert main([str(scene), "-o", str(tmp_path / "o"), "-q", "--intrinsics", str(tmp_path / "broken.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_interrupted_run_leaves_no_output(tmp_path, monkeypatch, capsys):
    import pipelines.run_sparse_recon as mod

    scene = write_scene(tmp_path / "s", n=2, with_gt=False)

    def interrupted(out, *args, **kwargs):
        (out / "cameras.json").write_text("{}")  # something half-written
        raise KeyboardInterrupt

    monkeypatch.setattr(mod, "write_outputs", interrupted)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "96"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_depth_generator_gives_a_metric_scene(tmp_path):
    scene = write_scene(tmp_path / "s", n=3)
    out = tmp_path / "out"
    rc = main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--pointmaps", "depth",
               "--depth-dir", str(scene / "gt" / "depth"), "--align-side", "160"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["units"] == "metres"
    pe = rep["ground_truth"]["poses"]
    assert pe["max_rel_rot_deg"] < 0.2
    assert pe["sim3_est_to_gt"]["scale"] == pytest.approx(1.0, abs=0.01)  # metres kept
    assert json.loads((out / "cameras.json").read_text())["units"] == "metres"


def test_intrinsics_from_the_calibrate_chain(tmp_path, monkeypatch):
    """Images without intrinsics.json get theirs from calib.calibrate (here a stand-in returning
    the true K), used fixed, with their source recorded."""
    import calib
    from calib.camera import Intrinsics

    scene = write_scene(tmp_path / "s", n=3, with_intrinsics=False)
    gt = json.loads((scene / "gt" / "cameras.json").read_text())["images"]
    calls = {}

    class Result:
        def __init__(self, cam):
            self.intrinsics, self.source, self.confidence = cam, "stand-in", 0.7
            self.notes = ["multiview focal not corroborated (a stand-in note)"]

    def fake_calibrate(images, method="auto", **kw):
        calls["method"] = method
        return [Result(Intrinsics.from_dict(gt[Path(p).name]["intrinsics"])) for p in images]

    monkeypatch.setattr(calib, "calibrate", fake_calibrate)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160",
                 "--calib-method", "vanishing"]) == 0
    assert calls["method"] == "vanishing"
    cams = json.loads((out / "cameras.json").read_text())["images"]
    assert {e["source"] for e in cams.values()} == {"stand-in"}
    rep = json.loads((out / "report.json").read_text())
    assert all(v["intrinsics_confidence"] == 0.7 for v in rep["images"].values())
    # the calibration's notes say why (e.g. whether a multi-view focal was corroborated)
    assert all(v["calibration_notes"] == ["multiview focal not corroborated (a stand-in note)"]
               for v in rep["images"].values())
    assert "Calibration notes:" in (out / "report.md").read_text()
    assert rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.3


def test_free_focal_alignment_failure_falls_back(tmp_path, monkeypatch):
    """--optimize-focal: when the alignment cannot work with free focal lengths, it is redone with
    the initial ones and the bundle adjustment still frees them."""
    import recon.pipeline as mod

    scene = write_scene(tmp_path / "s", n=3)
    real = mod._align
    seen = []

    def flaky(pairs, cams, names, opts, optimize_focal):
        seen.append(optimize_focal)
        if optimize_focal:
            raise ValueError("initialisation failed: cannot place views [0]")
        return real(pairs, cams, names, opts, optimize_focal)

    monkeypatch.setattr(mod, "_align", flaky)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160", "--optimize-focal"]) == 0
    assert seen == [True, False]
    rep = json.loads((out / "report.json").read_text())
    assert rep["refinement"]["intrinsics"].startswith("focal lengths refined")
    assert all(v["intrinsics_source"] == "given+optimized" for v in rep["images"].values())
    assert rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.5


def _calibrate_with_one_guess(monkeypatch, scene: Path, guessed: str, focal_factor: float) -> dict:
    """Replace calib.calibrate by the true intrinsics ("multiview"), except that view `guessed`
    gets the field-of-view prior's kind of result: a centred camera with the true focal length
    times `focal_factor`. Returns the true cameras of cameras.json."""
    import calib
    from calib.camera import Intrinsics

    gt = json.loads((scene / "gt" / "cameras.json").read_text())["images"]

    class Result:
        def __init__(self, cam, source):
            self.intrinsics, self.source, self.confidence = cam, source, 0.05 if source == "prior" else 0.8

    def fake_calibrate(images, method="auto", **kw):
        out = []
        for p in images:
            k = Intrinsics.from_dict(gt[Path(p).name]["intrinsics"])
            if Path(p).name == guessed:
                out.append(Result(Intrinsics.centred(k.fx * focal_factor, k.width, k.height), "prior"))
            else:
                out.append(Result(k, "multiview"))
        return out

    monkeypatch.setattr(calib, "calibrate", fake_calibrate)
    return gt


def test_prior_guess_intrinsics_are_refined(tmp_path, monkeypatch):
    """A view whose intrinsics are only the field-of-view prior (a guess) has its focal length
    (one, square pixels) and principal point refined while the calibrated views stay fixed."""
    from calib.camera import Intrinsics

    scene = write_scene(tmp_path / "s", n=4, with_intrinsics=False)
    gt = _calibrate_with_one_guess(monkeypatch, scene, "view_2.png", 1.2)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160"]) == 0
    cams = json.loads((out / "cameras.json").read_text())["images"]
    assert cams["view_2.png"]["source"] == "prior+refined" and cams["view_0.png"]["source"] == "multiview"
    true2 = Intrinsics.from_dict(gt["view_2.png"]["intrinsics"])
    got2 = Intrinsics.from_dict(cams["view_2.png"]["intrinsics"])
    assert abs(got2.fx / true2.fx - 1) < 0.03  # from +20 % back to the truth
    assert got2.fx == got2.fy  # one focal length refined, not two
    assert Intrinsics.from_dict(cams["view_0.png"]["intrinsics"]) == Intrinsics.from_dict(gt["view_0.png"]["intrinsics"])
    rep = json.loads((out / "report.json").read_text())
    assert rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.5
    assert "guessed intrinsics" in rep["refinement"]["intrinsics"]
    # a guess is never reported as checked, however well it came back
    assert rep["poses"]["status"] == "uncertain" and rep["poses"]["guessed_views"] == ["view_2.png"]


def _reconstruct_with_a_failing_alignment(monkeypatch, scene: Path, out: Path) -> dict:
    """run_sparse_recon on `scene` with the global alignment failing (the incremental-registration
    fallback takes over); returns report.json, after checking that the fallback placed every view."""
    import recon.pipeline as mod

    def broken(*args, **kwargs):
        raise ValueError("initialisation failed: cannot place views [1]")

    monkeypatch.setattr(mod, "_align", broken)
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["num_reconstructed"] == 4
    assert rep["alignment"]["initialisation"].startswith("incremental registration")
    return rep


def test_alignment_failure_falls_back_to_incremental_registration(tmp_path, monkeypatch):
    scene = write_scene(tmp_path / "s", n=4)
    rep = _reconstruct_with_a_failing_alignment(monkeypatch, scene, tmp_path / "out")
    assert "cannot place views" in rep["alignment"]["note"]
    pe = rep["ground_truth"]["poses"]
    assert pe["max_rel_rot_deg"] < 0.3 and pe["max_centre_err_pct"] < 1.0
    assert rep["ground_truth"]["relative_distance"]["median_rel_dist_err"] < 0.03  # fused depth is sane
    # with --no-refine there is no fallback: a clear error
    assert main([str(scene), "-o", str(tmp_path / "o2"), "-q", "--no-refine"]) == 2


def test_registration_fallback_hands_its_refined_guess_to_the_final_adjustment(tmp_path, monkeypatch):
    """When the global alignment fails, the incremental registration places the views and refines
    a guessed view's intrinsics in its local adjustments. Its poses fit those values, not the prior,
    so the final adjustment must start from them: its initial reprojection error is then the
    registration's own, not that of a 40 % wrong focal length."""
    from calib.camera import Intrinsics

    scene = write_scene(tmp_path / "s", n=4, with_intrinsics=False)
    gt = _calibrate_with_one_guess(monkeypatch, scene, "view_3.png", 1.4)
    out = tmp_path / "out"
    rep = _reconstruct_with_a_failing_alignment(monkeypatch, scene, out)
    assert rep["refinement"]["initial_mean_reprojection_error_px"] < 1.0
    got = Intrinsics.from_dict(json.loads((out / "cameras.json").read_text())["images"]["view_3.png"]["intrinsics"])
    assert abs(got.fx / Intrinsics.from_dict(gt["view_3.png"]["intrinsics"]).fx - 1) < 0.03
    assert rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.5


def test_a_failed_bundle_adjustment_is_reported_with_the_poses(tmp_path, monkeypatch):
    """A final bundle adjustment that cannot run leaves the alignment's poses: the report keeps
    them, says so in the pose status and does not call them checked."""
    import recon.refine as refine

    scene = write_scene(tmp_path / "s", n=3)

    def failing(cam_to_world, *args, **kwargs):
        return refine.RefineResult(list(cam_to_world), np.zeros((0, 3)), [], ok=False,
                                   message="too few consistent tracks to refine (3)")

    monkeypatch.setattr(refine, "refine_poses", failing)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["num_reconstructed"] == 3
    assert rep["poses"]["status"] == "uncertain"
    assert "final bundle adjustment did not run (too few consistent tracks" in rep["poses"]["reasons"][0]


def test_learned_depth_source_feeds_the_depth_generator(tmp_path, monkeypatch):
    """`--pointmaps depth --depth dmcalib --weights W --base B`: every view's depth comes from
    depth.estimate(source="dmcalib", ...) with the view's resolved intrinsics and the options
    passed through (here a stand-in returning the true depth), and the scene stays metric."""
    import depth
    from depth.result import DepthResult

    scene = write_scene(tmp_path / "s", n=3)
    calls = []

    stems = sorted(p.stem for p in (scene / "images").iterdir())  # the views, in input order

    def fake_estimate(image, intrinsics, **kw):
        calls.append(kw)
        d = np.load(scene / "gt" / "depth" / f"{stems[len(calls) - 1]}.npy").astype(np.float32)
        assert d.shape == np.asarray(image).shape[:2] == (intrinsics.height, intrinsics.width)
        return DepthResult(d, d > 0, "dmcalib:stand-in", intrinsics)

    monkeypatch.setattr(depth, "estimate", fake_estimate)
    out = tmp_path / "out"
    rc = main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--pointmaps", "depth", "--depth", "dmcalib",
               "--weights", str(tmp_path / "w"), "--base", str(tmp_path / "b"), "--depth-domain", "indoor",
               "--align-side", "160"])
    assert rc == 0 and len(calls) == 3
    assert {(c["source"], c["domain"], str(c["weights"]), str(c["base"])) for c in calls} == {
        ("dmcalib", "indoor", str(tmp_path / "w"), str(tmp_path / "b"))}
    rep = json.loads((out / "report.json").read_text())
    assert rep["units"] == "metres" and rep["ground_truth"]["poses"]["max_rel_rot_deg"] < 0.2
    assert rep["options"]["depth_source"] == "dmcalib"


def test_view_components_largest_first():
    from recon.pipeline import _components

    assert _components(7, [(0, 1), (2, 3), (3, 4), (6, 5)]) == [[2, 3, 4], [0, 1], [5, 6]]
    assert _components(3, []) == [[0], [1], [2]]


def test_an_ambiguous_comparison_writes_the_other_model(tmp_path, monkeypatch):
    """Where the tracks fit the self-calibrated model as well as the cue's and their poses differ,
    the run is uncertain and alternative_cameras.json holds that model: its intrinsics at the
    image's resolution and its poses in the output's frame (a similarity: relative rotations kept)."""
    import calib
    import recon.self_calibration as sc
    from calib.camera import Intrinsics
    from recon.metrics import pose_disagreement

    scene = write_scene(tmp_path / "s", n=4, with_intrinsics=False)
    gt = json.loads((scene / "gt" / "cameras.json").read_text())["images"]

    class Result:
        def __init__(self, cam):
            self.intrinsics, self.source, self.confidence = cam, "multiview", 0.8

    monkeypatch.setattr(calib, "calibrate", lambda images, method="auto", **kw: [
        Result(Intrinsics.from_dict(gt[Path(p).name]["intrinsics"])) for p in images])
    seen = {}
    real = sc.compare_with_self_calibration

    def tie(*args, **kwargs):  # the real comparison, its outcome declared a tie whose poses differ
        check = real(*args, **kwargs)
        assert check.decision == "kept" and check.poses is not None
        check.poses.ambiguous = True
        seen["check"] = check
        return check

    monkeypatch.setattr(sc, "compare_with_self_calibration", tie)
    out = tmp_path / "out"
    assert main([str(scene), "-o", str(out), "-q", "--mesh", "none", "--align-side", "160"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["poses"]["status"] == "uncertain" and rep["alternative_cameras"] == "alternative_cameras.json"
    assert "alternative_cameras.json" in (out / "report.md").read_text()
    alt = json.loads((out / "alternative_cameras.json").read_text())
    cams = json.loads((out / "cameras.json").read_text())
    assert alt["pose_convention"] == cams["pose_convention"] and sorted(alt["images"]) == sorted(cams["images"])
    check = seen["check"]
    names = {k: f"view_{k}.png" for k in check.compared_poses["self-calibrated"]}
    written = {k: np.array(alt["images"][n]["cam_to_world"]) for k, n in names.items()}
    assert pose_disagreement(written, check.compared_poses["self-calibrated"]).max_rel_rot_deg < 1e-6
    for k, n in names.items():
        e = alt["images"][n]
        assert e["source"] == "self-calibration (alternative)"
        want = check.alternative_intrinsics[k].resized_to(320, 240)
        assert Intrinsics.from_dict(e["intrinsics"]) == want
    # the similarity puts the model where the output is: camera centres within a fraction of the spread
    C_alt = np.array([written[k][:3, 3] for k in names])
    C_out = np.array([np.array(cams["images"][n]["cam_to_world"])[:3, 3] for n in names.values()])
    assert np.abs(C_alt - C_out).max() < 0.1 * np.ptp(C_out, axis=0).max()
