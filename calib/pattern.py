"""Classical calibration from a chessboard or ChArUco image set (OpenCV), the reference users expect.

All images are assumed to come from one camera (one focal length). Chessboard corners are found
with `cv2.findChessboardCorners` + `cornerSubPix` (11x11 window, as OpenCV's tutorial), falling
back to `findChessboardCornersSB`; ChArUco corners with `cv2.aruco.CharucoDetector`. The camera
is solved by `cv2.calibrateCamera` (k1, k2, p1, p2, k3). Views whose own reprojection error is an
outlier (> `outlier_factor` x the median view and > 0.5 px: a blurred or mis-detected board) are
dropped once and the camera is solved again. OpenCV's corner coordinates follow the project's
pixel convention (pixel centres at integer coordinates).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics
from calib.image_io import to_gray_uint8

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: squares (columns, rows), square and marker side (same unit), ArUco dictionary."""

    squares: tuple[int, int] = (7, 5)
    square_length: float = 0.04
    marker_length: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def board(self):
        import cv2

        name = self.dictionary.upper()
        if not hasattr(cv2.aruco, name):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50, DICT_5X5_100)")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_length, self.marker_length, dictionary)


@dataclass
class PatternResult:
    """Outcome of `calibrate_pattern`.

    intrinsics: pinhole part at the images' size; distortion: (k1, k2, p1, p2, k3) (OpenCV model).
    rms_px: RMS reprojection error over all corners of the used views; per_view_rms_px: {index: px}.
    used / rejected: image indices (rejected with the reason).
    """

    intrinsics: Intrinsics | None
    distortion: np.ndarray
    rms_px: float
    used: list[int]
    rejected: dict[int, str] = field(default_factory=dict)
    per_view_rms_px: dict[int, float] = field(default_factory=dict)
    board: str = "chessboard"

    @property
    def confidence(self) -> float:
        """High for a well-covered, low-error calibration: min(1, views/6) / (1 + rms²)."""
        if self.intrinsics is None:
            return 0.0
        coverage = min(1.0, len(self.used) / 6.0)
        return float(coverage / (1.0 + (self.rms_px / 1.0) ** 2))

    def to_json(self) -> dict[str, Any]:
        return {
            "board": self.board,
            "intrinsics": None if self.intrinsics is None else self.intrinsics.to_dict(),
            "distortion_k1_k2_p1_p2_k3": np.asarray(self.distortion).tolist(),
            "rms_px": self.rms_px,
            "per_view_rms_px": {str(k): v for k, v in self.per_view_rms_px.items()},
            "used": self.used,
            "rejected": {str(k): v for k, v in self.rejected.items()},
            "confidence": self.confidence,
        }


def find_chessboard(gray: np.ndarray, pattern_size: tuple[int, int]) -> np.ndarray | None:
    """(N, 2) float32 sub-pixel inner-corner positions, or None when the board is not found.

    gray: (H, W) float32 in [0, 1] or uint8; pattern_size: inner corners (columns, rows).
    """
    import cv2

    g8 = to_gray_uint8(gray)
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


def find_charuco(gray: np.ndarray, spec: CharucoSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """(object points (N, 3), image points (N, 2)) of the detected ChArUco corners, or None when
    fewer than 6 non-collinear corners are found."""
    import cv2

    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(to_gray_uint8(gray))
    if corners is None or ids is None or len(corners) < 6:
        return None
    if board.checkCharucoCornersCollinear(ids):
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def calibrate_pattern(
    images: Sequence[Any],
    pattern_size: tuple[int, int] = (9, 6),
    square_size: float = 1.0,
    fix_aspect: bool = False,
    charuco: CharucoSpec | None = None,
    outlier_factor: float = 3.0,
    min_views: int = 3,
    fix_distortion: bool = False,
) -> PatternResult:
    """Calibrate one camera from chessboard (default) or ChArUco (`charuco=CharucoSpec(...)`) views.

    images: paths, LoadedImages or arrays, all of the same size. pattern_size: chessboard inner
    corners (columns, rows). square_size: board square in any unit (poses only; K does not depend
    on it). Needs `min_views` views with a detected board; otherwise intrinsics is None.
    fix_distortion: solve a pinhole camera without distortion (for undistorted images).
    """
    import cv2

    from calib.image_io import ImageReadError, as_rgb_float, rgb_to_gray

    board = np.zeros((pattern_size[0] * pattern_size[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : pattern_size[0], 0 : pattern_size[1]].T.reshape(-1, 2) * square_size
    kind = "charuco" if charuco is not None else "chessboard"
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
        if charuco is not None:
            found = find_charuco(gray, charuco)
            if found is None:
                rejected[k] = "no ChArUco board found (fewer than 6 non-collinear corners)"
                continue
            obj, corners = found
        else:
            corners = find_chessboard(gray, pattern_size)
            if corners is None:
                rejected[k] = f"no {pattern_size[0]}x{pattern_size[1]} chessboard found"
                continue
            obj = board
        object_points.append(obj)
        image_points.append(corners)
        used.append(k)
    if size is None or len(used) < min_views:
        logger.warning("pattern calibration needs >= %d views with a detected board; got %d", min_views, len(used))
        return PatternResult(None, np.zeros(5), float("nan"), used, rejected, board=kind)
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect else 0
    if fix_distortion:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3

    def solve(views: list[int]):
        sel = [used.index(v) for v in views]
        rms, K, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(
            [object_points[s] for s in sel], [image_points[s] for s in sel], size, None, None, flags=flags
        )
        return float(rms), K, dist, {v: float(e) for v, e in zip(views, per_view.ravel())}

    views = list(used)
    rms, K, dist, per_view = solve(views)
    median = float(np.median(list(per_view.values())))
    outliers = [v for v, e in per_view.items() if e > max(outlier_factor * median, 0.5)]
    if outliers and len(views) - len(outliers) >= max(min_views, 6):
        for v in outliers:
            rejected[v] = f"view reprojection error {per_view[v]:.2f} px > {outlier_factor:g}x the median ({median:.2f} px)"
        views = [v for v in views if v not in outliers]
        rms, K, dist, per_view = solve(views)
    cam = Intrinsics.from_K(K, size[0], size[1])
    logger.info("%s calibration from %d views: rms %.3f px", kind, len(views), rms)
    return PatternResult(cam, dist.reshape(-1)[:5], rms, views, rejected, per_view, kind)


def pattern_images_in(folder: str | Path) -> list[Path]:
    """The images of a calibration folder (its `images/` subfolder if present)."""
    from calib.image_io import list_images

    return list_images(folder)
