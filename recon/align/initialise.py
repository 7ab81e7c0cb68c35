"""Initialisation of the global alignment: poses placed over a maximum spanning tree of the pair
scores (robust Umeyama, relative poses, PnP with fixed intrinsics), the edge similarities, the
gauge (anchor camera frame, pinned edge-scale mean) and the pointmap focal estimate."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch

from calib.camera import Intrinsics
from recon.align.options import AlignOptions
from recon.align.problem import Problem, State
from recon.procrustes import ransac_umeyama

logger = logging.getLogger(__name__)


def robust_sim3(src: np.ndarray, dst: np.ndarray, w: np.ndarray, rng: np.random.Generator,
                with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """RANSAC (LMedS threshold) Umeyama on a subsample, refit on all inliers."""
    if src.shape[0] > 8192:
        sel = rng.choice(src.shape[0], 8192, replace=False)
        src, dst, w = src[sel], dst[sel], w[sel]
    fit = ransac_umeyama(src, dst, w, iters=64, seed=int(rng.integers(1 << 31)), with_scale=with_scale,
                         max_eval=1024)
    return fit.scale, fit.R, fit.t


def pnp_c2w(points_world: np.ndarray, pixels: np.ndarray, cam: Intrinsics, rng: np.random.Generator) -> np.ndarray | None:
    """Camera-to-world pose from 3-D/2-D correspondences (calib.geometry.pnp_cam_to_world on at
    most 5000 of them, threshold 1 % of the long side, at least 2 px)."""
    from calib.geometry import pnp_cam_to_world

    if points_world.shape[0] < 6:
        return None
    if points_world.shape[0] > 5000:
        sel = rng.choice(points_world.shape[0], 5000, replace=False)
        points_world, pixels = points_world[sel], pixels[sel]
    thr = max(2.0, 0.01 * max(cam.width, cam.height))
    T, _ = pnp_cam_to_world(points_world, pixels, cam.K, thr, iterations=200, confidence=0.999, min_inliers=6)
    return T


def weiszfeld_focal_multiplier(points_cam: np.ndarray, pixels: np.ndarray, cam: Intrinsics) -> float | None:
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


def initialise(prob: Problem, opts: AlignOptions, base_scale: float,
               samples: list[torch.Tensor]) -> tuple[State, int, dict[str, Any]]:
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
            a = weiszfeld_focal_multiplier(pts, pixels_of(k), cams[k])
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
        T0 = pnp_c2w(pts_i[w_i > 0], pixels_of(i0)[w_i > 0], cams[i0], rng)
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
                s, Rq, t = robust_sim3(pts_p[ok], Wpts[p][ok], w_p[ok], rng)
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
                T = pnp_c2w(Wn[okn], pixels_of(n)[okn], cams[n], rng)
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
            s, Rq, t = robust_sim3(np.concatenate(src), np.concatenate(dst), np.concatenate(wts), rng)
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
    state = State(
        R=torch.tensor(Rw, dtype=dt, device=dev),
        C=torch.tensor(Cw * f, dtype=dt, device=dev),
        intr=intr.to(dev),
        Q=torch.tensor(Q, dtype=dt, device=dev),
        s=torch.tensor(logs + math.log(f), dtype=dt, device=dev),
        tau=torch.tensor(tau * f, dtype=dt, device=dev),
    )
    return state, anchor, {"placement": {str(k): v for k, v in how.items()},
                           "tree": sorted((int(a), int(b)) for a, b in tree)}
