"""`bench_relative_distance DATASET...` - relative distance error of the reconstructed geometry, with
and without the intrinsic cue, beside pycolmap (peer).

Relative distance error (recon.metrics.relative_distance_report): over random pairs of
corresponding points, median of |s d_est - d_gt| / d_gt with the global scale s = median(d_gt /
d_est) - scale-free, so metric and arbitrary-scale reconstructions compare alike.

Correspondences ("GT points"):
- sparse (every dataset with gt poses): each reconstructed 3-D point of a feature track is paired
  with the same track's observations triangulated with the ground-truth cameras (gt K and poses);
  for pycolmap its points3D with their tracks;
- dense (also reported when the views carry gt depth as .npy and no zoom is applied): every
  confident pixel of our depth maps against the gt depth lifted with the gt camera.
The view selection and zoom protocol are those of bench_pose_error.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics
from calib.geometry import triangulate_observations
from pipelines._common import UserError, cli_entry, setup_logging
from pipelines.bench_common import (
    ROWS,
    BenchContext,
    add_protocol_arguments,
    group_runs,
    ours_options,
    parse_rows,
    run_all,
    write_results,
)

logger = logging.getLogger("pipelines.bench_relative_distance")

DEFAULT_ROWS = ["ours-calib", "ours-gt", "ours-nocue", "pycolmap"]


def triangulate_with(obs: Sequence[Sequence[tuple[int, float, float]]], cams: Sequence[Intrinsics],
                     c2w: Sequence[np.ndarray]) -> np.ndarray:
    """Linear triangulation of each point's observations [(camera index, u, v)] (OpenCV pixels)
    with the given cameras -> (N, 3) world points (NaN where fewer than 2 observations)."""
    P = [np.linalg.inv(np.asarray(T))[:3, :4] for T in c2w]
    xn = [np.array([((u - cams[k].cx) / cams[k].fx, (v - cams[k].cy) / cams[k].fy) for k, u, v in ob]).reshape(-1, 2)
          for ob in obs]
    return triangulate_observations(xn, [np.array([P[k] for k, _, _ in ob]).reshape(-1, 3, 4) for ob in obs])


def sparse_pairs_ours(result, gt_views) -> tuple[np.ndarray, np.ndarray]:
    """(our refined track points, the same tracks triangulated with the gt cameras)."""
    ref = result.refine
    if ref is None or not ref.ok or not len(ref.points):
        return np.zeros((0, 3)), np.zeros((0, 3))
    feats = result.pointmaps.features
    cams, poses = [], []
    for k, v in enumerate(result.views):
        g = gt_views[v.name]
        wk = feats[k].size
        cams.append(g.intrinsics.resized_to(*wk))
        poses.append(g.cam_to_world)
    obs = [[(int(k), *feats[int(k)].keypoints[int(i)]) for k, i in tr] for tr in ref.tracks]
    return np.asarray(ref.points), triangulate_with(obs, cams, poses)


def sparse_pairs_pycolmap(rec, gt_views) -> tuple[np.ndarray, np.ndarray]:
    names, est, obs = [], [], []
    id_to_k: dict[int, int] = {}
    cams, poses = [], []
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        g = gt_views[im.name]
        cam = rec.camera(im.camera_id)
        id_to_k[image_id] = len(cams)
        cams.append(g.intrinsics.resized_to(cam.width, cam.height))
        poses.append(g.cam_to_world)
        names.append(im.name)
    for p in rec.points3D.values():
        ob = []
        for el in p.track.elements:
            if el.image_id not in id_to_k:
                continue
            xy = rec.image(el.image_id).points2D[el.point2D_idx].xy
            ob.append((id_to_k[el.image_id], float(xy[0]) - COLMAP_PIXEL_OFFSET, float(xy[1]) - COLMAP_PIXEL_OFFSET))
        est.append(np.asarray(p.xyz))
        obs.append(ob)
    return np.array(est).reshape(-1, 3), triangulate_with(obs, cams, poses)


def dense_pairs_ours(result, gt_views) -> tuple[np.ndarray, np.ndarray] | None:
    import cv2

    scene = result.scene
    e_all, g_all = [], []
    for k, name in enumerate(scene.view_names):
        g = gt_views[name]
        if g.depth_path is None or Path(g.depth_path).suffix != ".npy":
            return None
        cam = scene.intrinsics[k]
        gd = cv2.resize(np.load(g.depth_path).astype(np.float32), (cam.width, cam.height),
                        interpolation=cv2.INTER_NEAREST)
        ok = np.asarray(scene.masks[k], bool) & (scene.depth[k] > 0) & (gd > 0)
        vv, uu = np.nonzero(ok)
        e_all.append(scene.points_world(k)[vv, uu])
        gc = g.intrinsics.resized_to(cam.width, cam.height)
        Pc = gc.unproject(np.stack([uu, vv], 1).astype(float), gd[vv, uu])
        T = g.cam_to_world
        g_all.append(Pc @ T[:3, :3].T + T[:3, 3])
    if not e_all:
        return None
    return np.concatenate(e_all), np.concatenate(g_all)


def _measure(est: np.ndarray, gt: np.ndarray, seed: int) -> dict[str, Any] | None:
    from recon.metrics import relative_distance_report

    ok = np.isfinite(est).all(1) & np.isfinite(gt).all(1)
    if ok.sum() < 10:
        return None
    est, gt = est[ok], gt[ok]
    if len(est) > 50000:
        sel = np.random.default_rng(seed).choice(len(est), 50000, replace=False)
        est, gt = est[sel], gt[sel]
    return relative_distance_report(est, gt, n_pairs=20000, seed=seed).to_json()


def measure_distances(ctx: BenchContext, row: str, rec: dict[str, Any]) -> str:
    """Fill one run's record with its sparse (and, where gt depth applies, dense) distance errors."""
    from pipelines.run_sparse_recon import reconstruct_dir
    from recon.colmap import run_pycolmap_sfm

    a = ctx.args
    gt_views = {v.name: v for v in ctx.zds.views}  # gt depth only where it still applies (no zoom)
    if row.startswith("pycolmap"):
        known = [v.intrinsics for v in ctx.zds.views] if row == "pycolmap-gt" else None
        res = run_pycolmap_sfm([v.path for v in ctx.zds.views], known_intrinsics=known,
                               max_image_size=a.max_side, seed=ctx.seed)
        if not res.ok:
            raise UserError(res.message or "pycolmap found no model")
        e, g = sparse_pairs_pycolmap(res.reconstruction, gt_views)
        rec["registered"] = len(res.registered)
    else:
        result, _ = reconstruct_dir(ctx.scene_dir, ours_options(row, ctx.work, a.max_side, a.quiet, a.graph))
        e, g = sparse_pairs_ours(result, gt_views)
        rec["registered"] = len(result.recon_idx)
        dense = dense_pairs_ours(result, gt_views)
        if dense is not None:
            rec["dense"] = _measure(*dense, ctx.seed)
    rec["sparse"] = _measure(e, g, ctx.seed)
    rec["ok"] = rec["sparse"] is not None
    if not rec["ok"]:
        return "no result (too few points)"
    return f"sparse median rel. distance error {rec['sparse']['median_rel_dist_err']:.4f}"


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, method): aggregates over seeds."""
    rows = []
    for (ds, row), rs in group_runs(records).items():
        sp = [r["sparse"]["median_rel_dist_err"] for r in rs if r.get("sparse")]
        de = [r["dense"]["median_rel_dist_err"] for r in rs if r.get("dense")]
        rows.append({"dataset": ds, "method": ROWS[row], "runs": len(rs), "failed": sum(not r.get("ok") for r in rs),
                     "sparse_median": float(np.mean(sp)) if sp else float("nan"),
                     "sparse_worst": float(np.max(sp)) if sp else float("nan"),
                     "dense_median": float(np.mean(de)) if de else float("nan"),
                     "seconds_mean": float(np.mean([r["seconds"] for r in rs]))})
    return rows


def markdown_table(rows: list[dict[str, Any]], title: str = "") -> str:
    def f(x: float) -> str:
        return "-" if not np.isfinite(x) else f"{100 * x:.2f} %"

    lines = [title, ""] if title else []
    lines += ["| dataset | method | runs | failed | sparse rel. distance error (mean of runs) | worst run "
              "| dense rel. distance error | time (s) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dataset']} | {r['method']} | {r['runs']} | {r['failed']} | {f(r['sparse_median'])} | "
                     f"{f(r['sparse_worst'])} | {f(r['dense_median'])} | {r['seconds_mean']:.1f} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_relative_distance", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="+")
    p.add_argument("--methods", default=",".join(DEFAULT_ROWS), help=f"comma list of rows: {', '.join(ROWS)}")
    add_protocol_arguments(p)
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet)
    rows = parse_rows([r for r in args.methods.split(",") if r], args.no_peer)
    seeds, records = run_all(args, rows, measure_distances, logger, prefix="bench_dist_")
    summary = summarise(records)
    title = (f"Relative distance error, zoom {args.zoom}, views {args.views or 'all'}, "
             f"seeds {','.join(map(str, seeds))}, images <= {args.max_side} px")
    print(markdown_table(summary, f"### {title}"))
    write_results(args, summary, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
