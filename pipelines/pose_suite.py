"""Summaries of a pose-error suite (`bench_pose_error --suite ...`): per scene and row the worst and
the median run, runs with every view registered, and the runs where ours was worse than the
self-calibrating peer (pycolmap) by more than PEER_MARGIN_DEG; for our cue's row, how many runs
the pipeline reported checked / unchecked / uncertain (recon.pose_reliability) and the median
error of the checked ones."""

from __future__ import annotations

from typing import Any

import numpy as np

from pipelines.bench_common import ROWS, group_runs
from pipelines.pose_ambiguity import run_status
from recon.pose_reliability import STATUSES


def suite_summary(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (scene, row) over every setting and seed of a suite: worst run and median run of the
    max rel-rot and max centre error, runs with every view registered, and - for ours-calib -
    the runs where pycolmap registered every view but ours was more than PEER_MARGIN_DEG worse."""
    peer = {(r["setting"], r["seed"]): r for r in records if r["row"] == "pycolmap"}
    out = []
    for (ds, row), rs in group_runs(records).items():
        good = [r for r in rs if "max_rel_rot_deg" in r]
        rot = np.array([r["max_rel_rot_deg"] for r in good])
        ctr = np.array([r["max_centre_err_pct"] for r in good])
        item = {"dataset": ds, "row": row, "method": ROWS[row], "runs": len(rs),
                "all_registered_runs": sum(1 for r in rs if r["registered"] == r["n_views"]),
                "worst_rel_rot_deg": float(rot.max()) if rot.size else float("nan"),
                "median_rel_rot_deg": float(np.median(rot)) if rot.size else float("nan"),
                "worst_centre_pct": float(ctr.max()) if ctr.size else float("nan"),
                "median_centre_pct": float(np.median(ctr)) if ctr.size else float("nan"),
                "worst_setting": good[int(rot.argmax())]["setting"] + f" seed {good[int(rot.argmax())]['seed']}"
                if rot.size else ""}
        if row.startswith("ours-calib"):
            worse = []
            for r in rs:
                p = peer.get((r["setting"], r["seed"]))
                if p is None or p["registered"] != p["n_views"] or "max_rel_rot_deg" not in p:
                    continue
                if r["registered"] != r["n_views"] or r.get("max_rel_rot_deg", np.inf) > p["max_rel_rot_deg"] + \
                        PEER_MARGIN_DEG:
                    worse.append(f"{r['setting']} seed {r['seed']}")
            item["worse_than_peer"] = worse
            status = [(run_status(r), r["max_rel_rot_deg"]) for r in good]
            item["pose_status"] = {st: sum(1 for s, _ in status if s == st) for st in STATUSES}
            checked = [e for s, e in status if s == "checked"]
            item["median_rel_rot_checked_deg"] = float(np.median(checked)) if checked else float("nan")
        out.append(item)
    return out


#: "never worse than the self-calibrating peer" margin of issue 10 (deg)
PEER_MARGIN_DEG = 0.2


def suite_markdown(summary: list[dict[str, Any]], records: list[dict[str, Any]], title: str) -> str:
    def f(x: float, nd: int = 2) -> str:
        return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"

    lines = [f"### {title}", "", "Per scene, over every setting and seed (worst run / median run):", "",
             ("| scene | method | runs | all views registered | max rel-rot worst (deg) | median (deg) "
              "| max centre worst (%) | median (%) | worst run | runs worse than pycolmap + 0.2 deg "
              "| poses checked / unchecked / uncertain (runs with a model) | median of the checked (deg) |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        worse = r.get("worse_than_peer")
        st = r.get("pose_status")
        status = " / ".join(str(st[k]) for k in STATUSES) if st else "-"
        lines.append(f"| {r['dataset']} | {r['method']} | {r['runs']} | {r['all_registered_runs']}/{r['runs']} | "
                     f"{f(r['worst_rel_rot_deg'], 3)} | {f(r['median_rel_rot_deg'], 3)} | {f(r['worst_centre_pct'])} | "
                     f"{f(r['median_centre_pct'])} | {r['worst_setting']} | "
                     f"{'-' if worse is None else (len(worse) if worse else 0)} | {status} | "
                     f"{f(r.get('median_rel_rot_checked_deg'), 3) if st else '-'} |")
    lines += ["", "Per setting (rows side by side; max rel-rot deg / max centre % / registered, worst seed):", ""]
    rows = list(dict.fromkeys(r["row"] for r in records))
    lines += ["| setting | " + " | ".join(ROWS[r] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    by: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault((r["setting"], r["row"]), []).append(r)
    for setting in dict.fromkeys(r["setting"] for r in records):
        cells = []
        for row in rows:
            rs = by.get((setting, row), [])
            good = [r for r in rs if "max_rel_rot_deg" in r]
            if not good:
                cells.append("no model")
                continue
            cells.append(f"{max(r['max_rel_rot_deg'] for r in good):.3f} / "
                         f"{max(r['max_centre_err_pct'] for r in good):.2f} / "
                         f"{min(r['registered'] for r in rs)}/{rs[0]['n_views']}")
        lines.append(f"| {setting} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
