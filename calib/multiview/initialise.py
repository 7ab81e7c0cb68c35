"""Starting intrinsics of the multi-view self-calibration: the Bougnoux consensus per image (refined
by the essential-matrix cost over the view graph) and the joint epipolar + Manhattan start of
`calib.selfcal`."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from calib.geometry import camera_matrices
from calib.multiview.options import MultiViewOptions
from calib.twoview import PairGeometry, essential_costs

if TYPE_CHECKING:
    from calib.multiview.prepare import Prepared


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    v, w = values[order], weights[order]
    cw = np.cumsum(w)
    return float(v[np.searchsorted(cw, 0.5 * cw[-1])])


def pair_focal_estimates(n: int, pairs: list[PairGeometry], max_h: float) -> list[list[tuple[float, float]]]:
    """Per image, the (Bougnoux focal, weight) of every pair it is part of whose homography share
    is at most max_h; weight = inliers x (1 - homography share)."""
    est: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    for pg in pairs:
        if pg.h_ratio > max_h:
            continue
        w = pg.n_inliers * max(1e-3, 1.0 - pg.h_ratio)
        for idx, fval in ((pg.i, pg.focal_i), (pg.j, pg.focal_j)):
            if fval is not None:
                est[idx].append((fval, w))
    return est


def consensus_focals(
    n: int, pairs: list[PairGeometry], f_default: np.ndarray, known: np.ndarray, c0: np.ndarray, max_h: float
) -> tuple[np.ndarray, np.ndarray, list[list[float]]]:
    """Per-image focal from the pairs' Bougnoux estimates (weighted median of log f), refined by the
    essential-matrix cost over the view graph. Returns (focals, has_estimate, estimates per image)."""
    from scipy.optimize import least_squares

    est = pair_focal_estimates(n, pairs, max_h)
    f = f_default.copy()
    has = np.zeros(n, dtype=bool)
    for k in range(n):
        if known[k]:
            has[k] = True
            continue
        if est[k]:
            vals = np.log([e[0] for e in est[k]])
            wts = np.array([e[1] for e in est[k]])
            f[k] = math.exp(weighted_median(vals, wts))
            has[k] = True
    usable = [pg for pg in pairs if pg.h_ratio <= max_h]
    free = np.flatnonzero(~known & has)
    if len(free) and usable:
        pi = np.array([pg.i for pg in usable])
        pj = np.array([pg.j for pg in usable])
        Fs = np.stack([pg.F for pg in usable])
        w = np.sqrt(np.array([pg.n_inliers for pg in usable]) / 100.0)

        def fun(x: np.ndarray) -> np.ndarray:
            ff = f.copy()
            ff[free] = np.exp(x)
            K = camera_matrices(ff, c0)
            return w * essential_costs(Fs, K[pi], K[pj])

        res = least_squares(fun, np.log(f[free]), loss="cauchy", f_scale=0.05, max_nfev=200)
        refined = np.exp(res.x)
        # keep the refinement only where it stays near the closed-form consensus (factor 1.5)
        ok = np.abs(np.log(refined / f[free])) < math.log(1.5)
        f[free[ok]] = refined[ok]
    pair_est = [[e[0] for e in est[k]] for k in range(n)]
    return f, has, pair_est


def initial_hypotheses(prep: Prepared, opt: MultiViewOptions) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, f, c, focal reliable) starting points: Bougnoux consensus with centred principal
    points, and the joint epipolar + Manhattan self-calibration where vanishing points exist."""
    f0, has_f, _ = consensus_focals(prep.n, prep.pairs, prep.f_known, prep.known_mask, prep.c0, opt.max_h_ratio)
    out = [("bougnoux", f0, prep.c0.copy(), has_f)]
    if opt.estimate_principal_point is False or not opt.use_lines:
        return out
    from calib.selfcal import ViewLines, initial_intrinsics

    lines = {k: ViewLines(vr.free_vanishing_points) for k, vr in prep.vanishing.items()
             if vr.intrinsics is not None and len(vr.free_vanishing_points) >= 2}
    if len(lines) < 1:
        return out
    f_start = f0.copy()
    for k, vr in prep.vanishing.items():
        if vr.intrinsics is not None and not prep.known_mask[k] and not has_f[k]:
            f_start[k] = vr.intrinsics.fx
    # the strongest pairs of every image (at most 4 each) keep the cost linear in the image count
    chosen: set[int] = set()
    for k in range(prep.n):
        mine = sorted((q for q, pg in enumerate(prep.pairs) if k in (pg.i, pg.j)), key=lambda q: -prep.pairs[q].n_inliers)
        chosen.update(mine[:4])
    sc_pairs = [prep.pairs[q] for q in sorted(chosen)]
    sc = initial_intrinsics(
        prep.work, [(pg.i, pg.j, pg.F, pg.n_inliers) for pg in sc_pairs], lines, f_start,
        fixed=prep.known_mask, c_fixed=prep.c0, n_random_starts=opt.selfcal_starts, seed=opt.seed,
    )
    if sc is None:
        return out
    long_side = np.array([max(w, h) for w, h in prep.work], dtype=np.float64)
    agree = (np.max(np.abs(np.log(sc.f / f0)[has_f])) if has_f.any() else np.inf) < 0.05 and np.max(
        np.linalg.norm(sc.c - prep.c0, axis=1) / long_side) < 0.05
    manhattan = ("manhattan", sc.f, sc.c, np.ones(prep.n, dtype=bool))
    # both starts describe the same cameras: one reconstruction suffices
    return [manhattan] if agree else out + [manhattan]
