"""Single-image calibration from vanishing points of a man-made (Manhattan) scene.

Line segments (OpenCV's LSD) -> vanishing points by sequential RANSAC -> the orthogonal pair or
triplet that best explains the segments -> focal length (and, with three well-spread directions,
the principal point) refined jointly with the camera's rotation relative to the Manhattan frame.

Geometry (OpenCV pixels, camera axes x right, y down, z forward): the vanishing point of the scene
direction d is v ~ K R d. Two orthogonal directions give (v1 - c)·(v2 - c) = -f² for a known
principal point c; three give c as the orthocentre of the vanishing-point triangle and f from any
pair. With square pixels the image of the absolute conic is ω = [[1, 0, -cx], [0, 1, -cy],
[-cx, -cy, f² + cx² + cy²]] (up to scale), and orthogonality is v_i^T ω v_j = 0.

The refinement minimises, over (R, f[, c]), the distance of each segment's end point to the line
joining the segment's midpoint and its assigned vanishing point (pixels), with a robust loss.
The confidence is low (< 0.2) when fewer than two orthogonal directions are found.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

#: Largest image side the estimator works at (pixels); larger inputs are downscaled.
DEFAULT_MAX_SIDE = 1600


@dataclass
class VanishingOptions:
    """Tuning of the vanishing-point estimator (lengths relative to the image diagonal)."""

    min_segment_length: float = 0.02  # fraction of the diagonal
    max_segments: int = 2500  # longest ones kept
    inlier_angle_deg: float = 1.5  # segment-to-vanishing-point consistency in RANSAC
    ransac_iterations: int = 1500
    max_vanishing_points: int = 5
    min_support_segments: int = 8  # a vanishing point needs this many segments
    min_hfov_deg: float = 8.0  # plausible field of view for a result
    max_hfov_deg: float = 140.0
    max_pp_offset: float = 1.0  # principal point within this many half-sizes of the centre
    pp_sigma_max: float = 0.03  # estimate the principal point only if its sigma < this x half-size
    min_direction_angle_deg: float = 20.0  # candidate directions closer than this are one direction
    max_refined_hypotheses: int = 5
    ambiguity_margin: float = 0.3  # full confidence only if alternatives explain < 70 % of the segments
    min_third_share: float = 0.05  # the weakest of three directions needs this share of the support
    seed: int = 0


@dataclass
class VanishingResult:
    """Outcome of `calibrate_vanishing`.

    intrinsics: for the input image size (None when fewer than two orthogonal directions).
    confidence: in [0, 1]; < 0.2 when fewer than two orthogonal directions were found.
    vanishing_points: (k, 3) homogeneous pixel coordinates of the orthogonal directions used.
    n_orthogonal: number of mutually orthogonal directions used (0, 2 or 3).
    principal_point_estimated: False when the principal point was kept at the image centre.
    focal_sigma_rel: 1-sigma relative focal uncertainty from the refinement's Jacobian.
    """

    intrinsics: Intrinsics | None
    confidence: float
    vanishing_points: np.ndarray
    n_orthogonal: int
    principal_point_estimated: bool = False
    focal_sigma_rel: float = float("inf")
    pp_sigma_px: float = float("inf")
    n_segments: int = 0
    n_inlier_segments: int = 0
    rotation: np.ndarray | None = None  # camera-from-Manhattan rotation, columns = directions
    notes: list[str] = field(default_factory=list)
    # working-resolution details for multi-view use (not serialised): segments (N, 4), their
    # Manhattan axis (-1: none), and each axis' vanishing point fitted freely to its segments
    segments: np.ndarray | None = None
    segment_axis: np.ndarray | None = None
    free_vanishing_points: dict[int, np.ndarray] = field(default_factory=dict)
    work_size: tuple[int, int] | None = None
    candidates: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # RANSAC (vp, inliers)

    def to_json(self) -> dict[str, Any]:
        return {
            "intrinsics": None if self.intrinsics is None else self.intrinsics.to_dict(),
            "confidence": self.confidence,
            "vanishing_points": np.asarray(self.vanishing_points).tolist(),
            "n_orthogonal": self.n_orthogonal,
            "principal_point_estimated": self.principal_point_estimated,
            "focal_sigma_rel": self.focal_sigma_rel if math.isfinite(self.focal_sigma_rel) else None,
            "pp_sigma_px": self.pp_sigma_px if math.isfinite(self.pp_sigma_px) else None,
            "n_segments": self.n_segments,
            "n_inlier_segments": self.n_inlier_segments,
            "notes": list(self.notes),
        }


# --- segments ---------------------------------------------------------------------------------
def detect_segments(gray: np.ndarray, min_length: float = 0.02, max_segments: int = 2500) -> np.ndarray:
    """Line segments of a (H, W) grayscale image (float in [0, 1] or uint8) as (N, 4) x1, y1, x2, y2
    in pixels, longest first; segments shorter than `min_length` x the diagonal are dropped."""
    import cv2

    gray = np.asarray(gray)
    if gray.dtype != np.uint8:
        gray = np.clip(np.round(gray * 255.0), 0, 255).astype(np.uint8)
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    lines = lsd.detect(gray)[0]
    if lines is None:
        return np.zeros((0, 4))
    seg = lines.reshape(-1, 4).astype(np.float64)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    keep = length >= min_length * math.hypot(*gray.shape[:2])
    seg, length = seg[keep], length[keep]
    order = np.argsort(-length)[:max_segments]
    return seg[order]


def _segment_geometry(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Homogeneous lines (unit normal), midpoints (homogeneous), unit directions, lengths."""
    p1 = np.column_stack([seg[:, 0:2], np.ones(len(seg))])
    p2 = np.column_stack([seg[:, 2:4], np.ones(len(seg))])
    lines = np.cross(p1, p2)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    mid = 0.5 * (p1 + p2)
    d = seg[:, 2:4] - seg[:, 0:2]
    length = np.linalg.norm(d, axis=1)
    return lines, mid, d / length[:, None], length


def _sin_angle(vps: np.ndarray, mid: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """|sin| of the angle between each segment and the ray from its midpoint to each vanishing
    point; vps (M, 3) homogeneous -> (M, N). Works for points at infinity."""
    # direction from midpoint to v (homogeneous): v_xy - v_w * m_xy
    to_v = vps[:, None, :2] - vps[:, None, 2:3] * mid[None, :, :2]
    norm = np.linalg.norm(to_v, axis=2)
    cross = to_v[..., 0] * direction[None, :, 1] - to_v[..., 1] * direction[None, :, 0]
    return np.abs(cross) / np.maximum(norm, 1e-12)


def _fit_vp(lines: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares vanishing point of lines (unit normals): smallest eigenvector of sum w l l^T."""
    M = (lines * weights[:, None]).T @ lines
    _, vecs = np.linalg.eigh(M)
    v = vecs[:, 0]
    return v / np.linalg.norm(v)


def find_vanishing_points(
    segments: np.ndarray, width: int, height: int, options: VanishingOptions | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sequential RANSAC: up to `max_vanishing_points` (homogeneous unit vector in pixel-normalised
    coordinates converted back to pixels, inlier mask) pairs, strongest (length support) first."""
    opt = options or VanishingOptions()
    rng = np.random.default_rng(opt.seed)
    if len(segments) < 2:
        return []
    lines, mid, direction, length = _segment_geometry(segments)
    thr = math.sin(math.radians(opt.inlier_angle_deg))
    remaining = np.ones(len(segments), dtype=bool)
    found: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(opt.max_vanishing_points):
        idx = np.flatnonzero(remaining)
        if len(idx) < opt.min_support_segments:
            break
        p = length[idx] / length[idx].sum()
        a = rng.choice(idx, size=opt.ransac_iterations, p=p)
        b = rng.choice(idx, size=opt.ransac_iterations, p=p)
        ok = a != b
        hyp = np.cross(lines[a[ok]], lines[b[ok]])
        hyp_norm = np.linalg.norm(hyp, axis=1)
        hyp = hyp[hyp_norm > 1e-12] / hyp_norm[hyp_norm > 1e-12, None]
        if len(hyp) == 0:
            break
        best_v, best_score = None, 0.0
        # evaluate in chunks to bound memory
        for start in range(0, len(hyp), 256):
            chunk = hyp[start : start + 256]
            sin = _sin_angle(chunk, mid[idx], direction[idx])
            score = ((sin < thr) * length[idx][None, :]).sum(axis=1)
            k = int(np.argmax(score))
            if score[k] > best_score:
                best_score, best_v = float(score[k]), chunk[k]
        if best_v is None:
            break
        inl = np.zeros(len(segments), dtype=bool)
        inl[idx] = _sin_angle(best_v[None], mid[idx], direction[idx])[0] < thr
        for _ in range(3):  # refit and re-select
            if inl.sum() < 2:
                break
            v = _fit_vp(lines[inl], length[inl])
            new = np.zeros_like(inl)
            new[idx] = _sin_angle(v[None], mid[idx], direction[idx])[0] < thr
            best_v, inl = v, new
        if inl.sum() < opt.min_support_segments:
            break
        found.append((best_v, inl))
        remaining &= ~inl
    return found


# --- calibration from orthogonal vanishing points ------------------------------------------------
def focal_from_pair(v1: np.ndarray, v2: np.ndarray, cx: float, cy: float) -> float | None:
    """Focal (pixels) making two homogeneous vanishing points orthogonal for principal point (cx, cy);
    None when they cannot be orthogonal (f² <= 0)."""
    a = (v1[0] - cx * v1[2]) * (v2[0] - cx * v2[2]) + (v1[1] - cy * v1[2]) * (v2[1] - cy * v2[2])
    w = v1[2] * v2[2]
    if abs(w) < 1e-15:
        return None
    f2 = -a / w
    return math.sqrt(f2) if f2 > 0 else None


def calibration_from_triplet(v1: np.ndarray, v2: np.ndarray, v3: np.ndarray) -> tuple[float, float, float] | None:
    """(f, cx, cy) from three mutually orthogonal homogeneous vanishing points via the image of the
    absolute conic (square pixels, zero skew); None when degenerate or not a real camera."""
    rows = []
    for a, b in ((v1, v2), (v1, v3), (v2, v3)):
        # v_a^T ω v_b with ω = [[w1,0,w2],[0,w1,w3],[w2,w3,w4]]
        rows.append([a[0] * b[0] + a[1] * b[1], a[0] * b[2] + a[2] * b[0], a[1] * b[2] + a[2] * b[1], a[2] * b[2]])
    A = np.asarray(rows)
    _, s, vt = np.linalg.svd(A)
    w = vt[-1]
    if abs(w[0]) < 1e-15 or s[-2] < 1e-12 * s[0]:
        return None
    w = w / w[0]
    cx, cy = -w[1], -w[2]
    f2 = w[3] - cx * cx - cy * cy
    if not np.isfinite(f2) or f2 <= 0:
        return None
    return math.sqrt(f2), float(cx), float(cy)


def _rotation_from_vps(vps: list[np.ndarray], f: float, cx: float, cy: float) -> np.ndarray:
    """Camera-from-Manhattan rotation whose columns point towards the given vanishing points
    (two or three); the third column completes a right-handed frame."""
    Kinv = np.array([[1 / f, 0, -cx / f], [0, 1 / f, -cy / f], [0, 0, 1]])
    dirs = [Kinv @ v for v in vps]
    dirs = [d / np.linalg.norm(d) for d in dirs]
    if len(dirs) == 2:
        dirs.append(np.cross(dirs[0], dirs[1]))
    M = np.column_stack(dirs[:3])
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R


def _endpoint_residuals(
    vps: np.ndarray, seg: np.ndarray, assign: np.ndarray
) -> np.ndarray:
    """Distance (px) of each segment's first end point to the line through its midpoint and its
    vanishing point; vps (3, 3) rows homogeneous (or a stack (m, 3, 3) -> (m, N)), assign (N,)
    direction index."""
    p1 = np.column_stack([seg[:, 0:2], np.ones(len(seg))])
    mid = np.column_stack([0.5 * (seg[:, 0:2] + seg[:, 2:4]), np.ones(len(seg))])
    v = vps[..., assign, :]
    line = np.cross(mid, v)
    norm = np.linalg.norm(line[..., :2], axis=-1)
    return np.einsum("...ij,ij->...i", line, p1) / np.maximum(norm, 1e-12)


def _exp_or_inf(x: float) -> float:
    """math.exp, but inf instead of an OverflowError: a trust-region step that far out then gives
    non-finite residuals, which least_squares rejects (it shrinks the region) instead of aborting."""
    return math.exp(x) if x < 709.0 else math.inf


def _rodrigues(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


@dataclass
class _Fit:
    f: float
    cx: float
    cy: float
    R: np.ndarray
    directions: list[int]  # which Manhattan axes carry segments
    assign: np.ndarray  # (N,) axis index or -1
    cost: float
    sigma_f: float
    sigma_c: float
    n_inliers: int
    support: np.ndarray  # summed inlier length per axis


def _assign(R: np.ndarray, f: float, cx: float, cy: float, mid, direction, thr, axes) -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    vps = (K @ R).T  # row k = vanishing point of axis k
    sin = _sin_angle(vps[axes], mid, direction)
    best = np.argmin(sin, axis=0)
    ok = sin[best, np.arange(sin.shape[1])] < thr
    assign = np.where(ok, np.asarray(axes)[best], -1)
    return assign, vps


@np.errstate(over="ignore", invalid="ignore")  # far-out trial steps: non-finite residuals, rejected
def _refine(
    seg: np.ndarray,
    geometry,
    f: float,
    cx: float,
    cy: float,
    R: np.ndarray,
    axes: list[int],
    estimate_pp: bool,
    opt: VanishingOptions,
    width: int,
    height: int,
) -> _Fit | None:
    """Robust refinement of (R, f[, c]) over the segments assigned to the Manhattan axes; None when
    too few segments support it or the focal diverges."""
    from scipy.optimize import least_squares

    from calib.numdiff import batched_jacobian

    lines, mid, direction, length = geometry
    thr = math.sin(math.radians(2.0 * opt.inlier_angle_deg))
    scale = max(width, height)
    for _ in range(3):
        assign, _ = _assign(R, f, cx, cy, mid, direction, thr, axes)
        used = assign >= 0
        if used.sum() < 2 * opt.min_support_segments:
            return None
        s_used, a_used = seg[used], assign[used]

        def vanishing_points(x: np.ndarray) -> np.ndarray:
            Rx = _rodrigues(x[:3]) @ R
            fx = scale * _exp_or_inf(x[3])
            ccx, ccy = (x[4] * scale + cx, x[5] * scale + cy) if estimate_pp else (cx, cy)
            K = np.array([[fx, 0, ccx], [0, fx, ccy], [0, 0, 1.0]])
            return (K @ Rx).T

        def fun(x: np.ndarray) -> np.ndarray:
            return _endpoint_residuals(vanishing_points(x), s_used, a_used)

        def fun_batch(X: np.ndarray) -> np.ndarray:
            return _endpoint_residuals(np.stack([vanishing_points(x) for x in X]), s_used, a_used)

        x0 = np.zeros(6 if estimate_pp else 4)
        x0[3] = math.log(f / scale)
        res = least_squares(fun, x0, jac=batched_jacobian(fun_batch), loss="soft_l1", f_scale=1.0, x_scale="jac",
                            max_nfev=60)
        x = res.x
        R = _rodrigues(x[:3]) @ R
        f = scale * _exp_or_inf(x[3])
        if estimate_pp:
            cx, cy = x[4] * scale + cx, x[5] * scale + cy
        if not (np.isfinite(f) and f > 0):
            return None
    assign, _ = _assign(R, f, cx, cy, mid, direction, thr, axes)
    # Gauss-Newton covariance at the solution (residual sigma from the robust inliers)
    J = res.jac
    r = res.fun
    inl = np.abs(r) < 3.0
    dof = max(1, int(inl.sum()) - len(x))
    sigma2 = float(np.sum(np.minimum(r[inl] ** 2, 9.0)) / dof) if inl.any() else 1.0
    try:
        cov = np.linalg.inv(J[inl].T @ J[inl]) * sigma2
        sigma_f = math.sqrt(max(cov[3, 3], 0.0))  # sigma of log f = relative sigma of f
        sigma_c = math.sqrt(max(cov[4, 4], cov[5, 5], 0.0)) * scale if estimate_pp else 0.0
    except np.linalg.LinAlgError:
        sigma_f, sigma_c = float("inf"), float("inf")
    support = np.array([length[assign == k].sum() for k in range(3)])
    return _Fit(f, cx, cy, R, axes, assign, float(res.cost), sigma_f, sigma_c, int((assign >= 0).sum()), support)


def calibrate_vanishing(
    image: Any,
    max_side: int = DEFAULT_MAX_SIDE,
    options: VanishingOptions | None = None,
    estimate_principal_point: bool | None = None,
) -> VanishingResult:
    """Intrinsics of one image from orthogonal vanishing points.

    image: path, LoadedImage or (H, W[, 3]) array. Work happens at a long side <= `max_side`;
    the result is scaled back to the input size exactly. `estimate_principal_point`: None decides
    from the fit (three directions with a well-conditioned principal point), False keeps the centre.
    """
    from calib.image_io import working_gray

    opt = options or VanishingOptions()
    gray, W, H = working_gray(image, max_side)
    h, w = gray.shape
    result = _calibrate_gray(gray, opt, estimate_principal_point)
    if result.intrinsics is not None and (w, h) != (W, H):
        result.intrinsics = result.intrinsics.resized_to(W, H)
        sx = W / w
        vps = np.asarray(result.vanishing_points, dtype=np.float64).copy()
        if len(vps):
            vps[:, :2] = (vps[:, :2] + 0.5 * vps[:, 2:3]) * sx - 0.5 * vps[:, 2:3]
        result.vanishing_points = vps
        result.pp_sigma_px *= sx
    return result


#: Results of recent `_calibrate_gray` calls by content (image bytes, options): the multi-view
#: calibration and calib.auto's cross-check both run it on the same working image; it is
#: deterministic (seeded RANSAC), so a repeat returns a copy of the first result.
_RESULT_CACHE: OrderedDict[tuple, VanishingResult] = OrderedDict()
_RESULT_CACHE_SIZE = 32


def _cache_key(gray: np.ndarray, opt: VanishingOptions, estimate_pp: bool | None) -> tuple:
    digest = hashlib.blake2b(np.ascontiguousarray(gray).tobytes(), digest_size=16).digest()
    return (digest, gray.shape, gray.dtype.str, repr(opt), estimate_pp)


def _calibrate_gray(gray: np.ndarray, opt: VanishingOptions, estimate_pp: bool | None) -> VanishingResult:
    """`_calibrate_gray_uncached`, memoised on the image content and the options."""
    key = _cache_key(gray, opt, estimate_pp)
    if key in _RESULT_CACHE:
        _RESULT_CACHE.move_to_end(key)
        return copy.deepcopy(_RESULT_CACHE[key])
    result = _calibrate_gray_uncached(np.ascontiguousarray(gray), opt, estimate_pp)
    remember_result(gray, opt, estimate_pp, result)
    return result


def remember_result(gray: np.ndarray, opt: VanishingOptions, estimate_pp: bool | None, result: VanishingResult) -> None:
    """Memoise a `_calibrate_gray` result computed elsewhere (in a forked process)."""
    _RESULT_CACHE[_cache_key(gray, opt, estimate_pp)] = copy.deepcopy(result)
    while len(_RESULT_CACHE) > _RESULT_CACHE_SIZE:
        _RESULT_CACHE.popitem(last=False)


def _calibrate_gray_uncached(gray: np.ndarray, opt: VanishingOptions, estimate_pp: bool | None) -> VanishingResult:
    h, w = gray.shape
    seg = detect_segments(gray, opt.min_segment_length, opt.max_segments)
    notes: list[str] = []
    if len(seg) < 2 * opt.min_support_segments:
        return VanishingResult(None, 0.0, np.zeros((0, 3)), 0, n_segments=len(seg),
                               notes=[f"only {len(seg)} line segments found; no vanishing points"],
                               segments=seg, work_size=(w, h))
    candidates = find_vanishing_points(seg, w, h, opt)
    geometry = _segment_geometry(seg)
    cx0, cy0 = (w - 1) / 2, (h - 1) / 2
    scale = max(w, h)
    fmin = 0.5 * w / math.tan(math.radians(opt.max_hfov_deg) / 2)
    fmax = 0.5 * w / math.tan(math.radians(opt.min_hfov_deg) / 2)

    def plausible(f: float, cx: float, cy: float) -> bool:
        return (
            fmin <= f <= fmax
            and abs(cx - cx0) <= opt.max_pp_offset * w / 2 + 1
            and abs(cy - cy0) <= opt.max_pp_offset * h / 2 + 1
        )

    # hypotheses: (f, cx, cy, [vp...], estimate_pp)
    hyps: list[tuple[float, float, float, list[np.ndarray], bool]] = []
    vps = [v for v, _ in candidates]
    # rays under a nominal camera (f = long side, centred): directions closer than
    # `min_direction_angle_deg` are the same scene direction seen twice, never an orthogonal pair
    K_nom_inv = np.linalg.inv(np.array([[scale, 0, cx0], [0, scale, cy0], [0, 0, 1.0]]))
    rays = [K_nom_inv @ v / np.linalg.norm(K_nom_inv @ v) for v in vps]
    cos_max = math.cos(math.radians(opt.min_direction_angle_deg))

    def distinct(*ids: int) -> bool:
        return all(abs(float(rays[a] @ rays[b])) < cos_max for a, b in itertools.combinations(ids, 2))

    for i, j in itertools.combinations(range(len(vps)), 2):
        if not distinct(i, j):
            continue
        f = focal_from_pair(vps[i], vps[j], cx0, cy0)
        if f is not None and plausible(f, cx0, cy0):
            hyps.append((f, cx0, cy0, [vps[i], vps[j]], False))
    if estimate_pp is not False:
        for i, j, k in itertools.combinations(range(len(vps)), 3):
            if not distinct(i, j, k):
                continue
            sol = calibration_from_triplet(vps[i], vps[j], vps[k])
            if sol is not None and plausible(*sol):
                hyps.append((sol[0], sol[1], sol[2], [vps[i], vps[j], vps[k]], True))
    if not hyps:
        msg = (f"{len(candidates)} vanishing point(s) found but no orthogonal pair gives a plausible focal"
               if len(candidates) >= 2 else f"fewer than two vanishing directions found ({len(candidates)})")
        return VanishingResult(None, 0.05 if candidates else 0.0, np.asarray(vps).reshape(-1, 3), 0,
                               n_segments=len(seg), notes=[msg], segments=seg, work_size=(w, h),
                               candidates=candidates)

    # refine only the hypotheses that explain the most segments before refinement
    thr0 = math.sin(math.radians(2.0 * opt.inlier_angle_deg))

    def initial_support(h) -> float:
        R0 = _rotation_from_vps(h[3], h[0], h[1], h[2])
        a, _ = _assign(R0, h[0], h[1], h[2], geometry[1], geometry[2], thr0, [0, 1, 2])
        return float(geometry[3][a >= 0].sum())

    hyps = sorted(hyps, key=initial_support, reverse=True)[: opt.max_refined_hypotheses]
    fits: list[_Fit] = []
    for f, cx, cy, hv, _tri in hyps:
        R = _rotation_from_vps(hv, f, cx, cy)
        axes = [0, 1, 2]
        for pp in (False, True) if estimate_pp is not False else (False,):
            fit = _refine(seg, geometry, f, cx if pp else cx0, cy if pp else cy0, R, axes, pp, opt, w, h)
            if fit is not None and plausible(fit.f, fit.cx, fit.cy):
                fit.directions = [k for k in range(3) if fit.support[k] > 0]
                fits.append(fit)
    if not fits:
        return VanishingResult(None, 0.05, np.asarray(vps).reshape(-1, 3), 0, n_segments=len(seg),
                               notes=["refinement of the orthogonal vanishing points failed"], segments=seg,
                               work_size=(w, h), candidates=candidates)

    def n_dirs(fit: _Fit) -> int:
        return int(sum(np.sum(fit.assign == k) >= opt.min_support_segments for k in range(3)))

    # best explanation: most inlier length over >= 2 directions; pp only when well conditioned
    def score(fit: _Fit) -> float:
        return float(np.sort(fit.support)[-3:].sum()) if n_dirs(fit) >= 2 else 0.0

    fixed = [ft for ft in fits if ft.sigma_c == 0.0]
    def well_spread(fit: _Fit) -> bool:
        return n_dirs(fit) == 3 and float(np.min(fit.support)) >= opt.min_third_share * float(fit.support.sum())

    free = [
        ft for ft in fits if ft.sigma_c > 0.0 and well_spread(ft) and ft.sigma_c < opt.pp_sigma_max * scale / 2
    ]
    best_fixed = max(fixed, key=score, default=None)
    best_free = max(free, key=score, default=None)
    best = best_fixed
    if estimate_pp is not False and best_free is not None and (
        best_fixed is None or score(best_free) >= 0.98 * score(best_fixed)
    ):
        best = best_free
    if best is None or n_dirs(best) < 2:
        return VanishingResult(None, 0.05, np.asarray(vps).reshape(-1, 3), 0, n_segments=len(seg),
                               notes=["fewer than two orthogonal directions carry enough segments"],
                               segments=seg, work_size=(w, h), candidates=candidates)
    K = np.array([[best.f, 0, best.cx], [0, best.f, best.cy], [0, 0, 1.0]])
    dirs = [k for k in range(3) if np.sum(best.assign == k) >= opt.min_support_segments]
    vp_out = (K @ best.R[:, dirs]).T
    vp_out = vp_out / np.where(np.abs(vp_out[:, 2:3]) > 1e-12, vp_out[:, 2:3], 1.0)
    pp_est = best.sigma_c > 0.0
    nd = len(dirs)
    # confidence: two directions 0.35-0.5, three 0.5-0.7, scaled down by the focal uncertainty
    base = 0.7 if nd == 3 else 0.5
    conf = base / (1.0 + (best.sigma_f / 0.02) ** 2) ** 0.5
    # ambiguity: another Manhattan explanation with a clearly different focal (> 20 %) that
    # explains almost as many segments makes the answer a coin toss (e.g. a non-orthogonal
    # floor pattern taken for the third direction); the confidence drops with the margin
    alternatives = [score(ft) for ft in fits if abs(math.log(ft.f / best.f)) > math.log(1.2)]
    best_score = max(score(best), 1e-9)
    ambiguity = max(alternatives, default=0.0) / best_score
    if ambiguity > 0.0:
        factor = float(np.clip((1.0 - ambiguity) / opt.ambiguity_margin, 0.1, 1.0))
        if factor < 1.0:
            notes.append(f"an alternative with a different focal explains {100 * ambiguity:.0f}% as many segments")
        conf *= factor
    if not pp_est:
        notes.append("principal point kept at the image centre")
    intr = Intrinsics(best.f, best.f, best.cx, best.cy, w, h)
    lines = geometry[0]
    lengths = geometry[3]
    free_vps = {k: _fit_vp(lines[best.assign == k], lengths[best.assign == k]) for k in dirs}
    return VanishingResult(
        intr, float(conf), vp_out, nd, pp_est, best.sigma_f, best.sigma_c if pp_est else float("inf"),
        len(seg), best.n_inliers, best.R, notes, seg, best.assign, free_vps, (w, h), candidates,
    )
