"""`bench_calibration [DATASET...]` - intrinsics error of every weight-free calibration method on the
datasets with ground-truth intrinsics, on the originals and on the zoom protocol, beside pycolmap's
own self-calibration (the peer).

Protocol:
1. datasets: herzjesu, temple, dino, kitti, icl_nuim, lego, chessboard, sceaux (the ones with
   ground-truth intrinsics in ../shared/datasets); scene sets use their first `--views` views.
2. variants: "original" (the images as they are); for multi-view scene sets also the zoom
   protocol (`pipelines.datasets.zoom_dataset`, first `--zoom-views` views, images first
   downscaled to `--max-side`): every view independently zoomed by z ~ U[1, 2.5] with a window
   of size 1/z about the centre ("centre", optical zoom) or about a random point ("random",
   cropped photos: principal points far from the centre), resized back, exact K update.
3. methods: exif, multiview, vanishing, pattern (chessboard set), prior, auto (the `calibrate`
   chain), and the peer "pycolmap" = pycolmap 4 incremental SfM with one SIMPLE_RADIAL camera per
   image (principal point at the centre, default focal 1.2 x long side), on the same images.
   A method that cannot answer an image (no EXIF, no board, not registered, ...) leaves it out:
   "answered" counts the images it calibrated; the errors are over those. "vanishing" counts
   every estimate the estimator returns, whatever its confidence (the `calibrate` chain only
   takes those with confidence >= 0.3).
4. errors (calib.metrics): e_f = max relative focal error over fx, fy; e_b = max(2|dcx|/w,
   2|dcy|/h); mean / median / max per method, dataset and variant; seconds per image (wall clock).
Writes a markdown table to stdout (and `--markdown FILE`) and everything, per image, as JSON.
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
from pipelines.bench_common import add_engine_arguments, engine_options

logger = logging.getLogger("pipelines.bench_calibration")

DATASETS = ("herzjesu", "temple", "dino", "kitti", "icl_nuim", "lego", "chessboard", "sceaux")
#: scene sets whose views overlap: multi-view methods and the zoom protocol apply
MULTIVIEW_SETS = ("herzjesu", "temple", "dino", "lego", "icl_nuim", "slambook", "toy_room")
METHODS = ("exif", "multiview", "vanishing", "pattern", "prior", "auto", "pycolmap")
VARIANTS = ("original", "centre", "random")
QUICK = {"datasets": ("herzjesu", "chessboard", "sceaux"), "views": 4, "zoom_views": 4, "max_side": 1200}


def methods_for(dataset: str, variant: str) -> list[str]:
    """The methods that make sense for a dataset (pattern only on the board set, multi-view only on
    overlapping sets, EXIF only where files carry it)."""
    out = ["vanishing", "prior", "auto"]
    if dataset in MULTIVIEW_SETS:
        out = ["multiview", "pycolmap"] + out
    if dataset == "chessboard":
        out = ["pattern"] + out
    if dataset == "sceaux" and variant == "original":
        out = ["exif"] + out
    return out


def _errors(estimates: list[Any], gts: list[Any]) -> list[dict[str, float] | None]:
    from calib.metrics import intrinsics_errors

    out = []
    for est, gt in zip(estimates, gts):
        if est is None:
            out.append(None)
            continue
        if (est.width, est.height) != (gt.width, gt.height):
            est = est.resized_to(gt.width, gt.height)
        out.append(intrinsics_errors(est, gt).to_json())
    return out


def run_method(method: str, paths: list[Path], max_side: int) -> tuple[list[Any], dict[str, Any]]:
    """Per-image estimates (Intrinsics or None) and extra info for one method on one image set."""
    from calib import calibrate

    info: dict[str, Any] = {}
    if method == "pycolmap":
        from recon.colmap import run_pycolmap_sfm

        res = run_pycolmap_sfm(paths, camera_mode="per_image", max_image_size=max_side)
        info = {"registered": len(res.registered), "models": res.models, "message": res.message}
        return [res.intrinsics.get(p.name) for p in paths], info
    if method == "multiview":
        from calib.multiview import MultiViewOptions, calibrate_multiview

        res = calibrate_multiview(paths, MultiViewOptions(max_side=max_side))
        info = {
            "unconstrained": {paths[k].name: v for k, v in res.unconstrained.items()},
            "principal_point_estimated": res.principal_point_estimated,
            "confidence": res.confidence,
            "stats": res.stats,
        }
        return list(res.intrinsics), info
    if method == "vanishing":
        from calib.vanishing import calibrate_vanishing

        res = [calibrate_vanishing(p, max_side=max_side) for p in paths]
        info = {"confidence": [r.confidence for r in res], "n_orthogonal": [r.n_orthogonal for r in res],
                "principal_point_estimated": [r.principal_point_estimated for r in res]}
        return [r.intrinsics for r in res], info
    results = calibrate(paths, method=method, max_side=max_side, vanishing_candidates=(method == "auto"))
    info = {"sources": [r.source for r in results], "confidence": [r.confidence for r in results]}
    wanted = {"auto": None, "exif": "exif", "vanishing": "vanishing", "pattern": "pattern", "prior": "prior"}[method]
    # a single method's fallback to the prior is not an answer of that method
    return [r.intrinsics if wanted is None or r.source == wanted else None for r in results], info


def _summary(errors: list[dict[str, float] | None]) -> dict[str, Any]:
    vals = [e for e in errors if e is not None]
    out: dict[str, Any] = {"answered": len(vals), "n": len(errors)}
    for key in ("e_f", "e_b"):
        if vals:
            x = np.array([e[key] for e in vals])
            out[key] = {"mean": float(x.mean()), "median": float(np.median(x)), "max": float(x.max())}
    return out


def _variant_dataset(base, name: str, variant: str, views: int | None, zoom_views: int, max_side: int, seed: int,
                     work: Path):
    """The images of one (dataset, variant): the first views, or their zoomed copies under `work`."""
    from pipelines.datasets import zoom_dataset

    if variant == "original":
        count = len(base.views) if views is None or name not in MULTIVIEW_SETS else min(views, len(base.views))
        return base.subset(list(range(count)))
    idx = list(range(min(zoom_views, len(base.views))))
    return zoom_dataset(base, work / f"{name}-{variant}", mode=variant, seed=seed, views=idx, max_side=max_side)


def _method_row(name: str, variant: str, method: str, ds, max_side: int) -> dict[str, Any]:
    """Run one method on one image set -> its result row."""
    paths = [Path(v.path) for v in ds.views]
    gts = [v.intrinsics for v in ds.views]
    logger.info("%s / %s / %s (%d images)", name, variant, method, len(paths))
    t0 = time.perf_counter()
    try:
        estimates, info = run_method(method, paths, max_side)
    except Exception as exc:  # noqa: BLE001 - one failing method must not stop the benchmark
        logger.warning("%s / %s / %s failed: %s", name, variant, method, exc)
        estimates, info = [None] * len(paths), {"error": str(exc)}
    seconds = time.perf_counter() - t0
    errors = _errors(estimates, gts)
    return {
        "dataset": name,
        "variant": variant,
        "method": method,
        "images": [p.name for p in paths],
        "estimates": [None if e is None else e.to_dict() for e in estimates],
        "ground_truth": [g.to_dict() for g in gts],
        "errors": errors,
        "summary": _summary(errors),
        "seconds_per_image": seconds / max(1, len(paths)),
        "info": info,
        "zoom": ds.info.get("zoom"),
    }


def _setting_row(name: str, variant: str, method: str, views: int | None, zoom_views: int, max_side: int,
                 seed: int, work: Path) -> dict[str, Any]:
    """One (dataset, variant, method) run on its own (a parallel task; its own zoomed copies in `work`)."""
    from pipelines.datasets import load_dataset

    ds = _variant_dataset(load_dataset(name), name, variant, views, zoom_views, max_side, seed, work)
    return _method_row(name, variant, method, ds, max_side)


def benchmark(
    datasets: list[str],
    variants: list[str],
    methods: list[str] | None,
    views: int | None,
    zoom_views: int,
    max_side: int,
    seed: int,
    work: Path,
    engine: Any = None,
) -> list[dict[str, Any]]:
    """Every (dataset, variant, method) row; serially, or as pipelines.batch tasks with
    `engine` (EngineOptions), the rows in the serial order."""
    from pipelines.datasets import load_dataset

    rows, settings = [], []
    for name in datasets:
        try:
            base = load_dataset(name)
        except FileNotFoundError as exc:
            logger.warning("%s: skipped (%s)", name, exc)
            continue
        for variant in variants:
            if variant != "original" and name not in MULTIVIEW_SETS:
                continue
            chosen = [m for m in methods_for(name, variant) if methods is None or m in methods]
            if engine is not None:
                settings += [(name, variant, m) for m in chosen]
                continue
            ds = _variant_dataset(base, name, variant, views, zoom_views, max_side, seed, work)
            rows += [_method_row(name, variant, m, ds, max_side) for m in chosen]
    if engine is None:
        return rows
    from pipelines.batch import Task, run_tasks

    tasks = [Task(f"{n}/{v}/{m}", _setting_row, (n, v, m, views, zoom_views, max_side, seed, work / f"{n}-{v}-{m}"))
             for n, v, m in settings]
    run = run_tasks(tasks, engine, desc="bench_calibration")
    for res in run.results:
        if not res.ok:
            raise UserError(f"{res.key}: {res.error}")
    return [res.value for res in run.results]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| dataset | variant | method | answered | e_f mean | e_f median | e_f max | e_b mean | e_b median | e_b max | s/image |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["summary"]
        label = "pycolmap (peer)" if r["method"] == "pycolmap" else r["method"]
        if s["answered"] == 0:
            cells = ["–"] * 6
        else:
            cells = [f"{s[k][m]:.3f}" for k in ("e_f", "e_b") for m in ("mean", "median", "max")]
        lines.append(
            f"| {r['dataset']} | {r['variant']} | {label} | {s['answered']}/{s['n']} | " + " | ".join(cells)
            + f" | {r['seconds_per_image']:.1f} |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_calibration", description=__doc__.split("\n")[0])
    p.add_argument("datasets", nargs="*", help=f"datasets (default: {' '.join(DATASETS)})")
    p.add_argument("--quick", action="store_true",
                   help="herzjesu, chessboard, sceaux; 4 views; 1200 px (a few minutes)")
    p.add_argument("--views", type=int, default=8, help="first N views of each scene set (original variant)")
    p.add_argument("--zoom-views", type=int, default=4, help="first N views in the zoom variants")
    p.add_argument("--variants", default="original,centre,random", help="comma list of original,centre,random")
    p.add_argument("--methods", help=f"comma list of {','.join(METHODS)} (default: all that apply)")
    p.add_argument("--max-side", type=int, default=1600, help="working resolution of every method (long side, px)")
    p.add_argument("--seed", type=int, default=0, help="zoom protocol seed")
    p.add_argument("--json", type=Path, help="write all results (per image) here")
    p.add_argument("--markdown", type=Path, help="also write the table here")
    p.add_argument("-q", "--quiet", action="store_true")
    add_engine_arguments(p)
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet)
    datasets = list(args.datasets) or list(QUICK["datasets"] if args.quick else DATASETS)
    views, zoom_views, max_side = args.views, args.zoom_views, args.max_side
    if args.quick:
        views, zoom_views, max_side = QUICK["views"], QUICK["zoom_views"], QUICK["max_side"]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise UserError(f"unknown variant(s) {bad}; choose from {', '.join(VARIANTS)}")
    methods = None
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in METHODS]
        if bad:
            raise UserError(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}")
    if views is not None and views < 2:
        raise UserError("--views must be >= 2")
    if zoom_views < 2:
        raise UserError("--zoom-views must be >= 2")
    from pipelines.datasets import LOADERS, shared_datasets_root

    unknown = [d for d in datasets if d.lower() not in LOADERS]
    if unknown:
        raise UserError(f"unknown dataset(s) {unknown}; known: {', '.join(LOADERS)}")
    if shared_datasets_root() is None and any(d != "toy_room" for d in datasets):
        raise UserError("the shared datasets folder (../shared/datasets) is absent")
    work = Path(tempfile.mkdtemp(prefix="bench_calibration_"))
    try:
        t0 = time.perf_counter()
        rows = benchmark(datasets, variants, methods, views, zoom_views, max_side, args.seed, work,
                         engine=engine_options(args))
        elapsed = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)
    table = markdown_table(rows)
    print(table)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table + "\n")
    if args.json:
        write_json(args.json, {
            "protocol": {"datasets": datasets, "variants": variants, "views": views, "zoom_views": zoom_views,
                         "max_side": max_side, "seed": args.seed, "zoom_range": [1.0, 2.5]},
            "seconds": elapsed,
            "rows": rows,
        })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
