"""recon.normals: normals from depth (exact on planes, no grazing normals at jumps) and
conversion of predicted normal maps."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon.normals import (
    convert_normals,
    decode_normal_image,
    load_normal_map,
    normals_from_depth,
    orient_towards_camera,
)


def _plane_depth(cam: Intrinsics, z0: float, sx: float, sy: float) -> np.ndarray:
    """z-depth of the plane Z = z0 + sx X + sy Y."""
    rays = cam.pixel_rays()
    return z0 / (1.0 - sx * rays[..., 0] - sy * rays[..., 1])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.clip((a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)), -1, 1)
    return np.degrees(np.arccos(cos))


def test_plane_normal_is_exact():
    cam = Intrinsics.centred(80.0, 64, 48)
    sx, sy = 0.4, -0.25
    n, ok = normals_from_depth(_plane_depth(cam, 2.0, sx, sy), cam)
    expected = np.array([sx, sy, -1.0]) / np.linalg.norm([sx, sy, -1.0])  # camera-facing: n_z < 0
    assert ok.all()
    assert _angle_deg(n[ok].astype(np.float64), expected).max() < 1e-3


def test_fronto_parallel_plane_faces_camera():
    cam = Intrinsics.centred(60.0, 32, 32)
    n, ok = normals_from_depth(np.full((32, 32), 3.0), cam)
    assert ok.all()
    assert np.abs(n[ok] - np.array([0, 0, -1.0])).max() < 1e-6


def test_step_has_no_grazing_normals():
    """Two fronto-parallel planes at 2 m and 3 m: every pixel, including those next to the jump,
    keeps the exact normal (one-sided differences), none is tilted by the jump."""
    cam = Intrinsics.centred(70.0, 60, 40)
    depth = np.full((40, 60), 2.0)
    depth[:, 30:] = 3.0
    n, ok = normals_from_depth(depth, cam)
    assert ok.all()
    assert _angle_deg(n.astype(np.float64), np.array([0, 0, -1.0])).max() < 1e-4
    # without the gate (a huge tolerance) the jump columns get grazing normals
    n_bad, _ = normals_from_depth(depth, cam, max_rel_jump=10.0)
    assert _angle_deg(n_bad[:, 29:31].astype(np.float64), np.array([0, 0, -1.0])).min() > 60


def test_sphere_normals_accurate():
    cam = Intrinsics.centred(150.0, 96, 96)
    rays = cam.pixel_rays()
    C = np.array([0.0, 0.0, 3.0])
    a = (rays**2).sum(-1)
    b = -2 * rays @ C
    disc = b * b - 4 * a * (C @ C - 1.0)
    inside = disc > 0
    t = np.where(inside, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    n, ok = normals_from_depth(t, cam, inside)
    truth = rays * t[..., None] - C
    err = _angle_deg(n[ok].astype(np.float64), truth[ok])
    assert ok.sum() > 0.9 * inside.sum()
    interior = ok & (np.abs(truth[..., 2]) > 0.5)  # away from the grazing silhouette
    assert np.median(_angle_deg(n[interior].astype(np.float64), truth[interior])) < 0.2
    assert np.percentile(err, 90) < 3.0


def test_invalid_depth_gives_invalid_normals_and_bad_sizes_raise():
    cam = Intrinsics.centred(50.0, 20, 10)
    depth = np.full((10, 20), 2.0)
    depth[2, 3] = np.nan
    depth[5, 5] = 0.0
    depth[7, 12] = -1.0
    depth[0, 0] = np.inf
    n, ok = normals_from_depth(depth, cam)
    for r, c in ((2, 3), (5, 5), (7, 12), (0, 0)):
        assert not ok[r, c] and not n[r, c].any()
    assert ok.sum() == 200 - 4
    with pytest.raises(ValueError, match="intrinsics are for"):
        normals_from_depth(np.ones((11, 20)), cam)
    with pytest.raises(ValueError):
        normals_from_depth(np.ones((10, 20)), cam, max_rel_jump=0.0)


@pytest.mark.parametrize(
    "convention, source",
    [
        ("opencv", (0.3, 0.2, -0.9)),
        ("opengl", (0.3, -0.2, 0.9)),
        ("bini", (0.3, -0.2, 0.9)),
        ("omnidata", (0.3, 0.2, 0.9)),
        ("dsine", (-0.3, -0.2, 0.9)),
    ],
)
def test_convert_conventions(convention, source):
    expected = np.array([0.3, 0.2, -0.9]) / np.linalg.norm([0.3, 0.2, -0.9])
    n = convert_normals(np.broadcast_to(np.array(source), (4, 5, 3)), convention)
    assert np.abs(n - expected).max() < 1e-6


def test_convert_rejects_unknown_and_warns_on_wrong_orientation(caplog):
    with pytest.raises(ValueError, match="unknown normal convention"):
        convert_normals(np.zeros((2, 2, 3)), "nope")
    cam = Intrinsics.centred(20.0, 8, 8)
    away = np.broadcast_to(np.array([0, 0, 1.0]), (8, 8, 3))
    with caplog.at_level(logging.WARNING):
        convert_normals(away, "opencv", cam)
    assert "face away" in caplog.text
    fixed = orient_towards_camera(away, cam)
    assert np.allclose(fixed, [0, 0, -1.0])
    zero = convert_normals(np.zeros((3, 3, 3)), "opencv")
    assert not zero.any()


def test_decode_and_load_16bit_png(tmp_path):
    target = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])  # BiNI / OpenGL axes
    enc16 = np.round((target + 1) / 2 * 65535).astype(np.uint16)
    assert np.abs(decode_normal_image(np.broadcast_to(enc16, (2, 2, 3)).copy()) - target).max() < 1e-4
    enc8 = np.round((target + 1) / 2 * 255).astype(np.uint8)
    assert np.abs(decode_normal_image(np.broadcast_to(enc8, (2, 2, 3)).copy()) - target).max() < 1e-2
    # a 16-bit RGB PNG written via OpenCV (BGR order on disk)
    import cv2

    img = np.broadcast_to(enc16, (6, 7, 3)).copy()
    path = tmp_path / "n.png"
    cv2.imwrite(str(path), img[..., ::-1])
    n = load_normal_map(path, "bini")
    expected = np.array([target[0], -target[1], -target[2]])
    assert n.shape == (6, 7, 3)
    assert np.abs(n - expected).max() < 1e-4
    np.save(tmp_path / "n.npy", np.broadcast_to(target, (6, 7, 3)))
    assert np.abs(load_normal_map(tmp_path / "n.npy", "opengl") - expected).max() < 1e-6
