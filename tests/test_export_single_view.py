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
    assert rc == 2 and "no depth UNet found" in err and "juneyoung9/DM-Calib" in err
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


def _tiny_dmcalib_weights(tmp_path):
    """A weights root with tiny calibration and depth UNets and a depth decoder, plus a tiny SD 2.1 base."""
    from safetensors.torch import save_file

    from tests import dm_tiny

    root = dm_tiny.write_weights_root(tmp_path / "weights", "calib/unet", seed=1)
    dm_tiny.write_weights_root(root, "depth_safe", seed=2)
    save_file({k: v.contiguous() for k, v in dm_tiny.tiny_vae(seed=5).decoder.state_dict().items()},
              str(root / "depth_safe" / "vae_decoder.safetensors"))
    return root, dm_tiny.write_base(tmp_path / "base")


def _known_camera_image_decoder(cam, res):
    """Stand-in for DMCalib.decode_latents: the 8-bit Camera Image of `cam` in the letterbox frame
    (a random tiny VAE decodes noise, whose fit is meaningless)."""
    import torch

    from calib.camera_image import encode, quantize_uint8
    from calib.dmcalib import letterbox_geometry

    _, (w2, h2), (left, _, top, _) = letterbox_geometry(cam.width, cam.height, res)
    frame = np.zeros((3, res, res), np.float32)
    frame[:, top:top + h2, left:left + w2] = quantize_uint8(encode(cam.resized_to(w2, h2))).transpose(2, 0, 1) / 255.0
    return lambda self, latents: torch.from_numpy(frame[None]).repeat(latents.shape[0], 1, 1, 1)


def test_tiny_dmcalib_model_end_to_end(tmp_path, capsys, monkeypatch):
    """--weights/--base alone: K from DM-Calib, depth from DMDepth; the cloud is their back-projection."""
    pytest.importorskip("diffusers")
    from calib.dmcalib import DMCalib
    from depth.dmdepth import DMDepth

    root, base = _tiny_dmcalib_weights(tmp_path)
    cam, _, rgb = _scene(tmp_path, H=24, W=32)
    res = 128  # --processing-res: small for CI (the released models run at 768)
    monkeypatch.setattr(DMCalib, "decode_latents", _known_camera_image_decoder(cam, res))
    out = tmp_path / "cloud.ply"
    rc = main([str(tmp_path / "img.png"), "--weights", str(root), "--base", str(base), "--steps", "2",
               "--ensemble", "1", "--domain", "indoor", "--processing-res", str(res), "-o", str(out), "-q"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["intrinsics"]["source"].startswith("dmcalib:")
    assert summary["depth"]["source"].startswith("dmcalib:") and summary["depth"]["domain"] == "indoor"
    K = Intrinsics.from_dict(summary["intrinsics"])
    assert (K.width, K.height) == (32, 24)
    np.testing.assert_allclose([K.fx, K.fy, K.cx, K.cy], [cam.fx, cam.fy, cam.cx, cam.cy], rtol=0.02, atol=0.2)
    expected = DMDepth.from_pretrained(root, base=base, max_side=res).estimate(rgb, K, domain="indoor")
    cloud = read_ply(out)
    pts = cloud["points"].astype(np.float64)
    assert len(pts) == int(expected.valid.sum())
    np.testing.assert_allclose(pts, expected.points(), rtol=1e-5, atol=1e-5)
    # geometry: z is the model's depth and each point projects back onto its pixel with K
    v, u = np.nonzero(expected.valid)
    np.testing.assert_allclose(pts[:, 2], expected.depth[v, u], rtol=1e-6)
    np.testing.assert_allclose(K.project(pts), np.c_[u, v], atol=1e-3)
    # with --intrinsics the given K is used and only the depth model runs
    out2 = tmp_path / "cloud2.ply"
    rc = main([str(tmp_path / "img.png"), "--intrinsics", str(tmp_path / "K.json"), "--weights", str(root),
               "--base", str(base), "--processing-res", str(res), "-o", str(out2), "-q"])
    assert rc == 0
    expected2 = DMDepth.from_pretrained(root, base=base, max_side=res).estimate(rgb, cam, domain="outdoor")
    np.testing.assert_allclose(read_ply(out2)["points"], expected2.points(), rtol=1e-5, atol=1e-5)
    rc, err = _run_err([str(tmp_path / "img.png"), "--weights", str(root), "--base", str(tmp_path / "nobase"),
                        "-o", str(tmp_path / "c3.ply")], capsys)
    assert rc == 2 and "Stable Diffusion 2.1 base folder does not exist" in err
