"""Chessboard / ChArUco calibration: exact on synthetic boards, outlier views dropped, within 3 px of
OpenCV's published result on its sample set."""

from __future__ import annotations

import numpy as np

from calib.camera import Intrinsics
from calib.pattern import CharucoSpec, calibrate_pattern


def _render_board(cam: Intrinsics, rvec, tvec, squares=(10, 7), square_px=40) -> np.ndarray:
    """Image of a planar chessboard (square size 1) seen by `cam` at pose (rvec, tvec)."""
    import cv2

    cols, rows = squares
    board = np.kron((np.indices((rows + 2, cols + 2)).sum(0) % 2).astype(np.float32), np.ones((square_px, square_px)))
    board = 0.15 + 0.7 * board
    # board pixel (x, y) -> board plane point ((x + 0.5) / square_px - 2, ...): inner corner (0, 0) at 2 squares in
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    H_plane = cam.K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float)])
    S = np.array([[1 / square_px, 0, 0.5 / square_px - 2], [0, 1 / square_px, 0.5 / square_px - 2], [0, 0, 1]])
    H = H_plane @ S
    return cv2.warpPerspective(board, H, (cam.width, cam.height), flags=cv2.INTER_AREA, borderValue=0.5)


POSES = [
    ([0.3, -0.2, 0.05], [-4.0, -2.5, 14.0]),
    ([-0.25, 0.3, -0.1], [-3.5, -3.0, 13.0]),
    ([0.1, 0.45, 0.2], [-4.5, -2.0, 15.0]),
    ([-0.4, -0.1, 0.3], [-3.0, -3.0, 12.5]),
    ([0.2, 0.2, -0.3], [-4.0, -2.0, 13.5]),
    ([0.05, -0.45, 0.1], [-3.5, -2.5, 14.5]),
]


def test_synthetic_board_recovers_K():
    cam = Intrinsics(520.0, 515.0, 322.4, 236.1, 640, 480)
    images = [_render_board(cam, r, t) for r, t in POSES]
    result = calibrate_pattern(images, pattern_size=(9, 6))
    assert result.intrinsics is not None and len(result.used) >= 5  # one pose may put the board partly outside
    est = result.intrinsics
    assert abs(est.fx - cam.fx) < 0.5 and abs(est.fy - cam.fy) < 0.5
    assert abs(est.cx - cam.cx) < 0.5 and abs(est.cy - cam.cy) < 0.5
    assert result.rms_px < 0.2


def test_too_few_boards_gives_no_intrinsics():
    blank = np.full((120, 160), 0.5, np.float32)
    result = calibrate_pattern([blank, blank])
    assert result.intrinsics is None and len(result.rejected) == 2 and result.confidence == 0.0



def _render_charuco(cam: Intrinsics, spec: CharucoSpec, rvec, tvec, px_per_unit=100) -> np.ndarray:
    import cv2

    board = spec.board()
    cols, rows = spec.squares
    margin = 20
    img = board.generateImage((cols * px_per_unit + 2 * margin, rows * px_per_unit + 2 * margin), marginSize=margin)
    img = img.astype(np.float32) / 255.0
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    H_plane = cam.K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float)])
    # board image pixel (x, y) -> board plane ((x - margin + 0.5) / px_per_unit * square, ...)
    s = spec.square_length / px_per_unit
    S = np.array([[s, 0, (0.5 - margin) * s], [0, s, (0.5 - margin) * s], [0, 0, 1]])
    return cv2.warpPerspective(img, H_plane @ S, (cam.width, cam.height), flags=cv2.INTER_AREA, borderValue=0.5)


def test_synthetic_charuco_recovers_K():
    cam = Intrinsics(600.0, 598.0, 318.0, 244.0, 640, 480)
    spec = CharucoSpec((7, 5), 1.0, 0.75, "DICT_5X5_100")
    images = [_render_charuco(cam, spec, r, [0.9 * t[0] + 0.5, 0.9 * t[1] + 0.8, 0.9 * t[2]]) for r, t in POSES]
    result = calibrate_pattern(images, charuco=spec, fix_distortion=True)
    assert result.board == "charuco" and len(result.used) == 6, result.rejected
    est = result.intrinsics
    # ChArUco saddle points on this resampled rendering carry ~0.2 px of noise
    assert abs(est.fx - cam.fx) < 2.0 and abs(est.fy - cam.fy) < 2.0
    assert abs(est.cx - cam.cx) < 2.0 and abs(est.cy - cam.cy) < 2.0
    assert result.rms_px < 0.3


def test_blurred_view_is_dropped_as_outlier():
    import cv2

    cam = Intrinsics(520.0, 515.0, 322.4, 236.1, 640, 480)
    images = [_render_board(cam, r, t) for r, t in POSES]
    # a seventh view whose corners are displaced: a mis-detected / smeared board
    bad = _render_board(cam, [0.15, 0.1, 0.0], [-4.0, -2.5, 13.0])
    warp = np.float32([[1, 0.04, 0], [0, 1, 0]])
    images.append(cv2.warpAffine(bad, warp, (640, 480), borderValue=0.5))
    result = calibrate_pattern(images + [images[0]], pattern_size=(9, 6))
    assert 6 in result.rejected and "reprojection error" in result.rejected[6]
    assert abs(result.intrinsics.fx - cam.fx) < 1.0


def test_opencv_chessboard_set_matches_published_result(shared_datasets):
    from pipelines.datasets import CHESSBOARD_PUBLISHED, load_chessboard

    ds = load_chessboard()
    result = calibrate_pattern([v.path for v in ds.views], pattern_size=(9, 6))
    est = result.intrinsics
    # all 13 boards are found; left02 (1.2 px view error, 6x the median) is dropped as an outlier
    assert len(result.used) == 12 and ds.views[1].name == "left02.jpg" and 1 in result.rejected
    for name in ("fx", "fy", "cx", "cy"):
        assert abs(getattr(est, name) - getattr(CHESSBOARD_PUBLISHED, name)) < 3.0, name
    assert result.rms_px < 0.3
