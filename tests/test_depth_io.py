"""depth.io / depth.api: reading user depth (.npy, 16-bit PNG with a scale, .pfm), validation,
depth.estimate, and the KITTI LiDAR projection checked against the dataset's labels."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import depth
from calib.camera import Intrinsics
from depth.api import DepthResult
from depth.io import (
    DepthReadError,
    kitti_lidar_depth,
    kitti_lidar_points,
    read_depth,
    read_kitti_calib,
    read_pfm,
    validate_depth,
    write_pfm,
)


def test_npy_metres_and_invalid_values(tmp_path):
    d = np.full((6, 8), 2.5)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = np.nan, np.inf, 0.0, -1.0
    np.save(tmp_path / "d.npy", d)
    out, valid = read_depth(tmp_path / "d.npy", expected_size=(8, 6))
    assert out.dtype == np.float32 and out.shape == (6, 8)
    assert valid.sum() == 48 - 4 and not valid[[0, 1, 2, 3], [0, 1, 2, 3]].any()
    assert (out[~valid] == 0).all() and np.allclose(out[valid], 2.5)
    with pytest.raises(DepthReadError, match="8x6 but the image is 9x6"):
        read_depth(tmp_path / "d.npy", expected_size=(9, 6))
    np.save(tmp_path / "bad.npy", np.full((4, 4), np.nan))
    with pytest.raises(DepthReadError, match="no valid pixel"):
        read_depth(tmp_path / "bad.npy")
    np.save(tmp_path / "rgb.npy", np.ones((4, 4, 3)))
    with pytest.raises(DepthReadError, match="single-channel"):
        read_depth(tmp_path / "rgb.npy")


def test_png16_scales(tmp_path):
    raw = np.array([[1000, 2500, 0], [65535, 1, 12345]], np.uint16)
    Image.fromarray(raw).save(tmp_path / "mm.png")
    d, valid = read_depth(tmp_path / "mm.png")  # default: millimetres
    assert np.allclose(d, raw / 1000.0) and valid.sum() == 5
    d, _ = read_depth(tmp_path / "mm.png", depth_scale=256.0)  # KITTI depth PNGs
    assert np.allclose(d, raw / 256.0)
    Image.fromarray(np.full((3, 3), 7, np.uint8)).save(tmp_path / "u8.png")
    with pytest.raises(DepthReadError, match="8-bit"):
        read_depth(tmp_path / "u8.png")
    Image.fromarray(np.zeros((3, 3, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(DepthReadError, match="colour image"):
        read_depth(tmp_path / "rgb.png")
    with pytest.raises(DepthReadError, match="positive"):
        read_depth(tmp_path / "mm.png", depth_scale=0.0)


def test_pfm_round_trip_and_errors(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4) + 1.0  # rows differ: catches flipped order
    write_pfm(tmp_path / "d.pfm", a)
    assert np.array_equal(read_pfm(tmp_path / "d.pfm"), a)
    d, valid = read_depth(tmp_path / "d.pfm")
    assert np.array_equal(d, a) and valid.all()
    # a big-endian colour PFM written by hand
    rgb = np.random.default_rng(0).random((2, 3, 3)).astype(">f4")
    (tmp_path / "c.pfm").write_bytes(b"PF\n3 2\n1.0\n" + np.flipud(rgb).tobytes())
    assert np.allclose(read_pfm(tmp_path / "c.pfm"), rgb)
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 3\n-1.0\n" + b"\0" * 20)
    with pytest.raises(DepthReadError, match="truncated"):
        read_depth(tmp_path / "short.pfm")
    (tmp_path / "no.pfm").write_bytes(b"P6\n1 1\n255\n\0\0\0")
    with pytest.raises(DepthReadError, match="not a PFM"):
        read_depth(tmp_path / "no.pfm")


def test_missing_empty_and_unsupported(tmp_path):
    with pytest.raises(DepthReadError, match="does not exist"):
        read_depth(tmp_path / "none.npy")
    (tmp_path / "empty.npy").write_bytes(b"")
    with pytest.raises(DepthReadError, match="empty"):
        read_depth(tmp_path / "empty.npy")
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(DepthReadError, match="unsupported depth format"):
        read_depth(tmp_path / "d.exr")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(DepthReadError, match="cannot read"):
        read_depth(tmp_path / "junk.npy")
    with pytest.raises(ValueError):
        validate_depth(np.zeros((0, 3)))


def test_estimate_from_file_and_errors(tmp_path):
    img = np.zeros((6, 8, 3), np.float32)
    cam = Intrinsics.centred(10.0, 8, 6)
    np.save(tmp_path / "d.npy", np.full((6, 8), 3.0))
    res = depth.estimate(img, cam, depth_file=tmp_path / "d.npy")
    assert isinstance(res, DepthResult) and res.valid.all() and res.source.startswith("file:")
    assert res.points().shape == (48, 3) and np.allclose(res.points()[:, 2], 3.0)
    info = res.to_json()
    assert info["units"] == "metres" and info["depth_median"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="no depth UNet found"):  # the DM-Calib model needs its weights
        depth.estimate(img, cam, weights=tmp_path)
    with pytest.raises(ValueError, match="no depth source"):
        depth.estimate(img, cam)
    with pytest.raises(ValueError, match="not both"):
        depth.estimate(img, cam, depth_file=tmp_path / "d.npy", weights=tmp_path)
    with pytest.raises(ValueError, match="intrinsics are for"):
        depth.estimate(np.zeros((5, 8, 3)), cam, depth_file=tmp_path / "d.npy")
    with pytest.raises(DepthReadError, match="8x6 but the image is 8x5"):
        depth.estimate(np.zeros((5, 8, 3)), None, depth_file=tmp_path / "d.npy")


def test_kitti_lidar_depth_matches_labels(shared_datasets):
    root = shared_datasets / "kitti_object_3frames"
    shape = (370, 1224)
    velo, calib = root / "velodyne" / "000000.bin", root / "calib" / "000000.txt"
    uv, z, X = kitti_lidar_points(velo, calib, shape)
    assert 18_000 < len(z) < 20_500 and 4.0 < z.min() and z.max() < 80.0
    # X is in the rectified camera-0 frame; depth = (P2 X)[2] = X_z + P2[2, 3]
    P2 = read_kitti_calib(calib)["P2"]
    assert np.allclose(z, X[:, 2] + P2[2, 3], atol=1e-9)
    d = kitti_lidar_depth(velo, calib, shape)
    assert d.shape == shape and 18_000 < (d > 0).sum() <= len(z)
    # README check: LiDAR depth in the labelled pedestrian box of 000000 vs the label's Z = 8.41 m
    fields = (root / "label_2" / "000000.txt").read_text().split()
    x1, y1, x2, y2 = (float(v) for v in fields[4:8])
    box = d[int(y1):int(y2), int(x1):int(x2)]
    assert fields[0] == "Pedestrian"
    assert abs(np.percentile(box[box > 0], 25) - 8.41) < 0.15
