"""Manhattan line terms of the multi-view self-calibration: the shared world frame of three orthogonal
directions, the assignment of each image's line segments to its axes and their per-group sigmas."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.geometry import camera_matrices
from calib.multiview.reconstruction import Reconstruction

if TYPE_CHECKING:
    from calib.vanishing import VanishingResult


def manhattan_frame(rec: Reconstruction, lines: dict[int, "VanishingResult"]) -> np.ndarray | None:
    """World directions of the vanishing-point candidates of all registered images, clustered on
    the sphere; the strongest orthogonal pair (within 6 deg) defines world_from_manhattan
    (columns = axes)."""
    dirs, wts = [], []
    for i, vr in lines.items():
        if not rec.registered[i]:
            continue
        total = sum(float(m.sum()) for _, m in vr.candidates) or 1.0
        Kinv = np.linalg.inv(camera_matrices(rec.f[i], rec.c[i]))
        for v, m in vr.candidates:
            d = rec.R[i].T @ (Kinv @ v)
            dirs.append(d / np.linalg.norm(d))
            wts.append(float(m.sum()) / total)
    if len(dirs) < 2:
        return None
    order = np.argsort(-np.asarray(wts))
    clusters: list[list[Any]] = []  # [weighted sum of directions, weight]
    cos_join = math.cos(math.radians(4.0))
    for k in order:
        d, w = dirs[k], wts[k]
        for cl in clusters:
            mean = cl[0] / np.linalg.norm(cl[0])
            dot = float(mean @ d)
            if abs(dot) > cos_join:
                cl[0] = cl[0] + w * (d if dot > 0 else -d)
                cl[1] += w
                break
        else:
            clusters.append([w * d, w])
    axes = [(cl[0] / np.linalg.norm(cl[0]), cl[1]) for cl in clusters]
    best = None
    sin_orth = math.sin(math.radians(6.0))
    for a in range(len(axes)):
        for b in range(a + 1, len(axes)):
            if abs(float(axes[a][0] @ axes[b][0])) < sin_orth:
                score = axes[a][1] + axes[b][1]
                if best is None or score > best[0]:
                    best = (score, a, b)
    if best is None:
        return None
    u = axes[best[1]][0]
    v = axes[best[2]][0]
    v = v - (u @ v) * u
    v /= np.linalg.norm(v)
    return np.column_stack([u, v, np.cross(u, v)])


def assign_segments(
    R_cam: np.ndarray, f: float, c: np.ndarray, R_M: np.ndarray, vr: "VanishingResult", angle_deg: float,
    loose: bool, loose_deg: float = 40.0,
) -> np.ndarray:
    """Manhattan axis (0..2) or -1 for each segment of one image. `loose`: match whole
    vanishing-point candidates to the predicted axes (within `loose_deg`, one candidate per axis);
    else test each segment against the predicted vanishing points (within `angle_deg`)."""
    from calib.vanishing import _segment_geometry, _sin_angle

    K = camera_matrices(f, c)
    axes_cam = R_cam @ R_M  # columns: Manhattan axes in the camera frame
    seg = vr.segments
    out = -np.ones(0 if seg is None else len(seg), dtype=int)
    if seg is None or len(seg) == 0:
        return out
    if loose:
        Kinv = np.linalg.inv(K)
        taken: dict[int, float] = {}
        for v, m in vr.candidates:
            u = Kinv @ v
            u /= np.linalg.norm(u)
            cosang = np.abs(u @ axes_cam)
            k = int(np.argmax(cosang))
            ang = math.degrees(math.acos(min(1.0, float(cosang[k]))))
            if ang < loose_deg and (k not in taken or taken[k] > ang):
                out[out == k] = -1
                out[m] = k
                taken[k] = ang
        return out
    _, mid, direction, _ = _segment_geometry(seg)
    vps = (K @ axes_cam).T
    sin = _sin_angle(vps, mid, direction)
    best = np.argmin(sin, axis=0)
    ok = sin[best, np.arange(sin.shape[1])] < math.sin(math.radians(angle_deg))
    out[ok] = best[ok]
    return out


def line_sigmas(seg: np.ndarray, cams: np.ndarray, axes: np.ndarray, base: float, vp_sigma: float) -> np.ndarray:
    """Per-segment sigma (px): `base` inflated per (image, axis) group so that a group never
    claims a vanishing direction more precisely than `vp_sigma` (radians) - the errors of one
    group's segments are correlated (masonry, slightly non-orthogonal structures)."""
    half = 0.5 * np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    out = np.full(len(seg), base)
    for key in set(zip(cams.tolist(), axes.tolist())):
        sel = (cams == key[0]) & (axes == key[1])
        n_g = int(sel.sum())
        sigma_theta = base / max(float(np.median(half[sel])), 1.0)
        out[sel] = base * math.sqrt(1.0 + n_g * (vp_sigma / sigma_theta) ** 2)
    return out
