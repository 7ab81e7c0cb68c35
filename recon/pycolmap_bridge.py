"""What recon.colmap and recon.refine share about pycolmap: pose conversions between our
camera-to-world 4x4 (OpenCV axes) and pycolmap's `Rigid3d` cam_from_world, and pycolmap's log level.

pycolmap is imported inside the functions (it is heavy).
"""

from __future__ import annotations

import contextlib

import numpy as np


def rigid_from_c2w(c2w: np.ndarray):
    """pycolmap.Rigid3d cam_from_world from a camera-to-world 4x4."""
    import pycolmap

    T = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
    R = T[:3, :3]
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise against rounding
    R = U @ Vt
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), T[:3, 3].copy())


def c2w_from_rigid(cam_from_world) -> np.ndarray:
    """Camera-to-world 4x4 from a pycolmap.Rigid3d cam_from_world."""
    M = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    T = np.eye(4)
    T[:3, :4] = M
    return np.linalg.inv(T)


def image_cam_from_world(image):
    """A pycolmap.Image's cam_from_world Rigid3d (a method in newer pycolmap, a property before)."""
    cfw = image.cam_from_world
    return cfw() if callable(cfw) else cfw


def quiet_pycolmap(level: int = 2) -> None:
    """Silence pycolmap's glog output below `level` (2 = errors only)."""
    try:
        import pycolmap

        pycolmap.logging.minloglevel = int(level)
    except (ImportError, AttributeError):  # pragma: no cover - older pycolmap
        pass


@contextlib.contextmanager
def pycolmap_log_level(level: int):
    """pycolmap's glog threshold at `level` inside the block (3 = fatal only), restored afterwards:
    for calls whose failure the caller reports in its own words (incremental mapping that finds no
    model logs an error line of its own on stderr). The threshold is process-wide: pycolmap calls in
    other threads meanwhile (the pipeline's self-calibrated peer runs in one) log at it too."""
    try:
        import pycolmap

        before = int(pycolmap.logging.minloglevel)
    except (ImportError, AttributeError):  # pragma: no cover - older pycolmap
        yield
        return
    pycolmap.logging.minloglevel = int(level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before
