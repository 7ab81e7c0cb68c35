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
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import UserError, cli_entry, setup_logging, write_json

logger = logging.getLogger("pipelines.bench_pose_error")

ROWS = {
    "ours-calib": "ours (fixed K from calib)",
    "ours-gt": "ours (GT K)",
    "ours-nocue": "ours (optimize focal = no cue)",
    "pycolmap": "pycolmap incremental SfM",
    "pycolmap-gt": "pycolmap (GT K fixed)",
}
INTRINSICS_ROWS = {
    "gt": ["ours-gt", "pycolmap-gt", "pycolmap"],
    "calib": ["ours-calib", "ours-nocue", "pycolmap"],
    "all": ["ours-calib", "ours-gt", "ours-nocue", "pycolmap", "pycolmap-gt"],
}


def select_views(n: int, count: int | None, first: int | None, seed: int) -> list[int]:
    """`count` consecutive view indices (all when None)."""
    if count is None or count >= n:
        return list(range(n))
    if count < 1:
        raise UserError("--views must be >= 1")
    start = first if first is not None else seed % (n - count + 1)
    if start + count > n:
        raise UserError(f"--first {start} with --views {count} runs past the {n} views")
    return list(range(start, start + count))


def make_bench_scene(ds, indices: list[int], work: Path, zoom: str, zmin: float, zmax: float, seed: int,
                     max_side: int | None):
    """Zoomed (or plain, downscaled) copy of the chosen views laid out as a SCENE_DIR, plus a
    separate gt_intrinsics.json. Returns (scene_dir, zoomed Dataset)."""
    from pipelines.datasets import write_scene_dir, zoom_dataset

    sub = ds.subset(indices)
    if zoom == "none":
        zds = zoom_dataset(sub, work / "src", mode="centre", zmin=1.0, zmax=1.0, seed=seed, max_side=max_side)
    else:
        zds = zoom_dataset(sub, work / "src", mode=zoom, zmin=zmin, zmax=zmax, seed=seed, max_side=max_side)
    scene_dir = write_scene_dir(zds, work / "scene", with_gt=True, with_intrinsics=False)
    write_json(work / "gt_intrinsics.json",
               {v.name: dict(v.intrinsics.to_dict(), source="given (ground truth)", confidence=1.0)
                for v in zds.views})
    return scene_dir, zds


def _errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict[str, Any]:
    from recon.metrics import pose_error_report

    if len(est) < 2:
        return {}
    pe = pose_error_report(est, {n: gt[n] for n in est})
    return {k: pe.to_json()[k] for k in ("max_rel_rot_deg", "mean_rel_rot_deg", "max_centre_err_pct",
                                         "mean_centre_err_pct")}


def ours_options(row: str, work: Path, max_side: int, quiet: bool, graph: str = "auto"):
    """ReconOptions of a benchmark row."""
    from pipelines.run_sparse_recon import ReconOptions

    opts = ReconOptions(mesh="none", max_side=max_side, progress=not quiet, graph=graph)
    if row == "ours-gt":
        opts.intrinsics_file = work / "gt_intrinsics.json"
    elif row == "ours-nocue":
        opts.calib_method = "prior"
        opts.optimize_focal = True
    return opts


def run_ours(scene_dir: Path, work: Path, row: str, max_side: int, quiet: bool, graph: str = "auto"):
    """One run of our pipeline in-process -> ({name: c2w}, info dict)."""
    from pipelines.run_sparse_recon import reconstruct_dir

    result, _ = reconstruct_dir(scene_dir, ours_options(row, work, max_side, quiet, graph))
    est = dict(zip(result.names, result.cam_to_world))
    intr = {result.views[k].name: result.views[k].intrinsics.to_dict() for k in result.recon_idx}
    sources = {result.views[k].name: result.views[k].source for k in result.recon_idx}
    return est, {"intrinsics": intr, "sources": sources, "skipped": result.skipped, "timings": result.timings,
                 "before_refinement": dict(zip(result.names, result.info.get("aligned_cam_to_world", [])))}


def run_peer(zds, row: str, max_side: int, seed: int):
    from recon.colmap import run_pycolmap_sfm

    known = [v.intrinsics for v in zds.views] if row == "pycolmap-gt" else None
    res = run_pycolmap_sfm([v.path for v in zds.views], camera_mode="per_image", known_intrinsics=known,
                           max_image_size=max_side, seed=seed)
    return dict(res.cam_to_world), {"models": res.models, "message": res.message,
                                    "intrinsics": {k: v.to_dict() for k, v in res.intrinsics.items()}}


def bench_one(name: str, seed: int, args, rows: list[str]) -> list[dict[str, Any]]:
    from pipelines.datasets import load_dataset

    ds = load_dataset(name)
    if not ds.has_poses:
        raise UserError(f"dataset {name} has no ground-truth poses")
    idx = select_views(len(ds.views), args.views, args.first, seed)
    keep_work = args.work is not None
    work = Path(args.work) / f"{name}_{args.zoom}_s{seed}" if keep_work else Path(tempfile.mkdtemp(prefix="bench_pose_"))
    if work.exists() and keep_work:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    out = []
    try:
        scene_dir, zds = make_bench_scene(ds, idx, work, args.zoom, args.zmin, args.zmax, seed, args.max_side)
        gt = {v.name: v.cam_to_world for v in zds.views}
        for row in rows:
            t0 = time.perf_counter()
            rec: dict[str, Any] = {"dataset": name, "seed": seed, "views": [ds.views[k].name for k in idx],
                                   "zoom": args.zoom, "row": row, "method": ROWS[row]}
            try:
                if row.startswith("pycolmap"):
                    est, info = run_peer(zds, row, args.max_side, seed)
                else:
                    est, info = run_ours(scene_dir, work, row, args.max_side, args.quiet, args.graph)
                before = info.pop("before_refinement", None)
                rec.update(info)
                rec["registered"] = len(est)
                rec["ok"] = len(est) >= 2
                rec.update(_errors(est, gt))
                if before:
                    rec["before_refinement"] = _errors(before, gt)
            except Exception as exc:  # noqa: BLE001 - one failing run must not end the benchmark
                rec.update({"registered": 0, "ok": False, "message": f"{type(exc).__name__}: {exc}"})
            rec["n_views"] = len(idx)
            rec["seconds"] = time.perf_counter() - t0
            logger.info("%s seed %d %s: %s", name, seed, ROWS[row],
                        f"max rel-rot {rec['max_rel_rot_deg']:.3f} deg, centre {rec['max_centre_err_pct']:.3f} %"
                        if "max_rel_rot_deg" in rec else f"no model ({rec.get('message', '')})")
            out.append(rec)
    finally:
        if not keep_work:
            shutil.rmtree(work, ignore_errors=True)
    return out


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, method): aggregates over seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["dataset"], r["row"]), []).append(r)
    rows = []
    for (ds, row), rs in groups.items():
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
    p.add_argument("datasets", nargs="+", help="dataset names (pipelines.datasets: herzjesu, temple, toy_room, ...)")
    p.add_argument("--views", type=int, default=None, help="number of consecutive views (default all)")
    p.add_argument("--first", type=int, default=None, help="first view (default: seed mod (n - N + 1))")
    p.add_argument("--zoom", choices=("none", "centre", "random"), default="none")
    p.add_argument("--zmin", type=float, default=1.0)
    p.add_argument("--zmax", type=float, default=2.5)
    p.add_argument("--intrinsics", choices=("gt", "calib", "all"), default="all",
                   help="which rows: gt (ours with GT K + pycolmap), calib (ours from calibrate, no cue, pycolmap), all")
    p.add_argument("--methods", default=None, help=f"explicit comma list of rows: {', '.join(ROWS)}")
    p.add_argument("--no-peer", action="store_true", help="skip the pycolmap rows")
    p.add_argument("--seeds", default="0", help="comma list of seeds (default 0)")
    p.add_argument("--max-side", type=int, default=1024, help="downscale images to this long side first (default 1024)")
    p.add_argument("--graph", default="auto")
    p.add_argument("--json", type=Path, default=None, help="write all per-run results and the summary here")
    p.add_argument("--work", type=Path, default=None, help="keep the generated scenes in this folder")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet)
    try:
        seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds must be a comma list of integers, got {args.seeds!r}") from None
    rows = args.methods.split(",") if args.methods else list(INTRINSICS_ROWS[args.intrinsics])
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise UserError(f"unknown --methods {unknown}; choose from {', '.join(ROWS)}")
    if args.no_peer:
        rows = [r for r in rows if not r.startswith("pycolmap")]
    records = []
    for name in args.datasets:
        for seed in seeds:
            records += bench_one(name, seed, args, rows)
    summary = summarise(records)
    title = (f"Pose error, zoom {args.zoom}" + (f" [{args.zmin}, {args.zmax}]" if args.zoom != "none" else "")
             + f", views {args.views or 'all'}, seeds {','.join(map(str, seeds))}, images <= {args.max_side} px")
    print(markdown_table(summary, f"### {title}"))
    if args.json:
        write_json(args.json, {"protocol": vars(args), "summary": summary, "runs": records})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
