"""Pairwise pointmaps (`PairPrediction`, defined in recon/scene.py) and their generators.

A PairPrediction for the ordered pair (i, j) holds view i's points and view j's points, both in
camera i's frame (OpenCV axes), with per-pixel confidence and validity, at the *alignment
resolution* (`align_side`, default 512 px long side) of each view.

Generators (`compute_pointmaps(method=...)`):
- ``stereo`` (default, no weights): SIFT + ratio/mutual matching at the *working resolution*
  (`ViewInput`, e.g. 1024 px long side); relative pose from the essential matrix with both views'
  fixed intrinsics (may differ); rectification with a common rectified camera (canvas capped at
  `StereoOptions.max_canvas_side`, 1024 px); dense disparity by OpenCV SGBM on the rectified pair
  in both directions; left-right consistency and local texture as confidence; triangulation of
  every alignment-resolution pixel along its own ray, so X_i lies exactly on view i's pixel rays
  (the fixed intrinsics are honoured). Scale: unit baseline (`metric=False`), `cam_j_to_cam_i`
  filled. Pairs whose geometry is good but whose rectification is degenerate (epipole in the
  image: forward motion) or whose dense stereo finds nothing get a sparse pointmap from their
  triangulated inlier matches (`info["generator"] == "stereo-sparse"`).
- ``depth``: per-view metric depth lifted with the view's intrinsics; the relative pose from the
  matched keypoints' 3D points by robust (RANSAC) rigid Procrustes; `metric=True`.
- ``dust3r``: the DUSt3R network (`recon.pointmaps_dust3r.dust3r_pointmaps`, registered in
  recon.generators; it needs a checkpoint, so `compute_pointmaps(method="dust3r")` refers there).

Confidence: 0 at invalid pixels, in [1, 10] at valid ones, like DUSt3R's (>= 1, so the aligner's
log weighting gives 0..2.3). Stereo: conf = 1 + 9 * c_lr * c_tex, with c_lr = exp(-(Δd)^2 / 0.5)
from the left-right disparity disagreement Δd (canvas pixels) and c_tex = min(1, σ/0.03) from the
local grey-level standard deviation σ (5x5 window, image in [0, 1]). Depth: conf = 1 + 9 * c_fit
with c_fit the pair's Procrustes inlier ratio.
Pairs that cannot give a prediction are dropped with a reason (`PointmapSet.dropped`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics
from calib.image_io import to_gray_uint8
from recon.features import Features, TwoViewGeometry, estimate_two_view, extract_features, match_features
from recon.scene import PairPrediction

logger = logging.getLogger(__name__)

METHODS = ("stereo", "depth", "dust3r")


@dataclass
class ViewInput:
    """One view at the working resolution.

    image: (H, W, 3) float32 RGB in [0, 1]; intrinsics at (W, H); depth: optional (H, W) metric
    z-depth (0 = invalid) for the depth generator; mask: optional (H, W) bool of usable pixels.
    """

    name: str
    image: np.ndarray
    intrinsics: Intrinsics
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        return self.intrinsics.width, self.intrinsics.height


def resize_to_side(
    image: np.ndarray, intrinsics: Intrinsics, max_side: int | None
) -> tuple[np.ndarray, Intrinsics]:
    """Downscale (never upscale) so that the long side is <= max_side; exact K update."""
    import cv2

    h, w = image.shape[:2]
    if intrinsics.width != w or intrinsics.height != h:
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height}, image is {w}x{h}")
    if not max_side or max(w, h) <= max_side:
        return image, intrinsics
    s = max_side / max(w, h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    return cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA), intrinsics.resized_to(nw, nh)


def prepare_view(
    name: str, rgb: np.ndarray, intrinsics: Intrinsics, max_side: int | None = 1024,
    depth: np.ndarray | None = None, mask: np.ndarray | None = None,
) -> ViewInput:
    """A ViewInput at the working resolution (long side <= max_side) from a full image."""
    import cv2

    image, cam = resize_to_side(np.asarray(rgb, np.float32), intrinsics, max_side)
    size = (cam.width, cam.height)
    if depth is not None:
        depth = np.asarray(depth, np.float32)
        if depth.shape != (size[1], size[0]):
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != (size[1], size[0]):
            mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return ViewInput(name, image, cam, depth, mask)


def align_intrinsics(intrinsics: Intrinsics, align_side: int | None) -> Intrinsics:
    """Intrinsics at the alignment resolution (long side <= align_side)."""
    w, h = intrinsics.width, intrinsics.height
    if not align_side or max(w, h) <= align_side:
        return intrinsics
    s = align_side / max(w, h)
    return intrinsics.resized_to(max(1, round(w * s)), max(1, round(h * s)))


@dataclass
class StereoOptions:
    """Settings of the stereo generator (pixels are working-resolution pixels)."""

    max_features: int = 8000
    ratio: float = 0.8
    ransac_max_error_px: float = 1.5
    min_inliers: int = 30
    min_tri_angle_deg: float = 1.0
    max_disparities: int = 256  # SGBM search range cap; the rectified canvas is downscaled to fit
    max_canvas_side: int = 1024  # rectified canvas cap (px); 2x the 512 px pointmaps costs little accuracy
    block_size: int = 5
    lr_max_diff: float = 1.5  # canvas pixels
    min_texture: float = 0.004  # grey-level std below which a pixel is invalid


@dataclass
class PointmapSet:
    """Output of `compute_pointmaps`: the predictions, what was dropped and why, and the sparse
    front end (features at the working resolution, inlier matches per unordered pair) that the
    refinement step reuses."""

    pairs: list[PairPrediction]
    dropped: dict[str, str] = field(default_factory=dict)
    features: list[Features] = field(default_factory=list)
    geometries: dict[tuple[int, int], TwoViewGeometry] = field(default_factory=dict)
    method: str = "stereo"
    timings: dict[str, float] = field(default_factory=dict)
    sparse_only: list[tuple[int, int]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)  # generator details, e.g. the dust3r checkpoint
    # the ratio-test matches of every matched pair before any geometric verification (keypoint
    # index pairs); recon.self_calibration verifies them without intrinsics
    raw_matches: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "info": self.info,
            "sparse_only": [f"{i}_{j}" for i, j in self.sparse_only],
            "pairs": [
                {"i": p.i, "j": p.j, "valid_i": float(p.valid_i.mean()), "valid_j": float(p.valid_j.mean()),
                 **{k: v for k, v in p.info.items() if isinstance(v, (int, float, str, bool))}}
                for p in self.pairs
            ],
            "dropped": self.dropped,
            "geometries": {f"{i}_{j}": g.to_json() for (i, j), g in self.geometries.items()},
            "timings": self.timings,
        }


# --------------------------------------------------------------------------------------------
# rectification
# --------------------------------------------------------------------------------------------
@dataclass
class Rectification:
    """Common rectified camera of a pair: P_rect = Rr1 P_cam1 (view 1), P_rect = Rr2 P_cam2 (view 2),
    camera 2 at (1, 0, 0) of rectified frame 1. Canvas pixels: u = f x/z + cx_k, v = f y/z + cy.
    Canvas disparity dc = u1 - u2 relates to the true disparity by d = dc + d_shift, Z = f / d."""

    Rr1: np.ndarray
    Rr2: np.ndarray
    f: float
    cx1: float
    cx2: float
    cy: float
    width: int
    height: int
    d_shift: float
    num_disp: int

    def K(self, k: int) -> np.ndarray:
        cx = self.cx1 if k == 1 else self.cx2
        return np.array([[self.f, 0, cx], [0, self.f, self.cy], [0, 0, 1.0]])

    def homography(self, k: int, intr: Intrinsics) -> np.ndarray:
        """3x3 map from view-k pixels (at `intr`'s resolution) to canvas pixels."""
        R = self.Rr1 if k == 1 else self.Rr2
        return self.K(k) @ R @ intr.K_inv


def _rect_rotation(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c2 = -R.T @ t
    e1 = c2 / np.linalg.norm(c2)
    z_avg = np.array([0.0, 0.0, 1.0]) + R.T @ np.array([0.0, 0.0, 1.0])
    e3 = z_avg - (z_avg @ e1) * e1
    n = np.linalg.norm(e3)
    if n < 1e-6:
        raise ValueError("baseline along the optical axes")
    e3 /= n
    e2 = np.cross(e3, e1)
    Rr1 = np.stack([e1, e2, e3])
    return Rr1, Rr1 @ R.T


def _border_rays(intr: Intrinsics, n: int = 9) -> np.ndarray:
    w, h = intr.width, intr.height
    xs = np.linspace(-0.5, w - 0.5, n)
    ys = np.linspace(-0.5, h - 0.5, n)
    pts = np.concatenate([
        np.stack([xs, np.full(n, -0.5)], 1), np.stack([xs, np.full(n, h - 0.5)], 1),
        np.stack([np.full(n, -0.5), ys], 1), np.stack([np.full(n, w - 0.5), ys], 1),
    ])
    return intr.unproject(pts, 1.0)


def plan_rectification(
    intr1: Intrinsics, intr2: Intrinsics, geo: TwoViewGeometry, p1: np.ndarray, p2: np.ndarray,
    opts: StereoOptions,
) -> Rectification:
    """Choose the rectified camera and canvas; `p1`, `p2` are inlier keypoints (working pixels).
    Raises ValueError with a reason when the pair cannot be rectified usefully."""
    Rr1, Rr2 = _rect_rotation(geo.R, geo.t)
    norm = []
    for Rr, intr in ((Rr1, intr1), (Rr2, intr2)):
        P = _border_rays(intr) @ Rr.T
        cosz = P[:, 2] / np.linalg.norm(P, axis=1)
        if cosz.min() < 0.26:  # a border ray more than ~75 deg off the rectified axis
            raise ValueError("epipole in or near the image (forward motion); rectification degenerate")
        norm.append(P[:, :2] / P[:, 2:3])
    f = float(np.mean([intr1.fx, intr1.fy, intr2.fx, intr2.fy]))

    def rect_norm(Rr, intr, p):
        P = intr.unproject(p, 1.0) @ Rr.T
        return P[:, :2] / P[:, 2:3]

    q1 = rect_norm(Rr1, intr1, p1)
    q2 = rect_norm(Rr2, intr2, p2)
    dy = np.abs(q1[:, 1] - q2[:, 1]) * f
    if np.median(dy) > 2.0:
        raise ValueError(f"rectification check failed (median vertical disparity {np.median(dy):.1f} px)")
    d = (q1[:, 0] - q2[:, 0])
    if np.percentile(d, 5) <= 0:
        raise ValueError("matched points behind the cameras after rectification")

    def layout(f: float):
        dpx = d * f
        lo, hi = np.percentile(dpx, [1, 99])
        margin = 0.15 * (hi - lo) + 8
        dmin, dmax = max(lo - margin, 0.25 * lo), hi + margin
        (x0a, y0a), (x1a, y1a) = norm[0].min(0) * f, norm[0].max(0) * f
        (x0b, y0b), (x1b, y1b) = norm[1].min(0) * f, norm[1].max(0) * f
        y_lo, y_hi = max(y0a, y0b), min(y1a, y1b)
        r1 = (max(x0a, x0b + dmin), min(x1a, x1b + dmax))
        r2 = (max(x0a - dmax + dmin, x0b + dmin), min(x1a, x1b + dmin))
        x_lo, x_hi = min(r1[0], r2[0]), max(r1[1], r2[1])
        width, height = int(math.ceil(x_hi - x_lo)) + 1, int(math.ceil(y_hi - y_lo)) + 1
        return dmin, dmax, x_lo, y_lo, width, height

    for _ in range(4):
        dmin, dmax, x_lo, y_lo, width, height = layout(f)
        if width < 16 or height < 16:
            raise ValueError("views do not overlap after rectification")
        scale = min(1.0, opts.max_disparities / max(dmax - dmin, 1.0), opts.max_canvas_side / max(width, height))
        if scale >= 0.999:
            break
        f *= scale * 0.98
    else:
        dmin, dmax, x_lo, y_lo, width, height = layout(f)
    num_disp = int(math.ceil((dmax - dmin) / 16.0)) * 16
    num_disp = max(16, min(num_disp, int(math.ceil(opts.max_disparities / 16.0)) * 16))
    if width <= num_disp:  # OpenCV's SGBM needs a canvas wider than its disparity range
        raise ValueError(f"views overlap too little after rectification (canvas {width} px wide for a "
                         f"{num_disp}-px disparity range)")
    return Rectification(Rr1, Rr2, f, -x_lo, dmin - x_lo, -y_lo, width, height, float(dmin), num_disp)


# --------------------------------------------------------------------------------------------
# dense stereo
# --------------------------------------------------------------------------------------------
def _local_std(gray_u8: np.ndarray, k: int = 5) -> np.ndarray:
    import cv2

    g = gray_u8.astype(np.float32) / 255.0
    m = cv2.boxFilter(g, -1, (k, k))
    m2 = cv2.boxFilter(g * g, -1, (k, k))
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def _sgbm(left: np.ndarray, right: np.ndarray, num_disp: int, block: int) -> np.ndarray:
    import cv2

    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disp, blockSize=block,
        P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=-1, preFilterCap=63,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = matcher.compute(left, right).astype(np.float32) / 16.0
    disp[disp < 0] = np.nan
    return disp


def _sample(img: np.ndarray, mapx: np.ndarray, mapy: np.ndarray, nearest: bool = True, border=np.nan) -> np.ndarray:
    import cv2

    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(img.astype(np.float32), mapx.astype(np.float32), mapy.astype(np.float32), interp,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float(border) if np.isfinite(border) else np.nan)


def _warp_to_canvas(image: np.ndarray, intr: Intrinsics, H: np.ndarray, width: int, height: int,
                    border: float = 0.0) -> np.ndarray:
    import cv2

    return cv2.warpPerspective(image, H, (width, height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _canvas_coords(intr_out: Intrinsics, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canvas coordinates of every pixel of a view at resolution `intr_out` (H maps that grid)."""
    u, v = np.meshgrid(np.arange(intr_out.width, dtype=np.float64), np.arange(intr_out.height, dtype=np.float64))
    P = np.stack([u, v, np.ones_like(u)], -1) @ H.T
    return P[..., 0] / P[..., 2], P[..., 1] / P[..., 2]


def stereo_pair(
    v1: ViewInput, v2: ViewInput, geo: TwoViewGeometry, feats: tuple[Features, Features],
    align_side: int | None, opts: StereoOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Dense points of both views in camera-1 frame at the alignment resolution.

    Returns (X1 (H1,W1,3), conf1, X2 (H2,W2,3), conf2, info); conf 0 = invalid.
    Raises ValueError (with a reason) when the pair cannot be rectified.
    """
    p1 = feats[0].keypoints[geo.matches[:, 0]]
    p2 = feats[1].keypoints[geo.matches[:, 1]]
    rect = plan_rectification(v1.intrinsics, v2.intrinsics, geo, p1, p2, opts)
    H1 = rect.homography(1, v1.intrinsics)
    H2 = rect.homography(2, v2.intrinsics)
    g1 = to_gray_uint8(_warp_to_canvas(v1.image, v1.intrinsics, H1, rect.width, rect.height))
    g2 = to_gray_uint8(_warp_to_canvas(v2.image, v2.intrinsics, H2, rect.width, rect.height))
    inside1 = _warp_to_canvas(np.ones(v1.image.shape[:2], np.float32), v1.intrinsics, H1, rect.width, rect.height) > 0.99
    inside2 = _warp_to_canvas(np.ones(v2.image.shape[:2], np.float32), v2.intrinsics, H2, rect.width, rect.height) > 0.99
    if v1.mask is not None:
        inside1 &= _warp_to_canvas(v1.mask.astype(np.float32), v1.intrinsics, H1, rect.width, rect.height) > 0.5
    if v2.mask is not None:
        inside2 &= _warp_to_canvas(v2.mask.astype(np.float32), v2.intrinsics, H2, rect.width, rect.height) > 0.5
    bs = opts.block_size
    dl = _sgbm(g1, g2, rect.num_disp, bs)
    dr = _sgbm(g2[:, ::-1].copy(), g1[:, ::-1].copy(), rect.num_disp, bs)[:, ::-1]
    hgt, wid = dl.shape
    cols = np.arange(wid, dtype=np.float32)[None, :].repeat(hgt, 0)
    rows = np.arange(hgt, dtype=np.float32)[:, None].repeat(wid, 1)
    # left-right consistency: left pixel u matches right u - d; right pixel u matches left u + d
    dr_at_l = _sample(dr, cols - np.nan_to_num(dl, nan=-1e4), rows)
    dl_at_r = _sample(dl, cols + np.nan_to_num(dr, nan=-1e4), rows)
    diff_l = np.abs(dl - dr_at_l)
    diff_r = np.abs(dr - dl_at_r)
    tex1 = _local_std(g1)
    tex2 = _local_std(g2)

    def conf_map(disp, diff, tex, inside):
        ok = np.isfinite(disp) & np.isfinite(diff) & (diff <= opts.lr_max_diff) & (tex >= opts.min_texture) & inside
        ok &= (disp + rect.d_shift) > 0.05
        c = 1.0 + 9.0 * np.exp(-np.nan_to_num(diff, nan=99.0) ** 2 / 0.5) * np.clip(tex / 0.03, 0, 1)
        return np.where(ok, c, 0.0).astype(np.float32), np.where(ok, disp, np.nan).astype(np.float32)

    cl, dl = conf_map(dl, diff_l, tex1, inside1)
    cr, dr = conf_map(dr, diff_r, tex2, inside2)

    out = []
    for k, view, disp, conf in ((1, v1, dl, cl), (2, v2, dr, cr)):
        intr_a = align_intrinsics(view.intrinsics, align_side)
        Ha = rect.homography(k, intr_a)
        uc, vc = _canvas_coords(intr_a, Ha)
        d = _sample(disp, uc, vc) + rect.d_shift
        c = _sample(conf, uc, vc, border=0.0)
        c = np.nan_to_num(c, nan=0.0)
        good = np.isfinite(d) & (d > 0.05) & (c > 0)
        Z = np.where(good, rect.f / np.where(good, d, 1.0), 0.0)
        cx = rect.cx1 if k == 1 else rect.cx2
        Pr = np.stack([(uc - cx) * Z / rect.f, (vc - rect.cy) * Z / rect.f, Z], -1)
        if k == 2:
            Pr = Pr + np.array([1.0, 0.0, 0.0])
        P1 = Pr @ rect.Rr1  # rectified frame 1 -> camera 1 (Rr1^T applied to rows)
        P1[~good] = 0.0
        out.append((P1.astype(np.float32), np.where(good, c, 0.0).astype(np.float32)))
    info = {
        "rectified_size": [rect.width, rect.height],
        "rectified_focal": rect.f,
        "num_disparities": rect.num_disp,
        "valid_fraction_canvas": float(np.mean(np.isfinite(dl))),
    }
    return out[0][0], out[0][1], out[1][0], out[1][1], info


def sparse_pointmaps(
    v1: ViewInput, v2: ViewInput, geo: TwoViewGeometry, feats: tuple[Features, Features], align_side: int | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pointmaps from the triangulated inlier matches only (fallback when dense stereo fails):
    each match sets the pixel of the alignment grid nearest to its keypoint, on that pixel's ray at
    the triangulated depth. conf = 1 + 9 * min(1, angle / 5 deg)."""
    from recon.features import triangulate_rays, unit_rays

    p1 = feats[0].keypoints[geo.matches[:, 0]]
    p2 = feats[1].keypoints[geo.matches[:, 1]]
    X, ang = triangulate_rays(unit_rays(v1.intrinsics, p1), unit_rays(v2.intrinsics, p2), geo.R, geo.t)
    X2c = X @ geo.R.T + geo.t
    good = (X[:, 2] > 0) & (X2c[:, 2] > 0) & (ang > 0)
    out = []
    for view, p, z, k in ((v1, p1, X[:, 2], 1), (v2, p2, X2c[:, 2], 2)):
        intr_a = align_intrinsics(view.intrinsics, align_side)
        sx = intr_a.width / view.intrinsics.width
        sy = intr_a.height / view.intrinsics.height
        u = np.round((p[:, 0] + 0.5) * sx - 0.5).astype(int)
        v = np.round((p[:, 1] + 0.5) * sy - 0.5).astype(int)
        ok = good & (u >= 0) & (v >= 0) & (u < intr_a.width) & (v < intr_a.height)
        pts = np.zeros((intr_a.height, intr_a.width, 3), np.float32)
        conf = np.zeros((intr_a.height, intr_a.width), np.float32)
        rays = intr_a.pixel_rays()
        P = rays[v[ok], u[ok]] * z[ok, None]
        if k == 2:
            P = (P - geo.t) @ geo.R  # camera 2 -> camera 1
        pts[v[ok], u[ok]] = P
        conf[v[ok], u[ok]] = 1.0 + 9.0 * np.minimum(1.0, ang[ok] / 5.0)
        out.append((pts, conf))
    return out[0][0], out[0][1], out[1][0], out[1][1]


# --------------------------------------------------------------------------------------------
# depth generator helpers
# --------------------------------------------------------------------------------------------
def _lift_depth(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    return (intr.pixel_rays() * depth[..., None]).astype(np.float32)


def _depth_at(depth: np.ndarray, pts: np.ndarray) -> np.ndarray:
    u = np.clip(np.round(pts[:, 0]).astype(int), 0, depth.shape[1] - 1)
    v = np.clip(np.round(pts[:, 1]).astype(int), 0, depth.shape[0] - 1)
    return depth[v, u]


def robust_rigid(src: np.ndarray, dst: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC rigid fit dst ~ R src + t (recon.procrustes.ransac_umeyama without scale, least
    median of squares threshold). Returns (R, t, inliers)."""
    from recon.procrustes import ransac_umeyama

    fit = ransac_umeyama(src, dst, threshold=None, iters=512, seed=seed, with_scale=False)
    return np.asarray(fit.R, float), np.asarray(fit.t, float), np.asarray(fit.inliers, bool)


# --------------------------------------------------------------------------------------------
# the generators
# --------------------------------------------------------------------------------------------
def compute_features(views: Sequence[ViewInput], opts: StereoOptions, progress: bool = False) -> list[Features]:
    from tqdm import tqdm

    return [extract_features(v.image, opts.max_features, v.mask)
            for v in tqdm(views, desc="features", disable=not progress, leave=False)]


@dataclass
class SparseFrontEnd:
    """Features per view, the unordered pairs (a, b), a < b in first-seen order, their verified
    two-view geometries and the raw ratio-test matches (before any geometric verification)."""

    features: list[Features]
    unordered: list[tuple[int, int]]
    geometries: dict[tuple[int, int], TwoViewGeometry]
    raw_matches: dict[tuple[int, int], np.ndarray]
    timings: dict[str, float]


def sparse_front_end(
    views: Sequence[ViewInput], pairs: Sequence[tuple[int, int]], opts: StereoOptions,
    features: list[Features] | None = None, progress: bool = False, min_tri_angle_deg: float | None = None,
) -> SparseFrontEnd:
    """Phase 1 of every generator: features (unless given), matching and calibrated two-view
    geometry for each unordered pair of `pairs` (working-resolution pixels). The geometries feed
    the bundle-adjustment refinement whatever made the dense pointmaps."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    feats = features if features is not None else compute_features(views, opts, progress)
    timings = {"features_s": time.perf_counter() - t0}
    unordered: list[tuple[int, int]] = []
    for i, j in pairs:
        key = (min(i, j), max(i, j))
        if i != j and key not in unordered:
            unordered.append(key)
    tri = opts.min_tri_angle_deg if min_tri_angle_deg is None else min_tri_angle_deg
    geometries: dict[tuple[int, int], TwoViewGeometry] = {}
    raw_matches: dict[tuple[int, int], np.ndarray] = {}
    t0 = time.perf_counter()
    for a, b in tqdm(unordered, desc="matching", disable=not progress, leave=False):
        m = match_features(feats[a], feats[b], ratio=opts.ratio)
        geometries[(a, b)] = estimate_two_view(
            feats[a], feats[b], views[a].intrinsics, views[b].intrinsics, m,
            max_error_px=opts.ransac_max_error_px, min_inliers=opts.min_inliers, min_tri_angle_deg=tri,
        )
        raw_matches[(a, b)] = m
    timings["matching_geometry_s"] = time.perf_counter() - t0
    return SparseFrontEnd(list(feats), unordered, geometries, raw_matches, timings)


def compute_pointmaps(
    views: Sequence[ViewInput],
    pairs: Sequence[tuple[int, int]],
    method: str = "stereo",
    align_side: int | None = 512,
    options: StereoOptions | None = None,
    features: list[Features] | None = None,
    progress: bool = False,
    max_pairs_per_view: int | None = None,
) -> PointmapSet:
    """PairPredictions for the ordered `pairs` (a symmetric list gives both directions; each
    unordered pair is computed once). Failed pairs are listed in `.dropped` with the reason.

    Every listed pair is matched and verified; with `max_pairs_per_view` = k only the pairs among
    each view's k strongest verified partners (plus a maximum spanning tree, so the verified
    graph stays connected) get a pointmap - the others are `.sparse_only`: their matches still
    feed the refinement. Use it with a complete pair list for unordered photo sets."""
    from tqdm import tqdm

    if method not in METHODS:
        raise ValueError(f"unknown pointmap method {method!r}; choose one of {', '.join(METHODS)}")
    if method == "dust3r":
        raise ValueError("the dust3r generator needs a checkpoint: call recon.pointmaps_dust3r.dust3r_pointmaps("
                         "..., weights=FILE) (run_sparse_recon --pointmaps dust3r --dust3r-weights FILE)")
    if method == "depth":
        missing = [v.name for v in views if v.depth is None]
        if missing:
            raise ValueError(f"the depth generator needs a depth map for every view; missing: {', '.join(missing)}")
    opts = options or StereoOptions()
    front = sparse_front_end(views, pairs, opts, features, progress,
                             min_tri_angle_deg=opts.min_tri_angle_deg if method == "stereo" else 0.0)
    feats, unordered, geometries, raw_matches = front.features, front.unordered, front.geometries, front.raw_matches
    timings: dict[str, float] = dict(front.timings)
    dropped: dict[str, str] = {}
    results: dict[tuple[int, int], PairPrediction] = {}
    t_dense = 0.0
    # phase 2: pointmaps for the selected pairs
    dense = unordered
    sparse_only: list[tuple[int, int]] = []
    if max_pairs_per_view is not None:
        chosen = select_dense_pairs(len(views), geometries, max_pairs_per_view)
        dense = [k for k in unordered if k in chosen or not geometries[k].ok]
        sparse_only = [k for k in unordered if k not in chosen and geometries[k].ok]
    for a, b in tqdm(dense, desc=f"pointmaps ({method})", disable=not progress, leave=False):
        geo = geometries[(a, b)]
        tb = time.perf_counter()
        try:
            if method == "stereo":
                if not geo.ok:
                    raise ValueError(geo.reason)
                pred = _stereo_prediction(views, feats, a, b, geo, align_side, opts)
            else:
                pred = _depth_prediction(views, feats, a, b, raw_matches[(a, b)], geo, align_side, opts)
        except ValueError as exc:
            dropped[f"{a}_{b}"] = str(exc)
            logger.info("pair %s-%s dropped: %s", views[a].name, views[b].name, exc)
            continue
        finally:
            t_dense += time.perf_counter() - tb
        results[(a, b)] = pred
    timings["dense_s"] = t_dense

    out: list[PairPrediction] = []
    for i, j in pairs:
        if i == j:
            continue
        key = (min(i, j), max(i, j))
        if key not in results:
            continue
        pred = results[key]
        out.append(pred if (pred.i, pred.j) == (i, j) else pred.swapped())
    return PointmapSet(out, dropped, list(feats), geometries, method, timings, sparse_only,
                       raw_matches=raw_matches)


def select_dense_pairs(n_views: int, geometries: dict[tuple[int, int], TwoViewGeometry], k: int
                       ) -> set[tuple[int, int]]:
    """Unordered pairs among each view's `k` strongest verified partners (by inlier count), plus
    the maximum spanning tree of the verified pairs."""
    ok = {key: g.num_inliers for key, g in geometries.items() if g.ok}
    chosen: set[tuple[int, int]] = set()
    for v in range(n_views):
        mine = sorted((s, key) for key, s in ok.items() if v in key)[::-1]
        chosen.update(key for _, key in mine[:k])
    from scipy.cluster.hierarchy import DisjointSet

    sets = DisjointSet(range(n_views))
    for key, _ in sorted(ok.items(), key=lambda kv: -kv[1]):  # Kruskal, strongest first
        if sets.merge(*key):
            chosen.add(key)
    return chosen


def _stereo_prediction(views, feats, a, b, geo, align_side, opts) -> PairPrediction:
    try:
        X1, c1, X2, c2, info = stereo_pair(views[a], views[b], geo, (feats[a], feats[b]), align_side, opts)
        v1, v2 = c1 > 0, c2 > 0
        if v1.mean() < 0.01 or v2.mean() < 0.01:
            raise ValueError(f"dense stereo found almost no consistent pixels ({100 * v1.mean():.1f}% / "
                             f"{100 * v2.mean():.1f}%)")
        info["generator"] = "stereo"
    except ValueError as exc:
        # keep the pair with its sparse inlier matches: the geometry is good, only dense stereo failed
        logger.info("pair %s-%s: dense stereo unusable (%s); sparse pointmap from %d matches",
                    views[a].name, views[b].name, exc, len(geo.matches))
        X1, c1, X2, c2 = sparse_pointmaps(views[a], views[b], geo, (feats[a], feats[b]), align_side)
        v1, v2 = c1 > 0, c2 > 0
        info = {"generator": "stereo-sparse", "dense_failed": str(exc)}
    info.update(geo.to_json())
    return PairPrediction(
        a, b, X1, X2, c1, c2, v1, v2,
        align_intrinsics(views[a].intrinsics, align_side), align_intrinsics(views[b].intrinsics, align_side),
        metric=False, cam_j_to_cam_i=geo.cam2_to_cam1, info=info,
    )


def _depth_prediction(views, feats, a, b, matches, geo, align_side, opts) -> PairPrediction:
    import cv2

    va, vb = views[a], views[b]
    use = geo.matches if geo.ok and len(geo.matches) >= 8 else matches
    if len(use) < 8:
        raise ValueError(f"too few matches for a depth pair ({len(use)})")
    pa = feats[a].keypoints[use[:, 0]]
    pb = feats[b].keypoints[use[:, 1]]
    za, zb = _depth_at(va.depth, pa), _depth_at(vb.depth, pb)
    ok = (za > 0) & (zb > 0) & np.isfinite(za) & np.isfinite(zb)
    if ok.sum() < 8:
        raise ValueError("too few matches with valid depth")
    Pa = va.intrinsics.unproject(pa[ok], za[ok])
    Pb = vb.intrinsics.unproject(pb[ok], zb[ok])
    R, t, inl = robust_rigid(Pb, Pa)
    if inl.sum() < max(8, 0.2 * ok.sum()):
        raise ValueError(f"depth maps disagree: only {int(inl.sum())} of {int(ok.sum())} matches fit one rigid motion")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    preds = []
    for v in (va, vb):
        intr_a = align_intrinsics(v.intrinsics, align_side)
        depth = cv2.resize(v.depth, (intr_a.width, intr_a.height), interpolation=cv2.INTER_NEAREST)
        valid = np.isfinite(depth) & (depth > 0)
        X = _lift_depth(np.where(valid, depth, 0.0), intr_a)
        preds.append((X, valid, intr_a))
    Xb_in_a = (preds[1][0].reshape(-1, 3) @ R.T + t).reshape(preds[1][0].shape).astype(np.float32)
    Xb_in_a[~preds[1][1]] = 0.0
    c_fit = float(inl.mean())
    conf_a = np.where(preds[0][1], 1.0 + 9.0 * c_fit, 0.0).astype(np.float32)
    conf_b = np.where(preds[1][1], 1.0 + 9.0 * c_fit, 0.0).astype(np.float32)
    info = {"generator": "depth", "num_matches": int(ok.sum()), "num_inliers": int(inl.sum()),
            "median_tri_angle_deg": geo.median_tri_angle_deg}
    return PairPrediction(a, b, preds[0][0], Xb_in_a, conf_a, conf_b, preds[0][1], preds[1][1],
                          preds[0][2], preds[1][2], metric=True, cam_j_to_cam_i=T, info=info)
