"""bench_pose_error / bench_relative_distance: protocol helpers, a small run on a synthetic scene,
and (slow) the issue's accuracy targets on the real datasets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipelines import bench_pose_error as bpe
from pipelines import bench_relative_distance as brd
from tests.recon_synthetic import write_scene


def test_select_views():
    assert bpe.select_views(8, None, None, 3) == list(range(8))
    assert bpe.select_views(8, 3, None, 0) == [0, 1, 2]
    assert bpe.select_views(8, 3, None, 7) == [1, 2, 3]  # seed 7 mod 6
    assert bpe.select_views(8, 2, 5, 0) == [5, 6]
    with pytest.raises(Exception, match="runs past"):
        bpe.select_views(8, 4, 6, 0)


def test_summary_and_table():
    recs = [
        {"dataset": "d", "row": "ours-gt", "n_views": 4, "registered": 4, "ok": True, "seconds": 1.0,
         "max_rel_rot_deg": 0.2, "mean_rel_rot_deg": 0.1, "max_centre_err_pct": 0.5, "mean_centre_err_pct": 0.3},
        {"dataset": "d", "row": "ours-gt", "n_views": 4, "registered": 4, "ok": True, "seconds": 3.0,
         "max_rel_rot_deg": 0.4, "mean_rel_rot_deg": 0.3, "max_centre_err_pct": 0.1, "mean_centre_err_pct": 0.1},
        {"dataset": "d", "row": "pycolmap", "n_views": 4, "registered": 0, "ok": False, "seconds": 2.0},
    ]
    rows = bpe.summarise(recs)
    ours = next(r for r in rows if r["row"] == "ours-gt")
    assert ours["max_rel_rot_deg"] == 0.4 and ours["mean_rel_rot_deg"] == pytest.approx(0.2)
    assert ours["max_centre_err_pct"] == 0.5 and ours["no_model"] == 0 and ours["seconds_mean"] == 2.0
    peer = next(r for r in rows if r["row"] == "pycolmap")
    assert peer["no_model"] == 1 and np.isnan(peer["max_rel_rot_deg"])
    table = bpe.markdown_table(rows, "### t")
    assert "| d | ours (GT K) | 2 | 0 | 4/4 | 0.400 |" in table
    assert "| d | pycolmap incremental SfM | 1 | 1 | 0/4 | - |" in table


def test_triangulate_with_exact_cameras():
    from calib.camera import Intrinsics
    from tests.recon_synthetic import look_at

    cams = [Intrinsics.centred(300, 320, 240), Intrinsics(250, 251, 150, 120, 320, 240)]
    poses = [look_at([0, 0, 0], [0, 0, 5]), look_at([0.5, 0.1, 0], [0, 0, 5])]
    X = np.array([[0.1, -0.2, 4.0], [0.5, 0.3, 6.0]])
    obs = []
    for p in X:
        ob = []
        for k, (c, T) in enumerate(zip(cams, poses)):
            Pc = np.linalg.inv(T)[:3, :3] @ p + np.linalg.inv(T)[:3, 3]
            ob.append((k, *c.project(Pc[None])[0]))
        obs.append(ob)
    obs.append(obs[0][:1])  # a single observation cannot be triangulated
    got = brd.triangulate_with(obs, cams, poses)
    assert np.allclose(got[:2], X, atol=1e-9) and np.isnan(got[2]).all()


def test_bench_runs_on_a_synthetic_scene(tmp_path, capsys):
    scene = write_scene(tmp_path / "syn", n=4, width=320, height=240)
    out = tmp_path / "bench.json"
    rc = bpe.main([str(scene), "--methods", "ours-gt,pycolmap-gt", "--zoom", "centre", "--zmax", "1.6",
                   "--json", str(out), "-q"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "ours (GT K)" in table and "pycolmap (GT K fixed)" in table
    doc = json.loads(out.read_text())
    ours = next(r for r in doc["runs"] if r["row"] == "ours-gt")
    assert ours["registered"] == 4
    assert ours["max_rel_rot_deg"] < 0.5 and ours["max_centre_err_pct"] < 1.0
    # the zoomed views' exact intrinsics were used as given
    assert all(s.startswith("given") for s in ours["sources"].values())


# --------------------------------------------------------------------------------------------
# the accuracy targets on real data (slow; run with -m slow)
# --------------------------------------------------------------------------------------------
def _bench(argv, tmp_path):
    out = tmp_path / "b.json"
    assert bpe.main(argv + ["--json", str(out), "-q"]) == 0
    return json.loads(out.read_text())


@pytest.mark.slow
def test_target_herzjesu_8_views_gt_intrinsics(shared_datasets, tmp_path):
    doc = _bench(["herzjesu", "--methods", "ours-gt"], tmp_path)
    r = doc["runs"][0]
    assert r["registered"] == 8
    assert r["max_rel_rot_deg"] <= 0.5 and r["max_centre_err_pct"] <= 1.0


@pytest.mark.slow
def test_target_zoomed_4_views_true_intrinsics(shared_datasets, tmp_path):
    for zoom in ("centre", "random"):
        doc = _bench(["herzjesu", "--views", "4", "--zoom", zoom, "--methods", "ours-gt", "--seeds", "0,1"], tmp_path)
        for r in doc["runs"]:
            assert r["registered"] == 4
            assert r["max_rel_rot_deg"] <= 0.5 and r["max_centre_err_pct"] <= 1.0


@pytest.mark.slow
def test_target_temple_16_views(shared_datasets, tmp_path):
    doc = _bench(["temple", "--methods", "ours-gt", "--max-side", "640"], tmp_path)
    r = doc["runs"][0]
    assert r["registered"] == 16
    assert r["max_rel_rot_deg"] <= 2.0


@pytest.mark.slow
def test_target_sparse_regime_own_intrinsics(shared_datasets, tmp_path):
    pytest.importorskip("calib.auto")
    for n, centre_limit in ((2, None), (3, 3.0)):
        doc = _bench(["herzjesu", "--views", str(n), "--zoom", "centre", "--methods", "ours-calib",
                      "--seeds", "0,1,2,3"], tmp_path)
        for r in doc["runs"]:
            assert r["registered"] == n
            assert r["max_rel_rot_deg"] <= 2.0
            if centre_limit is not None:
                assert r["max_centre_err_pct"] <= centre_limit


@pytest.mark.slow
def test_target_zoomed_4_views_own_intrinsics(shared_datasets, tmp_path):
    """The calibrate chain's intrinsics held fixed: centred zoom <= 1 deg, <= 1 %; random-point zoom
    <= 2 deg, <= 3 % (seed 3 of the centred zoom is the facade set whose line terms once biased the
    focal lengths by -11 %; seed 0 of the random zoom once fell back to the prior)."""
    for zoom, rot, centre, seeds in (("centre", 1.0, 1.0, "0,3"), ("random", 2.0, 3.0, "0,3")):
        doc = _bench(["herzjesu", "--views", "4", "--zoom", zoom, "--methods", "ours-calib", "--seeds", seeds],
                     tmp_path)
        for r in doc["runs"]:
            assert r["registered"] == 4
            assert r["max_rel_rot_deg"] <= rot and r["max_centre_err_pct"] <= centre, (zoom, r["seed"])
            assert all(s == "multiview" for s in r["sources"].values())


def test_select_views_spread():
    assert bpe.select_views(19, 5, 0, 0, step=2) == [0, 2, 4, 6, 8]
    assert bpe.select_views(8, 3, None, 1, step=3) == [1, 4, 7]  # seed 1 mod (8 - 7 + 1)
    with pytest.raises(Exception, match="needs 9 views"):
        bpe.select_views(8, 5, None, 0, step=2)


def test_suite_definitions():
    from pipelines.bench_common import SUITE_SCENES, suite_settings

    counts = {"herzjesu": 8, "castle": 19, "temple": 16, "dino": 16, "lego": 8, "toy_room": 8}
    default = suite_settings("default", counts.get)
    assert {s.dataset for s in default} == set(SUITE_SCENES)
    assert {s.zoom for s in default} == {"centre", "random"}
    castle = {(s.views, s.step) for s in default if s.dataset == "castle"}
    assert castle == {(2, 1), (3, 1), (3, 3), (5, 1), (5, 2)}  # consecutive and spread subsets
    hj = {(s.views, s.step) for s in default if s.dataset == "herzjesu"}
    assert (3, 3) in hj and (5, 1) in hj and (5, 2) not in hj  # 5 views two apart need 9 views: not repeated
    assert all(bpe.select_views(counts[s.dataset], s.views, None, 4, s.step) for s in default)
    quick = suite_settings("quick", counts.get)
    assert [(s.dataset, s.views) for s in quick] == [("toy_room", 3), ("herzjesu", 3)]
    assert suite_settings("quick", {"toy_room": 8}.get) == quick[:1]  # unavailable datasets are skipped
    with pytest.raises(Exception, match="unknown --suite"):
        suite_settings("huge")


def test_suite_summary_worst_median_and_peer_check():
    def rec(row, seed, rot, reg=3):
        return {"dataset": "d", "setting": "d 3 views", "seed": seed, "row": row, "n_views": 3, "registered": reg,
                "ok": True, "max_rel_rot_deg": rot, "max_centre_err_pct": rot, "seconds": 1.0}

    recs = [rec("ours-calib", 0, 0.5), rec("ours-calib", 1, 2.0), rec("ours-calib", 2, 0.3),
            rec("pycolmap", 0, 0.2), rec("pycolmap", 1, 1.0), rec("pycolmap", 2, 0.25, reg=2)]
    for r, status in zip(recs, ("checked", "uncertain", "checked")):
        r["pose_reliability"] = {"status": status}
    s = {r["row"]: r for r in bpe.suite_summary(recs)}
    # the pipeline's own pose status per run, and the median error of the runs it called checked
    assert s["ours-calib"]["pose_status"] == {"checked": 2, "unchecked": 0, "uncertain": 1}
    assert s["ours-calib"]["median_rel_rot_checked_deg"] == pytest.approx(0.4) and "pose_status" not in s["pycolmap"]
    assert s["ours-calib"]["worst_rel_rot_deg"] == 2.0 and s["ours-calib"]["median_rel_rot_deg"] == 0.5
    # seed 0: 0.5 > 0.2 + 0.2; seed 1: 2.0 > 1.2; seed 2: pycolmap did not register every view
    assert s["ours-calib"]["worse_than_peer"] == ["d 3 views seed 0", "d 3 views seed 1"]
    md = bpe.suite_markdown(list(s.values()), recs, "t")
    assert "| d | ours (fixed K from calib) | 3 | 3/3 | 2.000 | 0.500 |" in md and "| 2 | 2 / 0 / 1 | 0.400 |" in md
    assert "| d 3 views | 2.000 / 2.00 / 3/3 | 1.000 / 1.00 / 2/3 |" in md


def test_quick_suite_runs_end_to_end_and_reports_worst_median_and_the_peer(tmp_path):
    """`bench_pose_error --suite quick` as CI runs it: the sample scene (always) and Herz-Jesu 0,3,6
    (with ../shared); our three rows per setting, the summary and the markdown."""
    out = tmp_path / "quick.json"
    assert bpe.main(["--suite", "quick", "--json", str(out), "--markdown", str(tmp_path / "quick.md"), "-q"]) == 0
    data = json.loads(out.read_text())
    runs = {(r["setting"], r["row"]): r for r in data["runs"]}
    toy = "toy_room 3 views consecutive, centre"
    assert {row for s, row in runs if s == toy} == {"ours-calib", "ours-gt", "pycolmap"}
    assert runs[(toy, "ours-gt")]["registered"] == 3 and runs[(toy, "ours-gt")]["max_rel_rot_deg"] < 0.5
    assert runs[(toy, "ours-calib")]["registered"] == 3
    # the self-calibrated comparison's three pose sets are scored beside the final poses; its peer is
    # the benchmark's pycolmap row run on the same pixels (toy_room needs no resize), so the same error
    calib, peer = runs[(toy, "ours-calib")], runs[(toy, "pycolmap")]
    assert calib["self_calibration"]["decision"] in ("kept", "replaced")
    assert calib["pose_reliability"]["status"] in ("checked", "uncertain")  # compared: never "unchecked"
    # the model selection's joint test: both of its models scored too (not when the cue was replaced:
    # the rebuilt reconstruction holds the self-calibrated intrinsics and runs no selection)
    selected = [r for (s, row), r in runs.items() if row == "ours-calib" and r["self_calibration"]["decision"] != "replaced"]
    assert selected or "herzjesu" not in {s.split()[0] for s, _ in runs}  # Herz-Jesu 0,3,6 is one (not run)
    assert all(set(r["selection_pose_errors"]) == {"cue fixed", "focal free"} for r in selected)
    compared = calib["self_calibration_pose_errors"]
    assert set(compared) == {"cue", "self-calibrated", "peer"}
    assert all(0.0 <= e["max_rel_rot_deg"] < 180.0 for e in compared.values())
    assert compared["peer"]["max_rel_rot_deg"] == pytest.approx(peer["max_rel_rot_deg"], abs=1e-6)
    summary = {(s["dataset"], s["row"]): s for s in data["summary"]}
    assert "worse_than_peer" in summary[("toy_room", "ours-calib")]
    md = (tmp_path / "quick.md").read_text()
    assert "worst run / median run" in md and "toy_room" in md
