"""Global alignment of pairwise pointmaps into one scene, with FIXED intrinsics by default.

Unknowns: per-view camera-to-world pose (R_k, C_k), per-view per-pixel log-depth, and per-edge
similarity S_e = (sigma_e, Q_e, tau_e) mapping pair e's frame (camera i's frame, pair scale) to
the world. A view's world point at pixel (u, v) is  X_k(u, v) = R_k (d * K_k^-1 [u, v, 1]) + C_k
with the given K_k (fx, fy, cx, cy; OpenCV pixels), so the intrinsics are used exactly.

Objective (DUSt3R's, `dust3r/cloud_opt/optimizer.py`): for every directed edge e = (i, j)
    L = sum_e sum_p w_i ||X_i(p) - S_e P_i^e(p)|| / A_i  +  sum_e sum_p w_j ||X_j(p) - S_e P_j^e(p)|| / A_j
with P_i^e = pair.points_i_in_i, P_j^e = pair.points_j_in_i, w = conf_transform(conf) on valid
pixels ("log": log(conf) for conf > 1, else 0 - DUSt3R's convention of confidences >= 1),
A_i = sum over edges of the pixel area (H*W) of the edge's i-view (likewise A_j), distance
"l1" = Euclidean norm, "l2" = squared norm. Collapse is prevented as in DUSt3R by pinning the
geometric mean of the edge scales sigma_e to `base_scale` (0.5 as DUSt3R; 1.0 when every pair
is metric, which keeps the scene in metres).

Pipeline of `global_align`:
1. Weights, usable edges (>= min_valid_points weighted points on both sides), connected
   components; the largest component is reconstructed, the other views go to Scene.skipped
   (never an endless loop on a disconnected graph).
2. Initialisation (on the optimisation's pixel samples) over a maximum spanning tree of pair
   scores (PairPrediction.score), grown from the strongest edge: a new view n next to a placed
   view p is placed by robust (RANSAC) Umeyama of p's points in the pair onto p's placed world
   points, then n's pose comes from the pair's cam_j_to_cam_i when the pair is (p, n) and has
   one, else from PnP (OpenCV SQPnP + RANSAC + LM) with n's fixed intrinsics, else (free
   intrinsics, pair (n, p)) from the similarity itself (the pair frame is camera n's frame).
   Every edge similarity is then fitted by RANSAC Umeyama (recon.procrustes), the world is
   moved into the anchor camera's frame and scaled so that the edge scales' geometric mean is
   base_scale.
3. Optimiser "lm" (default): Levenberg-Marquardt on the objective at a subsample of pixels (a
   regular grid of about `samples_per_view` pixels that carry a prediction per view; every
   pixel for small images), analytic Jacobians, "l1" by iteratively reweighted least squares
   (weights w/||r||; once progress slows, 80 % of the along-residual curvature is removed
   from the model, which makes the IRLS tail converge several times faster), the per-pixel log-depths eliminated by the Schur complement
   (the reduced system holds only the poses, focal/pp when freed and 7 parameters per edge),
   the anchor camera fixed as gauge and the sum of edge log-scales held by a Lagrange
   constraint. Variable projection: after every step each sample's depth is re-solved exactly
   (step 4's solver), so the loss the LM accepts is min over depths. Stops when the relative
   loss decrease < tol, the largest step < step_tol, or after max_iters. Then (when the
   samples are not every pixel) `refine_passes` full-resolution passes close the gap between
   the sample optimum and the full-image optimum: every pixel's depth is solved exactly, the
   exact full-resolution gradient over poses/edges is accumulated in the same sweep (no depth
   term, the depths being optimal), and a step is taken with the samples' reduced Hessian.
   Optimiser "adam": DUSt3R's schedule (Adam, betas (0.9, 0.9), lr 0.01 cosine to 1e-6, 300
   iterations, quaternion + signed-log1p parametrisation, every pixel's log-depth) from the
   same initialisation, as the baseline.
4. Dense depth (lm): with poses and edge similarities fixed, each pixel's depth minimises its
   own terms of L exactly: the pixel's predictions from all edges, mapped into the camera,
   are points at ray coordinate A_m and distance sqrt(B2_m) from the ray; the convex 1-D
   problem min_t sum_m w_m sqrt((t - A_m)^2 + B2_m) is solved from the better of the weighted
   mean and median by Newton steps guarded by Weiszfeld steps (closed form for l2). This is the
   "per-pixel weighted fusion of the pairwise pointmaps". Scene.loss is then L at full
   resolution, computed by the same code for both optimisers.

Scene.conf[k] is the per-pixel maximum raw confidence over the pairs (DUSt3R's im_conf),
Scene.masks[k] = conf > min_conf and depth > 0. Scene.info holds per-edge residuals, edge
scales, optimiser history (iterations, time, losses) and the options.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Sequence

import numpy as np
import torch

from calib.camera import Intrinsics
from recon.procrustes import ransac_umeyama
from recon.scene import PairPrediction, Scene

logger = logging.getLogger(__name__)

SKIP_REASON = "not connected to the largest component of the view graph"
_DISTS = ("l1", "l2")
_CONF_TRANSFORMS = ("log", "id", "sqrt", "m1")
_OPTIMIZERS = ("lm", "adam")
#: Share of the along-residual curvature removed from the IRLS model for "l1" (see _linearise_view).
IRLS_RADIAL_CORRECTION = 0.8
#: Relative loss decrease per LM iteration below which the radial correction is switched on.
SLOW_PROGRESS = 1e-2
#: Below this many pair-side pixels in all, torch runs single-threaded (threads cost more than they gain).
SMALL_PROBLEM_PIXELS = 2_000_000


@dataclass
class AlignOptions:
    """Options of `global_align` (see the module docstring for the method)."""

    optimize_focal: bool = False  # free one focal multiplier per view (fx, fy scaled together)
    optimize_pp: bool = False  # free the principal point (cx, cy) per view
    dist: str = "l1"  # "l1" (Euclidean norm) | "l2" (squared norm)
    conf_transform: str = "log"  # "log" | "id" | "sqrt" | "m1"
    min_conf: float = 3.0  # Scene.masks: raw confidence threshold (DUSt3R's min_conf_thr)
    max_iters: int = 60  # LM iterations
    tol: float = 1e-7  # LM stops when an accepted step lowers the loss by less than tol (relative)
    step_tol: float = 1e-8  # ... or when its largest parameter change is below this (see _step_size)
    device: str = "cpu"
    verbose: bool = False
    optimizer: str = "lm"  # "lm" | "adam" (DUSt3R's baseline schedule)
    samples_per_view: int = 4096  # LM pixel samples per view (grid stride chosen so); 0 = every pixel
    base_scale: float | None = None  # pinned geometric mean of edge scales; None: 1.0 if metric else 0.5
    min_valid_points: int = 16  # an edge needs this many weighted points on both sides
    focal_init: str = "pointmap"  # optimize_focal: "pointmap" (Weiszfeld, as DUSt3R) | "given"
    fusion_iters: int = 5  # Newton/Weiszfeld iterations of the per-pixel depth solve (2 when warm-started)
    adam_iters: int = 300
    adam_lr: float = 0.01
    adam_lr_min: float = 1e-6
    adam_schedule: str = "cosine"  # "cosine" | "linear"
    seed: int = 0
    refine_passes: int = 2  # lm: full-resolution quasi-Newton passes after the sampled LM (0 = off)
    num_threads: int | None = None  # torch CPU threads during the call; None: 1 for small problems, else as set

    def validate(self) -> "AlignOptions":
        if self.dist not in _DISTS:
            raise ValueError(f"dist must be one of {_DISTS}, got {self.dist!r}")
        if self.conf_transform not in _CONF_TRANSFORMS:
            raise ValueError(f"conf_transform must be one of {_CONF_TRANSFORMS}, got {self.conf_transform!r}")
        if self.optimizer not in _OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {self.optimizer!r}")
        if self.focal_init not in ("pointmap", "given"):
            raise ValueError(f"focal_init must be 'pointmap' or 'given', got {self.focal_init!r}")
        if self.adam_schedule not in ("cosine", "linear"):
            raise ValueError(f"adam_schedule must be 'cosine' or 'linear', got {self.adam_schedule!r}")
        if self.max_iters < 0 or self.adam_iters < 0:
            raise ValueError("iteration counts must be >= 0")
        if self.base_scale is not None and not self.base_scale > 0:
            raise ValueError(f"base_scale must be positive, got {self.base_scale}")
        if self.min_valid_points < 3:
            raise ValueError("min_valid_points must be >= 3")
        return self

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# ----------------------------------------------------------------------------------------------
# small rotation helpers (torch, batched)
# ----------------------------------------------------------------------------------------------
def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]_x."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [
            torch.stack([z, -v[..., 2], v[..., 1]], -1),
            torch.stack([v[..., 2], z, -v[..., 0]], -1),
            torch.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (N, 3) axis-angle -> (N, 3, 3) rotations (accurate near zero)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]
    theta = theta2.sqrt()
    small = theta2 < 1e-12
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    K = _skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def _quat_to_rot(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (x, y, z, w), normalised here -> (N, 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()  # (x, y, z, w)


def _signed_log1p(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(torch.abs(x))


def _signed_expm1(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(torch.abs(x))


# ----------------------------------------------------------------------------------------------
# problem data
# ----------------------------------------------------------------------------------------------
@dataclass
class _Side:
    """One side of one edge: the pair's points of view `view` and their weights (full resolution)."""

    edge: int
    view: int
    role: str  # "i" or "j"
    points: torch.Tensor  # (3, HW) float32, pair frame, component-major (fast elementwise work)
    weight: torch.Tensor  # (HW,) float32, conf_transform(conf) on valid pixels, else 0
    norm: float = 1.0  # 1 / A_role


@dataclass
class _Problem:
    n_views: int
    intrinsics: list[Intrinsics]
    edges: list[tuple[int, int]]  # compact view indices
    pairs: list[PairPrediction]
    sides: list[_Side]
    view_sides: list[list[int]]  # per view: indices into sides
    im_conf: list[np.ndarray]
    device: torch.device
    metric: bool


@dataclass
class _State:
    R: torch.Tensor  # (V, 3, 3) camera-to-world rotations, float64
    C: torch.Tensor  # (V, 3) camera centres
    intr: torch.Tensor  # (V, 4) fx, fy, cx, cy
    Q: torch.Tensor  # (E, 3, 3) edge rotations
    s: torch.Tensor  # (E,) edge log-scales
    tau: torch.Tensor  # (E, 3) edge translations

    def clone(self) -> "_State":
        return _State(*(getattr(self, f.name).clone() for f in fields(self)))


def _conf_weight(conf: np.ndarray, how: str) -> np.ndarray:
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


def _rays(cam_intr: torch.Tensor, width: int, height: int, index: torch.Tensor | None = None) -> torch.Tensor:
    """(P, 3) rays K^-1 [u, v, 1] of the flattened pixel indices `index` (all pixels if None)."""
    dev, dt = cam_intr.device, cam_intr.dtype
    if index is None:
        index = torch.arange(width * height, device=dev)
    u = (index % width).to(dt)
    v = torch.div(index, width, rounding_mode="floor").to(dt)
    fx, fy, cx, cy = cam_intr.unbind(-1)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)


def _check_inputs(pairs: Sequence[PairPrediction], intrinsics: Sequence[Intrinsics], names: Sequence[str]) -> None:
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


def _build_problem(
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
            w = _conf_weight(conf, opts.conf_transform)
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


# ----------------------------------------------------------------------------------------------
# initialisation
# ----------------------------------------------------------------------------------------------
def _robust_sim3(src: np.ndarray, dst: np.ndarray, w: np.ndarray, rng: np.random.Generator,
                 with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """RANSAC (LMedS threshold) Umeyama on a subsample, refit on all inliers."""
    if src.shape[0] > 8192:
        sel = rng.choice(src.shape[0], 8192, replace=False)
        src, dst, w = src[sel], dst[sel], w[sel]
    fit = ransac_umeyama(src, dst, w, iters=64, seed=int(rng.integers(1 << 31)), with_scale=with_scale,
                         max_eval=1024)
    return fit.scale, fit.R, fit.t


def _pnp_c2w(points_world: np.ndarray, pixels: np.ndarray, cam: Intrinsics, rng: np.random.Generator) -> np.ndarray | None:
    """Camera-to-world pose from 3-D/2-D correspondences (SQPnP in RANSAC, LM refinement)."""
    import cv2

    if points_world.shape[0] < 6:
        return None
    if points_world.shape[0] > 5000:
        sel = rng.choice(points_world.shape[0], 5000, replace=False)
        points_world, pixels = points_world[sel], pixels[sel]
    obj = np.ascontiguousarray(points_world, dtype=np.float64)
    img = np.ascontiguousarray(pixels, dtype=np.float64)
    K = cam.K
    thr = max(2.0, 0.01 * max(cam.width, cam.height))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=200, reprojectionError=thr,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 6:
        return None
    inl = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    R_wc, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ tvec[:, 0]
    return T


def _weiszfeld_focal_multiplier(points_cam: np.ndarray, pixels: np.ndarray, cam: Intrinsics) -> float | None:
    """Factor a with fx = a*fx0, fy = a*fy0 that best reprojects camera-frame points (N, 3) seen
    at pixels (N, 2) (L1 reprojection by Weiszfeld iterations, as DUSt3R's focal estimate)."""
    z = points_cam[:, 2]
    ok = np.isfinite(points_cam).all(-1) & (z > 1e-12)
    if ok.sum() < 10:
        return None
    pts, pix, z = points_cam[ok], pixels[ok], z[ok]
    p = np.stack([pix[:, 0] - cam.cx, pix[:, 1] - cam.cy], -1)
    q = np.stack([cam.fx * pts[:, 0] / z, cam.fy * pts[:, 1] / z], -1)
    a = float((p * q).sum() / max((q * q).sum(), 1e-300))
    for _ in range(10):
        wgt = 1.0 / np.maximum(np.linalg.norm(p - a * q, axis=1), 1e-8)
        a = float((wgt[:, None] * p * q).sum() / max((wgt[:, None] * q * q).sum(), 1e-300))
    return a if a > 0 and math.isfinite(a) else None


def _initialise(prob: _Problem, opts: AlignOptions, base_scale: float,
                samples: list[torch.Tensor]) -> tuple[_State, int, dict[str, Any]]:
    """MST initialisation of poses and edge similarities, computed on the pixel subsets
    `samples` (flattened indices per view); returns (state, anchor view, diagnostics)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    rng = np.random.default_rng(opts.seed)
    V, E = prob.n_views, len(prob.edges)
    dt, dev = torch.float64, prob.device
    intr = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in prob.intrinsics], dtype=dt)
    cams = list(prob.intrinsics)
    score = [p.score for p in prob.pairs]  # PairPrediction.score, computed once

    def pixels_of(k: int) -> np.ndarray:
        idx = samples[k].cpu().numpy()
        return np.stack([idx % cams[k].width, idx // cams[k].width], -1).astype(np.float64)

    def side_np(e: int, role: str) -> tuple[np.ndarray, np.ndarray]:
        s = prob.sides[2 * e + (0 if role == "i" else 1)]
        idx = samples[s.view]
        return s.points[:, idx].T.cpu().numpy().astype(np.float64), s.weight[idx].cpu().numpy().astype(np.float64)

    if opts.optimize_focal and opts.focal_init == "pointmap":
        for k in range(V):
            cand = [e for e, (i, _) in enumerate(prob.edges) if i == k]
            if not cand:
                continue
            e = max(cand, key=lambda e: score[e])
            pts, w = side_np(e, "i")
            pts = np.where((w > 0)[:, None], pts, np.nan)
            a = _weiszfeld_focal_multiplier(pts, pixels_of(k), cams[k])
            if a is not None:
                intr[k, :2] *= a
                cams[k] = Intrinsics(cams[k].fx * a, cams[k].fy * a, cams[k].cx, cams[k].cy,
                                     cams[k].width, cams[k].height)
        logger.debug("initial focals from pointmaps: %s", intr[:, 0].tolist())

    # undirected strongest prediction per view pair
    best_dir: dict[tuple[int, int], int] = {}
    for e, (i, j) in enumerate(prob.edges):
        key = (min(i, j), max(i, j))
        if key not in best_dir or score[e] > score[best_dir[key]]:
            best_dir[key] = e
    keys = list(best_dir)
    scores = np.array([max(score[best_dir[k]], 0.0) for k in keys])
    cost = (scores.max() + 1.0) - scores  # > 0; minimum spanning tree of cost = maximum of score
    mst = minimum_spanning_tree(coo_matrix((cost, ([k[0] for k in keys], [k[1] for k in keys])), shape=(V, V)))
    tree = {(min(a, b), max(a, b)) for a, b in zip(*mst.nonzero())}
    by_dir: dict[tuple[int, int], list[int]] = {}
    for e, ij in enumerate(prob.edges):
        by_dir.setdefault(ij, []).append(e)

    R = [None] * V
    C = [None] * V
    Wpts: list[np.ndarray | None] = [None] * V  # world points of each placed view (HW, 3), nan where unknown
    how: dict[int, str] = {}


    def masked(pts: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.where((w > 0)[:, None], pts, np.nan)

    first = max(tree, key=lambda k: score[best_dir[k]]) if tree else keys[0]
    e0 = best_dir[first]
    i0, j0 = prob.edges[e0]
    # The first pair's frame is the initial world; camera i0's pose in it is the identity by the
    # PairPrediction contract, checked by PnP when the intrinsics are fixed.
    pts_i, w_i = side_np(e0, "i")
    Wpts[i0] = masked(pts_i, w_i)
    R[i0], C[i0] = np.eye(3), np.zeros(3)
    how[i0] = "first pair's frame"
    if not opts.optimize_focal:
        T0 = _pnp_c2w(pts_i[w_i > 0], pixels_of(i0)[w_i > 0], cams[i0], rng)
        if T0 is not None and (np.linalg.norm(T0[:3, :3] - np.eye(3)) > 1e-3
                               or np.linalg.norm(T0[:3, 3]) > 1e-3 * np.median(np.linalg.norm(pts_i[w_i > 0], axis=1))):
            R[i0], C[i0] = T0[:3, :3], T0[:3, 3]
            how[i0] = "PnP in the first pair's frame"
    anchor = i0

    def place(p: int, n: int) -> None:
        """Place view n from an edge linking it to placed view p (stronger predictions first)."""
        cands = [(e, "n_p") for e in by_dir.get((n, p), [])] + [(e, "p_n") for e in by_dir.get((p, n), [])]
        cands.sort(key=lambda c: score[c[0]], reverse=True)
        for e, kind in cands:
            p_role, n_role = ("j", "i") if kind == "n_p" else ("i", "j")
            pts_p, w_p = side_np(e, p_role)
            ok = (w_p > 0) & np.isfinite(Wpts[p]).all(1)
            if ok.sum() < opts.min_valid_points:
                continue
            try:
                s, Rq, t = _robust_sim3(pts_p[ok], Wpts[p][ok], w_p[ok], rng)
            except ValueError:
                continue
            pts_n, w_n = side_np(e, n_role)
            Wn = s * pts_n @ Rq.T + t
            rel = prob.pairs[e].cam_j_to_cam_i
            T = None
            if kind == "p_n" and rel is not None:
                # the pair frame is camera p's frame at the pair's scale
                rel = np.asarray(rel, dtype=np.float64)
                T = np.eye(4)
                T[:3, :3] = Rq @ rel[:3, :3]
                T[:3, 3] = s * Rq @ rel[:3, 3] + t
                how[n] = f"relative pose of pair {prob.pairs[e].key}"
            elif not opts.optimize_focal:
                okn = w_n > 0
                T = _pnp_c2w(Wn[okn], pixels_of(n)[okn], cams[n], rng)
                how[n] = f"PnP with fixed intrinsics on pair {prob.pairs[e].key}"
            if T is None and kind == "n_p":
                # the pair frame is camera n's frame: its pose is the similarity's rigid part
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = Rq, t
                how[n] = f"umeyama on pair {prob.pairs[e].key}"
            if T is None:
                continue
            R[n], C[n] = T[:3, :3], T[:3, 3]
            Wpts[n] = masked(Wn, w_n)
            return
        raise RuntimeError(f"cannot place view {n} from view {p}")

    placed = {i0}
    while len(placed) < V:
        frontier = [k for k in tree if (k[0] in placed) != (k[1] in placed)]
        if not frontier:  # tree exhausted (should not happen in one component): use any edge
            frontier = [k for k in keys if (k[0] in placed) != (k[1] in placed)]
        frontier.sort(key=lambda k: score[best_dir[k]], reverse=True)
        done = False
        for k in frontier:
            p, n = (k[0], k[1]) if k[0] in placed else (k[1], k[0])
            try:
                place(p, n)
            except RuntimeError:
                continue
            placed.add(n)
            done = True
            break
        if not done:
            raise ValueError(f"initialisation failed: cannot place views {sorted(set(range(V)) - placed)}")

    # edge similarities from the placed points
    Q = np.zeros((E, 3, 3))
    logs = np.zeros(E)
    tau = np.zeros((E, 3))
    for e, (i, j) in enumerate(prob.edges):
        src, dst, wts = [], [], []
        for role, view in (("i", i), ("j", j)):
            pts, w = side_np(e, role)
            ok = (w > 0) & np.isfinite(Wpts[view]).all(1)
            src.append(pts[ok])
            dst.append(Wpts[view][ok])
            wts.append(w[ok])
        try:
            s, Rq, t = _robust_sim3(np.concatenate(src), np.concatenate(dst), np.concatenate(wts), rng)
        except ValueError:
            # fall back on the pair's i-view pose and a median depth ratio
            pts, w = side_np(e, "i")
            Rq, t = R[i], C[i]
            ok = (w > 0) & np.isfinite(Wpts[i]).all(1)
            s = float(np.median(np.linalg.norm(Wpts[i][ok] - C[i], axis=1) / np.maximum(np.linalg.norm(pts[ok], axis=1), 1e-12)))
        Q[e], logs[e], tau[e] = Rq, math.log(max(s, 1e-12)), t

    # gauge: world = the anchor camera's frame, geometric mean of edge scales = base_scale
    Ra, Ca = R[anchor], C[anchor]
    Rw = np.einsum("ji,njk->nik", Ra, np.stack(R))
    Cw = (np.stack(C) - Ca) @ Ra
    Q = np.einsum("ji,njk->nik", Ra, Q)
    tau = (tau - Ca) @ Ra
    f = base_scale / math.exp(logs.mean())
    state = _State(
        R=torch.tensor(Rw, dtype=dt, device=dev),
        C=torch.tensor(Cw * f, dtype=dt, device=dev),
        intr=intr.to(dev),
        Q=torch.tensor(Q, dtype=dt, device=dev),
        s=torch.tensor(logs + math.log(f), dtype=dt, device=dev),
        tau=torch.tensor(tau * f, dtype=dt, device=dev),
    )
    return state, anchor, {"placement": {str(k): v for k, v in how.items()},
                           "tree": sorted((int(a), int(b)) for a, b in tree)}


# ----------------------------------------------------------------------------------------------
# per-pixel depth fusion and the full-resolution loss
# ----------------------------------------------------------------------------------------------
def _solve_ray_depth(A: torch.Tensor, B2: torch.Tensor, Wt: torch.Tensor, dist: str,
                     iters: int, t_start: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, t minimising sum_m Wt_m * f(t - A_m, B2_m) with f = sqrt(d^2 + B2) ("l1") or
    d^2 + B2 ("l2"): the distance along the ray t to points at ray coordinate A_m and squared
    distance B2_m from the ray. (m, P) inputs -> (t (P,), objective (P,)).

    l2: closed form. l1 (convex in t): start from the better of the weighted mean and the
    weighted median (or from `t_start`), then per iteration a Newton step if it lowers the
    objective, else a Weiszfeld step (which always does) - monotone, quadratic near the optimum.
    """
    wsum = Wt.sum(0)
    t = (Wt * A).sum(0) / wsum.clamp_min(1e-30)
    if dist == "l2":
        return t, (Wt * ((t - A) ** 2 + B2)).sum(0)
    has = Wt > 0
    inf = torch.tensor(float("inf"), dtype=A.dtype, device=A.device)
    lo = torch.where(has, A, inf).amin(0)
    hi = torch.where(has, A, -inf).amax(0)
    none = wsum <= 0
    lo = torch.where(none, torch.zeros_like(lo), lo)
    hi = torch.where(none, torch.zeros_like(hi), hi)
    t = torch.minimum(torch.maximum(t, lo), hi)

    def objective(x: torch.Tensor) -> torch.Tensor:
        return (Wt * ((x - A) ** 2 + B2).sqrt()).sum(0)

    if t_start is not None:
        t = torch.where(none, t, torch.minimum(torch.maximum(t_start.to(t.dtype), lo), hi))
    else:
        # start from the better of the weighted mean and the weighted median (exact when B2 = 0)
        As, order = torch.sort(torch.where(has, A, inf), dim=0)
        cw = torch.cumsum(torch.gather(Wt, 0, order), 0)
        k = torch.searchsorted(cw.T.contiguous(), (0.5 * wsum)[:, None]).clamp_max(A.shape[0] - 1)
        med = torch.where(none, t, torch.gather(As, 0, k.T)[0])
        t = torch.where(objective(med) < objective(t), med, t)
    tiny = 1e-12 * (hi.abs() + lo.abs() + 1e-30)
    for _ in range(iters):
        d = t - A
        n = (d * d + B2).sqrt().clamp_min(tiny)
        om = Wt / n
        f = (Wt * n).sum(0)  # objective at t
        g = (om * d).sum(0)
        h = (om * B2 / (n * n)).sum(0)
        t_w = (om * A).sum(0) / om.sum(0).clamp_min(1e-30)  # Weiszfeld: a guaranteed descent step
        t_n = torch.where(h > 0, t - g / h, t_w)  # Newton: quadratic near the optimum
        t_n = torch.minimum(torch.maximum(torch.nan_to_num(t_n, nan=0.0), lo), hi)
        t = torch.where(objective(t_n) < f, t_n, t_w)
    return t, objective(t)


def _ray_terms(z: torch.Tensor, rhat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points z (m, P, 3) and unit rays (P, 3) -> ray coordinates and squared distances."""
    A = (z * rhat).sum(-1)
    perp = torch.linalg.cross(z, rhat.expand_as(z), dim=-1)  # no cancellation, unlike |z|^2 - A^2
    return A, (perp * perp).sum(-1)


def _positive(t: torch.Tensor, has: torch.Tensor) -> torch.Tensor:
    """Clamp ray distances to a small positive floor (the constrained 1-D minimiser, since convex)."""
    ref = t[has].abs().median() if has.any() else torch.ones((), dtype=t.dtype, device=t.device)
    return t.clamp_min(1e-3 * float(ref))


def _fuse_samples(state: _State, views: list["_ViewSamples"], opts: AlignOptions) -> tuple[float, list[torch.Tensor]]:
    """Exact per-sample depths for fixed poses/edges: (sample loss, log-depths per view)."""
    total, lams = 0.0, []
    for vs in views:
        ray = _sample_rays(state, vs)
        rnorm = ray.norm(dim=-1)
        Rk, Ck = state.R[vs.k], state.C[vs.k]
        e = vs.edge_idx
        Mt = (torch.exp(state.s[e])[:, None, None] * state.Q[e]).transpose(1, 2) @ Rk  # (m, 3, 3)
        b = (state.tau[e] - Ck) @ Rk  # (m, 3)
        A, B2 = _ray_terms(torch.matmul(vs.X, Mt) + b[:, None], ray / rnorm[:, None])
        has = vs.W.sum(0) > 0
        t, _ = _solve_ray_depth(A, B2, vs.W, opts.dist, opts.fusion_iters)
        t = _positive(t, has)
        d = t[None] - A
        f = d * d + B2
        total += float((vs.W * (f.sqrt() if opts.dist == "l1" else f)).sum())
        lams.append(torch.log(t / rnorm))
    return total, lams


def _fuse_depth(prob: _Problem, state: _State, k: int, opts: AlignOptions, t_start: torch.Tensor | None = None,
                iters: int | None = None, grad: torch.Tensor | None = None,
                lay: "_Layout | None" = None) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Full-resolution depth of view k minimising each pixel's terms of the objective with poses
    and edges fixed (float32 arithmetic, component-major arrays). Returns (depth (HW,) float64,
    0 where no prediction; the ray distances t for a warm start; the view's share of the
    objective). (torch sums float32 pairwise, accurate to ~1e-7 relative.)

    With `grad` (and `lay`), the gradient of the objective over the camera and edge parameters
    at these depths (the LM's parametrisation; no depth term since the depths are optimal) is
    added to `grad`, computed in camera k's frame from the same points."""
    cam = prob.intrinsics[k]
    dt, f64 = torch.float32, torch.float64
    ray = _rays(state.intr[k], cam.width, cam.height)
    rnorm = ray.norm(dim=-1)
    rhat = (ray / rnorm[:, None]).T.contiguous().to(dt)  # (3, HW)
    Rk, Ck = state.R[k], state.C[k]
    sides = [prob.sides[si] for si in prob.view_sides[k]]
    m, HW = len(sides), rhat.shape[1]
    Z = torch.empty(3, m, HW, dtype=dt, device=rhat.device)  # camera-frame points of every side
    Wt = torch.empty(m, HW, dtype=dt, device=rhat.device)
    for j, side in enumerate(sides):
        e = side.edge
        M = (Rk.T @ (torch.exp(state.s[e]) * state.Q[e])).to(dt)  # pair frame -> camera k, linear part
        b = (Rk.T @ (state.tau[e] - Ck)).to(dt)
        Z[:, j] = torch.addmm(b[:, None], M, side.points)
        torch.mul(side.weight, side.norm, out=Wt[j])
    A = Z[0] * rhat[0] + Z[1] * rhat[1] + Z[2] * rhat[2]  # ray coordinate
    B2 = torch.zeros_like(A)
    for i in range(3):  # squared distance from the ray, without cancellation
        perp = Z[i] - A * rhat[i]
        B2 += perp * perp
    has = Wt.sum(0) > 0
    t, _ = _solve_ray_depth(A, B2, Wt, opts.dist, opts.fusion_iters if iters is None else iters, t_start)
    t = _positive(t, has)
    d = t[None] - A
    f = d * d + B2
    n = f.sqrt()
    loss = float((Wt * (n if opts.dist == "l1" else f)).sum())
    depth = torch.where(has, t.to(f64) / rnorm, torch.zeros_like(rnorm))
    if grad is not None:
        xc = t[None] * rhat  # (3, HW) camera-frame point of each pixel
        om = Wt / n.clamp_min(1e-30) if opts.dist == "l1" else 2.0 * Wt
        omr = om[None] * (xc[:, None] - Z)  # (3, m, HW) weighted residuals in camera k's frame
        S = omr.sum(-1).T.to(f64)  # (m, 3)
        Srz = torch.einsum("imp,jmp->mij", omr, Z).to(f64)  # sum_p omr_i z_j per side
        e_idx = torch.tensor([s.edge for s in sides], device=Z.device)
        c = (Ck[None] - state.tau[e_idx]) @ Rk  # R^T (C - tau) per side, (m, 3)
        cross_rz = torch.stack([Srz[:, 1, 2] - Srz[:, 2, 1], Srz[:, 2, 0] - Srz[:, 0, 2], Srz[:, 0, 1] - Srz[:, 1, 0]], 1)
        rot_e = (cross_rz + torch.linalg.cross(S, c, dim=-1)) @ Rk.T
        o = lay.edge_offset + 7 * e_idx
        tr = -(S @ Rk.T)
        for q in range(3):
            grad.index_add_(0, o + q, rot_e[:, q])
            grad.index_add_(0, o + 4 + q, tr[:, q])
        grad.index_add_(0, o + 3, -(torch.diagonal(Srz, dim1=1, dim2=2).sum(-1) + (S * c).sum(-1)))
        Ssum = omr.sum(1)  # (3, HW): all sides of each pixel
        Sxs = (xc @ Ssum.T).to(f64)  # sum_p xc_i Ssum_j
        oc = k * lay.nc
        grad[oc : oc + 3] += Rk @ torch.stack([Sxs[1, 2] - Sxs[2, 1], Sxs[2, 0] - Sxs[0, 2], Sxs[0, 1] - Sxs[1, 0]])
        grad[oc + 3 : oc + 6] += Rk @ Ssum.sum(-1).to(f64)
        col = 6
        if opts.optimize_focal:
            grad[oc + col] += -(Sxs[0, 0] + Sxs[1, 1])
            col += 1
        if opts.optimize_pp:
            zd = t / rnorm.to(dt)
            grad[oc + col] += -((zd * Ssum[0]).sum().to(f64) / state.intr[k, 0])
            grad[oc + col + 1] += -((zd * Ssum[1]).sum().to(f64) / state.intr[k, 1])
    return depth, t, loss


def _full_loss(prob: _Problem, R: torch.Tensor, C: torch.Tensor, intr: torch.Tensor, depths: list[torch.Tensor],
               sigma: torch.Tensor, Q: torch.Tensor, tau: torch.Tensor, dist: str) -> tuple[float, dict[str, Any]]:
    """The objective at full resolution and per-edge residual summaries.

    Points are computed in float32 relative to each view's camera centre (so that the rounding
    does not depend on where the world origin is); torch's pairwise float32 sums per side are
    accumulated in float64."""
    f32, f64 = torch.float32, torch.float64
    total = 0.0
    per_edge: dict[str, dict[str, float]] = {}
    local = []  # world points minus the camera centre, float32, (3, HW)
    for k, cam in enumerate(prob.intrinsics):
        ray = _rays(intr[k].to(f64), cam.width, cam.height)
        local.append((R[k].to(f64) @ (depths[k].reshape(-1).to(f64)[:, None] * ray).T).to(f32))
    for side in prob.sides:
        e, k = side.edge, side.view
        A = (sigma[e] * Q[e]).to(f32)
        b = (tau[e] - C[k]).to(f32)
        diff = local[k] - torch.addmm(b[:, None], A, side.points)
        n = (diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]).sqrt()
        w = side.weight
        term = float((w * (n if dist == "l1" else n * n)).sum()) * side.norm
        total += term
        d = per_edge.setdefault(prob.pairs[e].key, {})
        wsum = float(w.sum())
        d[f"loss_{side.role}"] = term
        d[f"mean_residual_{side.role}"] = float((w * n).sum()) / max(wsum, 1e-300)
        d[f"median_residual_{side.role}"] = float(n[w > 0].median().item()) if wsum > 0 else float("nan")
        d[f"n_points_{side.role}"] = int((w > 0).sum().item())
        d["scale"] = float(sigma[e])
    return total, per_edge


# ----------------------------------------------------------------------------------------------
# Levenberg-Marquardt with the depths eliminated (Schur complement)
# ----------------------------------------------------------------------------------------------
@dataclass
class _ViewSamples:
    k: int
    index: torch.Tensor  # (P,) flattened pixel indices
    ray_uv: torch.Tensor  # (P, 2) u, v (float64)
    edge_idx: torch.Tensor  # (m,)
    X: torch.Tensor  # (m, P, 3) pair points
    W: torch.Tensor  # (m, P) weights incl. 1/A_role and the sample's pixel share
    lam: torch.Tensor  # (P,) log-depth (state)


def _sample_indices(prob: _Problem, opts: AlignOptions) -> tuple[list[torch.Tensor], list[float], list[int]]:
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


def _make_samples(prob: _Problem, samples: list[torch.Tensor], shares: list[float]) -> list[_ViewSamples]:
    dt = torch.float64
    out = []
    for k, cam in enumerate(prob.intrinsics):
        idx, share = samples[k], shares[k]
        sides = [prob.sides[si] for si in prob.view_sides[k]]
        X = torch.stack([s.points[:, idx].T.to(dt) for s in sides])
        W = torch.stack([s.weight[idx].to(dt) * (s.norm * share) for s in sides])
        uv = torch.stack([(idx % cam.width).to(dt), torch.div(idx, cam.width, rounding_mode="floor").to(dt)], -1)
        e_idx = torch.tensor([s.edge for s in sides], device=prob.device)
        out.append(_ViewSamples(k, idx, uv, e_idx, X, W, torch.zeros(idx.numel(), dtype=dt, device=prob.device)))
    return out


def _sample_rays(state: _State, vs: _ViewSamples) -> torch.Tensor:
    fx, fy, cx, cy = state.intr[vs.k].unbind(-1)
    u, v = vs.ray_uv.unbind(-1)
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)


@dataclass
class _Linearised:
    """Per-view Gauss-Newton blocks (with the depths still in)."""

    idx: torch.Tensor  # global parameter indices of the view's local block (nc + 7m)
    H: torch.Tensor  # local direct block over cameras + edges
    g: torch.Tensor  # local gradient
    M: torch.Tensor  # (P, nc + 7m) depth-to-block couplings
    h_dd: torch.Tensor  # (P,)
    g_d: torch.Tensor  # (P,)


def _edge_maps(state: _State, vs: _ViewSamples) -> tuple[torch.Tensor, torch.Tensor]:
    """(m, 3, 3) transposed linear parts (sigma Q)^T and (m, 3) translations of the view's edges."""
    e = vs.edge_idx
    return (torch.exp(state.s[e])[:, None, None] * state.Q[e]).transpose(1, 2), state.tau[e]


def _linearise_view(state: _State, vs: _ViewSamples, nc: int, opts: AlignOptions, eps: float,
                    cam_offset: int, edge_offset: int, beta: float = 0.0) -> _Linearised:
    """Gauss-Newton blocks of one view's residuals r = X_k(p) - S_e P(p) (IRLS weights for l1).

    Parameters: camera block (left rotation increment, centre, [log focal factor], [cx, cy]),
    per edge (left rotation increment, log-scale, translation), per pixel log-depth. The edge
    Jacobian [[v]_x, -v, -I] (v = sigma Q P) and the rotation columns are used in closed form.
    """
    dt, dev = torch.float64, vs.X.device
    k, e = vs.k, vs.edge_idx
    m, P = vs.X.shape[:2]
    Rk = state.R[k]
    ray = _sample_rays(state, vs)
    d = torch.exp(vs.lam)
    xc = d[:, None] * ray
    a = xc @ Rk.T  # (P, 3) = d R ray, also the log-depth Jacobian
    xw = a + state.C[k]
    Mt, tau = _edge_maps(state, vs)
    v = torch.matmul(vs.X, Mt)  # (m, P, 3)
    r = xw[None] - v - tau[:, None]
    n = r.norm(dim=-1)
    om = vs.W / n.clamp_min(eps) if opts.dist == "l1" else 2.0 * vs.W
    # camera Jacobian columns as vector fields (P, 3, nc): rotation e_c x a, centre e_c, extras
    eye = torch.eye(3, dtype=dt, device=dev)
    cols = [torch.cross(eye[None].expand(P, 3, 3), a[:, None, :].expand(P, 3, 3), dim=-1).transpose(1, 2),
            eye.expand(P, 3, 3)]
    if opts.optimize_focal:
        xy0 = torch.stack([xc[:, 0], xc[:, 1], torch.zeros_like(d)], -1)
        cols.append(-(xy0 @ Rk.T)[..., None])
    if opts.optimize_pp:
        fx, fy = state.intr[k, 0], state.intr[k, 1]
        cols.append(-(d / fx)[:, None, None] * Rk[:, 0][None, :, None])
        cols.append(-(d / fy)[:, None, None] * Rk[:, 1][None, :, None])
    Jc = torch.cat(cols, -1)  # (P, 3, nc)
    om_s = om.sum(0)
    omr = om[..., None] * r
    omr_s = omr.sum(0)
    h_dd = om_s * (a * a).sum(-1)
    g_d = (a * omr_s).sum(-1)
    h_cd = om_s[:, None] * torch.einsum("pic,pi->pc", Jc, a)
    H_cc = torch.einsum("pic,pid->cd", Jc * om_s[:, None, None], Jc)
    g_c = torch.einsum("pic,pi->c", Jc, omr_s)
    # edge blocks from weighted moments of v
    omv = om[..., None] * v
    S0 = om.sum(1)  # (m,)
    S1 = omv.sum(1)  # (m, 3)
    S2 = omv.transpose(1, 2) @ v  # (m, 3, 3) sum w v v^T
    trS2 = torch.diagonal(S2, dim1=1, dim2=2).sum(-1)
    H_ee = torch.zeros(m, 7, 7, dtype=dt, device=dev)
    H_ee[:, :3, :3] = trS2[:, None, None] * eye - S2
    H_ee[:, :3, 4:] = _skew(S1)
    H_ee[:, 4:, :3] = _skew(S1).transpose(1, 2)
    H_ee[:, 3, 3] = trS2
    H_ee[:, 3, 4:] = S1
    H_ee[:, 4:, 3] = S1
    H_ee[:, 4:, 4:] = S0[:, None, None] * eye
    g_e = torch.cat([torch.cross(omr, v, dim=-1).sum(1), -(omr * v).sum((1, 2))[:, None], -omr.sum(1)], 1)
    # camera-edge blocks: for a camera column field b, J_b^T J_e = [b x v, -b.v, -b]
    Jflat = Jc.reshape(P, 3 * nc)
    Svb = (omv.transpose(1, 2) @ Jflat).reshape(m, 3, 3, nc)  # [m, i, j, c] = sum w v_i b_j
    Sb = (om @ Jflat).reshape(m, 3, nc)  # [m, j, c] = sum w b_j
    cross = torch.stack([Svb[:, 2, 1] - Svb[:, 1, 2], Svb[:, 0, 2] - Svb[:, 2, 0], Svb[:, 1, 0] - Svb[:, 0, 1]], 1)
    bv = torch.diagonal(Svb, dim1=1, dim2=2).sum(-1)  # (m, nc)
    H_ce = torch.cat([cross.transpose(1, 2), -bv[..., None], -Sb.transpose(1, 2)], 2)  # (m, nc, 7)
    h_ed = torch.cat([torch.cross(a[None].expand(m, P, 3), v, dim=-1), -(v * a).sum(-1, keepdim=True),
                      -a[None].expand(m, P, 3)], -1) * om[..., None]  # (m, P, 7)
    if opts.dist == "l1" and beta > 0:
        # The Hessian of w||r|| is (w/||r||)(I - rr^T/||r||^2): IRLS's isotropic weight overstates
        # the curvature along r, which makes it converge slowly. Remove a share beta of it
        # (beta < 1 keeps the model positive definite): rank-1 terms u u^T with u = J^T r_hat.
        rh = r / n.clamp_min(eps)[..., None]
        ob = om * beta
        u_d = (a[None] * rh).sum(-1)  # (m, P)
        u_c = torch.einsum("pic,mpi->mpc", Jc, rh)  # (m, P, nc)
        u_e = torch.cat([torch.cross(rh, v, dim=-1), -(v * rh).sum(-1, keepdim=True), -rh], -1)  # (m, P, 7)
        obu_d = ob * u_d
        h_dd = h_dd - (obu_d * u_d).sum(0)
        h_cd = h_cd - (obu_d[..., None] * u_c).sum(0)
        h_ed = h_ed - obu_d[..., None] * u_e
        obu_c = ob[..., None] * u_c
        H_cc = H_cc - torch.einsum("mpc,mpd->cd", obu_c, u_c)
        H_ce = H_ce - obu_c.transpose(1, 2) @ u_e
        H_ee = H_ee - (ob[..., None] * u_e).transpose(1, 2) @ u_e
    nl = nc + 7 * m
    H = torch.zeros(nl, nl, dtype=dt, device=dev)
    H[:nc, :nc] = H_cc
    Hce = H_ce.permute(1, 0, 2).reshape(nc, 7 * m)
    H[:nc, nc:] = Hce
    H[nc:, :nc] = Hce.T
    H[nc:, nc:] = torch.block_diag(*H_ee)
    g = torch.cat([g_c, g_e.reshape(-1)])
    M = torch.cat([h_cd, h_ed.permute(1, 0, 2).reshape(P, 7 * m)], 1)
    idx = torch.cat([cam_offset + k * nc + torch.arange(nc, device=dev),
                     (edge_offset + 7 * e[:, None] + torch.arange(7, device=dev)[None]).reshape(-1)])
    return _Linearised(idx, H, g, M, h_dd, g_d)


@dataclass
class _Layout:
    """Parameter layout of the reduced system: per view nc camera parameters, then 7 per edge."""

    nc: int
    n_par: int
    edge_offset: int
    free_idx: torch.Tensor  # all but the anchor camera's pose
    scale_row: torch.Tensor  # constraint row over free_idx: sum of edge log-scale changes = 0


def _layout(V: int, E: int, anchor: int, opts: AlignOptions, device: torch.device) -> _Layout:
    nc = 6 + (1 if opts.optimize_focal else 0) + (2 if opts.optimize_pp else 0)
    n_par = V * nc + 7 * E
    free = torch.ones(n_par, dtype=torch.bool, device=device)
    free[anchor * nc : anchor * nc + 6] = False
    free_idx = torch.nonzero(free).reshape(-1)
    rows = torch.zeros(n_par, dtype=torch.float64, device=device)
    rows[V * nc + 3 :: 7] = 1.0
    return _Layout(nc, n_par, V * nc, free_idx, rows[free_idx])


def _assemble(lins: list[_Linearised], lay: _Layout) -> tuple[torch.Tensor, torch.Tensor]:
    dt, dev = torch.float64, lay.free_idx.device
    H_D = torch.zeros(lay.n_par, lay.n_par, dtype=dt, device=dev)
    g_D = torch.zeros(lay.n_par, dtype=dt, device=dev)
    for L in lins:
        H_D[L.idx[:, None], L.idx[None, :]] += L.H
        g_D[L.idx] += L.g
    return H_D, g_D


def _reduced_step(lins: list[_Linearised], H_D: torch.Tensor, g_D: torch.Tensor | None, lay: _Layout,
                  mu: float, g_override: torch.Tensor | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Solve the damped, depth-eliminated system with the scale constraint.

    Returns the full parameter step (zeros at fixed parameters) and the damped h_dd per view.
    With `g_override` the reduced gradient is taken as given (exact depths: no Schur term)."""
    dt, dev = torch.float64, H_D.device
    diag = torch.diagonal(H_D)
    H = H_D.clone()
    H.diagonal().add_(mu * diag.clamp_min(1e-12 * float(diag.max())))
    g = g_D.clone() if g_override is None else g_override.clone()
    hdds = []
    for L in lins:
        hdd = L.h_dd * (1 + mu) + 1e-300
        hdds.append(hdd)
        Mw = L.M / hdd[:, None]
        H[L.idx[:, None], L.idx[None, :]] -= L.M.T @ Mw
        if g_override is None:
            g[L.idx] -= Mw.T @ L.g_d
    fi = lay.free_idx
    nf = fi.numel()
    K = torch.zeros(nf + 1, nf + 1, dtype=dt, device=dev)
    K[:nf, :nf] = H[fi[:, None], fi[None, :]]
    K[:nf, nf] = lay.scale_row
    K[nf, :nf] = lay.scale_row
    rhs = torch.cat([-g[fi], torch.zeros(1, dtype=dt, device=dev)])
    try:
        sol = torch.linalg.solve(K, rhs)
    except RuntimeError:
        sol = torch.linalg.lstsq(K, rhs[:, None]).solution[:, 0]
    delta = torch.zeros(lay.n_par, dtype=dt, device=dev)
    delta[fi] = sol[:nf]
    return delta, hdds


def _lm_optimise(prob: _Problem, state: _State, views: list[_ViewSamples], lay: _Layout,
                 opts: AlignOptions) -> tuple[_State, dict[str, Any], float]:
    """LM on the pixel samples; returns (state, info, the radial-correction share in use)."""
    nc, edge_offset = lay.nc, lay.edge_offset
    depth_scale = float(torch.cat([torch.exp(vs.lam) for vs in views]).median())
    eps = 1e-9 * depth_scale
    loss, lams = _fuse_samples(state, views, opts)
    for vs, lam in zip(views, lams):
        vs.lam = lam
    history = [loss]
    mu = 1e-4
    # The radial correction suits the tail, where residuals are noise; far from the optimum
    # (residuals still systematically reducible) plain IRLS is better, so beta starts at 0, is
    # switched on once progress slows down, and halved (then dropped) after a rejected step.
    beta, beta_max = 0.0, IRLS_RADIAL_CORRECTION
    t0 = time.perf_counter()
    it = 0
    converged = False
    n_rejected = 0
    for it in range(1, opts.max_iters + 1):
        lins = [_linearise_view(state, vs, nc, opts, eps, 0, edge_offset, beta) for vs in views]
        H_D, g_D = _assemble(lins, lay)
        accepted = retry = False
        for _ in range(8):
            delta, _ = _reduced_step(lins, H_D, g_D, lay, mu)
            # variable projection: the trial's depths are re-solved exactly (the Schur step's
            # depth update is only used through the reduced system)
            trial = _apply_delta(state, delta, nc, edge_offset, opts)
            new_loss, new_lams = _fuse_samples(trial, views, opts)
            if math.isfinite(new_loss) and new_loss < loss:
                accepted = True
                rel = (loss - new_loss) / max(loss, 1e-300)
                step = _step_size(delta, nc, edge_offset, depth_scale, state)
                state, loss = trial, new_loss
                for vs, lam in zip(views, new_lams):
                    vs.lam = lam
                mu = max(mu / 3.0, 1e-10)
                break
            mu *= 6.0
            n_rejected += 1
            if beta > 0:  # the corrected model misled the step: fall back towards plain IRLS
                beta_max = beta = beta * 0.5 if beta > 0.1 else 0.0
                mu /= 6.0
                retry = True
                break
        if retry:
            continue
        if accepted and rel < SLOW_PROGRESS:
            beta = beta_max
        history.append(loss)
        log = logger.info if opts.verbose else logger.debug
        log("LM iteration %d: loss %.6g, mu %.2g", it, loss, mu)
        if not accepted or rel < opts.tol or step < opts.step_tol:
            converged = True
            break
    info = {
        "method": "levenberg-marquardt (IRLS for l1), depths by Schur complement + exact re-solve",
        "iterations": it,
        "rejected_steps": n_rejected,
        "converged": converged,
        "time_s": time.perf_counter() - t0,
        "sample_loss_history": history,
        "n_parameters_reduced": int(lay.free_idx.numel()),
        "n_depth_parameters": int(sum(vs.lam.numel() for vs in views)),
    }
    return state, info, beta_max


def _refine_full_resolution(prob: _Problem, state: _State, views: list[_ViewSamples], lay: _Layout,
                            beta: float, full_coverage: bool,
                            opts: AlignOptions) -> tuple[_State, list[torch.Tensor], float, dict]:
    """Close the gap between the sample optimum and the full-resolution optimum: quasi-Newton
    steps with the exact full-resolution gradient (depths solved exactly, so the gradient needs
    no depth term) and the reduced Hessian of the samples (which stand for the full image).
    Each sweep solves every pixel's depth and accumulates the gradient in the same pass."""
    t0 = time.perf_counter()
    want_grad = opts.refine_passes > 0 and not full_coverage  # samples = every pixel: no gap

    def sweep(st: _State, ts: list[torch.Tensor] | None, need_grad: bool = True):
        g = torch.zeros(lay.n_par, dtype=torch.float64, device=prob.device) if want_grad and need_grad else None
        iters = opts.fusion_iters if ts is None else 2  # warm start from the previous sweep
        out = [_fuse_depth(prob, st, k, opts, None if ts is None else ts[k], iters, g, lay)
               for k in range(prob.n_views)]
        return [o[0] for o in out], [o[1] for o in out], sum(o[2] for o in out), g

    depths, ts, loss, g = sweep(state, None)
    history = [loss]
    passes = 0
    if want_grad:
        depth_scale = float(torch.cat([torch.exp(vs.lam) for vs in views]).median())
        lins = [_linearise_view(state, vs, lay.nc, opts, 1e-9 * depth_scale, 0, lay.edge_offset, beta)
                for vs in views]
        H_D, _ = _assemble(lins, lay)
        mu = 1e-6
        for passes in range(1, opts.refine_passes + 1):
            accepted = False
            for _ in range(3):
                delta, _ = _reduced_step(lins, H_D, None, lay, mu, g_override=g)
                trial = _apply_delta(state, delta, lay.nc, lay.edge_offset, opts)
                t_depths, t_ts, t_loss, t_g = sweep(trial, ts, need_grad=passes < opts.refine_passes)
                if math.isfinite(t_loss) and t_loss < loss:
                    rel = (loss - t_loss) / loss
                    state, depths, ts, loss, g = trial, t_depths, t_ts, t_loss, t_g
                    accepted = True
                    break
                mu = max(mu * 10, 1e-3)
            history.append(loss)
            if not accepted or rel < opts.tol:
                break
    return state, depths, loss, {"passes": passes, "loss_history": history, "time_s": time.perf_counter() - t0}


def _step_size(delta: torch.Tensor, nc: int, edge_offset: int, depth_scale: float, state: _State) -> float:
    """Largest parameter change of an LM step in relative units: radians, log-scale and
    log-focal changes, translations / median depth, principal-point shifts / focal."""
    V = state.R.shape[0]
    dc = delta[:edge_offset].reshape(V, nc).abs()
    de = delta[edge_offset:].reshape(-1, 7).abs()
    parts = [dc[:, :3].max(), dc[:, 3:6].max() / depth_scale, de[:, :4].max(), de[:, 4:].max() / depth_scale]
    if nc > 6:
        extra = dc[:, 6:]
        if nc in (7, 9):
            parts.append(extra[:, 0].max())
        if nc >= 8:
            parts.append((extra[:, -2:] / state.intr[:, :1]).max())
    return float(torch.stack(parts).max())


def _apply_delta(state: _State, delta: torch.Tensor, nc: int, edge_offset: int, opts: AlignOptions) -> _State:
    V = state.R.shape[0]
    dc = delta[:edge_offset].reshape(V, nc)
    de = delta[edge_offset:].reshape(-1, 7)
    new = state.clone()
    new.R = _so3_exp(dc[:, :3]) @ state.R
    new.C = state.C + dc[:, 3:6]
    col = 6
    if opts.optimize_focal:
        new.intr[:, :2] = state.intr[:, :2] * torch.exp(dc[:, col : col + 1])
        col += 1
    if opts.optimize_pp:
        new.intr[:, 2:4] = state.intr[:, 2:4] + dc[:, col : col + 2]
    new.Q = _so3_exp(de[:, :3]) @ state.Q
    new.s = state.s + de[:, 3]
    new.tau = state.tau + de[:, 4:7]
    return new


# ----------------------------------------------------------------------------------------------
# DUSt3R's Adam schedule on every pixel (the baseline)
# ----------------------------------------------------------------------------------------------
def _adam_optimise(prob: _Problem, state: _State, depths: list[torch.Tensor], base_scale: float,
                   opts: AlignOptions) -> tuple[_State, list[torch.Tensor], dict[str, Any]]:
    dev, f32 = prob.device, torch.float32
    V = prob.n_views
    log_depth = [torch.nn.Parameter(torch.log(d.clamp_min(1e-6)).to(f32)) for d in depths]
    im_q = torch.nn.Parameter(torch.tensor(_rot_to_quat(state.R.cpu().numpy()), dtype=f32, device=dev))
    im_t = torch.nn.Parameter(_signed_log1p(state.C.to(f32)))
    pw_q = torch.nn.Parameter(torch.tensor(_rot_to_quat(state.Q.cpu().numpy()), dtype=f32, device=dev))
    pw_t = torch.nn.Parameter(_signed_log1p(state.tau.to(f32)))
    pw_s = torch.nn.Parameter(state.s.to(f32).clone())
    params = [*log_depth, im_q, im_t, pw_q, pw_t, pw_s]
    focal_p = pp_p = None
    if opts.optimize_focal:
        focal_p = torch.nn.Parameter(torch.zeros(V, dtype=f32, device=dev))  # 20 * log(multiplier)
        params.append(focal_p)
    if opts.optimize_pp:
        pp_p = torch.nn.Parameter(torch.zeros(V, 2, dtype=f32, device=dev))  # pp = pp0 + 10 * param
        params.append(pp_p)
    intr0 = state.intr.to(f32)
    u_v = []
    for cam in prob.intrinsics:
        vv, uu = torch.meshgrid(torch.arange(cam.height, device=dev, dtype=f32),
                                torch.arange(cam.width, device=dev, dtype=f32), indexing="ij")
        u_v.append((uu.reshape(-1), vv.reshape(-1)))
    # pair sides stacked per image size, as DUSt3R stacks its edges: (S, HW, 3) points, (S, HW) weights
    groups: dict[tuple[int, int], list[_Side]] = {}
    for s in prob.sides:
        cam = prob.intrinsics[s.view]
        groups.setdefault((cam.height, cam.width), []).append(s)
    stacks = []
    for (h, w_), members in groups.items():
        views_g = sorted({s.view for s in members})
        local = {v: n for n, v in enumerate(views_g)}
        stacks.append((
            views_g,
            torch.tensor([local[s.view] for s in members], device=dev),
            torch.tensor([s.edge for s in members], device=dev),
            torch.stack([s.points for s in members]),  # (S, 3, HW)
            torch.stack([s.weight * s.norm for s in members]).to(f32),
        ))
    optim = torch.optim.Adam(params, lr=opts.adam_lr, betas=(0.9, 0.9))

    def current(with_grad: bool = True):
        intr = intr0.clone()
        if focal_p is not None:
            intr = torch.cat([intr[:, :2] * torch.exp(focal_p / 20.0)[:, None], intr[:, 2:]], 1)
        if pp_p is not None:
            intr = torch.cat([intr[:, :2], intr[:, 2:] + 10.0 * pp_p], 1)
        R = _quat_to_rot(im_q)
        C = _signed_expm1(im_t)
        sig = torch.exp(pw_s - pw_s.mean() + math.log(base_scale))
        Q = _quat_to_rot(pw_q)
        tau = _signed_expm1(pw_t)
        return intr, R, C, sig, Q, tau

    t0 = time.perf_counter()
    history = []
    n_it = opts.adam_iters
    for it in range(n_it):
        frac = it / max(n_it, 1)
        if opts.adam_schedule == "cosine":
            lr = opts.adam_lr_min + 0.5 * (opts.adam_lr - opts.adam_lr_min) * (1 + math.cos(math.pi * frac))
        else:
            lr = opts.adam_lr + (opts.adam_lr_min - opts.adam_lr) * frac
        for gr in optim.param_groups:
            gr["lr"] = lr
        optim.zero_grad()
        intr, R, C, sig, Q, tau = current()
        loss = 0.0
        for views_g, vidx, eidx, X, w in stacks:
            world = []
            for k in views_g:
                u, v = u_v[k]
                fx, fy, cx, cy = intr[k].unbind(-1)
                ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)
                world.append(R[k] @ (torch.exp(log_depth[k]).reshape(-1, 1) * ray).T + C[k][:, None])
            world = torch.stack(world)  # (V_g, 3, HW)
            Y = torch.baddbmm(tau[eidx][:, :, None], sig[eidx, None, None] * Q[eidx], X)  # (S, 3, HW)
            diff = world[vidx] - Y
            n = (diff * diff).sum(1).sqrt()
            loss = loss + (w * (n if opts.dist == "l1" else n * n)).sum()
        loss.backward()
        optim.step()
        history.append(float(loss.detach()))
        if opts.verbose and it % 50 == 0:
            logger.info("Adam iteration %d: loss %.6g (lr %.2g)", it, float(loss), lr)
    with torch.no_grad():
        intr, R, C, sig, Q, tau = current()
        new = _State(R.to(torch.float64), C.to(torch.float64), intr.to(torch.float64), Q.to(torch.float64),
                     torch.log(sig).to(torch.float64), tau.to(torch.float64))
        out_depths = [torch.exp(ld).reshape(-1).detach() for ld in log_depth]
    info = {"method": "adam (DUSt3R schedule)", "iterations": n_it, "time_s": time.perf_counter() - t0,
            "loss_history": history[:: max(1, n_it // 30)] + history[-1:]}
    return new, out_depths, info


# ----------------------------------------------------------------------------------------------
# entry point
# ----------------------------------------------------------------------------------------------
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
    _check_inputs(pairs, intrinsics, view_names)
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
    kept, skipped, diag, usable = _build_problem(pairs, intrinsics, opts)
    remap = {v: n for n, v in enumerate(kept)}
    device = torch.device(opts.device)
    cams = [intrinsics[v] for v in kept]
    metric = all(p.metric for p, _ in usable)
    base_scale = opts.base_scale if opts.base_scale is not None else (1.0 if metric else 0.5)

    # sides and DUSt3R's area normalisers A_i = sum_e area(i_e), A_j = sum_e area(j_e)
    area = [c.width * c.height for c in cams]
    A_i = float(sum(area[remap[p.i]] for p, _ in usable))
    A_j = float(sum(area[remap[p.j]] for p, _ in usable))
    sides: list[_Side] = []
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
            sides.append(_Side(e, view, role, torch.as_tensor(np.ascontiguousarray(P), device=device),
                               torch.as_tensor(np.ascontiguousarray(wf, dtype=np.float32), device=device),
                               1.0 / (A_i if role == "i" else A_j)))
            c = np.asarray(conf, dtype=np.float32)
            c = np.where(np.asarray(valid, dtype=bool) & np.isfinite(c), c, np.float32(0.0))
            np.maximum(im_conf[view], c, out=im_conf[view])
    prob = _Problem(len(cams), cams, edges, used_pairs, sides, view_sides, im_conf, device, metric)
    logger.info("global alignment: %d views, %d pairs (%s), optimizer %s", len(cams), len(edges),
                "metric" if metric else "arbitrary scale", opts.optimizer)

    t0 = time.perf_counter()
    samples, shares, strides = _sample_indices(prob, opts)
    state, anchor, init_info = _initialise(prob, opts, base_scale, samples)
    t_init = time.perf_counter() - t0

    if opts.optimizer == "lm":
        views = _make_samples(prob, samples, shares)
        lay = _layout(prob.n_views, len(prob.edges), anchor, opts, device)
        init_loss_samples, _ = _fuse_samples(state, views, opts)
        state, opt_info, beta = _lm_optimise(prob, state, views, lay, opts)
        opt_info["init_sample_loss"] = init_loss_samples
        opt_info["grid_stride"] = strides
        opt_info["samples_per_view"] = [int(vs.index.numel()) for vs in views]
        state, depths, _, refine = _refine_full_resolution(prob, state, views, lay, beta,
                                                           all(s == 1.0 for s in shares), opts)
        opt_info["full_resolution_refinement"] = refine
        opt_info["time_s"] += refine["time_s"]
    else:
        init_depths = [_fuse_depth(prob, state, k, opts)[0] for k in range(prob.n_views)]
        for k, d in enumerate(init_depths):
            good = d > 0
            init_depths[k] = torch.where(good, d, d[good].median() if good.any() else torch.ones_like(d))
        state, depths, opt_info = _adam_optimise(prob, state, init_depths, base_scale, opts)

    sigma = torch.exp(state.s)
    loss, per_edge = _full_loss(prob, state.R, state.C, state.intr, depths, sigma, state.Q, state.tau, opts.dist)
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
