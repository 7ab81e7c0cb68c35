"""Benchmark of recon.align.global_align: the project's optimiser (LM) against DUSt3R's plain Adam schedule.

Synthetic scene: a box room (5 planes) seen by N cameras on an arc (default 10 views, 512x384
pointmaps, complete symmetrised graph = 90 pairs), distinct fixed intrinsics per view
(fx != fy, off-centre principal points). Pair predictions come from the exact GT depth: points
of both views in camera i's frame, a random scale per pair, Gaussian noise (0.5 % of depth),
2 % gross outliers, 10 % invalid pixels plus an invalid rectangle, confidences 1 + exp(N(1.5, 0.5)).

Both optimisers start from the same MST initialisation, optimise the same DUSt3R objective
(l1, log-confidence weights, per-image area normalisation, geometric-mean edge scale pinned)
and their final loss is evaluated by the same full-resolution code (Scene.loss).
Adam: 300 iterations, lr 0.01 cosine to 1e-6, betas (0.9, 0.9), every pixel's log-depth.

Usage: python benchmarks/bench_align.py [--views 10] [--width 512] [--height 384]
       [--threads 2] [--adam-iters 300] [--skip-adam] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time

import numpy as np
import torch

from calib.camera import Intrinsics
from calib.geometry import look_at
from recon.align import global_align
from recon.metrics import pose_error_report
from recon.pairs import make_pairs
from recon.scene import PairPrediction

# planes n . X = offset (world: x right, y down, z forward)
PLANES = [((0, 0, 1), 4.0), ((0, 1, 0), 1.2), ((0, 1, 0), -1.5), ((1, 0, 0), -3.0), ((1, 0, 0), 3.0)]


def make_scene(n_views: int, width: int, height: int, seed: int = 0):
    """Cameras (Intrinsics, camera-to-world 4x4) and exact z-depth maps of the room."""
    rng = np.random.default_rng(seed)
    cams, c2w, depth = [], [], []
    for k in range(n_views):
        ang = np.radians(-35 + 70 * k / max(n_views - 1, 1)) + rng.normal(0, 0.03)
        C = np.array([2.0 * np.sin(ang), rng.normal(0, 0.15), -2.0 * np.cos(ang) + 0.5])
        R = look_at(C, np.array([rng.normal(0, 0.3), rng.normal(0, 0.2), 3.0]), roll=rng.normal(0, 0.05))[:3, :3]
        f = 0.9 * width * rng.uniform(0.9, 1.1)
        cam = Intrinsics(f, f * rng.uniform(0.98, 1.02), (width - 1) / 2 + rng.normal(0, 3),
                         (height - 1) / 2 + rng.normal(0, 3), width, height)
        rays = cam.pixel_rays().reshape(-1, 3) @ R.T
        t = np.full(rays.shape[0], np.inf)
        for n, off in PLANES:
            n = np.asarray(n, float)
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (off - n @ C) / (rays @ n)
            t = np.minimum(t, np.where(tt > 1e-6, tt, np.inf))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, C
        cams.append(cam)
        c2w.append(T)
        depth.append(t.reshape(height, width))
    return cams, c2w, depth


def make_predictions(cams, c2w, depth, graph="complete", seed=1, noise=0.005, outliers=0.02, invalid=0.1):
    rng = np.random.default_rng(seed)
    Xw = [(cams[k].pixel_rays() * depth[k][..., None]) @ c2w[k][:3, :3].T + c2w[k][:3, 3] for k in range(len(cams))]
    out = []
    for i, j in make_pairs(len(cams), graph):
        s = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        M = np.linalg.inv(c2w[i])
        sides = []
        for k in (i, j):
            H, W = depth[k].shape
            P = s * (Xw[k] @ M[:3, :3].T + M[:3, 3])
            P += rng.normal(0, noise, P.shape) * s * depth[k][..., None]
            bad = rng.random((H, W)) < outliers
            P[bad] += rng.normal(0, 0.5 * s, (int(bad.sum()), 3))
            valid = rng.random((H, W)) >= invalid
            y0, x0 = rng.integers(0, H // 2), rng.integers(0, W // 2)
            valid[y0 : y0 + H // 4, x0 : x0 + W // 4] = False
            conf = np.where(valid, 1.0 + np.exp(rng.normal(1.5, 0.5, (H, W))), 0.0)
            sides.append((P.astype(np.float32), conf.astype(np.float32), valid))
        out.append(PairPrediction(i, j, sides[0][0], sides[1][0], sides[0][1], sides[1][1], sides[0][2],
                                  sides[1][2], cams[i], cams[j]))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--graph", default="complete")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--adam-iters", type=int, default=300)
    ap.add_argument("--skip-adam", action="store_true")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    cams, c2w, depth = make_scene(args.views, args.width, args.height)
    pairs = make_predictions(cams, c2w, depth, args.graph)
    names = [f"view{k:02d}" for k in range(args.views)]
    print(f"scene: {args.views} views, {args.width}x{args.height}, {len(pairs)} pairs ({args.graph}), "
          f"{args.threads} torch threads, device {args.device}; data built in {time.perf_counter() - t0:.1f} s")

    result: dict = {"views": args.views, "width": args.width, "height": args.height, "pairs": len(pairs),
                    "threads": args.threads, "device": args.device}
    runs = [("lm", {})] + ([] if args.skip_adam else [("adam", {"adam_iters": args.adam_iters})])
    for name, kw in runs:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        t, c = time.perf_counter(), time.process_time()
        scene = global_align(pairs, cams, names, optimizer=name, device=args.device, verbose=args.verbose,
                             num_threads=args.threads, **kw)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        rep = pose_error_report(scene.cam_to_world, c2w)
        oi = scene.info["optimizer"]
        result[name] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "load_average_at_start": load,
            "init_s": scene.info["init"]["time_s"],
            "optimise_s": oi["time_s"],
            "iterations": oi["iterations"],
            "loss": scene.loss,
            "max_rel_rot_deg": rep.max_rel_rot_deg,
            "max_centre_err_pct": rep.max_centre_err_pct,
        }
        print(f"{name:5s}: total {wall:7.2f} s wall, {cpu:7.2f} s CPU (load {load:.1f}; init {scene.info['init']['time_s']:.2f} s, optimise "
              f"{oi['time_s']:.2f} s, {oi['iterations']} iterations) loss {scene.loss:.9f}  "
              f"max rel rot {rep.max_rel_rot_deg:.4f} deg, max centre err {rep.max_centre_err_pct:.4f} %")
    if "adam" in result:
        ratio = result["adam"]["wall_s"] / result["lm"]["wall_s"]
        result["time_ratio_adam_over_lm"] = ratio
        result["cpu_time_ratio_adam_over_lm"] = result["adam"]["cpu_s"] / result["lm"]["cpu_s"]
        result["lm_loss_le_adam_loss"] = result["lm"]["loss"] <= result["adam"]["loss"]
        print(f"time ratio adam/lm = {ratio:.1f}x wall, {result['cpu_time_ratio_adam_over_lm']:.1f}x CPU; final loss lm {result['lm']['loss']:.9f} vs adam "
              f"{result['adam']['loss']:.9f} ({'lm lower or equal' if result['lm_loss_le_adam_loss'] else 'ADAM LOWER'})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
