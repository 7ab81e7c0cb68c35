"""The calibration benchmark: table and JSON on the board and EXIF sets (fast methods), the method
selection per dataset, and argument errors."""

from __future__ import annotations

import json

from pipelines.bench_calibration import main, markdown_table, methods_for


def test_methods_per_dataset():
    assert "pattern" in methods_for("chessboard", "original") and "multiview" not in methods_for("chessboard", "original")
    assert {"multiview", "pycolmap"} <= set(methods_for("herzjesu", "random"))
    assert "exif" in methods_for("sceaux", "original") and "exif" not in methods_for("herzjesu", "original")


def test_board_and_exif_rows(shared_datasets, tmp_path, capsys):
    out = tmp_path / "bench.json"
    md = tmp_path / "bench.md"
    code = main(["chessboard", "sceaux", "--variants", "original", "--methods", "pattern,exif,prior",
                 "--json", str(out), "--markdown", str(md), "-q"])
    assert code == 0
    table = capsys.readouterr().out
    assert table.startswith("| dataset | variant | method |") and md.read_text().strip() == table.strip()
    rows = {(r["dataset"], r["method"]): r for r in json.loads(out.read_text())["rows"]}
    pattern = rows[("chessboard", "pattern")]["summary"]
    assert pattern["answered"] == 13 and pattern["e_f"]["max"] < 0.01 and pattern["e_b"]["max"] < 0.02
    exif = rows[("sceaux", "exif")]["summary"]
    assert exif["answered"] == 2 and abs(exif["e_f"]["mean"] - 0.0137) < 0.003  # CIPA diagonal rule, -1.4 %
    prior = rows[("sceaux", "prior")]
    assert prior["summary"]["answered"] == 2 and len(prior["errors"]) == 2 and prior["estimates"][0]["width"] == 2832


def test_unanswered_rows_print_dashes():
    row = {"dataset": "kitti", "variant": "original", "method": "vanishing", "summary": {"answered": 0, "n": 3},
           "seconds_per_image": 0.5}
    assert "| 0/3 | – | – |" in markdown_table([row])


def test_argument_errors(capsys):
    assert main(["nosuchset", "-q"]) == 2
    assert "unknown dataset" in capsys.readouterr().err
    assert main(["chessboard", "--variants", "sideways", "-q"]) == 2
    assert "unknown variant" in capsys.readouterr().err
    assert main(["chessboard", "--methods", "magic", "-q"]) == 2
    assert "unknown method" in capsys.readouterr().err
