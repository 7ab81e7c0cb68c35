"""The entry point of the global alignment, `global_align`: options and threads, then problem set-up
-> initialisation -> LM (or Adam) -> dense depth -> Scene (see the `recon.align` docstring)."""

from __future__ import annotations

import logging
import time
from dataclasses import fields, replace
from typing import Any, Sequence

import numpy as np
import torch

from calib.camera import Intrinsics
from recon.align.adam import adam_optimise
from recon.align.fusion import full_loss, fuse_depth, fuse_samples
from recon.align.initialise import initialise
from recon.align.lm import lm_optimise, refine_full_resolution
from recon.align.options import SKIP_REASON, SMALL_PROBLEM_PIXELS, AlignOptions
from recon.align.problem import check_inputs, make_layout, make_problem, make_samples, sample_indices, select_component
from recon.scene import PairPrediction, Scene

logger = logging.getLogger(__name__)


def global_align(
    pairs: Sequence[PairPrediction],
    intrinsics: Sequence[Intrinsics],
    view_names: Sequence[str],
    *,
    options: AlignOptions | None = None,
    **overrides: Any,
) -> Scene:
    """Align the pairwise pointmaps `pairs` (views indexed into `intrinsics` / `view_names`) into a Scene.

    pairs: PairPrediction per directed pair, arrays at the working resolution of `intrinsics`
    (OpenCV pixels); confidences in DUSt3R's convention (>= 1 where valid) for the default
    conf_transform="log" and min_conf=3 (use conf_transform="id" and a suitable min_conf for
    other scales). Options are an `AlignOptions` (`options=`) and/or its fields as keywords
    (keywords win), e.g. ``global_align(pairs, K, names, optimize_focal=True, dist="l2")``.
    Intrinsics stay fixed (returned as the same objects) unless optimize_focal / optimize_pp.
    Views outside the largest connected component of the usable pair graph are left out and
    named in Scene.skipped. Poses are camera-to-world (OpenCV axes) in the anchor camera's
    frame; metres when every pair is metric. `device` puts the tensors on a torch device.
    ValueError on bad input or when no two views are linked by a usable pair.
    """
    unknown = set(overrides) - {f.name for f in fields(AlignOptions)}
    if unknown:
        raise TypeError(f"global_align got unknown options {sorted(unknown)}")
    opts = replace(options or AlignOptions(), **overrides).validate()
    check_inputs(pairs, intrinsics, view_names)
    threads = opts.num_threads
    if threads is None:
        side_pixels = sum(intrinsics[p.i].width * intrinsics[p.i].height + intrinsics[p.j].width * intrinsics[p.j].height
                          for p in pairs)
        threads = 1 if side_pixels < SMALL_PROBLEM_PIXELS else torch.get_num_threads()
    previous = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    try:
        return _global_align(pairs, intrinsics, view_names, opts)
    finally:
        torch.set_num_threads(previous)


def _global_align(pairs: Sequence[PairPrediction], intrinsics: Sequence[Intrinsics], view_names: Sequence[str],
                  opts: AlignOptions) -> Scene:
    t_start = time.perf_counter()
    kept, skipped, diag, usable = select_component(pairs, intrinsics, opts)
    remap = {v: n for n, v in enumerate(kept)}
    device = torch.device(opts.device)
    cams = [intrinsics[v] for v in kept]
    metric = all(p.metric for p, _ in usable)
    base_scale = opts.base_scale if opts.base_scale is not None else (1.0 if metric else 0.5)

    prob = make_problem(usable, cams, remap, metric, device)
    im_conf = prob.im_conf
    logger.info("global alignment: %d views, %d pairs (%s), optimizer %s", len(cams), len(prob.edges),
                "metric" if metric else "arbitrary scale", opts.optimizer)

    t0 = time.perf_counter()
    samples, shares, strides = sample_indices(prob, opts)
    state, anchor, init_info = initialise(prob, opts, base_scale, samples)
    t_init = time.perf_counter() - t0

    if opts.optimizer == "lm":
        views = make_samples(prob, samples, shares)
        lay = make_layout(prob.n_views, len(prob.edges), anchor, opts, device)
        init_loss_samples, _ = fuse_samples(state, views, opts)
        state, opt_info, beta = lm_optimise(prob, state, views, lay, opts)
        opt_info["init_sample_loss"] = init_loss_samples
        opt_info["grid_stride"] = strides
        opt_info["samples_per_view"] = [int(vs.index.numel()) for vs in views]
        state, depths, _, refine = refine_full_resolution(prob, state, views, lay, beta,
                                                          all(s == 1.0 for s in shares), opts)
        opt_info["full_resolution_refinement"] = refine
        opt_info["time_s"] += refine["time_s"]
    else:
        init_depths = [fuse_depth(prob, state, k, opts)[0] for k in range(prob.n_views)]
        for k, d in enumerate(init_depths):
            good = d > 0
            init_depths[k] = torch.where(good, d, d[good].median() if good.any() else torch.ones_like(d))
        state, depths, opt_info = adam_optimise(prob, state, init_depths, base_scale, opts)

    sigma = torch.exp(state.s)
    loss, per_edge = full_loss(prob, state.R, state.C, state.intr, depths, sigma, state.Q, state.tau, opts.dist)
    opt_info["final_loss"] = loss

    out_cams = []
    for k, cam in enumerate(cams):
        if opts.optimize_focal or opts.optimize_pp:
            fx, fy, cx, cy = state.intr[k].tolist()
            out_cams.append(Intrinsics(fx, fy, cx, cy, cam.width, cam.height))
        else:
            out_cams.append(cam)
    c2w = []
    for k in range(prob.n_views):
        T = np.eye(4)
        T[:3, :3] = state.R[k].cpu().numpy()
        T[:3, 3] = state.C[k].cpu().numpy()
        c2w.append(T)
    depth_np, masks = [], []
    for k, cam in enumerate(cams):
        d = depths[k].reshape(cam.height, cam.width).cpu().numpy().astype(np.float32)
        has = torch.stack([prob.sides[si].weight > 0 for si in prob.view_sides[k]]).any(0)
        ok = has.reshape(cam.height, cam.width).cpu().numpy() & (d > 0)
        if ok.any():  # depths at the solver's positivity floor are not trusted either
            ok &= d > 2e-3 * float(np.median(d[ok]))
        depth_np.append(np.where(ok, d, 0.0).astype(np.float32))
        masks.append(ok & (im_conf[k] > opts.min_conf))
    info = {
        "optimizer": opt_info,
        "init": {
            "placement": {view_names[kept[int(k)]]: v for k, v in init_info["placement"].items()},
            "tree": [(view_names[kept[a]], view_names[kept[b]]) for a, b in init_info["tree"]],
            "time_s": t_init,
            "anchor_view": view_names[kept[anchor]],
        },
        "edges": per_edge,
        "base_scale": base_scale,
        "graph": diag,
        "options": opts.to_json(),
        "total_time_s": time.perf_counter() - t_start,
    }
    logger.info("global alignment done: loss %.6g, %s iterations, %.2f s", loss, opt_info["iterations"],
                info["total_time_s"])
    return Scene(
        view_names=[view_names[v] for v in kept],
        cam_to_world=c2w,
        intrinsics=out_cams,
        depth=depth_np,
        conf=im_conf,
        masks=masks,
        metric=metric,
        skipped={view_names[v]: SKIP_REASON for v in skipped},
        loss=loss,
        info=info,
    )
