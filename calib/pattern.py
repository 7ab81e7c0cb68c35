"""Classical calibration from a chessboard image set (OpenCV), the reference users expect.

All images are assumed to come from one camera. Corners are found with
`cv2.findChessboardCornersSB` (falling back to `findChessboardCorners` + `cornerSubPix`) and the
camera is solved by `cv2.calibrateCamera` with k1, k2, p1, p2, k3. OpenCV's corner coordinates
follow the project's pixel convention (pixel centres at integer coordinates).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)


@dataclass
class PatternResult:
    """Outcome of `calibrate_pattern`.

    intrinsics: pinhole part at the images' size; distortion: (k1, k2, p1, p2, k3) (OpenCV model).
    rms_px: RMS reprojection error over all corners; used / rejected: image indices.
    """

    intrinsics: Intrinsics | None
    distortion: np.ndarray
    rms_px: float
    used: list[int]
    rejected: dict[int, str] = field(default_factory=dict)

    @property
    def confidence(self) -> float:
        if self.intrinsics is None:
            return 0.0
        coverage = min(1.0, len(self.used) / 6.0)
        return float(coverage / (1.0 + (self.rms_px / 1.0) ** 2))

    def to_json(self) -> dict[str, Any]:
        return {
            "intrinsics": None if self.intrinsics is None else self.intrinsics.to_dict(),
            "distortion_k1_k2_p1_p2_k3": np.asarray(self.distortion).tolist(),
            "rms_px": self.rms_px,
            "used": self.used,
            "rejected": {str(k): v for k, v in self.rejected.items()},
            "confidence": self.confidence,
        }


def find_chessboard(gray: np.ndarray, pattern_size: tuple[int, int]) -> np.ndarray | None:
    """(N, 2) float32 sub-pixel inner-corner positions, or None when the board is not found.

    gray: (H, W) float32 in [0, 1] or uint8.
    """
    import cv2

    g8 = gray if gray.dtype == np.uint8 else np.clip(np.round(gray * 255), 0, 255).astype(np.uint8)
    found, corners = cv2.findChessboardCorners(
        g8, pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        found, corners = cv2.findChessboardCornersSB(g8, pattern_size, flags=cv2.CALIB_CB_ACCURACY)
        if not found:
            return None
        return corners.reshape(-1, 2).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    corners = cv2.cornerSubPix(g8, corners, (11, 11), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float32)


def calibrate_pattern(
    images: Sequence[Any],
    pattern_size: tuple[int, int] = (9, 6),
    square_size: float = 1.0,
    fix_aspect: bool = False,
) -> PatternResult:
    """Calibrate one camera from chessboard views.

    images: paths, LoadedImages or arrays, all of the same size. pattern_size: inner corners
    (columns, rows). square_size: board square in any unit (poses only; K does not depend on it).
    Needs at least 3 views with a detected board; otherwise intrinsics is None.
    """
    import cv2

    from calib.image_io import ImageReadError, as_rgb_float, rgb_to_gray

    board = np.zeros((pattern_size[0] * pattern_size[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : pattern_size[0], 0 : pattern_size[1]].T.reshape(-1, 2) * square_size
    object_points, image_points, used = [], [], []
    rejected: dict[int, str] = {}
    size: tuple[int, int] | None = None
    for k, image in enumerate(images):
        try:
            gray = rgb_to_gray(as_rgb_float(image))
        except ImageReadError as exc:
            rejected[k] = str(exc)
            continue
        h, w = gray.shape
        if size is None:
            size = (w, h)
        elif size != (w, h):
            rejected[k] = f"image size {w}x{h} differs from the first image's {size[0]}x{size[1]}"
            continue
        corners = find_chessboard(gray, pattern_size)
        if corners is None:
            rejected[k] = f"no {pattern_size[0]}x{pattern_size[1]} chessboard found"
            continue
        object_points.append(board)
        image_points.append(corners)
        used.append(k)
    if size is None or len(used) < 3:
        logger.warning("pattern calibration needs >= 3 views with a detected board; got %d", len(used))
        return PatternResult(None, np.zeros(5), float("nan"), used, rejected)
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect else 0
    rms, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None, flags=flags)
    cam = Intrinsics.from_K(K, size[0], size[1])
    logger.info("pattern calibration from %d views: rms %.3f px", len(used), rms)
    return PatternResult(cam, dist.reshape(-1)[:5], float(rms), used, rejected)


def pattern_images_in(folder: str | Path) -> list[Path]:
    from calib.image_io import list_images

    return list_images(folder)
