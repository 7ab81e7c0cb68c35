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

from pipelines._common import UserError, cli_entry, setup_logging, write_json
from pipelines.bench_common import add_engine_arguments, engine_options
from pipelines.calibration_bench import (  # noqa: F401 - the benchmark functions, re-exported
    DATASETS,
    METHODS,
    MULTIVIEW_SETS,
    QUICK,
    SUITE_METHODS,
    VARIANTS,
    _errors,
    _method_row,
    _setting_row,
    _summary,
    _variant_dataset,
    benchmark,
    markdown_table,
    methods_for,
    run_method,
    suite_benchmark,
    suite_markdown,
)

logger = logging.getLogger("pipelines.bench_calibration")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_calibration", description=__doc__.split("\n")[0])
    p.add_argument("datasets", nargs="*", help=f"datasets (default: {' '.join(DATASETS)})")
    p.add_argument("--suite", choices=("default", "quick"), default=None,
                   help="the suite of bench_pose_error (scenes x centred/random zoom x 2/3/5-view subsets x seeds) "
                        "with the calibrate chain (auto) and the peer; per scene worst and median")
    p.add_argument("--seeds", default=None, help="comma list of seeds for --suite (default: the suite's)")
    p.add_argument("--no-peer", action="store_true", help="--suite without the pycolmap rows")
    p.add_argument("--reliability", nargs="+", type=Path, default=None, metavar="JSON",
                   help="instead of running: the reliability plot (confidence vs e_f of every image) from "
                        "bench_calibration / bench_pose_error JSON files; writes --png, --json, --markdown")
    p.add_argument("--png", type=Path, default=None, help="--reliability: the figure")
    p.add_argument("--quick", action="store_true",
                   help="herzjesu, chessboard, sceaux; 4 views; 1200 px (a few minutes)")
    p.add_argument("--views", type=int, default=8, help="first N views of each scene set (original variant)")
    p.add_argument("--zoom-views", type=int, default=4, help="first N views in the zoom variants")
    p.add_argument("--variants", default="original,centre,random", help="comma list of original,centre,random")
    p.add_argument("--methods", help=f"comma list of {','.join(METHODS)} (default: all that apply)")
    p.add_argument("--max-side", type=int, default=None,
                   help="working resolution of every method (long side, px; default 1600, the suite's with --suite)")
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
    if args.reliability:
        from pipelines.bench_reliability import reliability_report

        rep = reliability_report(args.reliability, png=args.png)
        print(rep.markdown())
        if args.markdown:
            args.markdown.parent.mkdir(parents=True, exist_ok=True)
            args.markdown.write_text(rep.markdown() + "\n")
        if args.json:
            write_json(args.json, rep.to_json())
        return 0
    if args.suite:
        from pipelines.bench_common import parse_seeds

        work = Path(tempfile.mkdtemp(prefix="bench_calibration_"))
        try:
            t0 = time.perf_counter()
            methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
            rows = suite_benchmark(args.suite, methods, parse_seeds(args.seeds) if args.seeds else None,
                                   args.max_side, work, args.no_peer)
            elapsed = time.perf_counter() - t0
        finally:
            shutil.rmtree(work, ignore_errors=True)
        table = suite_markdown(rows, f"Calibration, suite {args.suite}")
        print(table)
        if args.markdown:
            args.markdown.parent.mkdir(parents=True, exist_ok=True)
            args.markdown.write_text(table + "\n")
        if args.json:
            write_json(args.json, {"protocol": {"suite": args.suite, "seeds": args.seeds, "max_side": args.max_side},
                                   "seconds": elapsed, "rows": rows})
        return 0
    if args.max_side is None:
        args.max_side = 1600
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
