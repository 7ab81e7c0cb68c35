"""recon.colmap: COLMAP export read back by pycolmap, pose conversions, pycolmap SfM as peer."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon.colmap import (
    c2w_from_rigid,
    read_colmap_model,
    rigid_from_c2w,
    run_pycolmap_sfm,
    scene_to_reconstruction,
    write_colmap_model,
)
from tests.recon_synthetic import look_at, write_scene


def _rot_err_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def test_rigid_roundtrip():
    T = look_at([0.3, -0.2, 1.0], [1.0, 0.5, 5.0])
    rig = rigid_from_c2w(T)
    # cam_from_world maps the camera centre to the origin
    M = np.asarray(rig.matrix())
    assert np.allclose(M[:, :3] @ T[:3, 3] + M[:, 3], 0, atol=1e-12)
    assert np.allclose(c2w_from_rigid(rig), T, atol=1e-12)


def test_export_is_read_back_by_pycolmap(tmp_path):
    import pycolmap

    cams = [Intrinsics(500.0, 505.0, 319.5, 239.5, 640, 480), Intrinsics(300.0, 300.0, 150.25, 99.75, 301, 200)]
    poses = [look_at([0, 0, 0], [0, 0, 5]), look_at([1.0, 0.1, 0.2], [0, 0, 5])]
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 4], [1, 1, 6], (20, 3))
    obs = []
    for p in X:
        row = []
        for k, (c, T) in enumerate(zip(cams, poses)):
            Pc = np.linalg.inv(T)[:3, :3] @ p + np.linalg.inv(T)[:3, 3]
            u, v = c.project(Pc[None])[0]
            row.append((k, u, v))
        obs.append(row)
    colors = rng.integers(0, 255, (20, 3)).astype(np.uint8)
    rec = scene_to_reconstruction(["a.png", "b.jpg"], poses, cams, X, colors, obs)
    write_colmap_model(rec, tmp_path / "m")
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "m" / f).is_file()
    back = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert back.num_reg_images() == 2 and back.num_points3D() == 20
    # PINHOLE with COLMAP's +0.5 principal point
    cam_a = back.camera(back.find_image_with_name("a.png").camera_id)
    assert cam_a.model.name == "PINHOLE"
    assert np.allclose(cam_a.params, [500.0, 505.0, 320.0, 240.0])
    poses_back, intr_back = read_colmap_model(tmp_path / "m")
    for name, T, c in zip(["a.png", "b.jpg"], poses, cams):
        assert np.allclose(poses_back[name], T, atol=1e-9)
        assert intr_back[name] == c
    # observations reproject (pixel convention consistent): COLMAP's mean error ~ 0
    back.update_point_3d_errors() if hasattr(back, "update_point_3d_errors") else None
    assert back.compute_mean_reprojection_error() < 1e-6
    pts = np.array([p.xyz for p in back.points3D.values()])
    assert np.allclose(np.sort(pts, axis=0), np.sort(X, axis=0), atol=1e-9)


def test_export_without_observations(tmp_path):
    import pycolmap

    cams = [Intrinsics.centred(400, 320, 240)] * 2
    poses = [np.eye(4), look_at([0.5, 0, 0], [0, 0, 4])]
    rec = scene_to_reconstruction(["x.png", "y.png"], poses, cams)
    write_colmap_model(rec, tmp_path / "m", text=True)
    back = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert back.num_reg_images() == 2 and back.num_points3D() == 0


def test_pycolmap_sfm_with_fixed_known_intrinsics(tmp_path):
    """pycolmap's incremental SfM on 4 synthetic views; the given K is used exactly (not refined)."""
    scene = write_scene(tmp_path / "scene", n=4, with_gt=True)
    import json

    gt = json.loads((scene / "gt" / "cameras.json").read_text())["images"]
    names = sorted(gt)
    known = [Intrinsics.from_dict(gt[n]["intrinsics"]) for n in names]
    res = run_pycolmap_sfm([scene / "images" / n for n in names], known_intrinsics=known, max_image_size=320)
    if not res.ok:
        pytest.skip(f"pycolmap did not reconstruct the tiny synthetic scene: {res.message}")
    assert len(res.registered) >= 3
    for n, k in zip(names, known):
        if n in res.intrinsics:
            got = res.intrinsics[n]
            assert (got.fx, got.fy, got.cx, got.cy) == pytest.approx((k.fx, k.fy, k.cx, k.cy), abs=1e-6)
    reg = res.registered
    a, b = reg[0], reg[-1]
    Rg = np.array(gt[a]["cam_to_world"])[:3, :3].T @ np.array(gt[b]["cam_to_world"])[:3, :3]
    Re = res.cam_to_world[a][:3, :3].T @ res.cam_to_world[b][:3, :3]
    assert _rot_err_deg(Re, Rg) < 0.5
    assert res.to_json()["registered"] == reg


def _same_result(a, b) -> bool:
    return (a.registered == b.registered
            and all(np.array_equal(a.cam_to_world[n], b.cam_to_world[n]) for n in a.registered)
            and all(a.intrinsics[n].to_dict() == b.intrinsics[n].to_dict() for n in a.registered))


def test_pycolmap_sfm_repeats_exactly(tmp_path):
    """With the default single thread, the self-calibrating SfM gives bit-identical cameras twice."""
    scene = write_scene(tmp_path / "scene", n=4, with_gt=True)
    paths = sorted((scene / "images").glob("*.png"))
    first = run_pycolmap_sfm(paths, max_image_size=320)
    if not first.ok:
        pytest.skip(f"pycolmap did not reconstruct the tiny synthetic scene: {first.message}")
    assert _same_result(first, run_pycolmap_sfm(paths, max_image_size=320))


@pytest.mark.slow
def test_pycolmap_sfm_repeats_exactly_where_threads_made_it_vary(shared_datasets, tmp_path):
    """castle-P19, 5 consecutive centred views, seed 3 at 768 px (the default suite's run): with
    extraction and matching on every core, one run in three registered 3 views instead of 5 here;
    on one thread three runs give the same cameras to the bit."""
    from pipelines.bench_common import select_views
    from pipelines.datasets import load_dataset, zoom_dataset

    base = load_dataset("castle")
    idx = select_views(len(base.views), 5, None, 3, 1)
    ds = zoom_dataset(base, tmp_path / "zoomed", mode="centre", seed=3, views=idx, max_side=768)
    paths = [v.path for v in ds.views]
    runs = [run_pycolmap_sfm(paths, max_image_size=768) for _ in range(3)]
    assert len(runs[0].registered) == 5
    assert all(_same_result(runs[0], r) for r in runs[1:])


def test_pycolmap_sfm_argument_checks(tmp_path):
    with pytest.raises(ValueError, match="camera_mode"):
        run_pycolmap_sfm([tmp_path / "a.png"], camera_mode="weird")
    with pytest.raises(ValueError, match="one entry"):
        run_pycolmap_sfm([tmp_path / "a.png"], known_intrinsics=[None, None])


def test_pycolmap_sfm_without_a_model_says_so_without_a_glog_error(tmp_path, capfd):
    import cv2
    import pycolmap

    rng = np.random.default_rng(0)
    paths = []
    for k in range(3):  # independent noise: no pair can be verified
        p = tmp_path / f"noise{k}.png"
        cv2.imwrite(str(p), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
        paths.append(p)
    res = run_pycolmap_sfm(paths, work_dir=tmp_path / "work")
    assert res.models == 0 and res.registered == [] and res.message == "pycolmap found no model"
    assert pycolmap.logging.minloglevel == 2  # errors only again (quiet_pycolmap) after the mapping
    assert "Failed to create any sparse model" not in capfd.readouterr().err
