"""The `calibrate` command: table, JSON output readable as intrinsics.json, clear errors."""

from __future__ import annotations

import json

import numpy as np

from calib.auto import read_intrinsics_file
from pipelines.calibrate import main


def test_pattern_set_to_json(shared_datasets, tmp_path, capsys):
    out = tmp_path / "intrinsics.json"
    assert main([str(shared_datasets / "opencv_chessboard_left"), "--method", "pattern", "-o", str(out), "-q"]) == 0
    table = capsys.readouterr().out
    assert "| left01.jpg | 534.13 |" in table and "pattern" in table
    assert "| left02.jpg | 534.13 |" in table  # its board was dropped as an outlier view; same camera
    data = json.loads(out.read_text())
    assert len(data) == 13 and data["left01.jpg"]["source"] == "pattern"
    assert set(data["left01.jpg"]) == {"fx", "fy", "cx", "cy", "width", "height", "source", "confidence"}
    assert read_intrinsics_file(out)["left05.jpg"].width == 640


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "junk.jpg").write_text("not an image")
    assert main([str(tmp_path / "junk.jpg"), "-q"]) == 2
    assert "no readable images" in capsys.readouterr().err


def test_prior_for_a_blank_image(tmp_path, capsys):
    import cv2

    cv2.imwrite(str(tmp_path / "blank.png"), np.full((60, 80, 3), 128, np.uint8))
    assert main([str(tmp_path / "blank.png"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "prior (guess)" in out
    assert "notes:" in out and "blank.png: " in out.split("notes:")[1]  # why no estimator answered
