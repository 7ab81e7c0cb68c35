"""The ``dust3r`` pointmap generator: DUSt3R network pointmaps for the fixed-intrinsics alignment.

`dust3r_pointmaps` has the signature of `recon.pointmaps.compute_pointmaps` (plus the network's
keywords) and returns the same `PointmapSet`:

1. Sparse front end, exactly as the geometric generators (`recon.pointmaps.sparse_front_end`):
   SIFT features at the working resolution and verified calibrated two-view geometries for every
   listed pair; the bundle-adjustment refinement uses them. With `max_pairs_per_view` = k only
   each view's k strongest verified partners plus a spanning tree get network pointmaps (pairs
   without a verified geometry are always run: the network does not need one).
2. Every needed view is preprocessed once as the reference does (`dust3r_model.preprocess` of
   the working-resolution image: long side -> the model's size, centred crop to multiples of 16),
   and every listed ordered pair (i, j) - both orders when the pair list is symmetric, as
   DUSt3R's `make_pairs` - runs through the network in batches of `batch_size` pairs of equal
   image shapes. CPU float32; float16 / bfloat16 through autocast (the heads stay float32).
3. pred1["pts3d"] (view i in camera i) and pred2["pts3d_in_other_view"] (view j in camera i)
   become PairPrediction(i, j).points_i_in_i / points_j_in_i: the network frame of each view
   is mapped exactly onto its alignment-resolution grid (`align_intrinsics(view.intrinsics,
   align_side)`): alignment pixel u_a <-> network pixel u_n = (u_a + 0.5) W_r / W_a - 0.5 - left
   (W_r the resized width before the crop at offset `left`; same for v), sampled bilinearly;
   the identity when both grids coincide (e.g. 4:3 views, align_side = 512). Alignment pixels
   outside the network's crop are invalid. The points stay as the network predicts them; the
   alignment then fits each view's depth along its CALIBRATED rays (intrinsics fixed), which is
   DUSt3R with preset focals. The calibrated intrinsics in the network frame
   (`dust3r_model.network_intrinsics`) and the network's own implied focal (Weiszfeld, as
   DUSt3R's estimate_focal_knowing_depth) are recorded per pair in `info`.
4. Confidences are DUSt3R's raw ones (1 + exp(c) >= 1, the convention PairPrediction and
   `recon.align.global_align`'s default log weighting and min_conf = 3 expect) - no conversion;
   0 at invalid pixels. Scale: arbitrary per pair (`metric=False`); `cam_j_to_cam_i` is None.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics
from recon.features import Features
from recon.pointmaps import (
    PointmapSet,
    StereoOptions,
    ViewInput,
    align_intrinsics,
    select_dense_pairs,
    sparse_front_end,
)
from recon.scene import PairPrediction

logger = logging.getLogger(__name__)

DTYPES = ("float32", "float16", "bfloat16")
DEFAULT_BATCH_SIZE = 4


def _torch_dtype(dtype: str, device: str):
    import torch

    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if dtype == "float16" and not str(device).startswith("cuda"):
        raise ValueError("dtype float16 needs a CUDA device; use float32 (or bfloat16) on the CPU")
    return getattr(torch, dtype)


def network_to_grid(maps: np.ndarray, frame, target: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Resample (Hn, Wn, C) network-frame maps onto the pixel grid of `target` (the same image
    at another resolution, intrinsics at target.width x target.height).

    Returns ((Ht, Wt, C) float32, (Ht, Wt) bool inside): target pixel centre (u, v) samples the
    network image at u_n = (u + 0.5) W_r / W_t - 0.5 - left, v_n likewise (bilinear, exact float
    arithmetic); `inside` is False where that position is outside the network image."""
    import torch

    Hn, Wn = maps.shape[:2]
    Wt, Ht = target.width, target.height
    if (Wn, Hn) != (frame.width, frame.height):
        raise ValueError(f"maps are {Wn}x{Hn}, the network frame is {frame.width}x{frame.height}")
    un = (np.arange(Wt, dtype=np.float64) + 0.5) * frame.resized[0] / Wt - 0.5 - frame.left
    vn = (np.arange(Ht, dtype=np.float64) + 0.5) * frame.resized[1] / Ht - 0.5 - frame.top
    in_u = (un >= -0.5) & (un <= Wn - 0.5)
    in_v = (vn >= -0.5) & (vn <= Hn - 0.5)
    inside = in_v[:, None] & in_u[None, :]
    if (Wt, Ht) == (Wn, Hn) and np.allclose(un, np.arange(Wn), atol=1e-9) and np.allclose(vn, np.arange(Hn), atol=1e-9):
        return np.ascontiguousarray(maps, dtype=np.float32), inside
    x = 2.0 * np.clip(un, 0, Wn - 1) / max(Wn - 1, 1) - 1.0
    y = 2.0 * np.clip(vn, 0, Hn - 1) / max(Hn - 1, 1) - 1.0
    grid = torch.from_numpy(np.stack(np.broadcast_arrays(x[None, :], y[:, None]), axis=-1)[None])
    src = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float64)).permute(2, 0, 1)[None]
    out = torch.nn.functional.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0].permute(1, 2, 0).numpy().astype(np.float32), inside


def implied_focal(points_cam: np.ndarray, cx: float, cy: float, iters: int = 10) -> float:
    """The focal (pixels, f_x = f_y) that best reprojects (H, W, 3) camera-frame points onto their
    own pixels about (cx, cy): DUSt3R's Weiszfeld estimate (minimises sum ||p - f r||)."""
    H, W = points_cam.shape[:2]
    step = max(1, int(np.sqrt(H * W / 4096)))
    pts = points_cam[::step, ::step].reshape(-1, 3).astype(np.float64)
    v, u = np.mgrid[0:H:step, 0:W:step]
    p = np.stack([u.ravel() - cx, v.ravel() - cy], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = pts[:, :2] / pts[:, 2:3]
    r = np.where(np.isfinite(r), r, 0.0)
    denom = float((r * r).sum())
    if denom <= 0:
        return float("nan")
    f = float((r * p).sum()) / denom
    for _ in range(iters):
        w = 1.0 / np.maximum(np.linalg.norm(p - f * r, axis=1), 1e-8)
        f = float((w * (r * p).sum(1)).sum() / max((w * (r * r).sum(1)).sum(), 1e-12))
    return f


def _load(weights: Any):
    import torch

    from recon import dust3r_model

    if isinstance(weights, torch.nn.Module):
        report = getattr(weights, "load_report", None)
        return weights, (report.path if report is not None else "<in-memory model>")
    if weights is None:
        raise FileNotFoundError("the dust3r generator needs a checkpoint (--dust3r-weights FILE): download "
                                "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from naver/dust3r")
    model = dust3r_model.load(Path(weights))
    return model, str(weights)


def _run_batches(model, inputs: dict[int, dict[str, Any]], ordered: list[tuple[int, int]], device: str,
                 dtype: str, batch_size: int, progress: bool) -> dict[tuple[int, int], tuple[np.ndarray, ...]]:
    """(i, j) -> (pts_i (H,W,3), conf_i (H,W), pts_j_in_i, conf_j) as float32 numpy."""
    import torch
    from tqdm import tqdm

    tdt = _torch_dtype(dtype, device)
    groups: dict[tuple, list[tuple[int, int]]] = {}
    for i, j in ordered:
        groups.setdefault((tuple(inputs[i]["img"].shape), tuple(inputs[j]["img"].shape)), []).append((i, j))
    batches = [g[s:s + batch_size] for g in groups.values() for s in range(0, len(g), batch_size)]
    out: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
    dev = torch.device(device)
    model = model.to(dev)
    for batch in tqdm(batches, desc="pointmaps (dust3r)", disable=not progress, leave=False):
        view1 = {"img": torch.cat([inputs[i]["img"] for i, _ in batch]).to(dev),
                 "true_shape": torch.from_numpy(np.concatenate([inputs[i]["true_shape"] for i, _ in batch])).to(dev)}
        view2 = {"img": torch.cat([inputs[j]["img"] for _, j in batch]).to(dev),
                 "true_shape": torch.from_numpy(np.concatenate([inputs[j]["true_shape"] for _, j in batch])).to(dev)}
        with torch.inference_mode(), torch.autocast(dev.type, dtype=tdt, enabled=tdt != torch.float32):
            pred1, pred2 = model(view1, view2)
        arrays = [pred1["pts3d"], pred1["conf"], pred2["pts3d_in_other_view"], pred2["conf"]]
        arrays = [a.float().cpu().numpy() for a in arrays]
        for n, key in enumerate(batch):
            out[key] = tuple(a[n] for a in arrays)
    return out


def dust3r_pointmaps(
    views: Sequence[ViewInput],
    pairs: Sequence[tuple[int, int]],
    align_side: int | None = 512,
    options: StereoOptions | None = None,
    features: list[Features] | None = None,
    progress: bool = False,
    max_pairs_per_view: int | None = None,
    *,
    weights: Any,
    device: str = "cpu",
    dtype: str = "float32",
    batch_size: int = DEFAULT_BATCH_SIZE,
) -> PointmapSet:
    """PairPredictions from the DUSt3R network for the ordered `pairs` (see the module docstring).

    weights: a checkpoint path for `recon.dust3r_model.load` (released .pth, or safetensors +
    config.json) or an already loaded model. device: torch device; dtype: "float32" |
    "float16" (CUDA) | "bfloat16" (autocast). Arrays at the alignment resolution (long side <=
    align_side) of each view; confidences raw DUSt3R (>= 1 valid, 0 invalid)."""
    from recon import dust3r_model

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    _torch_dtype(dtype, device)
    t_start = time.perf_counter()
    model, checkpoint = _load(weights)
    timings: dict[str, float] = {"load_s": time.perf_counter() - t_start}
    opts = options or StereoOptions()
    front = sparse_front_end(views, pairs, opts, features, progress)
    timings.update(front.timings)
    dense = set(front.unordered)
    sparse_only: list[tuple[int, int]] = []
    if max_pairs_per_view is not None:
        chosen = select_dense_pairs(len(views), front.geometries, max_pairs_per_view)
        dense = {k for k in front.unordered if k in chosen or not front.geometries[k].ok}
        sparse_only = [k for k in front.unordered if k not in dense]
    ordered = []
    for i, j in pairs:
        if i != j and (min(i, j), max(i, j)) in dense and (i, j) not in ordered:
            ordered.append((i, j))

    size = dust3r_model.network_size(model)
    t0 = time.perf_counter()
    needed = sorted({k for p in ordered for k in p})
    inputs, frames = {}, {}
    for k in needed:
        cam = views[k].intrinsics
        frames[k] = dust3r_model.network_frame(cam.width, cam.height, size)
        inputs[k] = dust3r_model.preprocess(views[k].image, size=size)
    timings["preprocess_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw = _run_batches(model, inputs, ordered, device, dtype, batch_size, progress)
    timings["network_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    align_cams = {k: align_intrinsics(views[k].intrinsics, align_side) for k in needed}
    net_cams = {k: dust3r_model.network_intrinsics(views[k].intrinsics, size) for k in needed}
    out: list[PairPrediction] = []
    dropped: dict[str, str] = {}
    for i, j in ordered:
        pts_i, conf_i, pts_j, conf_j = raw[(i, j)]
        sides = []
        for k, pts, conf in ((i, pts_i, conf_i), (j, pts_j, conf_j)):
            maps, inside = network_to_grid(np.concatenate([pts, conf[..., None]], axis=-1), frames[k], align_cams[k])
            X, c = maps[..., :3], maps[..., 3]
            valid = inside & np.isfinite(X).all(-1) & np.isfinite(c) & (c > 0)
            sides.append((np.where(valid[..., None], X, 0.0).astype(np.float32),
                          np.where(valid, c, 0.0).astype(np.float32), valid))
        (Xi, ci, vi), (Xj, cj, vj) = sides
        if not vi.any() or not vj.any():
            dropped[f"{i}_{j}"] = "the network gave no finite points"
            continue
        nc = net_cams[i]
        f_net = implied_focal(pts_i, nc.cx, nc.cy)
        info = {"generator": "dust3r", "checkpoint": Path(checkpoint).name, "network_size": f"{frames[i].width}x{frames[i].height}",
                "net_fx": nc.fx, "net_fy": nc.fy, "net_cx": nc.cx, "net_cy": nc.cy, "implied_focal": f_net,
                "implied_focal_ratio": f_net / (0.5 * (nc.fx + nc.fy)), "mean_conf_i": float(conf_i.mean()),
                "mean_conf_j": float(conf_j.mean())}
        out.append(PairPrediction(i, j, Xi, Xj, ci, cj, vi, vj, align_cams[i], align_cams[j], metric=False,
                                  cam_j_to_cam_i=None, info=info))
    timings["resample_s"] = time.perf_counter() - t0
    timings["dense_s"] = timings["preprocess_s"] + timings["network_s"] + timings["resample_s"]
    info = {"checkpoint": checkpoint, "network_size": size, "device": str(device), "dtype": dtype,
            "batch_size": batch_size, "num_network_pairs": len(ordered),
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in model.config.items()}}
    logger.info("dust3r: %d ordered pairs through %s in %.1f s (%s, %s)", len(ordered), Path(checkpoint).name,
                timings["network_s"], device, dtype)
    return PointmapSet(out, dropped, front.features, front.geometries, "dust3r", timings, sparse_only, info,
                       raw_matches=front.raw_matches)
