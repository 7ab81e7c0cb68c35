"""Dataset loaders convert each dataset's conventions correctly; the zoom protocol's K is exact."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Intrinsics
from pipelines import datasets


def _project(view, X_world):
    w2c = np.linalg.inv(view.cam_to_world)
    Xc = X_world @ w2c[:3, :3].T + w2c[:3, 3]
    return view.intrinsics.project(Xc), Xc[:, 2]


def test_middlebury_bbox_projects_inside_every_view(shared_datasets):
    ds = datasets.load_temple()
    assert len(ds.views) == 16
    lo, hi = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for view in ds.views:
        uv, z = _project(view, corners)
        assert (z > 0).all()
        assert (uv[:, 0] > -0.5).all() and (uv[:, 0] < 640).all() and (uv[:, 1] > -0.5).all() and (uv[:, 1] < 480).all()
    assert 0.5 < ds.scene_extent < 1.2


def test_lego_origin_in_front_and_centred(shared_datasets):
    ds = datasets.load_lego()
    assert len(ds.views) == 13
    assert ds.views[0].intrinsics.fx == pytest.approx(1111.111, abs=1e-2)
    for view in ds.views:
        uv, z = _project(view, np.zeros((1, 3)))
        assert z[0] == pytest.approx(4.03, abs=0.05)
        assert np.allclose(uv[0], [399.5, 399.5], atol=40)


def test_herzjesu_cameras_look_at_common_scene(shared_datasets):
    ds = datasets.load_herzjesu()
    assert len(ds.views) == 8 and ds.metric
    assert ds.views[0].intrinsics.fx == pytest.approx(2759.48)
    # optical axes of neighbouring views converge in front of both cameras
    c0, c1 = ds.views[0].cam_to_world, ds.views[1].cam_to_world
    A = np.stack([c0[:3, 2], -c1[:3, 2]], axis=1)
    s, *_ = np.linalg.lstsq(A, c1[:3, 3] - c0[:3, 3], rcond=None)
    assert (s > 1.0).all() and (s < 30).all()


def _reprojected_depth_error(ds, a, b):
    from PIL import Image

    scale = ds.info["depth_scale"]
    da = np.asarray(Image.open(ds.views[a].depth_path), dtype=np.float64) * scale
    db = np.asarray(Image.open(ds.views[b].depth_path), dtype=np.float64) * scale
    cam = ds.views[a].intrinsics
    v, u = np.nonzero(da > 0)
    pts = cam.unproject(np.stack([u, v], 1).astype(float), da[v, u])
    T = np.linalg.inv(ds.views[b].cam_to_world) @ ds.views[a].cam_to_world
    pb = pts @ T[:3, :3].T + T[:3, 3]
    uv = ds.views[b].intrinsics.project(pb)
    ub, vb = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (pb[:, 2] > 0) & (ub >= 0) & (ub < 640) & (vb >= 0) & (vb < 480)
    zb = db[vb[inside], ub[inside]]
    ok = zb > 0
    return float(np.median(np.abs(zb[ok] - pb[inside, 2][ok]))), inside.mean()


def test_icl_nuim_poses_are_camera_to_world(shared_datasets):
    err, frac = _reprojected_depth_error(datasets.load_icl_nuim(), 0, 4)
    assert err < 0.01 and frac > 0.8


def test_slambook_world_flip_keeps_geometry(shared_datasets):
    ds = datasets.load_slambook()
    for view in ds.views:
        assert np.linalg.det(view.cam_to_world[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    err, frac = _reprojected_depth_error(ds, 0, 1)
    assert err < 0.05 and frac > 0.2


def test_kitti_and_sceaux_intrinsics(shared_datasets):
    kitti = datasets.load_kitti()
    assert kitti.views[0].intrinsics.fx == pytest.approx(707.0493) and kitti.views[0].intrinsics.width == 1224
    sceaux = datasets.load_sceaux()
    assert sceaux.views[0].intrinsics.cx == pytest.approx(1415.5)


@pytest.mark.parametrize("mode", ["centre", "random"])
def test_zoom_protocol_intrinsics_are_exact(tmp_path, mode):
    """A dot rendered at the projection of a 3D point lands where the new K projects it."""
    import cv2

    cam = Intrinsics(300.0, 310.0, 150.3, 98.7, 320, 200)
    X = np.array([[0.21, -0.13, 2.0], [-0.3, 0.2, 3.0], [0.05, 0.02, 1.5]])
    image = np.zeros((200, 320, 3), np.float32)
    uv = cam.project(X)
    yy, xx = np.mgrid[0:200, 0:320]
    for u, v in uv:
        image += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 2.0**2))[..., None]
    src = tmp_path / "src.png"
    cv2.imwrite(str(src), (np.clip(image, 0, 1) * 255).astype(np.uint8))
    ds = datasets.Dataset("synthetic", [datasets.View("src.png", src, cam, np.eye(4))])
    zoomed = datasets.zoom_dataset(ds, tmp_path / "out", mode=mode, zmin=1.3, zmax=1.3, seed=3)
    new_cam = zoomed.views[0].intrinsics
    assert new_cam.fx == pytest.approx(390.0) and new_cam.fy == pytest.approx(403.0)
    out = cv2.imread(str(zoomed.views[0].path), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    for u, v in new_cam.project(X):
        if not (10 < u < 310 and 10 < v < 190):
            continue
        ui, vi = int(round(u)), int(round(v))
        patch = out[vi - 6 : vi + 7, ui - 6 : ui + 7]
        py, px = np.mgrid[-6:7, -6:7]
        cu = ui + (patch * px).sum() / patch.sum()
        cv_ = vi + (patch * py).sum() / patch.sum()
        assert abs(cu - u) < 0.15 and abs(cv_ - v) < 0.15
    if mode == "centre":
        assert new_cam.cx == pytest.approx(1.3 * (cam.cx + 0.5 - (320 - 320 / 1.3) / 2) - 0.5)


def test_write_scene_dir_roundtrip(tmp_path):
    cam = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    img = tmp_path / "a.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((48, 64, 3), np.uint8))
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    ds = datasets.Dataset("x", [datasets.View("a.png", img, cam, T)], metric=True)
    out = datasets.write_scene_dir(ds, tmp_path / "scene", with_intrinsics=True)
    back = datasets.load_scene_dir(out)
    assert back.views[0].intrinsics == cam and np.allclose(back.views[0].cam_to_world, T) and back.metric
