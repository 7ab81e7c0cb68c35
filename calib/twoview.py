"""Two-view building blocks of multi-view self-calibration: robust fundamental matrices, the
homography test and closed-form focal lengths from F (Bougnoux), on the features and matches of
`calib.features` (`Features`, `DescriptorIndex`, `detect_rootsift` are re-exported here, and
`extract_features` / `match_features` keep the calibration's defaults: contrast 0.015, FLANN).

Pixel coordinates are OpenCV's (pixel centres at integers) at the working resolution of each image.
F maps image-1 points to epipolar lines of image 2: x2^T F x1 = 0.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from calib.features import DescriptorIndex, Features, detect_rootsift  # noqa: F401 (re-exported)
from calib.features import extract_features as _extract_features
from calib.features import match_features as _match_features

logger = logging.getLogger(__name__)


@dataclass
class PairGeometry:
    """Verified matches of images (i, j): indices into each image's keypoints, the fundamental
    matrix, the homography inlier share (near 1: planar scene or pure rotation, F unreliable) and
    the Bougnoux focal estimates (None where they failed)."""

    i: int
    j: int
    matches: np.ndarray  # (n, 2) inlier keypoint indices (in i, in j)
    F: np.ndarray
    n_putative: int
    h_ratio: float
    focal_i: float | None = None
    focal_j: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def n_inliers(self) -> int:
        return len(self.matches)


def extract_features(gray: np.ndarray, max_features: int = 4000, contrast_threshold: float = 0.015) -> Features:
    """`calib.features.extract_features` with the calibration's defaults, on a (H, W) float [0, 1]
    or uint8 gray image."""
    return _extract_features(gray, max_features, contrast_threshold=contrast_threshold)


def match_features(
    a: Features, b: Features, ratio: float = 0.8, index_a: DescriptorIndex | None = None,
    index_b: DescriptorIndex | None = None,
) -> np.ndarray:
    """`calib.features.match_features` with the calibration's FLANN matcher: mutual nearest
    neighbours passing Lowe's ratio test -> (n, 2) index pairs (into a, into b)."""
    return _match_features(a, b, ratio, method="flann", index_1=index_a, index_2=index_b)


def estimate_fundamental(
    x1: np.ndarray, x2: np.ndarray, threshold_px: float = 1.0, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust F (MAGSAC++) -> (F or None, inlier mask)."""
    import cv2

    if len(x1) < 8:
        return None, np.zeros(len(x1), dtype=bool)
    cv2.setRNGSeed(seed)
    F, mask = cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, threshold_px, 0.9999, 10000)
    if F is None or F.shape != (3, 3):
        return None, np.zeros(len(x1), dtype=bool)
    return F / np.linalg.norm(F), mask.ravel().astype(bool)


def homography_inlier_ratio(x1: np.ndarray, x2: np.ndarray, threshold_px: float = 2.0, seed: int = 0) -> float:
    """Share of the given (F-inlier) matches that one homography explains."""
    import cv2

    if len(x1) < 4:
        return 1.0
    cv2.setRNGSeed(seed)
    H, mask = cv2.findHomography(x1, x2, cv2.USAC_MAGSAC, threshold_px, confidence=0.999, maxIters=5000)
    if H is None:
        return 0.0
    return float(mask.mean())


def bougnoux_focals(F: np.ndarray, pp1: tuple[float, float], pp2: tuple[float, float]) -> tuple[float | None, float | None]:
    """Bougnoux's closed-form focal lengths of both views from F (x2^T F x1 = 0) and the principal
    points (square pixels, zero skew). None where the formula gives f² <= 0 (noise or a degenerate
    configuration, e.g. optical axes that intersect)."""
    F = np.asarray(F, dtype=np.float64)
    p1 = np.array([pp1[0], pp1[1], 1.0])
    p2 = np.array([pp2[0], pp2[1], 1.0])
    # condition: work in coordinates centred at the principal points and scaled
    s = max(abs(p1[:2]).max(), abs(p2[:2]).max(), 1.0)
    T1 = np.array([[1 / s, 0, -p1[0] / s], [0, 1 / s, -p1[1] / s], [0, 0, 1]])
    T2 = np.array([[1 / s, 0, -p2[0] / s], [0, 1 / s, -p2[1] / s], [0, 0, 1]])
    Fn = np.linalg.inv(T2).T @ F @ np.linalg.inv(T1)  # principal points at the origin now
    o = np.array([0.0, 0.0, 1.0])
    Itilde = np.diag([1.0, 1.0, 0.0])
    _, _, Vt = np.linalg.svd(Fn)
    e1 = Vt[-1]
    _, _, Vt2 = np.linalg.svd(Fn.T)
    e2 = Vt2[-1]

    def sk(v: np.ndarray) -> np.ndarray:
        return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])

    num1 = -(o @ sk(e2) @ Itilde @ Fn @ o) * (o @ Fn.T @ o)
    den1 = o @ sk(e2) @ Itilde @ Fn @ Itilde @ Fn.T @ o
    num2 = -(o @ sk(e1) @ Itilde @ Fn.T @ o) * (o @ Fn @ o)
    den2 = o @ sk(e1) @ Itilde @ Fn.T @ Itilde @ Fn @ o
    out = []
    for num, den in ((num1, den1), (num2, den2)):
        if abs(den) < 1e-300:
            out.append(None)
            continue
        f2 = num / den
        out.append(math.sqrt(f2) * s if np.isfinite(f2) and f2 > 0 else None)
    return out[0], out[1]


def essential_cost(F: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> float:
    """Mendonça-Cipolla cost (s1 - s2) / (s1 + s2) of E = K2^T F K1: 0 for consistent intrinsics."""
    return float(essential_costs(F[None], K1[None], K2[None])[0])


def essential_costs(Fs: np.ndarray, K1s: np.ndarray, K2s: np.ndarray) -> np.ndarray:
    """`essential_cost` of many pairs at once: (P, 3, 3) stacks of F (x2^T F x1 = 0), K1 and K2."""
    s = np.linalg.svd(K2s.transpose(0, 2, 1) @ Fs @ K1s, compute_uv=False)
    return (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)


def verify_pair(
    i: int,
    j: int,
    fa: Features,
    fb: Features,
    ratio: float = 0.8,
    threshold_px: float = 1.0,
    min_inliers: int = 30,
    seed: int = 0,
    index_a: DescriptorIndex | None = None,
    index_b: DescriptorIndex | None = None,
) -> PairGeometry | None:
    """Match, estimate F robustly and measure how planar the pair is; None if too few inliers."""
    matches = _match_features(fa, fb, ratio, method="flann", index_1=index_a, index_2=index_b)
    if len(matches) < min_inliers:
        return None
    x1 = fa.keypoints[matches[:, 0]]
    x2 = fb.keypoints[matches[:, 1]]
    F, inl = estimate_fundamental(x1, x2, threshold_px, seed)
    if F is None or inl.sum() < min_inliers:
        return None
    # a homography within 0.25 % of the image diagonal: parallax too small for F to be meaningful
    diag = float(np.hypot(fa.width, fa.height))
    h_ratio = homography_inlier_ratio(x1[inl], x2[inl], max(2.0 * threshold_px, 0.0025 * diag), seed)
    return PairGeometry(i, j, matches[inl], F, len(matches), h_ratio)
