"""Multi-view geometry shared by calibration, reconstruction, the sample data and the benchmarks:
pinhole camera matrices, linear (DLT) triangulation of points seen by several cameras, and look-at
camera poses.

Conventions: OpenCV camera axes (x right, y down, z forward); `world_to_cam` is the 3x4 matrix
[R | t] with x_cam = R X_world + t; normalised image coordinates are ((u - cx) / fx, (v - cy) / fy)
with OpenCV pixel centres at integer coordinates.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def camera_matrices(f: np.ndarray | float, c: np.ndarray) -> np.ndarray:
    """K of square-pixel pinhole cameras, (..., 3, 3): focals f (...) and principal points c (..., 2),
    pixels; a scalar f and a (2,) c give one (3, 3) K."""
    f = np.asarray(f, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    K = np.zeros(f.shape + (3, 3))
    K[..., 0, 0] = K[..., 1, 1] = f
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = c[..., 0], c[..., 1], 1.0
    return K


def triangulate_linear(points_normalised: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of T points, each observed by the same number L >= 2 of cameras.

    points_normalised: (T, L, 2) normalised image coordinates of the observations.
    world_to_cam: (T, L, 3, 4) [R | t] of the camera of each observation.
    Returns (T, 4) homogeneous world points: the right singular vector of the smallest singular
    value of each point's 2L x 4 system: first the rows x P_3 - P_1 of the L observations, then
    the rows y P_3 - P_2 (the row order only moves the result at rounding level, ~1e-12 relative;
    this one keeps the calibration's numbers as they were). Divide by the last coordinate; near
    zero means a point at infinity.
    """
    xn = np.asarray(points_normalised, dtype=np.float64)
    P = np.asarray(world_to_cam, dtype=np.float64)
    if xn.ndim != 3 or xn.shape[2] != 2 or P.shape != xn.shape[:2] + (3, 4):
        raise ValueError(f"triangulate_linear needs (T, L, 2) points and (T, L, 3, 4) cameras, "
                         f"got {xn.shape} and {P.shape}")
    n = xn.shape[0]
    rows_x = xn[..., 0:1] * P[..., 2, :] - P[..., 0, :]
    rows_y = xn[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    A = np.concatenate([rows_x, rows_y], axis=1)  # (T, 2L, 4)
    if n == 0:
        return np.zeros((0, 4))
    _, _, Vt = np.linalg.svd(A)
    return Vt[:, -1]


def triangulate_observations(points_normalised: list[np.ndarray], world_to_cam: list[np.ndarray],
                             min_w: float = 1e-12) -> np.ndarray:
    """Linear triangulation of points with different numbers of observations.

    points_normalised[k]: (L_k, 2) normalised coordinates of point k; world_to_cam[k]: (L_k, 3, 4).
    Returns (N, 3) world points, NaN where a point has fewer than 2 observations or its
    homogeneous coordinate is below `min_w` (at infinity). Points of equal length are solved
    together with `triangulate_linear`.
    """
    out = np.full((len(points_normalised), 3), np.nan)
    by_length: dict[int, list[int]] = {}
    for k, x in enumerate(points_normalised):
        if len(x) >= 2:
            by_length.setdefault(len(x), []).append(k)
    for idx in by_length.values():
        Xh = triangulate_linear(np.stack([points_normalised[k] for k in idx]), np.stack([world_to_cam[k] for k in idx]))
        ok = np.abs(Xh[:, 3]) > min_w
        out[np.asarray(idx)[ok]] = Xh[ok, :3] / Xh[ok, 3:4]
    return out


def pnp_cam_to_world(points_world: np.ndarray, pixels: np.ndarray, K: np.ndarray, threshold_px: float,
                     iterations: int, confidence: float, min_inliers: int) -> tuple[np.ndarray | None, int]:
    """Camera-to-world 4x4 (OpenCV axes) from 3-D/2-D correspondences: SQPnP in RANSAC (OpenCV),
    then Levenberg-Marquardt on the inliers. Returns (pose, inliers); the pose is None when RANSAC
    fails or finds fewer than `min_inliers`."""
    import cv2

    obj = np.ascontiguousarray(points_world, dtype=np.float64)
    img = np.ascontiguousarray(pixels, dtype=np.float64)
    try:
        found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=int(iterations),
                                                    reprojectionError=float(threshold_px),
                                                    confidence=float(confidence), flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None, 0
    n_inl = 0 if inl is None else len(inl)
    if not found or inl is None or n_inl < min_inliers:
        return None, n_inl
    idx = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    R_wc, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ tvec.reshape(3)
    return T, n_inl


def look_at(centre: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, -1.0, 0.0),
            roll: float = 0.0) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV camera axes) of a camera at `centre` looking at `target`.

    The camera's z axis points at the target, its x axis is horizontal (perpendicular to the world
    direction `up`; the default (0, -1, 0) suits worlds with y down, like OpenCV's camera frame), so
    image "up" (-y) leans towards `up`; then the camera turns by `roll` radians about its optical
    axis (R = R_look_at @ R_z(roll)). `up` must not be parallel to the viewing direction.
    """
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        R = R @ np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c
    return T
