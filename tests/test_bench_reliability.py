"""pipelines.bench_reliability: samples from both benchmarks' JSON, bins, the >= 0.7 check, the figure."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipelines.bench_calibration import main
from pipelines.bench_reliability import reliability_report


def _write(tmp_path):
    pose = {"runs": [{"row": "ours-calib", "dataset": "d", "seed": 0, "setting": "d 3 views",
                      "cue_confidence": {"a": 0.9, "b": 0.75, "c": 0.2},
                      "cue_errors": {"a": {"e_f": 0.01, "e_b": 0}, "b": {"e_f": 0.12, "e_b": 0}, "c": {"e_f": 0.3, "e_b": 0}},
                      "selection_decisions": {"b": "refined (focal)"}},
                     {"row": "ours-gt", "dataset": "d", "seed": 0, "cue_confidence": {"a": 1.0},
                      "cue_errors": {"a": {"e_f": 0.0, "e_b": 0}}}]}
    cal = {"rows": [{"method": "auto", "dataset": "e", "variant": "centre", "images": ["x", "y"],
                     "info": {"confidence": [0.8, 0.05]}, "errors": [{"e_f": 0.02, "e_b": 0}, None]},
                    {"method": "multiview", "dataset": "e", "images": ["x"], "info": {"confidence": [0.9]},
                     "errors": [{"e_f": 0.5, "e_b": 0}]}]}
    (tmp_path / "pose.json").write_text(json.dumps(pose))
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    return [tmp_path / "pose.json", tmp_path / "cal.json"]


def test_samples_bins_and_check(tmp_path):
    rep = reliability_report(_write(tmp_path), png=tmp_path / "r.png")
    assert sorted((s.image, s.confidence) for s in rep.samples) == [("a", 0.9), ("b", 0.75), ("c", 0.2), ("x", 0.8)]
    c = rep.confident()
    assert c["n"] == 3 and c["good"] == 2 and c["share"] == pytest.approx(2 / 3) and not c["met"]
    assert c["worst_e_f"] == 0.12
    b7 = next(b for b in rep.bins if b["lo"] == 0.7)
    assert b7["n"] == 1 and b7["e_f_max"] == 0.12
    assert (tmp_path / "r.png").stat().st_size > 5000
    assert "2 of 3 images" in rep.markdown() and "NOT met" in rep.markdown()
    assert next(s for s in rep.samples if s.image == "b").decision == "refined (focal)"


def test_command_writes_json_and_markdown(tmp_path, capsys):
    paths = _write(tmp_path)
    assert main(["--reliability", *map(str, paths), "--json", str(tmp_path / "o.json"),
                 "--markdown", str(tmp_path / "o.md"), "-q"]) == 0
    assert json.loads((tmp_path / "o.json").read_text())["confident"]["n"] == 3
    assert (tmp_path / "o.md").read_text().startswith("| confidence |")
    (tmp_path / "empty.json").write_text("{}")
    assert main(["--reliability", str(tmp_path / "empty.json"), "-q"]) == 2
    assert "no (confidence, e_f) samples" in capsys.readouterr().err


def test_wilson_lower_bound_matches_the_closed_form():
    from scipy.stats import norm

    from pipelines.bench_reliability import wilson_lower_bound

    z = norm.ppf(0.975)
    # 20 of 20: (1 + z^2/2n - z sqrt(z^2/4n^2)) / (1 + z^2/n) = 1 / (1 + z^2/n) = 0.8389
    assert wilson_lower_bound(20, 20) == pytest.approx(1 / (1 + z ** 2 / 20), rel=1e-9)
    assert wilson_lower_bound(95, 100) == pytest.approx(0.8883, abs=1e-4)  # the textbook value
    assert np.isnan(wilson_lower_bound(0, 0))
