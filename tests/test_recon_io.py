"""recon.io: coloured PLY, GLB, cameras.json and depth writers, read back by other libraries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon.io import (
    POSE_CONVENTION,
    camera_frustum_lines,
    cameras_json,
    depth_to_color,
    read_cameras_json,
    read_ply,
    write_depth,
    write_glb,
    write_ply,
)


@pytest.fixture()
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    return pts, cols


def test_ply_header_and_roundtrip(tmp_path, cloud):
    pts, cols = cloud
    path = write_ply(tmp_path / "p.ply", pts, cols)
    head = path.read_bytes()[:400].decode("ascii", "replace")
    assert "format binary_little_endian 1.0" in head
    for prop in ("property float x", "property uchar red", "property uchar green", "property uchar blue"):
        assert prop in head
    back = read_ply(path)
    assert np.array_equal(back["points"], pts)
    assert np.array_equal(back["colors"], cols)
    assert path.stat().st_size == len(head.split("end_header\n")[0]) + len("end_header\n") + 500 * 15


def test_ply_colours_are_seen_by_trimesh_and_open3d(tmp_path, cloud):
    pts, cols = cloud
    normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    path = write_ply(tmp_path / "p.ply", pts, cols.astype(np.float32) / 255.0, normals=normals)
    import trimesh

    pc = trimesh.load(path)
    assert np.allclose(pc.vertices, pts, atol=1e-6)
    assert np.array_equal(np.asarray(pc.colors)[:, :3], cols)
    o3d = pytest.importorskip("open3d")
    cloud3d = o3d.io.read_point_cloud(str(path))
    assert cloud3d.has_colors() and cloud3d.has_normals()
    assert np.allclose(np.asarray(cloud3d.colors), cols / 255.0, atol=1e-6)
    assert np.allclose(np.asarray(cloud3d.points), pts, atol=1e-6)


def test_ply_rejects_bad_colours(tmp_path, cloud):
    with pytest.raises(ValueError, match="colors must be"):
        write_ply(tmp_path / "p.ply", cloud[0], cloud[1][:10])


def test_glb_holds_points_in_gltf_axes_and_cameras(tmp_path, cloud):
    import trimesh

    pts, cols = cloud
    cam = Intrinsics.centred(300, 320, 240)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    path = write_glb(tmp_path / "s.glb", pts, cols, cameras=[(np.eye(4), cam), (T, cam)])
    scene = trimesh.load(path)
    geoms = list(scene.geometry.values())
    pcs = [g for g in geoms if isinstance(g, trimesh.PointCloud)]
    assert len(pcs) == 1
    got = np.asarray(pcs[0].vertices)
    # OpenCV -> glTF: y and z flipped
    assert np.allclose(np.sort(got[:, 0]), np.sort(pts[:, 0]), atol=1e-5)
    assert np.allclose(np.sort(got[:, 1]), np.sort(-pts[:, 1]), atol=1e-5)
    assert len(geoms) >= 3  # points + 2 camera frusta


def test_frustum_geometry():
    cam = Intrinsics.centred(100, 200, 100)
    T = np.eye(4)
    segs = camera_frustum_lines(T, cam, 2.0)
    assert segs.shape == (9, 2, 3)
    assert np.allclose(segs[:4, 0], 0)  # apex at the centre
    assert np.allclose(segs[:4, 1, 2], 2.0)  # corners at depth 2
    assert np.allclose(np.abs(segs[:4, 1, 0]), 2.0 * 100 / 100)  # half width / f * depth


def test_cameras_json_format_and_roundtrip(tmp_path):
    from pipelines._common import write_json

    cams = [Intrinsics(500, 501, 319.5, 239.5, 640, 480), Intrinsics.centred(300, 320, 240)]
    poses = [np.eye(4), np.diag([1.0, -1.0, -1.0, 1.0])]
    doc = cameras_json(["a.png", "b.png"], cams, poses, ["given", "exif"], metric=True, skipped={"c.png": "duplicate"})
    assert doc["pose_convention"] == POSE_CONVENTION
    assert doc["units"] == "metres"
    assert doc["images"]["a.png"]["source"] == "given"
    assert set(doc["images"]["a.png"]["intrinsics"]) == {"fx", "fy", "cx", "cy", "width", "height"}
    assert doc["skipped"] == {"c.png": "duplicate"}
    write_json(tmp_path / "cameras.json", doc)
    poses_back, cams_back = read_cameras_json(tmp_path / "cameras.json")
    assert cams_back["a.png"] == cams[0]
    assert np.array_equal(poses_back["b.png"], poses[1])
    assert json.loads((tmp_path / "cameras.json").read_text())["images"]["b.png"]["cam_to_world"][1][1] == -1.0


def test_depth_writer(tmp_path):
    import cv2

    d = np.linspace(1, 5, 12 * 16, dtype=np.float32).reshape(12, 16)
    d[0, 0] = np.nan
    d[1, 1] = -1
    npy, png = write_depth(tmp_path / "depth", "view", d)
    back = np.load(npy)
    assert back.dtype == np.float32 and back.shape == (12, 16)
    assert back[0, 0] == 0 and back[1, 1] == 0 and back[5, 5] == pytest.approx(d[5, 5])
    img = cv2.imread(str(png))
    assert img.shape == (12, 16, 3)
    assert (img[0, 0] == 0).all()
    vis = depth_to_color(d)
    assert vis.dtype == np.uint8 and vis[6, 6].any()


def test_no_temporary_files_left(tmp_path, cloud):
    write_ply(tmp_path / "p.ply", *cloud)
    write_depth(tmp_path, "d", np.ones((4, 4), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npy", "d.png", "p.ply"]
