"""`bench_pose_error DATASET...` - pose error of the sparse-view reconstruction against ground truth,
with and without the intrinsic cue, beside pycolmap's incremental SfM on the same images (peer).

Protocol per dataset and seed:
1. views: `--views N` consecutive views starting at `--first` (default: seed mod (n - N + 1), so
   seeds walk along the sequence); all views when N is not given.
2. zoom (`--zoom`): "none" = the images as they are; "centre" / "random" = the zoom protocol of the
   calibration benchmark (pipelines.datasets.zoom_dataset: each view zoomed by z ~ U[zmin, zmax]
   about the centre or about a random point, resized back, exact K). Images are first downscaled
   to `--max-side` (default 1024 px long side; K updated exactly).
3. rows (methods):
   - "ours (fixed K from calib)": intrinsics from the project's `calibrate` chain, held fixed;
   - "ours (GT K)": the true intrinsics given as intrinsics.json, held fixed;
   - "ours (optimize focal = no cue)": a field-of-view prior (calibrate method "prior") with the
     focal lengths free in alignment and refinement;
   - "pycolmap incremental SfM": pycolmap 4 defaults, one camera per image, intrinsics unknown
     (the peer); "pycolmap (GT K fixed)": the same with the true K fixed.
4. errors (recon.metrics): relative rotation error over all pairs of registered views (deg);
   camera-centre error after a Sim(3) fit onto gt, in % of the scene extent (largest distance
   between two gt camera centres of the chosen views); registered views; runs with no model.
The table aggregates over seeds: worst-run maximum and mean-of-runs mean.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import cli_entry
from pipelines.bench_common import (
    CUE_FILE,
    ROWS,
    BenchContext,
    add_protocol_arguments,
    group_runs,
    make_bench_scene,
    ours_options,
    parse_protocol_args,
    parse_rows,
    run_all,
    run_suite,
    select_views,
    write_results,
)
from pipelines.pose_suite import PEER_MARGIN_DEG, suite_markdown, suite_summary  # noqa: F401 - re-exported

__all__ = ["ROWS", "make_bench_scene", "ours_options", "select_views", "summarise", "markdown_table", "main"]

logger = logging.getLogger("pipelines.bench_pose_error")

INTRINSICS_ROWS = {
    "gt": ["ours-gt", "pycolmap-gt", "pycolmap"],
    "calib": ["ours-calib", "ours-nocue", "pycolmap"],
    "all": ["ours-calib", "ours-gt", "ours-nocue", "pycolmap", "pycolmap-gt"],
}
#: rows of `--suite`: our cue, the ceiling (true K) and the peer
SUITE_ROWS = ["ours-calib", "ours-gt", "pycolmap"]


def _errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict[str, Any]:
    from recon.metrics import pose_error_report

    if len(est) < 2:
        return {}
    pe = pose_error_report(est, {n: gt[n] for n in est})
    return {k: pe.to_json()[k] for k in ("max_rel_rot_deg", "mean_rel_rot_deg", "max_centre_err_pct",
                                         "mean_centre_err_pct")}


def run_ours(scene_dir: Path, work: Path, row: str, max_side: int, quiet: bool, graph: str = "auto"):
    """One run of our pipeline in-process -> ({name: c2w}, info dict). The ours-calib row writes
    its calibrate output (the cue) to work/CUE_FILE, which ours-calib-fixed then reuses."""
    from pipelines._common import write_json
    from pipelines.run_sparse_recon import reconstruct_dir

    result, _ = reconstruct_dir(scene_dir, ours_options(row, work, max_side, quiet, graph))
    est = dict(zip(result.names, result.cam_to_world))
    intr = {result.views[k].name: result.views[k].intrinsics.to_dict() for k in result.recon_idx}
    sources = {result.views[k].name: result.views[k].source for k in result.recon_idx}
    cue = result.info.get("cue_intrinsics", {})
    if row == "ours-calib" and cue:
        write_json(work / CUE_FILE, {n: dict(c["intrinsics"], source=c["source"], confidence=c["confidence"])
                                     for n, c in cue.items()})
    sel = (result.refine.selection if result.refine is not None else None) or {}
    return est, {"intrinsics": intr, "sources": sources, "skipped": result.skipped, "timings": result.timings,
                 "cue": cue, "selection_decisions": sel.get("decisions"),
                 "self_calibration": result.info.get("self_calibration"),
                 "selection_tests": [{k: t[k] for k in ("larger", "views", "df", "statistic", "chi2_threshold",
                                                        "accepted")} for t in sel.get("tests", [])],
                 "selection_pose_disagreement": sel.get("pose_disagreement"),
                 "principal_point_check": result.info.get("principal_point_check"),
                 "self_calibration_poses": result.info.get("self_calibration_poses") or {},
                 "selection_poses": result.info.get("selection_poses") or {},
                 "principal_point_poses": result.info.get("principal_point_poses") or {},
                 "pose_reliability": result.pose_reliability.to_json() if result.pose_reliability is not None else None,
                 "before_refinement": dict(zip(result.names, result.info.get("aligned_cam_to_world", [])))}


def _intrinsics_errors(found: dict[str, dict], gt: dict[str, Any]) -> dict[str, dict[str, float]]:
    """{name: {"e_f", "e_b"}} of intrinsics dicts against the gt Intrinsics."""
    from calib.camera import Intrinsics
    from calib.metrics import intrinsics_errors

    out = {}
    for n, d in found.items():
        if n in gt and d:
            est = Intrinsics.from_dict(d)
            e = intrinsics_errors(est.resized_to(gt[n].width, gt[n].height), gt[n]).to_json()
            out[n] = {"e_f": e["e_f"], "e_b": e["e_b"]}
    return out


def run_peer(zds, row: str, max_side: int, seed: int):
    from recon.colmap import run_pycolmap_sfm

    known = [v.intrinsics for v in zds.views] if row == "pycolmap-gt" else None
    res = run_pycolmap_sfm([v.path for v in zds.views], camera_mode="per_image", known_intrinsics=known,
                           max_image_size=max_side, seed=seed)
    return dict(res.cam_to_world), {"models": res.models, "message": res.message,
                                    "intrinsics": {k: v.to_dict() for k, v in res.intrinsics.items()}}


def measure_pose(ctx: BenchContext, row: str, rec: dict[str, Any]) -> str:
    """Fill one run's record with its pose errors against the zoomed dataset's gt cameras."""
    a = ctx.args
    if row.startswith("pycolmap"):
        est, info = run_peer(ctx.zds, row, a.max_side, ctx.seed)
    else:
        est, info = run_ours(ctx.scene_dir, ctx.work, row, a.max_side, a.quiet, a.graph)
    gt = {v.name: v.cam_to_world for v in ctx.zds.views}
    gt_k = {v.name: v.intrinsics for v in ctx.zds.views}
    before = info.pop("before_refinement", None)
    compared = info.pop("self_calibration_poses", None) or {}
    joint = info.pop("selection_poses", None) or {}
    pp_freed = info.pop("principal_point_poses", None) or {}
    rec.update(info)
    if row.startswith("ours"):  # the cue's and the final intrinsics' errors, with the cue's confidence
        cue = info.get("cue", {})
        rec["cue_errors"] = _intrinsics_errors({n: c["intrinsics"] for n, c in cue.items()}, gt_k)
        rec["cue_confidence"] = {n: c["confidence"] for n, c in cue.items()}
        rec["final_errors"] = _intrinsics_errors(info.get("intrinsics", {}), gt_k)
    rec["registered"] = len(est)
    rec["ok"] = len(est) >= 2
    rec.update(_errors(est, gt))
    if before:
        rec["before_refinement"] = _errors(before, gt)
    if compared:  # the self-calibrated comparison's models: cue / self-calibrated (adjusted) / peer
        rec["self_calibration_pose_errors"] = {label: _errors(p, gt) for label, p in compared.items()}
    if joint:  # the model selection's joint test: the cue held and every cue focal freed, same tracks
        rec["selection_pose_errors"] = {label: _errors(p, gt) for label, p in joint.items()}
    if pp_freed:  # recon.principal_point_check: each tested view's focal and principal point freed
        rec["principal_point_pose_errors"] = {name: _errors(p, gt) for name, p in pp_freed.items()}
    if "max_rel_rot_deg" not in rec:
        return f"no model ({rec.get('message', '')})"
    return f"max rel-rot {rec['max_rel_rot_deg']:.3f} deg, centre {rec['max_centre_err_pct']:.3f} %"


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, method): aggregates over seeds."""
    rows = []
    for (ds, row), rs in group_runs(records).items():
        good = [r for r in rs if "max_rel_rot_deg" in r]
        n_views = rs[0]["n_views"]
        rows.append({
            "dataset": ds, "method": ROWS[row], "row": row, "runs": len(rs),
            "no_model": sum(1 for r in rs if not r.get("ok")),
            "registered_min": min(r["registered"] for r in rs), "n_views": n_views,
            "all_registered_runs": sum(1 for r in rs if r["registered"] == n_views),
            "max_rel_rot_deg": max((r["max_rel_rot_deg"] for r in good), default=float("nan")),
            "mean_rel_rot_deg": float(np.mean([r["mean_rel_rot_deg"] for r in good])) if good else float("nan"),
            "max_centre_err_pct": max((r["max_centre_err_pct"] for r in good), default=float("nan")),
            "mean_centre_err_pct": float(np.mean([r["mean_centre_err_pct"] for r in good])) if good else float("nan"),
            "seconds_mean": float(np.mean([r["seconds"] for r in rs])),
        })
    return rows


def markdown_table(rows: list[dict[str, Any]], title: str = "") -> str:
    def f(x: float, nd: int = 2) -> str:
        return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"

    lines = [title, ""] if title else []
    lines += ["| dataset | method | runs | no model | registered (worst run) | max rel-rot (deg) | mean rel-rot (deg) "
              "| max centre err (% extent) | mean centre err (%) | time (s) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dataset']} | {r['method']} | {r['runs']} | {r['no_model']} | "
                     f"{r['registered_min']}/{r['n_views']} | {f(r['max_rel_rot_deg'], 3)} | "
                     f"{f(r['mean_rel_rot_deg'], 3)} | {f(r['max_centre_err_pct'])} | {f(r['mean_centre_err_pct'])} | "
                     f"{f(r['seconds_mean'], 1)} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_pose_error", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="*", help="dataset names (pipelines.datasets: herzjesu, castle, temple, "
                                               "toy_room, ...); none with --suite")
    p.add_argument("--intrinsics", choices=("gt", "calib", "all"), default="all",
                   help="which rows: gt (ours with GT K + pycolmap), calib (ours from calibrate, no cue, pycolmap), all")
    p.add_argument("--methods", default=None, help=f"explicit comma list of rows: {', '.join(ROWS)}")
    p.add_argument("--suite", choices=("default", "quick"), default=None,
                   help="run a fixed suite (pipelines.bench_common.SUITES): default = every scene x centred/random "
                        "zoom x 2/3/5-view subsets x seeds 0-4; quick = a few minutes (CI)")
    p.add_argument("--markdown", type=Path, default=None, help="also write the table(s) here")
    add_protocol_arguments(p)
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    from pipelines._common import UserError

    args = parse_protocol_args(build_parser(), argv)
    default_rows = SUITE_ROWS if args.suite else list(INTRINSICS_ROWS[args.intrinsics])
    rows = parse_rows(args.methods.split(",") if args.methods else default_rows, args.no_peer)
    if args.suite:
        settings, records = run_suite(args, rows, measure_pose, logger, prefix="bench_pose_")
        summary = suite_summary(records)
        text = suite_markdown(summary, records, f"Pose error, suite {args.suite} ({len(settings)} settings)")
    else:
        if not args.datasets:
            raise UserError("give one or more datasets, or --suite default|quick")
        seeds, records = run_all(args, rows, measure_pose, logger, prefix="bench_pose_")
        summary = summarise(records)
        title = (f"Pose error, zoom {args.zoom}" + (f" [{args.zmin}, {args.zmax}]" if args.zoom != "none" else "")
                 + f", views {args.views or 'all'}" + (f" step {args.step}" if args.step != 1 else "")
                 + f", seeds {','.join(map(str, seeds))}, images <= {args.max_side} px")
        text = markdown_table(summary, f"### {title}")
    print(text)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text + "\n")
    write_results(args, summary, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
