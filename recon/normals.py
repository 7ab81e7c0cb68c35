"""Surface normals in the camera frame (OpenCV axes: x right, y down, z forward; unit length,
facing the camera, so a surface seen head-on has n = (0, 0, -1)): from a depth map and the
intrinsics with discontinuity-aware differences, and conversion of predicted normal maps from
the common conventions.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

#: Default depth gate: a neighbour is used for a difference only when its depth differs by at
#: most this fraction of the pixel's depth (a slope of 87 deg at f = 500 px still passes; a
#: foreground/background jump does not).
DEFAULT_MAX_REL_JUMP = 0.05

#: Conventions of predicted normal maps -> per-axis sign flips to OpenCV camera-facing normals.
#: (x, y, z) of the source are multiplied by these signs (see reference/bini.md section 2).
CONVENTIONS: dict[str, tuple[float, float, float]] = {
    # OpenCV camera frame, facing the camera (Metric3D v2, MoGe / utils3d)
    "opencv": (1.0, 1.0, 1.0),
    "metric3d": (1.0, 1.0, 1.0),
    "moge": (1.0, 1.0, 1.0),
    # x right, y up, z towards the viewer (OpenGL camera, BiNI's normal-map PNGs)
    "opengl": (1.0, -1.0, -1.0),
    "bini": (1.0, -1.0, -1.0),
    # Omnidata (as 2D3DS): +X right, +Y down, +Z towards the viewer
    "omnidata": (1.0, 1.0, -1.0),
    # DSINE / StableNormal: a wall facing the camera is (0, 0, 1); all three axes flip
    "dsine": (-1.0, -1.0, -1.0),
    "stablenormal": (-1.0, -1.0, -1.0),
}


def _check_depth(depth: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    H, W = depth.shape
    if (intrinsics.width, intrinsics.height) != (W, H):
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the depth map is {W}x{H}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (H, W):
            raise ValueError(f"mask has shape {mask.shape}, depth is {H}x{W}")
        valid &= mask
    return np.where(valid, depth, 0.0), valid


def normals_from_depth(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    mask: np.ndarray | None = None,
    max_rel_jump: float = DEFAULT_MAX_REL_JUMP,
) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a z-depth map -> ((H, W, 3) float32 camera-frame normals, (H, W) bool valid).

    Tangents along u and v come from the back-projected points P = d K^-1 [u, v, 1]. A neighbour
    counts only when its depth is valid and within `max_rel_jump` (relative) of the pixel's, so
    differences never straddle a depth discontinuity (no grazing normals at jumps): central
    differences where both neighbours count, one-sided where one does, invalid where neither
    does on an axis. Normals are flipped to face the camera (n . P < 0). Depth <= 0, NaN, inf
    and pixels outside `mask` are invalid; invalid normals are 0.
    """
    if not (np.isfinite(max_rel_jump) and max_rel_jump > 0):
        raise ValueError(f"max_rel_jump must be positive, got {max_rel_jump}")
    d, valid = _check_depth(depth, intrinsics, mask)
    P = intrinsics.pixel_rays() * d[..., None]

    def tangent(axis: int) -> tuple[np.ndarray, np.ndarray]:
        """Tangent along `axis` (1 = u/columns, 0 = v/rows) and where it exists."""
        def shifted(a, step):
            out = np.zeros_like(a)
            src = [slice(None)] * a.ndim
            dst = [slice(None)] * a.ndim
            if step > 0:
                src[axis], dst[axis] = slice(1, None), slice(None, -1)
            else:
                src[axis], dst[axis] = slice(None, -1), slice(1, None)
            out[tuple(dst)] = a[tuple(src)]
            return out

        d_next, d_prev = shifted(d, +1), shifted(d, -1)
        v_next, v_prev = shifted(valid, +1), shifted(valid, -1)
        with np.errstate(invalid="ignore"):
            ok_next = valid & v_next & (np.abs(d_next - d) <= max_rel_jump * d)
            ok_prev = valid & v_prev & (np.abs(d - d_prev) <= max_rel_jump * d)
        P_next, P_prev = shifted(P, +1), shifted(P, -1)
        forward = P_next - P
        backward = P - P_prev
        both = (ok_next & ok_prev)[..., None]
        t = np.where(both, 0.5 * (forward + backward), np.where(ok_next[..., None], forward, backward))
        return t, ok_next | ok_prev

    t_u, ok_u = tangent(1)
    t_v, ok_v = tangent(0)
    n = np.cross(t_v, t_u)  # y x x = -z: camera-facing for a fronto-parallel plane
    length = np.linalg.norm(n, axis=-1)
    ok = valid & ok_u & ok_v & (length > 0)
    n = np.where(ok[..., None], n / np.where(length > 0, length, 1.0)[..., None], 0.0)
    flip = (n * P).sum(axis=-1) > 0
    n[flip] *= -1.0
    return n.astype(np.float32), ok


def convert_normals(
    normals: np.ndarray, convention: str = "opencv", intrinsics: Intrinsics | None = None
) -> np.ndarray:
    """A normal map (H, W, 3) in `convention` (see CONVENTIONS) -> OpenCV camera-facing unit
    normals, float32; zero-length or non-finite entries become 0. With `intrinsics`, the
    orientation is checked (mean n . ray must be negative) and a warning logged otherwise."""
    key = convention.lower()
    if key not in CONVENTIONS:
        raise ValueError(f"unknown normal convention {convention!r}; expected one of {sorted(CONVENTIONS)}")
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[2] != 3:
        raise ValueError(f"normals must be an (H, W, 3) array, got shape {n.shape}")
    n = n * np.asarray(CONVENTIONS[key])
    with np.errstate(invalid="ignore"):
        length = np.linalg.norm(n, axis=-1)
        ok = np.isfinite(length) & (length > 1e-6)
    n = np.where(ok[..., None], n / np.where(ok, length, 1.0)[..., None], 0.0)
    if intrinsics is not None and ok.any():
        rays = intrinsics.pixel_rays()
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        facing = float((n * rays).sum(axis=-1)[ok].mean())
        if facing >= 0:
            logger.warning(
                "normals converted from %r face away from the camera on average (mean n.ray = %.2f); "
                "is the convention right?", convention, facing,
            )
    return n.astype(np.float32)


def decode_normal_image(image: np.ndarray) -> np.ndarray:
    """Encoded normal image -> components in [-1, 1]: uint8 v / 255 * 2 - 1, uint16 v / 65535 * 2 - 1,
    floats in [0, 1] 2 v - 1; floats with negative values are taken as already decoded."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] < 3:
        raise ValueError(f"a normal image must be (H, W, 3), got shape {a.shape}")
    a = a[..., :3]
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0 * 2.0 - 1.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) / 65535.0 * 2.0 - 1.0
    a = a.astype(np.float64)
    finite = a[np.isfinite(a)]
    if finite.size and finite.min() < 0:
        return a
    return a * 2.0 - 1.0


def load_normal_map(path: str | Path, convention: str, intrinsics: Intrinsics | None = None) -> np.ndarray:
    """Read a normal map (.npy with components in [-1, 1], or an 8/16-bit image encoded as
    (n + 1) / 2) and convert it to OpenCV camera-facing normals (float32 (H, W, 3))."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        data = np.load(path, allow_pickle=False)
        if data.ndim != 3 or data.shape[2] != 3:
            raise ValueError(f"{path}: a normal map must be (H, W, 3), got {data.shape}")
        return convert_normals(data, convention, intrinsics)
    from calib.image_io import read_image

    img = read_image(path)  # float in [0, 1]; 16-bit PNGs keep their precision
    return convert_normals(decode_normal_image(img.rgb.astype(np.float64)), convention, intrinsics)


def orient_towards_camera(normals: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Flip normals that face away from the camera (n . ray > 0)."""
    n = np.array(normals, dtype=np.float32, copy=True)
    flip = (n * intrinsics.pixel_rays()).sum(axis=-1) > 0
    n[flip] *= -1.0
    return n
