"""Weighted Umeyama similarity (Sim(3)) between corresponding 3-D point sets, and a RANSAC wrapper.

`umeyama(src, dst)` returns (scale, R, t) minimising sum_k w_k ||scale * R @ src_k + t - dst_k||^2
(Umeyama 1991; weights normalised to sum 1). R is a proper rotation (det +1): a reflection of the
SVD solution is corrected as in the special Procrustes problem. Frames are whatever the caller's
points are in: the result maps src's frame into dst's frame, dst ~ scale * R @ src + t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Relative size below which a singular value counts as zero (collinear / coincident points).
_DEGENERATE_RTOL = 1e-9


def _as_points(name: str, points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {arr.shape}")
    arr = arr.reshape(-1, 3)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _as_weights(weights: np.ndarray | None, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != n:
        raise ValueError(f"weights has {w.shape[0]} entries for {n} points")
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError("weights must be finite and non-negative")
    return w


def umeyama(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity with dst ~ scale * R @ src + t.

    src, dst: (..., 3) corresponding points (flattened to (N, 3)); weights: (...) >= 0 or None.
    Returns (scale, R (3, 3) rotation, t (3,)); scale is 1.0 when `with_scale` is False.
    Raises ValueError for mismatched shapes, non-finite input, fewer than 3 weighted points,
    or a degenerate configuration (coincident or collinear points: rotation not determined).
    """
    src = _as_points("src", src)
    dst = _as_points("dst", dst)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    w = _as_weights(weights, src.shape[0])
    if int((w > 0).sum()) < 3:
        raise ValueError(f"umeyama needs at least 3 points with positive weight, got {int((w > 0).sum())}")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    sc = src - mu_s
    dc = dst - mu_d
    var_s = float(w @ (sc * sc).sum(axis=1))
    spread = max(float(np.abs(sc).max()), float(np.abs(dc).max()), 1e-300)
    if var_s <= (_DEGENERATE_RTOL * spread) ** 2:
        raise ValueError("umeyama: source points coincide (zero spread)")
    cov = (dc * w[:, None]).T @ sc  # (3, 3) = sum w d s^T
    U, D, Vt = np.linalg.svd(cov)
    if D[0] <= 0 or D[1] <= _DEGENERATE_RTOL * D[0]:
        raise ValueError("umeyama: degenerate configuration (collinear or coincident points)")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    scale = float((D * S).sum() / var_s) if with_scale else 1.0
    if with_scale and scale <= 0:
        raise ValueError("umeyama: non-positive scale (degenerate configuration)")
    t = mu_d - scale * R @ mu_s
    return scale, R, t


def _umeyama_batch(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unweighted Umeyama for a batch of minimal samples: src, dst (B, m, 3) -> s (B,), R (B,3,3), t (B,3).

    Degenerate samples give non-finite or meaningless values; callers score and discard them.
    """
    mu_s = src.mean(axis=1, keepdims=True)
    mu_d = dst.mean(axis=1, keepdims=True)
    sc, dc = src - mu_s, dst - mu_d
    cov = np.einsum("bni,bnj->bij", dc, sc) / src.shape[1]
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones_like(D)
    S[:, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    S[S[:, 2] == 0, 2] = 1.0
    R = np.einsum("bij,bj,bjk->bik", U, S, Vt)
    var_s = (sc * sc).sum(axis=(1, 2)) / src.shape[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (D * S).sum(axis=1) / var_s if with_scale else np.ones(src.shape[0])
    t = mu_d[:, 0] - s[:, None] * np.einsum("bij,bj->bi", R, mu_s[:, 0])
    return s, R, t


@dataclass
class SimilarityFit:
    """A robust similarity dst ~ scale * R @ src + t with its inlier set.

    inliers: (N,) bool over the input points; rmse: root-mean-square residual over the inliers
    (units of dst); threshold: the inlier distance used (given, or derived from the LMedS scale).
    """

    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    rmse: float
    threshold: float
    iterations: int

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def matrix(self) -> np.ndarray:
        """4x4 similarity matrix [[scale * R, t], [0, 1]]."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (..., 3) points of the src frame into the dst frame."""
        pts = np.asarray(points, dtype=np.float64)
        return pts @ (self.scale * self.R).T + self.t

    def to_json(self) -> dict[str, Any]:
        n = int(self.inliers.size)
        return {
            "scale": float(self.scale),
            "R": np.asarray(self.R).tolist(),
            "t": np.asarray(self.t).tolist(),
            "n_points": n,
            "n_inliers": self.n_inliers,
            "inlier_ratio": self.n_inliers / n if n else 0.0,
            "rmse": float(self.rmse),
            "threshold": float(self.threshold),
            "iterations": int(self.iterations),
        }


def _residuals(src: np.ndarray, dst: np.ndarray, s: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(B, N) distances ||s R src + t - dst|| for B hypotheses."""
    pred = np.matmul(src[None], (R * s[:, None, None]).transpose(0, 2, 1)) + t[:, None, :]
    diff = pred - dst[None]
    return np.sqrt(np.einsum("bni,bni->bn", diff, diff))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted median along the last axis of (B, N) values with (N,) weights."""
    order = np.argsort(values, axis=1)
    v = np.take_along_axis(values, order, axis=1)
    cw = np.cumsum(weights[order], axis=1)
    k = np.argmax(cw >= 0.5 * cw[:, -1:], axis=1)
    return v[np.arange(v.shape[0]), k]


def ransac_umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    threshold: float | None = None,
    iters: int = 256,
    seed: int = 0,
    with_scale: bool = True,
    refine_iters: int = 3,
    max_eval: int = 2048,
) -> SimilarityFit:
    """RANSAC similarity: minimal 3-point Umeyama hypotheses, scored, then refined on the inliers.

    threshold: inlier distance in dst units. Given -> hypotheses are scored by the weighted MSAC
    cost sum w min(r^2, threshold^2). None -> least median of squares: the hypothesis with the
    smallest weighted median residual wins and threshold = 2.5 * 1.4826 * (1 + 5 / (N - 3)) *
    that median (Rousseeuw's robust scale), so up to ~50 % outliers are tolerated.
    Hypotheses are scored on at most `max_eval` points (a random subset); the winner is refined
    by weighted `umeyama` on its inliers among all points, `refine_iters` times.
    Raises ValueError like `umeyama` when no non-degenerate fit exists.
    """
    src = _as_points("src", src)
    dst = _as_points("dst", dst)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    w = _as_weights(weights, src.shape[0])
    n = src.shape[0]
    usable = np.flatnonzero(w > 0)
    if usable.size < 3:
        raise ValueError(f"ransac_umeyama needs at least 3 points with positive weight, got {usable.size}")
    if threshold is not None and not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    rng = np.random.default_rng(seed)
    iters = max(1, int(iters))
    # Weighted sampling favours confident points; duplicates within a sample are degenerate and lose.
    p = w[usable] / w[usable].sum()
    idx = usable[rng.choice(usable.size, size=(iters, 3), p=p)]
    s, R, t = _umeyama_batch(src[idx], dst[idx], with_scale)
    ok = np.isfinite(s) & (s > 0) & np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    if not ok.any():
        raise ValueError("ransac_umeyama: every minimal sample was degenerate (collinear points?)")
    s, R, t = s[ok], R[ok], t[ok]
    eval_idx = usable if usable.size <= max_eval else rng.choice(usable, size=max_eval, replace=False)
    res = _residuals(src[eval_idx], dst[eval_idx], s, R, t)
    we = w[eval_idx]
    if threshold is None:
        med = _weighted_median(res, we)
        best = int(np.argmin(med))
        m = max(eval_idx.size - 3, 1)
        thr = 2.5 * 1.4826 * (1.0 + 5.0 / m) * float(med[best])
        scale_ref = float(np.median(np.linalg.norm(dst[usable] - dst[usable].mean(0), axis=1)))
        thr = max(thr, 1e-9 * max(scale_ref, 1e-300))
    else:
        thr = float(threshold)
        cost = (np.minimum(res, thr) ** 2 * we).sum(axis=1)
        best = int(np.argmin(cost))
    fit = (float(s[best]), R[best], t[best])
    inliers = np.zeros(n, dtype=bool)
    for _ in range(max(1, refine_iters)):
        r = np.linalg.norm(fit[0] * src @ fit[1].T + fit[2] - dst, axis=1)
        new_inliers = (r <= thr) & (w > 0)
        if new_inliers.sum() < 3:
            break
        try:
            fit = umeyama(src[new_inliers], dst[new_inliers], w[new_inliers], with_scale=with_scale)
        except ValueError:
            break
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    r = np.linalg.norm(fit[0] * src @ fit[1].T + fit[2] - dst, axis=1)
    inliers = (r <= thr) & (w > 0)
    rmse = float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else float("nan")
    return SimilarityFit(float(fit[0]), np.asarray(fit[1]), np.asarray(fit[2]), inliers, rmse, thr, iters)
