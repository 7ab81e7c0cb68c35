"""recon.mesh: per-view meshes (vertex count, faces cut at jumps, colours, orientation), export
(PLY/GLB/OBJ, GLB y-up), scene fusion of overlapping views, Poisson and TSDF surfaces."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from calib.camera import Intrinsics
from recon.mesh import (
    OPENCV_TO_GLTF,
    build_scene_mesh,
    depth_to_mesh,
    export_mesh,
    grid_faces,
    view_mesh,
)
from recon.scene import Scene


def test_plane_mesh_vertex_and_face_counts():
    H, W = 20, 30
    cam = Intrinsics.centred(40.0, W, H)
    depth = np.full((H, W), 2.0)
    depth[4, 7] = 0.0  # invalid pixels: no vertex, and the 6 triangles around each are gone
    depth[10, 20] = np.nan
    img = np.zeros((H, W, 3), np.float32)
    img[..., 0] = np.linspace(0, 1, W)[None, :]
    mesh = depth_to_mesh(depth, cam, img)
    assert len(mesh.vertices) == H * W - 2
    assert len(mesh.faces) == 2 * (H - 1) * (W - 1) - 2 * 6
    assert np.allclose(mesh.vertices[:, 2], 2.0)
    # vertex at pixel (u, v) = (3, 0) is the 4th vertex (row-major over valid pixels)
    assert np.allclose(mesh.vertices[3], cam.unproject(np.array([3.0, 0.0]), 2.0))
    assert mesh.visual.vertex_colors[3, 0] == round(3 / (W - 1) * 255)
    # faces face the camera (OpenCV frame: normal . centre < 0)
    centres = mesh.triangles_center
    assert ((mesh.face_normals * centres).sum(axis=1) < 0).all()


def test_faces_across_a_jump_are_cut():
    H, W = 12, 16
    cam = Intrinsics.centred(30.0, W, H)
    depth = np.full((H, W), 2.0)
    depth[:, 8:] = 3.0
    faces = grid_faces(depth, np.ones((H, W), bool))
    # one column of quads straddles the jump: its 2 (H-1) triangles are cut
    assert len(faces) == 2 * (H - 1) * (W - 1) - 2 * (H - 1)
    mesh = depth_to_mesh(depth, cam)
    assert mesh.edges_unique_length.max() < 0.2  # no long thin faces bridging the 1 m jump
    # a slanted plane (87 deg at the border columns is fine) keeps all faces
    rays = cam.pixel_rays()
    slanted = 2.0 / (1 - 0.8 * rays[..., 0])
    assert len(grid_faces(slanted, np.ones((H, W), bool))) == 2 * (H - 1) * (W - 1)


def test_view_mesh_bini_keeps_metric_depth():
    H, W = 40, 50
    cam = Intrinsics.centred(60.0, W, H)
    rays = cam.pixel_rays()
    depth = 2.0 / (1 - 0.3 * rays[..., 0] - 0.2 * rays[..., 1])
    depth[:, 25:] *= 1.25  # a step the normals cannot see
    mesh = view_mesh(depth, cam)
    assert len(mesh.vertices) == H * W
    z = mesh.vertices[:, 2].reshape(H, W)
    assert np.mean(np.abs(z - depth) / depth) < 5e-3
    with pytest.raises(ValueError):
        view_mesh(depth, cam, method="nope")


def test_export_ply_glb_obj(tmp_path):
    cam = Intrinsics.centred(30.0, 10, 8)
    depth = np.full((8, 10), 2.0)
    depth[:, 5:] = 2.5
    img = np.random.default_rng(0).random((8, 10, 3)).astype(np.float32)
    mesh = depth_to_mesh(depth, cam, img, max_rel_jump=0.5)
    out = tmp_path / "out"
    out.mkdir()
    written = export_mesh(mesh, out)
    assert set(written) == {"ply", "glb"} and written["ply"].name == "mesh.ply"
    ply = trimesh.load(written["ply"], process=False)
    assert len(ply.vertices) == 80 and len(ply.faces) == len(mesh.faces)
    assert np.array_equal(ply.visual.vertex_colors[:, :3], mesh.visual.vertex_colors[:, :3])
    glb = trimesh.load(written["glb"], force="mesh", process=False)
    # y-up: the GLB holds diag(1, -1, -1) applied to the OpenCV-frame vertices
    assert np.allclose(glb.vertices, mesh.vertices @ OPENCV_TO_GLTF[:3, :3].T, atol=1e-5)
    assert glb.vertices[:, 2].max() < 0  # in front of a glTF camera (looking along -z)
    stem = export_mesh(mesh, tmp_path / "scene.ply", obj=True)
    assert {p.name for p in stem.values()} == {"scene.ply", "scene.glb", "scene.obj"}
    assert len(trimesh.load(stem["obj"], force="mesh", process=False).faces) == len(mesh.faces)
    with pytest.raises(ValueError):
        export_mesh(None, tmp_path)


def _two_view_wall(depth_scale=1.0, baseline=0.3):
    """Two cameras 0.3 m apart (x) looking at a wall z = 2 (world = first camera)."""
    H, W = 40, 48
    cam = Intrinsics.centred(48.0, W, H)
    poses, depths = [], []
    for k in range(2):
        T = np.eye(4)
        T[0, 3] = k * baseline
        poses.append(T)
        depths.append(np.full((H, W), 2.0 * depth_scale, np.float32))
    imgs = [np.full((H, W, 3), 0.5, np.float32) for _ in range(2)]
    scene = Scene(["a", "b"], poses, [cam, cam], depths, [np.ones((H, W), np.float32)] * 2,
                  [np.ones((H, W), bool)] * 2, metric=True)
    return scene, imgs, cam


def test_scene_fusion_removes_overlap():
    scene, imgs, cam = _two_view_wall()
    single = build_scene_mesh(Scene(["a"], scene.cam_to_world[:1], [cam], scene.depth[:1], scene.conf[:1],
                                    scene.masks[:1]), imgs[:1], method="bini")
    fused = build_scene_mesh(scene, imgs, method="bini")
    assert np.abs(fused.vertices[:, 2] - 2.0).max() < 1e-3
    # footprint at z = 2: (W - 1) / f * 2 wide; the second view adds a 0.3 m strip, not a copy
    width = (48 - 1) / 48.0 * 2.0
    expected_ratio = (width + 0.3) / width
    ratio = fused.area / single.area
    assert abs(ratio - expected_ratio) < 0.05
    xs = fused.vertices[:, 0]
    assert xs.min() == pytest.approx(-width / 2, abs=1e-3) and xs.max() == pytest.approx(width / 2 + 0.3, abs=1e-3)
    assert build_scene_mesh(scene, imgs, method="none") is None
    with pytest.raises(ValueError, match="mesh method"):
        build_scene_mesh(scene, imgs, method="marching")


@pytest.mark.parametrize("method", ["poisson", "tsdf"])
def test_open3d_surfaces_are_not_empty(method):
    scene, imgs, cam = _two_view_wall()
    mesh = build_scene_mesh(scene, imgs, method=method, tsdf_resolution=96, poisson_depth=7)
    assert mesh is not None and len(mesh.faces) > 100
    assert np.median(np.abs(mesh.vertices[:, 2] - 2.0)) < 0.03
    assert mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)


def test_scene_without_valid_depth_gives_none():
    scene, imgs, cam = _two_view_wall()
    scene.depth = [np.zeros_like(d) for d in scene.depth]
    assert build_scene_mesh(scene, imgs, method="bini") is None
    with pytest.raises(ValueError, match="images"):
        build_scene_mesh(scene, imgs[:1], method="bini")
