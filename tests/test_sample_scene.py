"""The bundled toy room (data_samples/): regenerates to the committed files, and its images,
cameras and depth agree with each other and with the scene's analytic geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from calib.camera import Intrinsics
from calib.image_io import read_image
from data_samples import TOY_ROOM_DIR, generate

POSE_CONVENTION = "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)"


# --- committed data ---------------------------------------------------------------------
def _load_scene(folder: Path) -> dict:
    cams = json.loads((folder / "gt" / "cameras.json").read_text())
    params = json.loads((folder / "gt" / "scene.json").read_text())
    views = {}
    for name, entry in cams["images"].items():
        views[name] = {
            "K": Intrinsics.from_dict(entry["intrinsics"]),
            "T": np.array(entry["cam_to_world"], dtype=np.float64),
            "rgb": read_image(folder / "images" / name).uint8(),
            "depth": np.load(folder / "gt" / "depth" / f"{Path(name).stem}.npy"),
        }
    return {"cameras": cams, "params": params, "views": views}


@pytest.fixture(scope="module")
def committed() -> dict:
    if not (TOY_ROOM_DIR / "gt" / "cameras.json").is_file():
        pytest.fail(f"{TOY_ROOM_DIR} is missing; run make_sample_scene --overwrite")
    return _load_scene(TOY_ROOM_DIR)


@pytest.fixture(scope="module")
def room(committed) -> generate.ToyRoom:
    return generate.build_room(committed["params"]["seed"])


def _names(committed: dict) -> list[str]:
    return sorted(committed["views"])


def test_committed_files_have_the_project_formats(committed):
    cams, params = committed["cameras"], committed["params"]
    assert cams["pose_convention"] == POSE_CONVENTION
    assert cams["units"] == "metres"
    assert _names(committed) == [f"view_{i:02d}.png" for i in range(8)]
    assert params["version"] == generate.GENERATOR_VERSION and params["seed"] == 0
    for name, view in committed["views"].items():
        K, rgb, depth = view["K"], view["rgb"], view["depth"]
        assert set(cams["images"][name]["intrinsics"]) == {"fx", "fy", "cx", "cy", "width", "height"}
        assert rgb.shape == (K.height, K.width, 3) and rgb.dtype == np.uint8
        assert depth.shape == (K.height, K.width) and depth.dtype == np.float32
        # closed room in front of every camera: every centre ray hits something 1-6 m away
        assert 1.0 < depth.min() and depth.max() < 6.0
        assert rgb.std() > 30  # textured, not flat
    total = sum(p.stat().st_size for p in TOY_ROOM_DIR.rglob("*") if p.is_file())
    assert total < 5_000_000


def _compare_view(name: str, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T: np.ndarray, committed):
    ref = committed["views"][name]
    diff = np.abs(rgb.astype(np.int16) - ref["rgb"].astype(np.int16))
    assert diff.max() <= 1, f"{name}: image differs by up to {diff.max()}/255"
    assert (diff > 0).mean() < 1e-3
    np.testing.assert_allclose(depth, ref["depth"], rtol=1e-5, atol=0)
    assert K == ref["K"] or np.allclose(K.K, ref["K"].K, rtol=1e-12)
    np.testing.assert_allclose(T, ref["T"], rtol=0, atol=1e-12)


@pytest.mark.slow  # ~10 s of CPU for all 8 views; the fast suite regenerates one view below
def test_render_scene_regenerates_the_committed_files(committed, tmp_path):
    p = committed["params"]
    out = generate.render_scene(tmp_path / "toy_room", seed=p["seed"], width=p["width"], height=p["height"],
                                supersample=p["supersample"], n_views=p["n_views"])
    fresh = _load_scene(out)
    assert fresh["cameras"]["images"].keys() == committed["cameras"]["images"].keys()
    assert fresh["params"] == committed["params"]
    for name, view in fresh["views"].items():
        _compare_view(name, view["rgb"], view["depth"], view["K"], view["T"], committed)
    assert not list(tmp_path.glob(".toy_room.partial-*"))  # atomic write left no temporary folder


def test_render_view_regenerates_a_committed_view(committed, room):
    """View 3 (off-centre principal point) rendered again, in other chunks, equals the file."""
    p = committed["params"]
    view = generate.render_view(3, seed=p["seed"], width=p["width"], height=p["height"],
                                supersample=p["supersample"], room=room, rows_per_chunk=7)
    _compare_view(view.name, view.rgb, view.depth_m, view.intrinsics, view.cam_to_world, committed)
    with pytest.raises(ValueError, match="seed"):
        generate.render_view(0, seed=1, room=room)
    with pytest.raises(ValueError):
        generate.render_view(8, room=room)


# --- geometry ---------------------------------------------------------------------------
def _points_world(view: dict) -> np.ndarray:
    """(H*W, 3) world points of the pixel centres from the z-depth."""
    K, T, depth = view["K"], view["T"], view["depth"].astype(np.float64)
    P = (K.pixel_rays() * depth[..., None]).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


def _reprojection(src: dict, dst: dict) -> tuple[np.ndarray, float]:
    """Relative z error of src pixels projected into dst where they land inside dst, and the
    fraction of src pixels that are visible in dst (z agrees within 1 %)."""
    Kd, Td = dst["K"], dst["T"]
    world_to_dst = np.linalg.inv(Td)
    P = _points_world(src) @ world_to_dst[:3, :3].T + world_to_dst[:3, 3]
    uv = Kd.project(P)
    inside = (P[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= Kd.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= Kd.height - 1)
    z_dst = map_coordinates(dst["depth"].astype(np.float64), [uv[inside, 1], uv[inside, 0]], order=1)
    rel = np.abs(z_dst - P[inside, 2]) / P[inside, 2]
    return rel, float((rel < 1e-2).sum() / len(P))


def test_depth_agrees_between_views(committed):
    views = [committed["views"][n] for n in _names(committed)]
    rel, _ = _reprojection(views[0], views[1])
    assert np.median(rel) < 1e-3
    assert np.median(rel) < 1e-4  # in practice ~1e-6: only bilinear sampling of the depth map
    for i in range(len(views) - 1):
        for a, b in ((i, i + 1), (i + 1, i)):
            rel, visible = _reprojection(views[a], views[b])
            assert np.median(rel) < 1e-3, (a, b)
            assert visible > 0.6, f"view {a} overlaps view {b} by only {visible:.2f}"


def _sdf(prim: dict, p: np.ndarray) -> np.ndarray:
    """Unsigned distance (metres) of points p (N, 3) to the surface of a primitive of scene.json."""
    kind = prim["type"]
    if kind == "rectangle":
        p0, e1, e2 = (np.array(prim[k]) for k in ("p0", "e1", "e2"))
        q = p - p0
        s = np.clip(q @ e1, 0, prim["extent_m"][0])
        r = np.clip(q @ e2, 0, prim["extent_m"][1])
        return np.linalg.norm(q - s[:, None] * e1 - r[:, None] * e2, axis=1)
    if kind == "sphere":
        return np.abs(np.linalg.norm(p - np.array(prim["centre"]), axis=1) - prim["radius_m"])
    if kind == "box":
        c, s = math.cos(math.radians(prim["yaw_deg"])), math.sin(math.radians(prim["yaw_deg"]))
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        q = np.abs((p - np.array(prim["centre"])) @ R) - np.array(prim["half_size_m"])
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        return np.abs(outside + np.minimum(q.max(axis=1), 0))
    if kind == "cylinder":
        q = p - np.array(prim["base"])
        d_r = np.hypot(q[:, 0], q[:, 1]) - prim["radius_m"]
        d_z = np.maximum(-q[:, 2], q[:, 2] - prim["height_m"])
        d = np.stack([d_r, d_z], 1)
        return np.abs(np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0))
    raise AssertionError(kind)


def test_depth_lies_on_the_scene_surfaces(committed):
    """Every back-projected pixel centre lies on a primitive described in gt/scene.json."""
    prims = committed["params"]["primitives"]
    assert {p["type"] for p in prims} == {"rectangle", "box", "sphere", "cylinder"}
    for name in ("view_00.png", "view_07.png"):
        P = _points_world(committed["views"][name])
        dist = np.min(np.stack([_sdf(prim, P) for prim in prims]), axis=0)
        assert dist.max() < 1e-4, f"{name}: {dist.max():.2e} m off the surfaces"
        assert (np.abs(P[:, 2]) < 1e-4).mean() > 0.1  # a good part of the view is floor


def test_fields_of_view_and_principal_points(committed):
    Ks = [committed["views"][n]["K"] for n in _names(committed)]
    hfov = np.array([K.hfov_deg for K in Ks])
    assert 34.0 < hfov.min() < 37.0 and 73.0 < hfov.max() < 76.0
    assert len({round(K.fx, 3) for K in Ks}) >= 3
    assert all(K.fx == K.fy for K in Ks)
    offsets = np.array([[K.cx - (K.width - 1) / 2, K.cy - (K.height - 1) / 2] for K in Ks])
    off_centre = np.abs(offsets).max(axis=1) > 0
    assert 1 <= off_centre.sum() <= 2
    assert np.all(np.abs(offsets[off_centre]) <= 8) and np.all(np.abs(offsets[off_centre]).max(axis=1) >= 2)


def test_poses_are_rigid_and_look_at_the_cluster(committed):
    centre = np.array(committed["params"]["cluster_centre_m"])
    eyes = []
    for name in _names(committed):
        T = committed["views"][name]["T"]
        R, C = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1) < 1e-12
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        to_centre = (centre - C) / np.linalg.norm(centre - C)
        assert R[:, 2] @ to_centre > math.cos(math.radians(5))
        assert R[2, 1] < -0.9  # image y points down in the world (z up)
        eyes.append(C)
    baselines = np.linalg.norm(np.diff(np.array(eyes), axis=0), axis=1)
    assert np.all((0.3 < baselines) & (baselines < 0.8))  # ~10-20 % of the ~4 m scene depth


def _rotation_error_deg(R: np.ndarray, R_gt: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))


def test_sift_features_give_the_true_relative_pose(committed):
    views = [committed["views"][n] for n in _names(committed)]
    sift = cv2.SIFT_create()
    feats = [sift.detectAndCompute(cv2.cvtColor(v["rgb"], cv2.COLOR_RGB2GRAY), None) for v in views]
    assert min(len(k) for k, _ in feats) > 1000
    matcher = cv2.BFMatcher()
    for i, j in ((0, 1), (3, 4), (6, 7)):
        (k0, d0), (k1, d1) = feats[i], feats[j]
        good = [m for m, n in matcher.knnMatch(d0, d1, k=2) if m.distance < 0.8 * n.distance]
        assert len(good) > 300
        p0 = np.float64([k0[m.queryIdx].pt for m in good])
        p1 = np.float64([k1[m.trainIdx].pt for m in good])
        n0 = cv2.undistortPoints(p0[:, None], views[i]["K"].K, None)[:, 0]
        n1 = cv2.undistortPoints(p1[:, None], views[j]["K"].K, None)[:, 0]
        cv2.setRNGSeed(0)
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), cv2.USAC_ACCURATE, 0.9999, 1.0 / views[i]["K"].fx)
        _, R, t, _ = cv2.recoverPose(E[:3], n0, n1, np.eye(3), mask=mask.copy())
        rel = np.linalg.inv(views[j]["T"]) @ views[i]["T"]  # cam i -> cam j
        assert _rotation_error_deg(R, rel[:3, :3]) < 1.0
        t_gt = rel[:3, 3] / np.linalg.norm(rel[:3, 3])
        assert math.degrees(math.acos(np.clip(float(t.ravel() @ t_gt), -1, 1))) < 5.0


# --- command line -----------------------------------------------------------------------
def test_cli_writes_a_scene_and_refuses_to_overwrite(tmp_path, capsys, room, monkeypatch):
    monkeypatch.setattr(generate, "build_room", lambda seed=0: room)  # reuse the built textures
    out = tmp_path / "small"
    args = ["-o", str(out), "--width", "40", "--height", "30", "--supersample", "1", "--views", "2", "-q"]
    assert generate.main(args) == 0
    cams = json.loads((out / "gt" / "cameras.json").read_text())
    assert sorted(cams["images"]) == ["view_00.png", "view_01.png"]
    K = Intrinsics.from_dict(cams["images"]["view_00.png"]["intrinsics"])
    assert (K.width, K.height) == (40, 30) and abs(K.hfov_deg - 35.0) < 1e-9
    assert np.load(out / "gt" / "depth" / "view_01.npy").shape == (30, 40)
    before = (out / "images" / "view_00.png").read_bytes()
    assert generate.main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert (out / "images" / "view_00.png").read_bytes() == before
    assert generate.main(["-o", str(tmp_path / "bad"), "--views", "1"]) == 2
    assert not (tmp_path / "bad").exists()
