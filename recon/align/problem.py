"""Problem set-up of the global alignment: input checks, pair weights, the usable component of the
view graph, the per-side data (`Problem`), the optimisation state (`State`), the pixel samples of
the LM and the parameter layout of its reduced system."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields
from typing import Any, Sequence

import numpy as np
import torch

from calib.camera import Intrinsics
from recon.align.options import AlignOptions
from recon.scene import PairPrediction

logger = logging.getLogger(__name__)


@dataclass
class Side:
    """One side of one edge: the pair's points of view `view` and their weights (full resolution)."""

    edge: int
    view: int
    role: str  # "i" or "j"
    points: torch.Tensor  # (3, HW) float32, pair frame, component-major (fast elementwise work)
    weight: torch.Tensor  # (HW,) float32, conf_transform(conf) on valid pixels, else 0
    norm: float = 1.0  # 1 / A_role


@dataclass
class Problem:
    n_views: int
    intrinsics: list[Intrinsics]
    edges: list[tuple[int, int]]  # compact view indices
    pairs: list[PairPrediction]
    sides: list[Side]
    view_sides: list[list[int]]  # per view: indices into sides
    im_conf: list[np.ndarray]
    device: torch.device
    metric: bool


@dataclass
class State:
    R: torch.Tensor  # (V, 3, 3) camera-to-world rotations, float64
    C: torch.Tensor  # (V, 3) camera centres
    intr: torch.Tensor  # (V, 4) fx, fy, cx, cy
    Q: torch.Tensor  # (E, 3, 3) edge rotations
    s: torch.Tensor  # (E,) edge log-scales
    tau: torch.Tensor  # (E, 3) edge translations

    def clone(self) -> "State":
        return State(*(getattr(self, f.name).clone() for f in fields(self)))


def conf_weight(conf: np.ndarray, how: str) -> np.ndarray:
    """Objective weights (float32) from raw confidences; non-finite confidences give 0."""
    c = np.asarray(conf, dtype=np.float32)
    c = np.where(np.isfinite(c), c, np.float32(0.0))
    if how == "log":
        return np.log(np.maximum(c, 1.0))
    if how == "id":
        return np.maximum(c, 0.0)
    if how == "sqrt":
        return np.sqrt(np.maximum(c, 0.0))
    return np.maximum(c - 1.0, 0.0)  # m1


def pixel_rays(cam_intr: torch.Tensor, width: int, height: int, index: torch.Tensor | None = None) -> torch.Tensor:
    """(P, 3) rays K^-1 [u, v, 1] of the flattened pixel indices `index` (all pixels if None)."""
    dev, dt = cam_intr.device, cam_intr.dtype
    if index is None:
        index = torch.arange(width * height, device=dev)
    u = (index % width).to(dt)
    v = torch.div(index, width, rounding_mode="floor").to(dt)
    fx, fy, cx, cy = cam_intr.unbind(-1)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)


def check_inputs(pairs: Sequence[PairPrediction], intrinsics: Sequence[Intrinsics], names: Sequence[str]) -> None:
    if len(intrinsics) != len(names):
        raise ValueError(f"{len(intrinsics)} intrinsics for {len(names)} view names")
    if len(names) < 2:
        raise ValueError(f"global alignment needs at least 2 views, got {len(names)}")
    if not pairs:
        raise ValueError("global alignment needs at least one pair prediction")
    for p in pairs:
        if not isinstance(p, PairPrediction):
            raise ValueError(f"expected PairPrediction, got {type(p).__name__}")
        for idx in (p.i, p.j):
            if not 0 <= idx < len(names):
                raise ValueError(f"pair {p.key} refers to view {idx}, but there are {len(names)} views")
        if p.i == p.j:
            raise ValueError(f"pair {p.key} pairs a view with itself")
        for side, view, pts, conf, valid in (
            ("i", p.i, p.points_i_in_i, p.conf_i, p.valid_i),
            ("j", p.j, p.points_j_in_i, p.conf_j, p.valid_j),
        ):
            cam = intrinsics[view]
            shape = (cam.height, cam.width)
            if np.shape(pts) != shape + (3,) or np.shape(conf) != shape or np.shape(valid) != shape:
                raise ValueError(
                    f"pair {p.key} side {side}: arrays {np.shape(pts)}, {np.shape(conf)}, {np.shape(valid)} "
                    f"do not match view {view}'s working resolution {cam.width}x{cam.height}"
                )
    differ = sorted({p.i for p in pairs if p.intrinsics_i is not None and p.intrinsics_i != intrinsics[p.i]})
    if differ:
        logger.warning("the pairs' intrinsics_i differ from the given intrinsics of views %s; using the given ones",
                       differ)


def select_component(
    pairs: Sequence[PairPrediction], intrinsics: Sequence[Intrinsics], opts: AlignOptions
) -> tuple[list[int], list[int], dict[str, Any], list[tuple[PairPrediction, list]]]:
    """Weights per pair side, usable edges, components. Returns (kept views, skipped views,
    diagnostics, [(pair, [w_i, w_j, n_i, n_j])] for the usable pairs)."""
    n = len(intrinsics)
    usable: list[tuple[PairPrediction, list]] = []
    dropped = {}
    for p in pairs:
        ws = []
        counts = []
        for pts, conf, valid in ((p.points_i_in_i, p.conf_i, p.valid_i), (p.points_j_in_i, p.conf_j, p.valid_j)):
            w = conf_weight(conf, opts.conf_transform)
            ok = np.asarray(valid, dtype=bool) & np.isfinite(np.asarray(pts)).all(-1) & (w > 0)
            w = np.where(ok, w, np.float32(0.0))
            ws.append(w)
            counts.append(int(ok.sum()))
        if min(counts) >= opts.min_valid_points:
            usable.append((p, ws + counts))
        else:
            dropped[p.key] = counts
    if dropped:
        logger.info("dropping %d pairs with fewer than %d weighted points on a side: %s",
                    len(dropped), opts.min_valid_points, dropped)
    if not usable:
        hint = ""
        if opts.conf_transform == "log":
            hint = " (conf_transform='log' gives weight 0 to confidences <= 1; use conf_transform='id' for such confidences)"
        raise ValueError(f"no pair has at least {opts.min_valid_points} weighted points on both sides{hint}")
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = [p.i for p, _ in usable]
    cols = [p.j for p, _ in usable]
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    n_comp, labels = connected_components(adj, directed=False)
    in_graph = np.zeros(n, dtype=bool)
    in_graph[rows] = True
    in_graph[cols] = True
    best, best_key = -1, None
    for c in range(n_comp):
        members = np.flatnonzero((labels == c) & in_graph)
        if members.size < 2:
            continue
        score = sum(p.score for p, _ in usable if labels[p.i] == c)
        key = (members.size, score)
        if best_key is None or key > best_key:
            best, best_key = c, key
    kept = [k for k in range(n) if labels[k] == best and in_graph[k]]
    skipped = [k for k in range(n) if k not in kept]
    usable = [(p, ws) for p, ws in usable if labels[p.i] == best]
    diag = {"n_components": int(sum(1 for c in range(n_comp) if ((labels == c) & in_graph).sum() >= 2)),
            "dropped_pairs": dropped}
    return kept, skipped, diag, usable


def make_problem(usable: list[tuple[PairPrediction, list]], cams: list[Intrinsics], remap: dict[int, int],
                 metric: bool, device: torch.device) -> Problem:
    """The optimisation problem of the usable pairs (`select_component`): per pair side its points
    (component-major, zero where unweighted), weights and area normaliser, and per view the maximum
    raw confidence over the pairs. `remap`: input view index -> compact index into `cams`."""
    # sides and DUSt3R's area normalisers A_i = sum_e area(i_e), A_j = sum_e area(j_e)
    area = [c.width * c.height for c in cams]
    A_i = float(sum(area[remap[p.i]] for p, _ in usable))
    A_j = float(sum(area[remap[p.j]] for p, _ in usable))
    sides: list[Side] = []
    view_sides: list[list[int]] = [[] for _ in cams]
    im_conf = [np.zeros((c.height, c.width), dtype=np.float32) for c in cams]
    edges = []
    used_pairs = []
    for e, (p, (w_i, w_j, _, _)) in enumerate(usable):
        i, j = remap[p.i], remap[p.j]
        edges.append((i, j))
        used_pairs.append(p)
        for role, view, pts, w, conf, valid in (
            ("i", i, p.points_i_in_i, w_i, p.conf_i, p.valid_i),
            ("j", j, p.points_j_in_i, w_j, p.conf_j, p.valid_j),
        ):
            wf = w.reshape(-1)
            P = np.where((wf > 0)[None], np.asarray(pts, dtype=np.float32).reshape(-1, 3).T, np.float32(0.0))
            view_sides[view].append(len(sides))
            sides.append(Side(e, view, role, torch.as_tensor(np.ascontiguousarray(P), device=device),
                              torch.as_tensor(np.ascontiguousarray(wf, dtype=np.float32), device=device),
                              1.0 / (A_i if role == "i" else A_j)))
            c = np.asarray(conf, dtype=np.float32)
            c = np.where(np.asarray(valid, dtype=bool) & np.isfinite(c), c, np.float32(0.0))
            np.maximum(im_conf[view], c, out=im_conf[view])
    return Problem(len(cams), cams, edges, used_pairs, sides, view_sides, im_conf, device, metric)


@dataclass
class ViewSamples:
    k: int
    index: torch.Tensor  # (P,) flattened pixel indices
    ray_uv: torch.Tensor  # (P, 2) u, v (float64)
    edge_idx: torch.Tensor  # (m,)
    X: torch.Tensor  # (m, P, 3) pair points
    W: torch.Tensor  # (m, P) weights incl. 1/A_role and the sample's pixel share
    lam: torch.Tensor  # (P,) log-depth (state)


def sample_indices(prob: Problem, opts: AlignOptions) -> tuple[list[torch.Tensor], list[float], list[int]]:
    """Per view: flattened pixel indices of the optimisation samples (a regular grid of about
    `samples_per_view` pixels that carry a prediction; random valid pixels when the grid catches
    too few), the number of full-resolution pixels one sample stands for, and the grid stride."""
    rng = np.random.default_rng(opts.seed + 1)
    out, shares, strides = [], [], []
    for k, cam in enumerate(prob.intrinsics):
        HW = cam.width * cam.height
        sides = [prob.sides[si] for si in prob.view_sides[k]]
        anyw = torch.stack([s.weight > 0 for s in sides]).any(0)
        n_any = int(anyw.sum())
        stride = 1 if opts.samples_per_view <= 0 else max(1, int(math.sqrt(HW / opts.samples_per_view)))
        off = (stride - 1) // 2
        vv, uu = torch.meshgrid(torch.arange(off, cam.height, stride), torch.arange(off, cam.width, stride), indexing="ij")
        grid = (vv * cam.width + uu).reshape(-1).to(prob.device)
        idx = grid[anyw[grid]]
        target = min(n_any, opts.samples_per_view if opts.samples_per_view > 0 else n_any)
        if idx.numel() < target // 4:  # sparse predictions: sample the valid pixels directly
            valid = torch.nonzero(anyw).reshape(-1).cpu().numpy()
            idx = torch.as_tensor(np.sort(rng.choice(valid, size=target, replace=False)), device=prob.device)
        out.append(idx)
        shares.append(n_any / max(idx.numel(), 1))
        strides.append(stride)
    return out, shares, strides


def make_samples(prob: Problem, samples: list[torch.Tensor], shares: list[float]) -> list[ViewSamples]:
    dt = torch.float64
    out = []
    for k, cam in enumerate(prob.intrinsics):
        idx, share = samples[k], shares[k]
        sides = [prob.sides[si] for si in prob.view_sides[k]]
        X = torch.stack([s.points[:, idx].T.to(dt) for s in sides])
        W = torch.stack([s.weight[idx].to(dt) * (s.norm * share) for s in sides])
        uv = torch.stack([(idx % cam.width).to(dt), torch.div(idx, cam.width, rounding_mode="floor").to(dt)], -1)
        e_idx = torch.tensor([s.edge for s in sides], device=prob.device)
        out.append(ViewSamples(k, idx, uv, e_idx, X, W, torch.zeros(idx.numel(), dtype=dt, device=prob.device)))
    return out


def sample_rays(state: State, vs: ViewSamples) -> torch.Tensor:
    fx, fy, cx, cy = state.intr[vs.k].unbind(-1)
    u, v = vs.ray_uv.unbind(-1)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)


@dataclass
class Layout:
    """Parameter layout of the reduced system: per view nc camera parameters, then 7 per edge."""

    nc: int
    n_par: int
    edge_offset: int
    free_idx: torch.Tensor  # all but the anchor camera's pose
    scale_row: torch.Tensor  # constraint row over free_idx: sum of edge log-scale changes = 0


def make_layout(V: int, E: int, anchor: int, opts: AlignOptions, device: torch.device) -> Layout:
    nc = 6 + (1 if opts.optimize_focal else 0) + (2 if opts.optimize_pp else 0)
    n_par = V * nc + 7 * E
    free = torch.ones(n_par, dtype=torch.bool, device=device)
    free[anchor * nc : anchor * nc + 6] = False
    free_idx = torch.nonzero(free).reshape(-1)
    rows = torch.zeros(n_par, dtype=torch.float64, device=device)
    rows[V * nc + 3 :: 7] = 1.0
    return Layout(nc, n_par, V * nc, free_idx, rows[free_idx])
