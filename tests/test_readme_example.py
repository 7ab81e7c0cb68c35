"""The README's Python API example runs as written and gives the sample scene's cameras."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _python_api_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_python_example_runs_and_is_accurate(tmp_path, monkeypatch, capsys):
    from recon.metrics import pose_error_report

    code = _python_api_example()
    monkeypatch.chdir(tmp_path)
    os.symlink(ROOT / "data_samples", tmp_path / "data_samples")
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the documented example itself
    out = capsys.readouterr().out
    rec = scope["rec"]
    assert len(rec.poses) == 4 and "toy_room_mesh.ply" in os.listdir(tmp_path)
    assert out.count("view_") >= 8  # calibration lines and pose lines printed
    assert rec.pose_reliability.status in ("checked", "unchecked", "uncertain")
    assert f"poses {rec.pose_reliability.status}" in out
    gt = json.loads((ROOT / "data_samples/toy_room/gt/cameras.json").read_text())["images"]
    est = rec.poses
    pe = pose_error_report(est, {n: np.asarray(gt[n]["cam_to_world"]) for n in est})
    assert pe.max_rel_rot_deg < 3.0  # self-calibrated 320x240 views (see docs/pose_benchmark.md)
    assert len(scope["mesh"].faces) > 1000
