"""pipelines.pose_ambiguity: the pose disagreement of the self-calibration check against the error."""

from __future__ import annotations

import json

import pytest

from pipelines import pose_ambiguity as pa


def _run(d, err, stat, decision="kept", thr=16.27, amb=None, row="ours-calib"):
    amb = (abs(stat) <= thr and d > 1.0) if amb is None else amb
    return {"row": row, "setting": "scene 3 views", "seed": 0, "max_rel_rot_deg": err, "registered": 3, "n_views": 3,
            "self_calibration": {"decision": decision, "statistic": stat, "chi2_threshold": thr,
                                 "pose_disagreement": {"max_rel_rot_deg": d, "ambiguous": amb, "per_view_deg": {}}}}


RUNS = [_run(0.2, 0.3, 0.5), _run(0.3, 2.0, 1.0), _run(4.5, 3.2, 0.8), _run(8.0, 17.0, -10.0),
        _run(12.0, 6.0, -900.0), _run(2.0, 0.3, 120.0, "replaced"),
        _run(3.0, 1.0, 0.1, row="ours-gt"),  # not a cue run
        {"row": "ours-calib", "max_rel_rot_deg": 1.0, "self_calibration": {"decision": "not run"}}]


def test_samples_groups_and_bands():
    s = pa.samples_from_runs(RUNS)
    assert len(s) == 6
    assert [x.group for x in s] == ["tie", "tie", "tie", "tie", "cue clearly better", "replaced"]
    rows = {(r["group"], r["from_deg"]): r for r in pa.band_table(s)}
    assert rows[("tie", 0.0)]["runs"] == 2 and rows[("tie", 0.0)]["median_error_deg"] == pytest.approx(1.15)
    assert rows[("tie", 0.0)]["share_wrong"] == pytest.approx(0.5)
    assert rows[("tie", 2.0)]["worst_error_deg"] == pytest.approx(3.2)
    assert rows[("tie", 5.0)]["to_deg"] is None and rows[("tie", 5.0)]["runs"] == 1
    assert rows[("cue clearly better", 5.0)]["runs"] == 1 and rows[("replaced", 2.0)]["runs"] == 1
    summary = pa.flag_summary(s)
    # flagged: the two ties above 1 deg, both wrong; wrong ties: 3 (2.0, 3.2, 17.0), 2 of them flagged
    assert (summary["flagged"], summary["flagged_wrong"]) == (2, 2)
    assert (summary["ties"], summary["ties_wrong"], summary["ties_wrong_flagged"]) == (4, 3, 2)


def test_main_writes_table_plot_and_samples(tmp_path):
    src = tmp_path / "suite.json"
    src.write_text(json.dumps({"runs": RUNS}))
    assert pa.main([str(src), "--out", str(tmp_path / "amb")]) == 0
    text = (tmp_path / "amb.md").read_text()
    assert "Flagged ambiguous" in text and "| tie | 0-0.5 | 2 | 1.15 |" in text
    doc = json.loads((tmp_path / "amb.json").read_text())
    assert doc["comparison"]["summary"]["flagged"] == 2 and len(doc["comparison"]["samples"]) == 6
    assert doc["selection"]["samples"] == []  # no run carries the model selection's disagreement
    assert (tmp_path / "amb.png").stat().st_size > 10_000 and (tmp_path / "amb_selection.png").is_file()


def test_the_model_selection_stage_groups_by_its_joint_test():
    runs = [{"row": "ours-calib", "setting": "s", "seed": 1, "max_rel_rot_deg": e, "registered": 2, "n_views": 2,
             "selection_tests": [{"statistic": st, "chi2_threshold": 13.8, "accepted": st > 13.8}],
             "selection_pose_disagreement": {"max_rel_rot_deg": d, "ambiguous": st <= 13.8 and d > 1.0}}
            for e, st, d in ((26.7, 2.0, 5.4), (0.2, 1.0, 0.1), (1.0, 90.0, 3.0))]
    s = pa.samples_from_runs(runs, "selection")
    assert [x.group for x in s] == ["tie", "tie", "cue rejected"] and [x.ambiguous for x in s] == [True, False, False]
    assert pa.samples_from_runs(runs, "comparison") == []


def test_error_by_pose_status():
    """A run's status as recorded, else assessed from its record (sources, the two disagreements,
    its final intrinsics); the table has each status per zoom protocol and over all."""
    centred = {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}

    def run(err, zoom, **fields):
        return {"row": "ours-calib", "max_rel_rot_deg": err, "zoom": zoom, "sources": {"a": "multiview"},
                "intrinsics": {"a": centred}, "self_calibration": {"decision": "kept"}, **fields}

    runs = [run(0.4, "centre"), run(0.8, "centre"), run(3.0, "random"),
            run(9.0, "centre", sources={"a": "prior+refined"}),
            run(5.0, "random", intrinsics={"a": dict(centred, cx=319.5 + 50.0)}),  # 5.7 deg off the centre
            run(2.0, "centre", self_calibration={"decision": "not run", "reason": "two views"}),
            run(7.0, "random", pose_reliability={"status": "uncertain"}),
            run(1.0, "centre", row="ours-gt")]
    assert [pa.run_status(r) for r in runs[:7]] == ["checked"] * 3 + ["uncertain"] * 2 + ["unchecked", "uncertain"]
    rows = {(r["status"], r["zoom"]): r for r in pa.status_table(runs)}
    assert rows[("checked", "centre")]["runs"] == 2 and rows[("checked", "centre")]["median_error_deg"] == pytest.approx(0.6)
    assert rows[("checked", "all")]["runs"] == 3 and rows[("checked", "all")]["share_above_1"] == pytest.approx(1 / 3)
    assert rows[("uncertain", "random")]["runs"] == 2 and rows[("uncertain", "random")]["worst_error_deg"] == 7.0
    assert rows[("uncertain", "all")]["share_above_2"] == 1.0 and rows[("unchecked", "random")]["runs"] == 0
    assert "| checked | centre | 2 | 0.60 |" in pa.status_markdown(runs)
