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
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics
from pipelines._common import UserError, cli_entry, setup_logging, write_json
from pipelines.bench_pose_error import ROWS, make_bench_scene, ours_options, select_views

logger = logging.getLogger("pipelines.bench_relative_distance")

DEFAULT_ROWS = ["ours-calib", "ours-gt", "ours-nocue", "pycolmap"]


def triangulate_with(obs: Sequence[Sequence[tuple[int, float, float]]], cams: Sequence[Intrinsics],
                     c2w: Sequence[np.ndarray]) -> np.ndarray:
    """Linear triangulation of each point's observations [(camera index, u, v)] (OpenCV pixels)
    with the given cameras -> (N, 3) world points (NaN where fewer than 2 observations)."""
    P = [np.linalg.inv(np.asarray(T))[:3, :4] for T in c2w]
    out = np.full((len(obs), 3), np.nan)
    for n, ob in enumerate(obs):
        if len(ob) < 2:
            continue
        rows = []
        for k, u, v in ob:
            K = cams[k]
            x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
            rows += [x * P[k][2] - P[k][0], y * P[k][2] - P[k][1]]
        _, _, Vt = np.linalg.svd(np.array(rows))
        X = Vt[-1]
        if abs(X[3]) > 1e-12:
            out[n] = X[:3] / X[3]
    return out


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


def bench_one(name: str, seed: int, args, rows: list[str]) -> list[dict[str, Any]]:
    from pipelines.datasets import load_dataset
    from pipelines.run_sparse_recon import reconstruct_dir
    from recon.colmap import run_pycolmap_sfm

    ds = load_dataset(name)
    idx = select_views(len(ds.views), args.views, args.first, seed)
    work = Path(tempfile.mkdtemp(prefix="bench_dist_"))
    out = []
    try:
        scene_dir, zds = make_bench_scene(ds, idx, work, args.zoom, args.zmin, args.zmax, seed, args.max_side)
        gt_views = {v.name: v for v in zds.views}
        if args.zoom == "none":  # unzoomed copies (maybe downscaled): the gt depth maps still apply
            for v, orig in zip(zds.views, [ds.views[k] for k in idx]):
                v.depth_path = orig.depth_path
        for row in rows:
            t0 = time.perf_counter()
            rec: dict[str, Any] = {"dataset": name, "seed": seed, "row": row, "method": ROWS[row],
                                   "views": [ds.views[k].name for k in idx], "zoom": args.zoom}
            try:
                if row.startswith("pycolmap"):
                    known = [v.intrinsics for v in zds.views] if row == "pycolmap-gt" else None
                    res = run_pycolmap_sfm([v.path for v in zds.views], known_intrinsics=known,
                                           max_image_size=args.max_side, seed=seed)
                    if not res.ok:
                        raise UserError(res.message or "pycolmap found no model")
                    e, g = sparse_pairs_pycolmap(res.reconstruction, gt_views)
                    rec["registered"] = len(res.registered)
                else:
                    opts = ours_options(row, work, args.max_side, args.quiet, args.graph)
                    result, _ = reconstruct_dir(scene_dir, opts)
                    e, g = sparse_pairs_ours(result, gt_views)
                    rec["registered"] = len(result.recon_idx)
                    dense = dense_pairs_ours(result, gt_views)
                    if dense is not None:
                        rec["dense"] = _measure(*dense, seed)
                rec["sparse"] = _measure(e, g, seed)
                rec["ok"] = rec["sparse"] is not None
            except Exception as exc:  # noqa: BLE001 - one failing run must not end the benchmark
                rec.update({"ok": False, "registered": 0, "message": f"{type(exc).__name__}: {exc}"})
            rec["seconds"] = time.perf_counter() - t0
            logger.info("%s seed %d %s: %s", name, seed, ROWS[row],
                        f"sparse median rel. distance error {rec['sparse']['median_rel_dist_err']:.4f}"
                        if rec.get("sparse") else f"no result ({rec.get('message', '')})")
            out.append(rec)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["dataset"], r["row"]), []).append(r)
    rows = []
    for (ds, row), rs in groups.items():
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
    p.add_argument("--views", type=int, default=None)
    p.add_argument("--first", type=int, default=None)
    p.add_argument("--zoom", choices=("none", "centre", "random"), default="none")
    p.add_argument("--zmin", type=float, default=1.0)
    p.add_argument("--zmax", type=float, default=2.5)
    p.add_argument("--methods", default=",".join(DEFAULT_ROWS), help=f"comma list of rows: {', '.join(ROWS)}")
    p.add_argument("--no-peer", action="store_true")
    p.add_argument("--seeds", default="0")
    p.add_argument("--max-side", type=int, default=1024)
    p.add_argument("--graph", default="auto")
    p.add_argument("--json", type=Path, default=None)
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
    rows = [r for r in args.methods.split(",") if r]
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
    title = (f"Relative distance error, zoom {args.zoom}, views {args.views or 'all'}, "
             f"seeds {','.join(map(str, seeds))}, images <= {args.max_side} px")
    print(markdown_table(summary, f"### {title}"))
    if args.json:
        write_json(args.json, {"protocol": vars(args), "summary": summary, "runs": records})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
