"""Calibrated two-view geometry (the front end of the geometric path), on the project's one
feature and matching implementation.

- `extract_features`, `match_features`, `Features`: `calib.features` (SIFT + RootSIFT; the exact
  blockwise matcher by default, `method="flann"` for the approximate one), re-exported here.
- `estimate_two_view`: relative pose from the essential matrix with BOTH views' fixed intrinsics
  (pycolmap LO-RANSAC on the tangent Sampson error, then non-linear refinement over the inliers),
  with checks for too few inliers, pure rotation / degenerate baseline.

Conventions: rotation R and unit translation t map camera-1 coordinates to camera 2
(X_2 = R X_1 + t), OpenCV axes; `cam2_to_cam1` is the inverse as a 4x4.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics
from calib.features import Features, extract_features, match_features  # noqa: F401 (re-exported)

logger = logging.getLogger(__name__)


@dataclass
class TwoViewGeometry:
    """Calibrated relative pose of a view pair.

    R, t: camera 1 -> camera 2 (X_2 = R X_1 + t), |t| = 1. `matches` are the inlier index pairs.
    ok False means the pair is unusable; `reason` says why.
    """

    ok: bool
    reason: str = ""
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    num_matches: int = 0
    num_inliers: int = 0
    median_tri_angle_deg: float = 0.0
    median_error_px: float = float("nan")

    @property
    def cam2_to_cam1(self) -> np.ndarray:
        """4x4 pose of camera 2 in camera 1's frame (unit baseline)."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = -self.R.T @ self.t
        return T

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "reason": self.reason,
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "median_tri_angle_deg": self.median_tri_angle_deg,
            "median_error_px": self.median_error_px,
        }


def unit_rays(intr: Intrinsics, pts: np.ndarray) -> np.ndarray:
    """Unit viewing rays (camera frame) of pixels (N, 2) under `intr`."""
    x = (pts[:, 0] - intr.cx) / intr.fx
    y = (pts[:, 1] - intr.cy) / intr.fy
    r = np.stack([x, y, np.ones_like(x)], axis=1)
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def triangulate_rays(r1: np.ndarray, r2: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mid-point triangulation of unit rays (camera 1 frame) -> (points in camera 1, angle in degrees)."""
    c2 = -R.T @ t  # centre of camera 2 in frame 1
    d2 = r2 @ R  # ray 2 directions in frame 1 (R^T r2)
    # solve s1 r1 - s2 d2 = c2 in least squares for each point
    a = np.einsum("ij,ij->i", r1, r1)
    b = np.einsum("ij,ij->i", r1, d2)
    c = np.einsum("ij,ij->i", d2, d2)
    d = r1 @ c2
    e = d2 @ c2
    den = a * c - b * b
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    s1 = (d * c - b * e) / den
    s2 = (b * d - a * e) / den
    X = 0.5 * (s1[:, None] * r1 + (c2 + s2[:, None] * d2))
    cosang = np.clip(np.einsum("ij,ij->i", r1, d2), -1.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    valid = (s1 > 0) & (s2 > 0)
    ang = np.where(valid, ang, 0.0)
    return X, ang


def _reproj_error(intr1: Intrinsics, intr2: Intrinsics, p1, p2, X1, R, t) -> np.ndarray:
    X2 = X1 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.linalg.norm(intr1.project(X1) - p1, axis=1)
        e2 = np.linalg.norm(intr2.project(X2) - p2, axis=1)
    err = np.maximum(e1, e2)
    return np.where((X1[:, 2] > 0) & (X2[:, 2] > 0), err, np.inf)


def estimate_two_view(
    f1: Features,
    f2: Features,
    intr1: Intrinsics,
    intr2: Intrinsics,
    matches: np.ndarray,
    max_error_px: float = 1.5,
    min_inliers: int = 30,
    min_tri_angle_deg: float = 1.0,
    seed: int = 0,
) -> TwoViewGeometry:
    """Relative pose with both views' intrinsics held fixed; drops degenerate pairs with a reason.

    `max_error_px` is the RANSAC threshold in pixels (tangent Sampson error); intrinsics must be at
    the resolution of the features.
    """
    import pycolmap

    n = int(len(matches))
    if n < min_inliers:
        return TwoViewGeometry(False, f"too few matches ({n} < {min_inliers})", num_matches=n)
    p1 = f1.keypoints[matches[:, 0]]
    p2 = f2.keypoints[matches[:, 1]]
    cam1 = intr1.to_pycolmap()
    cam2 = intr2.to_pycolmap()
    q1 = p1 + COLMAP_PIXEL_OFFSET
    q2 = p2 + COLMAP_PIXEL_OFFSET
    ropts = pycolmap.RANSACOptions()
    ropts.max_error = float(max_error_px)
    ropts.confidence = 0.9999
    ropts.min_num_trials = 200
    ropts.max_num_trials = 20000
    ropts.random_seed = int(seed)
    try:
        res = pycolmap.estimate_relative_pose(cam1, q1, cam2, q2, ropts)
    except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeError on degenerate input
        return TwoViewGeometry(False, f"relative pose estimation failed ({exc})", num_matches=n)
    if res is None:
        return TwoViewGeometry(False, "no essential matrix found", num_matches=n)
    mask = np.asarray(res["inlier_mask"], dtype=bool).reshape(-1)
    pose = res["cam2_from_cam1"]
    if int(mask.sum()) >= 8:
        try:
            refined = pycolmap.refine_relative_pose(pose, cam1, q1, cam2, q2, mask)
            if refined is not None and "cam2_from_cam1" in refined:
                pose = refined["cam2_from_cam1"]
        except Exception as exc:  # noqa: BLE001
            logger.debug("relative pose refinement failed: %s", exc)
    M = pose.matrix()
    R, t = np.asarray(M[:, :3], float), np.asarray(M[:, 3], float)
    nt = float(np.linalg.norm(t))
    if nt < 1e-12:
        return TwoViewGeometry(False, "zero baseline", num_matches=n)
    t = t / nt
    # Inliers by reprojection of triangulated points, cheirality, then degeneracy checks.
    r1, r2 = unit_rays(intr1, p1), unit_rays(intr2, p2)
    X, ang = triangulate_rays(r1, r2, R, t)
    err = _reproj_error(intr1, intr2, p1, p2, X, R, t)
    inl = mask & (err < 2.0 * max_error_px)
    ninl = int(inl.sum())
    if ninl < min_inliers:
        return TwoViewGeometry(False, f"too few inliers ({ninl} < {min_inliers})", R=R, t=t, num_matches=n,
                               num_inliers=ninl)
    med_ang = float(np.median(ang[inl]))
    med_err = float(np.median(err[inl]))
    if med_ang < min_tri_angle_deg:
        # homography check distinguishes pure rotation from a small baseline
        return TwoViewGeometry(
            False,
            f"degenerate baseline (median triangulation angle {med_ang:.2f} deg < {min_tri_angle_deg}; "
            "pure rotation or too little camera motion)",
            R=R, t=t, num_matches=n, num_inliers=ninl, median_tri_angle_deg=med_ang, median_error_px=med_err,
        )
    return TwoViewGeometry(True, "", R, t, matches[inl], n, ninl, med_ang, med_err)
