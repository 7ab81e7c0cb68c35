"""export_single_view: coloured PLY point cloud, JSON summary, --mesh, --measure (KITTI LiDAR:
within 1 % of the LiDAR geometry), and clean errors for bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from calib.camera import Intrinsics
from pipelines.export_single_view import main
from recon.io import read_ply


def _scene(tmp_path, H=40, W=60, f=50.0):
    """Image, intrinsics JSON and the depth of a slanted plane with a step (metres)."""
    cam = Intrinsics.centred(f, W, H)
    rays = cam.pixel_rays()
    depth = 2.0 / (1 - 0.3 * rays[..., 0] - 0.1 * rays[..., 1])
    depth[:, W // 2:] *= 1.2
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = np.linspace(0, 255, W).astype(np.uint8)[None, :]
    rgb[..., 1] = np.linspace(0, 255, H).astype(np.uint8)[:, None]
    Image.fromarray(rgb).save(tmp_path / "img.png")
    (tmp_path / "K.json").write_text(json.dumps(cam.to_dict()))
    np.save(tmp_path / "d.npy", depth)
    return cam, depth, rgb


def test_point_cloud_and_measure(tmp_path, capsys):
    cam, depth, rgb = _scene(tmp_path)
    out = tmp_path / "cloud.ply"
    rc = main([str(tmp_path / "img.png"), "--intrinsics", str(tmp_path / "K.json"), "--depth",
               str(tmp_path / "d.npy"), "-o", str(out), "--measure", "3,4:50,30", "--measure", "10,10:10,11", "-q"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    p = cam.unproject(np.array([[3, 4], [50, 30], [10, 10], [10, 11]], float),
                      depth[[4, 30, 10, 11], [3, 50, 10, 10]])
    assert lines[0] == f"{np.linalg.norm(p[0] - p[1]):.4f} m"
    assert lines[1] == f"{np.linalg.norm(p[2] - p[3]):.4f} m"
    cloud = read_ply(out)
    assert cloud["points"].shape == (40 * 60, 3)
    expected = (cam.pixel_rays() * depth[..., None]).reshape(-1, 3)
    assert np.abs(cloud["points"] - expected).max() < 1e-5
    assert np.array_equal(cloud["colors"], rgb.reshape(-1, 3))
    header = out.read_bytes()[:400]
    assert b"binary_little_endian" in header and b"property uchar red" in header
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["points"] == 2400 and summary["intrinsics"]["source"].startswith("file:")
    assert summary["measurements"][0]["metres"] == pytest.approx(np.linalg.norm(p[0] - p[1]))
    # the output exists now: refused without --overwrite
    rc = main([str(tmp_path / "img.png"), "--intrinsics", str(tmp_path / "K.json"), "--depth",
               str(tmp_path / "d.npy"), "-o", str(out), "-q"])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err


def test_mesh_from_dense_depth(tmp_path):
    cam, depth, _ = _scene(tmp_path)
    out = tmp_path / "v.ply"
    rc = main([str(tmp_path / "img.png"), "--intrinsics", str(tmp_path / "K.json"), "--depth",
               str(tmp_path / "d.npy"), "-o", str(out), "--mesh", "-q"])
    assert rc == 0
    mesh = trimesh.load(tmp_path / "v_mesh.ply", process=False)
    assert len(mesh.vertices) == 40 * 60
    z = mesh.vertices[:, 2].reshape(40, 60)
    assert np.mean(np.abs(z - depth) / depth) < 5e-3
    # the step is cut, not bridged
    assert len(mesh.faces) <= 2 * 39 * 59 - 2 * 39
    glb = trimesh.load(tmp_path / "v_mesh.glb", force="mesh", process=False)
    assert np.allclose(glb.vertices[:, 1], -mesh.vertices[:, 1], atol=1e-5)


def _run_err(argv, capsys):
    rc = main(argv + ["-q"])
    return rc, capsys.readouterr().err


def test_bad_input_gives_clear_errors(tmp_path, capsys):
    cam, depth, _ = _scene(tmp_path)
    img, K = str(tmp_path / "img.png"), str(tmp_path / "K.json")
    out = str(tmp_path / "x.ply")
    np.save(tmp_path / "small.npy", depth[:-1])
    rc, err = _run_err([img, "--intrinsics", K, "--depth", str(tmp_path / "small.npy"), "-o", out], capsys)
    assert rc == 2 and "60x39 but the image is 60x40" in err
    holes = depth.copy()
    holes[5, 7] = np.nan
    np.save(tmp_path / "holes.npy", holes)
    rc, err = _run_err([img, "--intrinsics", K, "--depth", str(tmp_path / "holes.npy"), "-o", out,
                        "--measure", "7,5:20,20"], capsys)
    assert rc == 2 and "pixel (7, 5) has no valid depth" in err
    rc, err = _run_err([img, "--intrinsics", K, "--depth", str(tmp_path / "d.npy"), "-o", out,
                        "--measure", "7,5-20,20"], capsys)
    assert rc == 2 and "u1,v1:u2,v2" in err
    rc, err = _run_err([img, "--intrinsics", K, "--depth-weights", str(tmp_path), "-o", out], capsys)
    assert rc == 2 and "not available in this version yet" in err
    rc, err = _run_err([img, "--intrinsics", K, "-o", out], capsys)
    assert rc == 2 and "no depth source" in err
    sparse = np.zeros_like(depth)
    sparse[::7, ::7] = 2.0
    np.save(tmp_path / "sparse.npy", sparse)
    rc, err = _run_err([img, "--intrinsics", K, "--depth", str(tmp_path / "sparse.npy"), "-o", out, "--mesh"], capsys)
    assert rc == 2 and "dense depth" in err
    np.save(tmp_path / "nan.npy", np.full_like(depth, np.nan))
    rc, err = _run_err([img, "--intrinsics", K, "--depth", str(tmp_path / "nan.npy"), "-o", out], capsys)
    assert rc == 2 and "no valid pixel" in err
    (tmp_path / "Kbad.json").write_text(json.dumps({**cam.to_dict(), "width": 100}))
    rc, err = _run_err([img, "--intrinsics", str(tmp_path / "Kbad.json"), "--depth", str(tmp_path / "d.npy"),
                        "-o", out], capsys)
    assert rc == 2 and "aspect ratio" in err
    assert not list(tmp_path.glob("x*"))  # nothing half-written


def test_without_intrinsics_uses_calibrate(tmp_path, capsys):
    _scene(tmp_path)
    out = tmp_path / "auto.ply"
    rc, err = _run_err([str(tmp_path / "img.png"), "--depth", str(tmp_path / "d.npy"), "-o", str(out)], capsys)
    try:
        import calib.auto  # noqa: F401
    except ImportError:
        assert rc == 2 and "--intrinsics" in err
        return
    assert rc == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["intrinsics"]["width"] == 60 and summary["intrinsics"]["fx"] > 0


def test_kitti_measure_matches_lidar(shared_datasets, tmp_path, capsys):
    """Distances between LiDAR-covered pixels of KITTI 000000 match the LiDAR points' 3D
    distance within 1 % (the depth map stores each point at its nearest pixel centre)."""
    from depth.io import kitti_lidar_depth, kitti_lidar_points, read_kitti_calib

    root = shared_datasets / "kitti_object_3frames"
    image = root / "image_2" / "000000.png"
    velo, calib = root / "velodyne" / "000000.bin", root / "calib" / "000000.txt"
    shape = (370, 1224)
    P2 = read_kitti_calib(calib)["P2"]
    cam = Intrinsics(P2[0, 0], P2[1, 1], P2[0, 2], P2[1, 2], 1224, 370)
    (tmp_path / "K.json").write_text(json.dumps(cam.to_dict()))
    d = kitti_lidar_depth(velo, calib, shape)
    np.save(tmp_path / "lidar.npy", d)
    uv, z, X = kitti_lidar_points(velo, calib, shape)
    px = np.round(uv).astype(int)
    # pixels hit by exactly one point, and pairs far apart in the image
    flat = px[:, 1] * 1224 + px[:, 0]
    counts = np.bincount(flat, minlength=370 * 1224)
    single = np.flatnonzero(counts[flat] == 1)
    rng = np.random.default_rng(0)
    pairs = []
    while len(pairs) < 5:
        i, j = rng.choice(single, 2, replace=False)
        if np.linalg.norm(X[i] - X[j]) > 3.0:
            pairs.append((i, j))
    args = [str(image), "--intrinsics", str(tmp_path / "K.json"), "--depth", str(tmp_path / "lidar.npy"),
            "-o", str(tmp_path / "k.ply"), "-q"]
    for i, j in pairs:
        args += ["--measure", f"{px[i, 0]},{px[i, 1]}:{px[j, 0]},{px[j, 1]}"]
    assert main(args) == 0
    measured = [float(line.split()[0]) for line in capsys.readouterr().out.strip().splitlines()]
    truth = [float(np.linalg.norm(X[i] - X[j])) for i, j in pairs]
    assert len(measured) == 5
    assert np.max(np.abs(np.array(measured) - truth) / truth) < 0.01
    assert read_ply(tmp_path / "k.ply")["points"].shape[0] == int((d > 0).sum())


@pytest.mark.slow
def test_icl_nuim_dense_mesh(shared_datasets, tmp_path):
    """ICL-NUIM living-room frame (dense rendered depth, mm PNG): mesh through normals + BiNI
    keeps the metric depth (< 1 % mean relative change)."""
    root = shared_datasets / "icl_nuim_rgbd" / "open3d_testdata_5frames"
    color = root / "color" / "00000.jpg"
    depth_png = root / "depth" / "00000.png"
    cam = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    (tmp_path / "K.json").write_text(json.dumps(cam.to_dict()))
    rc = main([str(color), "--intrinsics", str(tmp_path / "K.json"), "--depth", str(depth_png),
               "-o", str(tmp_path / "icl.ply"), "--mesh", "-q"])
    assert rc == 0
    from depth.io import read_depth

    d, valid = read_depth(depth_png)
    mesh = trimesh.load(tmp_path / "icl_mesh.ply", process=False)
    assert len(mesh.vertices) == int(valid.sum())
    z = mesh.vertices[:, 2]
    assert np.mean(np.abs(z - d[valid]) / d[valid]) < 0.01
    assert len(mesh.faces) > 1.5 * valid.sum()
