"""The DM-Calib Camera Image: intrinsics + image -> 3-channel map, and the robust fit back to intrinsics.

Channel 0 is the normalised azimuth θ = atan2(r_x, r_z), channel 1 the normalised polar angle
φ = acos(r_y) of the unit ray r ∝ K⁻¹[u, v, 1] (OpenCV camera axes), channel 2 the grayscale image;
all three in [-1, 1], angles clipped. Pixel (u, v) is the pixel centre in the project's OpenCV
convention. The reference builds its rays at (u + 0.5, v + 0.5) with a COLMAP-style K whose principal
point is 0.5 px larger; both give the same rays, so `encode(K)` equals the reference map of
`K + 0.5` (see `calib.camera.COLMAP_PIXEL_OFFSET`).

Why the map encodes K exactly: tan θ = r_x / r_z = (u - c_x) / f_x and
cot φ / cos θ = r_y / r_z = (v - c_y) / f_y, i.e. two straight lines, which `decode` fits.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from calib.camera import Intrinsics

if TYPE_CHECKING:
    from calib.image_io import LoadedImage

logger = logging.getLogger(__name__)

__all__ = [
    "AngleRanges",
    "DEFAULT_RANGES",
    "FitReport",
    "encode",
    "decode",
    "map_to_angles",
    "to_unit",
    "from_unit",
    "quantize_uint8",
]


@dataclass(frozen=True)
class AngleRanges:
    """Normalisation ranges of the two angle channels, in units of π (reference defaults).

    A channel value n ∈ [-1, 1] means angle/π = min + (n + 1) / 2 · (max - min).
    """

    theta_min: float = -0.31
    theta_max: float = 0.31
    phi_min: float = 0.21
    phi_max: float = 0.79

    def __post_init__(self) -> None:
        if not (self.theta_max > self.theta_min and self.phi_max > self.phi_min):
            raise ValueError(f"angle ranges must have max > min, got {self}")


DEFAULT_RANGES = AngleRanges()


# --- [-1, 1] <-> [0, 1] / uint8 --------------------------------------------------------------
def to_unit(camera_image: np.ndarray) -> np.ndarray:
    """[-1, 1] map -> [0, 1] (the form the diffusion VAE decoder's postprocess emits), float32."""
    return np.clip((np.asarray(camera_image, dtype=np.float32) + 1.0) * 0.5, 0.0, 1.0)


def from_unit(unit_image: np.ndarray) -> np.ndarray:
    """[0, 1] float map, or a uint8 map (0..255), -> [-1, 1] float32."""
    unit_image = np.asarray(unit_image)
    if unit_image.dtype == np.uint8:
        unit_image = unit_image.astype(np.float32) / 255.0
    return (2.0 * np.asarray(unit_image, dtype=np.float32) - 1.0).astype(np.float32)


def quantize_uint8(camera_image: np.ndarray) -> np.ndarray:
    """[-1, 1] map -> uint8 as the reference pipeline does: round(255 · clip((x + 1) / 2, 0, 1))."""
    return np.round(to_unit(camera_image) * 255.0).astype(np.uint8)


# --- encode --------------------------------------------------------------------------------
def _normalise(angle_over_pi: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip(2.0 * ((angle_over_pi - lo) / (hi - lo) - 0.5), -1.0, 1.0)


def encode(
    intrinsics: Intrinsics,
    image: "np.ndarray | str | Path | LoadedImage | None" = None,
    ranges: AngleRanges = DEFAULT_RANGES,
) -> np.ndarray:
    """Camera Image of `intrinsics`: (H, W, 3) float32 in [-1, 1] = [θ_n, φ_n, gray].

    `image` (array, path or LoadedImage; RGB, gray or RGBA, values as `calib.image_io.as_rgb_float`)
    must be intrinsics.width x intrinsics.height; channel 2 is its grayscale (0.299, 0.587, 0.114)
    mapped to [-1, 1] (2·gray - 1, as the reference computes it on RGB in [-1, 1]); 0 when None.
    """
    rays = intrinsics.pixel_rays()  # (H, W, 3), z = 1, OpenCV pixel centres
    norm = np.linalg.norm(rays, axis=-1)
    theta = np.arctan2(rays[..., 0], rays[..., 2])
    phi = np.arccos(np.clip(rays[..., 1] / norm, -1.0, 1.0))
    out = np.zeros((intrinsics.height, intrinsics.width, 3), dtype=np.float32)
    out[..., 0] = _normalise(theta / math.pi, ranges.theta_min, ranges.theta_max)
    out[..., 1] = _normalise(phi / math.pi, ranges.phi_min, ranges.phi_max)
    if image is not None:
        from calib.image_io import as_rgb_float, rgb_to_gray

        rgb = as_rgb_float(image)
        if rgb.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ValueError(
                f"image is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for "
                f"{intrinsics.width}x{intrinsics.height}"
            )
        out[..., 2] = np.clip(2.0 * rgb_to_gray(rgb) - 1.0, -1.0, 1.0)
    return out


def map_to_angles(camera_image: np.ndarray, ranges: AngleRanges = DEFAULT_RANGES) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, >=2) map in [-1, 1] (or uint8) -> (θ, φ) in radians, each (H, W) float64."""
    data = _as_signed_map(camera_image)
    theta = math.pi * (ranges.theta_min + (data[..., 0] + 1.0) * 0.5 * (ranges.theta_max - ranges.theta_min))
    phi = math.pi * (ranges.phi_min + (data[..., 1] + 1.0) * 0.5 * (ranges.phi_max - ranges.phi_min))
    return theta.astype(np.float64), phi.astype(np.float64)


def _as_signed_map(camera_image: np.ndarray) -> np.ndarray:
    data = np.asarray(camera_image)
    if data.ndim != 3 or data.shape[2] < 2:
        raise ValueError(f"camera image must be (H, W, C) with C >= 2, got shape {data.shape}")
    if data.dtype == np.uint8:
        return from_unit(data)
    return data


# --- decode --------------------------------------------------------------------------------
@dataclass
class FitReport:
    """Statistics of `decode`'s line fits. Residuals are in pixels along u (x) resp. v (y), over the
    inliers; `threshold_*_px` the inlier thresholds used (on gain-scaled residuals, i.e. px at the
    optical axis); inlier ratios are over the pixels fitted; `confidence` ∈ [0, 1] is a heuristic
    (inlier ratio x angular residual size x unsaturated fraction). `n_used`: usable pixels (real,
    not saturated); `n_rejected_padded` counts letterbox bands and masked-out pixels."""

    inlier_ratio_x: float
    inlier_ratio_y: float
    rms_residual_x_px: float
    rms_residual_y_px: float
    median_residual_x_px: float
    median_residual_y_px: float
    threshold_x_px: float
    threshold_y_px: float
    n_used: int
    n_rejected_saturated: int
    n_rejected_padded: int
    confidence: float

    def to_json(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass
class _LineFit:
    focal: float
    centre: float
    inlier_ratio: float
    rms_px: float
    median_px: float
    median_angle_rad: float  # median scaled residual / focal: the map's angular error
    threshold_px: float


def _weighted_line(coord: np.ndarray, value: np.ndarray, weight: np.ndarray) -> tuple[float, float]:
    """Weighted LS of value = a·coord + b (centred for conditioning) -> (a, b)."""
    wsum = weight.sum()
    c_mean = np.dot(weight, coord) / wsum
    v_mean = np.dot(weight, value) / wsum
    dc = coord - c_mean
    denom = np.dot(weight * dc, dc)
    if denom <= 0:
        raise ValueError("camera image fit is degenerate: all usable pixels lie in one row/column")
    a = np.dot(weight * dc, value - v_mean) / denom
    return float(a), float(v_mean - a * c_mean)


def _fit_axis(
    coord: np.ndarray,
    value: np.ndarray,
    gain: np.ndarray,
    rng: np.random.Generator,
    max_samples: int,
    ransac_iters: int,
    threshold: float,
) -> _LineFit:
    """Robust fit of coord = f·value + c, i.e. value = a·coord + b with f = 1/a, c = -b/a.

    `gain` is the local factor between an error of the angle channel and the error of `value`
    (sec²θ for tan θ); residuals are compared after dividing by it, so that the noise of a
    quantised or predicted map (uniform in angle) has the same scale everywhere. The refit
    regresses `value` on the exact pixel coordinate (the noise lives in the map, not in u), with
    inverse-variance weights 1 / gain².
    """
    n = coord.size
    m = min(max_samples, n)
    sample = rng.choice(n, size=m, replace=False) if m < n else np.arange(n)
    cs, vs, gs = coord[sample], value[sample], gain[sample]
    pairs = rng.integers(0, m, size=(ransac_iters, 2))
    dc = cs[pairs[:, 1]] - cs[pairs[:, 0]]
    dv = vs[pairs[:, 1]] - vs[pairs[:, 0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = dv / dc
    ok = (dc != 0) & np.isfinite(a) & (a > 0)
    if not ok.any():
        raise ValueError("camera image fit found no valid line hypothesis (map does not encode a pinhole camera)")
    a = a[ok]
    b = vs[pairs[ok, 0]] - a * cs[pairs[ok, 0]]
    # Scaled pixel residuals of every hypothesis on the sample, scored by their median (LMedS): no
    # threshold needed, which matters because 8-bit quantisation steps grow with the focal length.
    f32 = np.float32
    res = (vs.astype(f32)[None, :] - b.astype(f32)[:, None]) * (1.0 / a).astype(f32)[:, None]
    res -= cs.astype(f32)[None, :]
    np.abs(res, out=res)
    res *= (1.0 / gs).astype(f32)[None, :]
    kth = m // 2
    medians = np.partition(res, kth, axis=1)[:, kth]
    best = int(np.argmin(medians))
    sigma = 1.4826 * (1.0 + 5.0 / max(m - 2, 1)) * float(medians[best])
    thr = max(threshold, 3.0 * sigma)

    weight = 1.0 / (gain * gain)
    a_fit, b_fit = float(a[best]), float(b[best])
    for _ in range(2):
        scaled = np.abs(value - a_fit * coord - b_fit) / (a_fit * gain)
        inliers = scaled <= thr
        if inliers.sum() < 2:
            raise ValueError("camera image fit has fewer than 2 inliers")
        a_new, b_new = _weighted_line(coord[inliers], value[inliers], weight[inliers])
        if not a_new > 0:
            raise ValueError("camera image fit gives a non-positive focal length")
        a_fit, b_fit = a_new, b_new
    scaled = np.abs(value - a_fit * coord - b_fit) / (a_fit * gain)
    inliers = scaled <= thr
    raw = np.abs(value[inliers] - a_fit * coord[inliers] - b_fit) / a_fit
    return _LineFit(
        focal=1.0 / a_fit,
        centre=-b_fit / a_fit,
        inlier_ratio=float(inliers.mean()),
        rms_px=float(np.sqrt(np.mean(raw * raw))) if raw.size else math.inf,
        median_px=float(np.median(raw)) if raw.size else math.inf,
        median_angle_rad=float(np.median(scaled[inliers])) * a_fit if raw.size else math.inf,
        threshold_px=thr,
    )


def decode(
    camera_image: np.ndarray,
    valid_mask: np.ndarray | None = None,
    *,
    ranges: AngleRanges = DEFAULT_RANGES,
    padding: tuple[int, int, int, int] = (0, 0, 0, 0),
    reference_pixel_convention: bool = False,
    max_samples: int = 2000,
    ransac_iters: int = 256,
    threshold: float = 1.0,
    saturation_eps: float = 1e-3,
    max_fit_pixels: int = 65536,
    min_pixels: int = 50,
    seed: int = 0,
) -> tuple[Intrinsics, FitReport]:
    """Recover pinhole intrinsics from a Camera Image by two robust line fits.

    camera_image: (H, W, C >= 2), float in [-1, 1] or uint8 (0..255 ↔ -1..1); only channels 0, 1 are used.
    valid_mask: optional (H, W) bool, True where the map is real (e.g. not letterbox).
    padding: (left, right, top, bottom) letterbox bands, cropped off first as the reference does; the
        result then refers to the unpadded (W - left - right) x (H - top - bottom) image.
    Pixels with |channel| >= 1 - saturation_eps on either angle channel are clipped (outside the
    representable range, e.g. the top/bottom of very wide views) and ignored.

    Fit, per axis: u = f_x·tan θ + c_x and v = f_y·cot φ / cos θ + c_y, with u, v the integer column /
    row in the project's OpenCV convention. RANSAC (least-median scoring) over `ransac_iters`
    two-point hypotheses on `max_samples` random pixels (numpy Generator(seed)), then a weighted
    least-squares refit over the inliers among the usable pixels (a regular stride through them when
    there are more than `max_fit_pixels`); inliers are pixels whose residual (px, divided by the local
    angle-to-pixel gain, i.e. px at the optical axis) is <= max(threshold, 3·robust sigma).

    reference_pixel_convention: the reference fits integer indices against rays built at +0.5, so
    the number it prints equals the project-convention c of the map's camera, but it then uses that
    number as a K in its own +0.5 convention (e.g. to build the depth model's Camera Image). In the
    project's convention that camera has c_x - 0.5, c_y - 0.5. With True, decode returns exactly that
    camera: principal point 0.5 px lower (up/left) on both axes, focal unchanged; its
    `to_colmap_params()` are the reference's printed numbers. Default False: unbiased.

    Returns (Intrinsics in the (cropped) map's pixel frame, FitReport). Raises ValueError when fewer
    than `min_pixels` pixels remain or the fit is degenerate.
    """
    data = _as_signed_map(camera_image)
    height, width = data.shape[:2]
    left, right, top, bottom = (int(p) for p in padding)
    if min(left, right, top, bottom) < 0 or left + right >= width or top + bottom >= height:
        raise ValueError(f"padding {padding} is invalid for a {width}x{height} camera image")
    crop = data[top : height - bottom, left : width - right, :2]
    h, w = crop.shape[:2]
    real = np.ones((h, w), dtype=bool)
    if valid_mask is not None:
        valid_mask = np.asarray(valid_mask, dtype=bool)
        if valid_mask.shape != (height, width):
            raise ValueError(f"valid_mask is {valid_mask.shape}, camera image is {(height, width)}")
        real = valid_mask[top : height - bottom, left : width - right]
    n_padded = height * width - int(real.sum())

    c0, c1 = crop[..., 0], crop[..., 1]
    limit = 1.0 - saturation_eps
    usable = real & (np.abs(c0) < limit) & (np.abs(c1) < limit)  # NaN compares False -> rejected
    n_used = int(np.count_nonzero(usable))
    n_saturated = int(real.sum()) - n_used
    if n_used < max(min_pixels, 2):
        raise ValueError(
            f"camera image has only {n_used} usable pixels ({n_padded} padded/masked, {n_saturated} saturated);"
            f" need at least {max(min_pixels, 2)}"
        )

    # The fit is over-determined; a regular stride keeps it fast. A stride coprime with the width
    # visits every column (a quantised θ channel is constant per column: columns carry the information).
    stride = -(-n_used // max_fit_pixels)
    while stride > 1 and math.gcd(stride, w) != 1:
        stride += 1
    index = np.arange(0, h * w, stride)
    index = index[usable.ravel()[index]]
    v_idx, u_idx = np.divmod(index, w)
    half_theta, half_phi = 0.5 * (ranges.theta_max - ranges.theta_min), 0.5 * (ranges.phi_max - ranges.phi_min)
    theta = (math.pi * (ranges.theta_min + (c0[v_idx, u_idx] + 1) * half_theta)).astype(np.float32)
    phi = (math.pi * (ranges.phi_min + (c1[v_idx, u_idx] + 1) * half_phi)).astype(np.float32)
    cos_t, sin_p, cos_p = np.cos(theta), np.sin(phi), np.cos(phi)
    x = np.tan(theta).astype(np.float64)  # tan θ = (u - c_x) / f_x
    y = (cos_p / (sin_p * cos_t)).astype(np.float64)  # cot φ / cos θ = (v - c_y) / f_y
    gain_x = 1.0 + x * x  # d tanθ / dθ
    dy_dphi = 1.0 / (sin_p * sin_p * cos_t)
    gain_y = np.sqrt(dy_dphi.astype(np.float64) ** 2 + (y * x) ** 2)  # |∇ y| over (φ, θ)
    u = u_idx.astype(np.float64)
    v = v_idx.astype(np.float64)

    rng = np.random.default_rng(seed)
    fit_x = _fit_axis(u, x, gain_x, rng, max_samples, ransac_iters, threshold)
    fit_y = _fit_axis(v, y, gain_y, rng, max_samples, ransac_iters, threshold)

    shift = 0.5 if reference_pixel_convention else 0.0
    intrinsics = Intrinsics(fit_x.focal, fit_y.focal, fit_x.centre - shift, fit_y.centre - shift, w, h)

    # Confidence: inlier share x small angular residual (0.01 rad halves it; an 8-bit map gives
    # ~0.002) x share of real pixels that are not saturated.
    angle_residual = max(fit_x.median_angle_rad, fit_y.median_angle_rad)
    unsaturated = n_used / max(n_used + n_saturated, 1)
    confidence = (
        min(fit_x.inlier_ratio, fit_y.inlier_ratio) / (1.0 + (angle_residual / 0.01) ** 2) * math.sqrt(unsaturated)
    )
    report = FitReport(
        inlier_ratio_x=fit_x.inlier_ratio,
        inlier_ratio_y=fit_y.inlier_ratio,
        rms_residual_x_px=fit_x.rms_px,
        rms_residual_y_px=fit_y.rms_px,
        median_residual_x_px=fit_x.median_px,
        median_residual_y_px=fit_y.median_px,
        threshold_x_px=fit_x.threshold_px,
        threshold_y_px=fit_y.threshold_px,
        n_used=int(n_used),
        n_rejected_saturated=n_saturated,
        n_rejected_padded=n_padded,
        confidence=float(min(max(confidence, 0.0), 1.0)),
    )
    logger.debug("decoded %s; %s", intrinsics, report)
    return intrinsics, report
