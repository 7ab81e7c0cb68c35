"""The depth benchmark as library functions: ground truth of the shared datasets, predictions from a
folder, DM-Calib depth or the reconstruction's depth maps, the metric and scale-aligned rows and
their markdown; the command is `pipelines.bench_depth`."""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import UserError

logger = logging.getLogger("pipelines.bench_depth")


ROW_KEYS = ("dataset", "source", "alignment", "abs_rel", "sq_rel", "rmse", "rmse_log",
            "delta1", "delta2", "delta3", "silog", "pixels")
#: Per-dataset evaluation defaults: DM-Calib domain and the ground-truth depth cap (metres).
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "kitti": {"domain": "outdoor", "max_depth": 80.0},
    "icl_nuim": {"domain": "indoor", "max_depth": 10.0},
    "slambook": {"domain": "indoor", "max_depth": 10.0},
}
FALLBACK_DEFAULTS: dict[str, Any] = {"domain": "indoor", "max_depth": None}
MIN_DEPTH = 1e-3


@dataclass
class Prediction:
    """Depth maps of one source for one dataset: {view name: (H, W) metres, 0 invalid}."""

    depths: dict[str, np.ndarray]
    metric: bool = True  # False: arbitrary scale, the metric row is not meaningful
    note: str = ""
    missing: list[str] = field(default_factory=list)


# --- ground truth ----------------------------------------------------------------------------
def ground_truth(ds, view) -> np.ndarray:
    """(H, W) float32 ground-truth depth (metres, 0 invalid) of a view of a pipelines.datasets Dataset."""
    from depth.io import kitti_lidar_depth, read_depth

    if ds.name == "kitti":
        base = Path(view.path).parent.parent
        stem = Path(view.name).stem
        return kitti_lidar_depth(base / "velodyne" / f"{stem}.bin", base / "calib" / f"{stem}.txt",
                                 (view.intrinsics.height, view.intrinsics.width))
    if view.depth_path is None:
        raise UserError(f"dataset {ds.name}: view {view.name} has no ground-truth depth")
    metres_per_unit = ds.info.get("depth_scale")
    scale = None if metres_per_unit is None or Path(view.depth_path).suffix == ".npy" else 1.0 / metres_per_unit
    depth, _ = read_depth(view.depth_path, depth_scale=scale,
                          expected_size=(view.intrinsics.width, view.intrinsics.height))
    return depth


def resize_nearest(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) depth -> shape (H, W) with nearest neighbour (pixel-centre aligned, as cv2/PIL)."""
    import cv2

    d = np.asarray(depth, dtype=np.float32)
    if d.shape == tuple(shape):
        return d
    return cv2.resize(d, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


# --- sources ---------------------------------------------------------------------------------
def predict_from_dir(ds, folder: Path, depth_scale: float | None = None) -> Prediction:
    """Depth maps DIR/<stem>.<ext> (any format depth.io reads) for every view."""
    from depth.io import DEPTH_EXTENSIONS, read_depth

    if not folder.is_dir():
        raise UserError(f"{folder}: depth folder does not exist")
    depths, missing = {}, []
    for view in ds.views:
        stem = Path(view.name).stem
        files = [folder / f"{stem}{ext}" for ext in DEPTH_EXTENSIONS if (folder / f"{stem}{ext}").is_file()]
        if not files:
            missing.append(view.name)
            continue
        depths[view.name], _ = read_depth(files[0], depth_scale=depth_scale)
    if not depths:
        raise UserError(f"{folder}: no depth map for any view of {ds.name} (expected <stem>.npy, e.g. "
                        f"{Path(ds.views[0].name).stem}.npy)")
    return Prediction(depths, metric=True, missing=missing)


def predict_dmcalib(ds, args: argparse.Namespace, domain: str) -> Prediction:
    """DMDepth on every view with its ground-truth intrinsics."""
    from depth.api import load_dmdepth

    model = load_dmdepth(args.weights, args.base, args.device, args.dtype, args.allow_pickled_decoder,
                         max_side=args.processing_res)
    depths = {}
    for view in ds.views:
        depths[view.name] = model.estimate(view.path, view.intrinsics, domain=domain).depth
    return Prediction(depths, metric=True, note=f"domain {domain}, ground-truth intrinsics")


def run_recon(scene_dir: Path, out: Path, args: argparse.Namespace) -> int:
    """run_sparse_recon on scene_dir -> exit status (its outputs in `out`)."""
    from pipelines import run_sparse_recon

    argv = [str(scene_dir), "-o", str(out), "--mesh", "none", "--overwrite", "--max-side", str(args.max_side)]
    if args.quiet:
        argv.append("-q")
    return run_sparse_recon.main(argv)


def predict_recon(ds, args: argparse.Namespace, work: Path,
                  runner: Callable[[Path, Path, argparse.Namespace], int] | None = None) -> Prediction:
    """The depth maps run_sparse_recon writes for the dataset's views (OUT/depth/<stem>.npy)."""
    from pipelines.datasets import write_scene_dir

    runner = runner or run_recon
    scene = write_scene_dir(ds, work / f"{ds.name}_scene", with_gt=False, with_intrinsics=not args.recon_calibrate)
    out = work / f"{ds.name}_recon"
    rc = runner(scene, out, args)
    if rc != 0 or not (out / "cameras.json").is_file():
        return Prediction({}, metric=False, note=f"run_sparse_recon produced no reconstruction (exit {rc})",
                          missing=[v.name for v in ds.views])
    cams = json.loads((out / "cameras.json").read_text())
    metric = cams.get("units") == "metres"
    depths, missing = {}, []
    for view in ds.views:
        path = out / "depth" / f"{Path(view.name).stem}.npy"
        if path.is_file():
            depths[view.name] = np.load(path, allow_pickle=False).astype(np.float32)
        else:
            missing.append(view.name)
    note = "metric scale known" if metric else "scale unknown (units arbitrary): metric row not meaningful"
    intr = "calibrated by the pipeline" if args.recon_calibrate else "ground-truth intrinsics"
    return Prediction(depths, metric=metric, note=f"{note}; {intr}", missing=missing)


# --- evaluation ------------------------------------------------------------------------------
def evaluate(ds, pred: Prediction, source: str, max_depth: float | None) -> tuple[list[dict[str, Any]], int]:
    """Rows (metric when meaningful, scale) of one source on one dataset, and the number of valid
    ground-truth pixels (in range) over all views (the denominator of the coverage)."""
    from depth.metrics import aggregate, depth_metrics

    alignments = ("metric", "scale") if pred.metric else ("scale",)
    per: dict[str, list] = {a: [] for a in alignments}
    gt_pixels = 0
    for view in ds.views:
        gt = ground_truth(ds, view)
        gt_pixels += int(((gt >= MIN_DEPTH) & (gt <= (max_depth if max_depth is not None else np.inf))).sum())
        if view.name not in pred.depths:
            continue
        p = resize_nearest(pred.depths[view.name], gt.shape)
        for a in alignments:
            try:
                per[a].append(depth_metrics(p, gt, alignment=a, min_depth=MIN_DEPTH, max_depth=max_depth))
            except ValueError as exc:
                logger.warning("%s %s: %s", ds.name, view.name, exc)
    rows = []
    for a in alignments:
        if per[a]:
            values = aggregate(per[a]).to_json()
        else:
            values = {k: None for k in ROW_KEYS[3:-1]} | {"pixels": 0}
        rows.append({"dataset": ds.name, "source": source, "alignment": a, **values})
    return rows, gt_pixels


def markdown(rows: list[dict[str, Any]], notes: list[str]) -> str:
    head = ("| dataset | source | alignment | AbsRel | SqRel | RMSE (m) | RMSE-log | δ1 | δ2 | δ3 | SILog | pixels |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|\n")

    def fmt(v, digits=3):
        return "–" if v is None else f"{v:.{digits}f}"

    body = "".join(
        f"| {r['dataset']} | {r['source']} | {r['alignment']} | {fmt(r['abs_rel'])} | {fmt(r['sq_rel'])} | "
        f"{fmt(r['rmse'])} | {fmt(r['rmse_log'])} | {fmt(r['delta1'])} | {fmt(r['delta2'])} | {fmt(r['delta3'])} | "
        f"{fmt(r['silog'], 2)} | {r['pixels']} |\n"
        for r in rows
    )
    return head + body + "".join(f"\n- {n}" for n in notes) + ("\n" if notes else "")


def bench(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[str]]:
    """All datasets for the chosen source -> (rows, notes)."""
    from pipelines.datasets import load_dataset

    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    source = args.source
    kind = source if source in ("dmcalib", "recon") else "dir"
    label = source if kind != "dir" else f"dir:{Path(source).name}"
    work_ctx = tempfile.TemporaryDirectory(prefix="bench_depth_") if args.work is None else None
    work = Path(work_ctx.name) if work_ctx else Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    try:
        for name in args.datasets:
            try:
                ds = load_dataset(name)
            except FileNotFoundError as exc:
                raise UserError(f"dataset {name}: {exc}") from None
            if args.views:
                ds = ds.subset(list(range(min(args.views, len(ds.views)))))
            defaults = DATASET_DEFAULTS.get(ds.name, FALLBACK_DEFAULTS)
            max_depth = args.max_depth if args.max_depth is not None else defaults["max_depth"]
            if kind == "dir":
                pred = predict_from_dir(ds, Path(source), args.depth_scale)
            elif kind == "dmcalib":
                pred = predict_dmcalib(ds, args, args.domain or defaults["domain"])
            else:
                pred = predict_recon(ds, args, work)
            ds_rows, gt_pixels = evaluate(ds, pred, label, max_depth)
            rows += ds_rows
            cap = f"depth ≤ {max_depth:g} m" if max_depth else "no depth cap"
            coverage = 100.0 * ds_rows[-1]["pixels"] / max(gt_pixels, 1)
            parts = [f"{ds.name} / {label}: {len(pred.depths)}/{len(ds.views)} views, {cap}, "
                     + (f"{coverage:.1f}" if coverage >= 1 or coverage == 0 else f"{coverage:.2g}")
                     + " % of the valid ground-truth pixels evaluated"]
            if pred.note:
                parts.append(pred.note)
            if pred.missing:
                parts.append(f"no prediction for {', '.join(pred.missing)}")
            notes.append("; ".join(parts))
            for r in ds_rows:
                logger.info("%s %s %s: AbsRel %s, δ1 %s, %d px", r["dataset"], r["source"], r["alignment"],
                            r["abs_rel"], r["delta1"], r["pixels"])
    finally:
        if work_ctx is not None:
            work_ctx.cleanup()
    return rows, notes
