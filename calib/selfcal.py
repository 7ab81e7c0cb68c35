"""Initial intrinsics of an image set from fundamental matrices and per-image vanishing points.

A starting point for the multi-view bundle adjustment that does not assume the principal point
at the image centre (cropped photos). Unknowns: per image the focal f_i and principal point c_i
(pixels, OpenCV, square pixels). Residuals:

- Manhattan orthogonality in each image: the back-projected vanishing directions
  d_a = K_i^-1 v_a of the image's orthogonal axes must be orthogonal;
- Mendonça-Cipolla: E_ij = K_j^T F_ij K_i must have two equal singular values;
- Manhattan consistency between views: the relative rotation R_ij in E_ij must map image i's
  Manhattan frame Q_i onto image j's up to a relabelling of the axes, so Q_j^T R_ij Q_i must be a
  signed permutation matrix (no labelling across images is needed).

Solved by robust least squares from several starts (centred and randomly offset principal
points); the lowest cost wins. Each term alone is ambiguous (self-calibration of a few views is
near-critical, a single image's vanishing points pin the principal point poorly when two of
them are far away); together they are not.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from calib.geometry import camera_matrices
from calib.numdiff import batched_jacobian
from calib.parallel import run_forked

logger = logging.getLogger(__name__)


@dataclass
class ViewLines:
    """Orthogonal vanishing points of one image (homogeneous pixels, working resolution): {axis: v}."""

    vps: dict[int, np.ndarray]


@dataclass
class SelfCalResult:
    f: np.ndarray  # (N,) pixels
    c: np.ndarray  # (N, 2) pixels
    cost: float
    n_starts: int


def _rotations_from_E(E: np.ndarray) -> list[np.ndarray]:
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    return [U @ W @ Vt, U @ W.T @ Vt]


def _signed_permutation_residual(D: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 9): D - P for the signed permutation P nearest to D (greedy on |entries|)."""
    D = np.asarray(D, dtype=np.float64)
    flat = D.reshape(-1, 3, 3)
    P = np.zeros_like(flat)
    A = np.abs(flat).copy()
    idx = np.arange(len(flat))
    for _ in range(3):
        k = np.argmax(A.reshape(len(flat), 9), axis=1)
        r, c = k // 3, k % 3
        sign = np.sign(flat[idx, r, c])
        P[idx, r, c] = np.where(sign == 0, 1.0, sign)
        A[idx, r, :] = -1
        A[idx, :, c] = -1
    return (flat - P).reshape(D.shape[:-2] + (9,))


def initial_intrinsics(
    sizes: list[tuple[int, int]],
    pairs: list[tuple[int, int, np.ndarray, int]],
    lines: dict[int, ViewLines],
    f_start: np.ndarray,
    fixed: np.ndarray | None = None,
    c_fixed: np.ndarray | None = None,
    n_random_starts: int = 24,
    seed: int = 0,
    sigma_orth: float = 0.01,
    sigma_mc: float = 0.01,
    sigma_rot: float = 0.01,
) -> SelfCalResult | None:
    """Best (f, c) for every image; pairs are (i, j, F_ij with x_j^T F x_i = 0, n_inliers).

    sizes: working (width, height) per image; f_start: focal starts (pixels); fixed: mask of
    images whose intrinsics (f_start, c_fixed) are known. None when nothing constrains it.
    """
    from scipy.optimize import least_squares

    n = len(sizes)
    fixed = np.zeros(n, dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
    centre = np.array([[(w - 1) / 2, (h - 1) / 2] for w, h in sizes], dtype=np.float64)
    c_known = centre.copy() if c_fixed is None else np.asarray(c_fixed, dtype=np.float64)
    scale = np.array([max(w, h) for w, h in sizes], dtype=np.float64)
    free = np.flatnonzero(~fixed)
    if len(free) == 0 or not pairs:
        return None
    usable_lines = {i: vl for i, vl in lines.items() if len(vl.vps) >= 2}

    def unpack(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(m, 3 * n_free) parameter rows -> focals (m, n) and principal points (m, n, 2)."""
        m = len(X)
        f = np.tile(np.asarray(f_start, dtype=np.float64), (m, 1))
        c = np.tile(c_known, (m, 1, 1))
        xs = X.reshape(m, -1, 3)
        f[:, free] = scale[free] * np.exp(xs[..., 0])
        c[:, free] = centre[free] + xs[..., 1:3] * scale[free, None]
        return f, c

    pi = np.array([p[0] for p in pairs])
    pj = np.array([p[1] for p in pairs])
    Fs = np.stack([p[2] for p in pairs])
    wts = np.sqrt(np.minimum([p[3] for p in pairs], 400) / 100.0)
    with_frames = np.array([(i in usable_lines) and (j in usable_lines) for i, j in zip(pi, pj)])
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])

    line_ids = np.array(sorted(usable_lines), dtype=int)
    V = np.zeros((len(line_ids), 3, 3))  # rows: vanishing points of axes 0..2
    present = np.zeros((len(line_ids), 3), dtype=bool)
    for q, i in enumerate(line_ids):
        for a, v in usable_lines[int(i)].vps.items():
            V[q, a] = v
            present[q, a] = True
    first = np.argmax(present, axis=1)
    second = np.array([np.flatnonzero(row)[1] for row in present], dtype=int) if len(line_ids) else np.zeros(0, int)
    pair_mask = np.stack([present[:, 0] & present[:, 1], present[:, 0] & present[:, 2], present[:, 1] & present[:, 2]], axis=1)

    def frames_and_orth(Kinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kinv (m, n, 3, 3) -> Manhattan frames (m, n, 3, 3), orthogonality residuals (m, k)."""
        m = len(Kinv)
        if len(line_ids) == 0:
            return np.tile(np.eye(3), (m, n, 1, 1)), np.zeros((m, 0))
        d = np.einsum("mqij,qaj->mqai", Kinv[:, line_ids], V)
        d /= np.maximum(np.linalg.norm(d, axis=3, keepdims=True), 1e-300)
        dots = np.stack([(d[:, :, 0] * d[:, :, 1]).sum(2), (d[:, :, 0] * d[:, :, 2]).sum(2),
                         (d[:, :, 1] * d[:, :, 2]).sum(2)], axis=2)
        q = np.arange(len(line_ids))
        u = d[:, q, first]
        v = d[:, q, second]
        v = v - (u * v).sum(2, keepdims=True) * u
        v /= np.linalg.norm(v, axis=2, keepdims=True)
        frames = np.tile(np.eye(3), (m, n, 1, 1))
        frames[:, line_ids] = np.stack([u, v, np.cross(u, v)], axis=3)
        return frames, dots[:, pair_mask]

    def residuals_batch(X: np.ndarray) -> np.ndarray:
        """Residuals of m parameter rows at once: (m, 3 * n_free) -> (m, n_residuals)."""
        m = len(X)
        f, c = unpack(X)
        Ks = camera_matrices(f, c)
        Kinv = np.zeros((m, n, 3, 3))
        Kinv[..., 0, 0] = Kinv[..., 1, 1] = 1.0 / f
        Kinv[..., 0, 2], Kinv[..., 1, 2], Kinv[..., 2, 2] = -c[..., 0] / f, -c[..., 1] / f, 1.0
        frames, orth = frames_and_orth(Kinv)
        out = [orth / sigma_orth]
        E = np.einsum("mpji,pjk,mpkl->mpil", Ks[:, pj], Fs, Ks[:, pi])
        E /= np.linalg.norm(E, axis=(2, 3))[..., None, None]
        U, S, Vt = np.linalg.svd(E)
        out.append(wts * (S[..., 0] - S[..., 1]) / (S[..., 0] + S[..., 1]) / sigma_mc)
        if with_frames.any():
            U = U * np.sign(np.linalg.det(U))[..., None, None]
            Vt = Vt * np.sign(np.linalg.det(Vt))[..., None, None]
            sel = np.flatnonzero(with_frames)
            Qi = frames[:, pi[sel]]
            QjT = frames[:, pj[sel]].transpose(0, 1, 3, 2)
            ra = _signed_permutation_residual(QjT @ (U[:, sel] @ W @ Vt[:, sel]) @ Qi)
            rb = _signed_permutation_residual(QjT @ (U[:, sel] @ W.T @ Vt[:, sel]) @ Qi)
            use_a = (ra * ra).sum(-1) < (rb * rb).sum(-1)
            r = np.where(use_a[..., None], ra, rb)
            out.append((wts[sel, None] * r / sigma_rot).reshape(m, -1))
        return np.concatenate(out, axis=1)

    def residuals(x: np.ndarray) -> np.ndarray:
        return residuals_batch(x[None])[0]

    # Jacobian sparsity (each residual involves one or two images)
    col = -np.ones(n, dtype=int)
    col[free] = np.arange(len(free))
    rows: list[list[int]] = []
    for q, i in enumerate(line_ids):
        rows += [[int(i)]] * int(pair_mask[q].sum())
    rows += [[int(i), int(j)] for i, j in zip(pi, pj)]
    for k in np.flatnonzero(with_frames):
        rows += [[int(pi[k]), int(pj[k])]] * 9
    sparsity = np.zeros((len(rows), 3 * len(free)), dtype=bool)
    for r, imgs in enumerate(rows):
        for i in imgs:
            if col[i] >= 0:
                sparsity[r, 3 * col[i] : 3 * col[i] + 3] = 1

    rng = np.random.default_rng(seed)
    x_base = np.zeros((len(free), 3))
    x_base[:, 0] = np.log(np.asarray(f_start, dtype=np.float64)[free] / scale[free])
    starts = [x_base.ravel()]
    for _ in range(n_random_starts):
        x = x_base.copy()
        x[:, 0] += rng.normal(0.0, 0.3, len(free))
        x[:, 1:3] = rng.uniform(-0.3, 0.3, (len(free), 2))
        starts.append(x.ravel())
    lower = np.tile([math.log(0.1), -1.0, -1.0], len(free))
    upper = np.tile([math.log(10.0), 1.0, 1.0], len(free))
    # few images: dense exact trust region; more: the sparse Jacobian with lsmr
    jac = batched_jacobian(residuals_batch, lower, upper, sparsity if len(free) > 4 else None)

    def solve_from(x0: np.ndarray) -> tuple[float, np.ndarray] | None:
        x0 = np.clip(x0, lower + 1e-6, upper - 1e-6)
        try:
            res = least_squares(residuals, x0, jac=jac, bounds=(lower, upper), loss="cauchy", f_scale=3.0,
                                max_nfev=60, ftol=1e-6, xtol=1e-6)
        except (np.linalg.LinAlgError, ValueError):
            return None
        return float(res.cost), res.x

    # the starts are independent: spread over the cores; the first of equal costs wins, as in order
    best = None
    for sol in run_forked([partial(solve_from, x0) for x0 in starts]):
        if sol is not None and (best is None or sol[0] < best[0]):
            best = sol
    if best is None:
        return None
    best_cost, best_x = best
    f, c = (a[0] for a in unpack(best_x[None]))
    logger.debug("self-calibration start: cost %.2f over %d starts", best_cost, len(starts))
    return SelfCalResult(f, c, best_cost, len(starts))
