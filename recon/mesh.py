"""Meshes from depth: per-view meshes (one vertex per valid pixel, faces across depth
discontinuities cut, vertex colours from the image), BiNI-integrated depth, fused scene meshes
(per-view meshes in the world frame with overlaps removed, or a Poisson / TSDF surface through
Open3D), and export to PLY, GLB and OBJ.

Frames: per-view meshes are in the camera frame (OpenCV axes, metres when the depth is metric);
scene meshes in the world frame of the Scene (camera-to-world poses, OpenCV-style axes). PLY and
OBJ keep that frame; GLB (glTF is y-up, -z forward) gets the axis flip diag(1, -1, -1) so that
viewers show the scene upright.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from functools import partial
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

#: Faces whose corner depths differ by more than this fraction are cut (depth discontinuity).
DEFAULT_MAX_REL_JUMP = 0.05
#: OpenCV axes -> glTF / OpenGL axes (y up, z towards the viewer); a rotation (det +1), so
#: the winding is preserved.
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0, 1.0])
MESH_METHODS = ("bini", "poisson", "tsdf", "none")
#: IRLS cap for the per-view BiNI of scene meshes (normals derived from the depth itself, so
#: BiNI only smooths edge-aware; later iterations change little). Override with bini={...}.
SCENE_BINI_MAX_ITER = 40


# --------------------------------------------------------------------------------------------
# per-view meshes
# --------------------------------------------------------------------------------------------


def _valid_depth(depth: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"mask has shape {mask.shape}, depth is {d.shape}")
        valid &= mask
    return np.where(valid, d, 0.0), valid


def _colors_rgba(image: np.ndarray | None, valid: np.ndarray) -> np.ndarray:
    n = int(valid.sum())
    if image is None:
        return np.tile(np.array([[200, 200, 200, 255]], np.uint8), (n, 1))
    img = np.asarray(image)
    if img.shape[:2] != valid.shape or img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"image has shape {img.shape}, expected {valid.shape + (3,)}")
    rgb = img[..., :3][valid]
    if rgb.dtype != np.uint8:
        rgb = np.clip(np.round(rgb.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return np.concatenate([rgb, np.full((n, 1), 255, np.uint8)], axis=1)


def grid_faces(depth: np.ndarray, valid: np.ndarray, max_rel_jump: float = DEFAULT_MAX_REL_JUMP) -> np.ndarray:
    """Triangles of the pixel grid -> (F, 3) indices into the row-major list of valid pixels.

    Each 2x2 block gives (TL, BL, BR) and (TL, BR, TR), camera-facing in the OpenCV frame; a
    triangle is kept when its three pixels are valid and max(d) / min(d) - 1 <= max_rel_jump.
    """
    H, W = valid.shape
    index = np.full((H, W), -1, np.int64)
    index[valid] = np.arange(int(valid.sum()))
    tl, tr, bl, br = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    dtl, dtr, dbl, dbr = depth[:-1, :-1], depth[:-1, 1:], depth[1:, :-1], depth[1:, 1:]
    faces = []
    for (a, b, c), (da, db, dc) in (((tl, bl, br), (dtl, dbl, dbr)), ((tl, br, tr), (dtl, dbr, dtr))):
        ok = (a >= 0) & (b >= 0) & (c >= 0)
        hi = np.maximum(np.maximum(da, db), dc)
        lo = np.minimum(np.minimum(da, db), dc)
        with np.errstate(divide="ignore", invalid="ignore"):
            ok &= hi <= (1.0 + max_rel_jump) * lo
        faces.append(np.stack([a[ok], b[ok], c[ok]], axis=1))
    return np.concatenate(faces, axis=0) if faces else np.zeros((0, 3), np.int64)


def depth_to_mesh(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    image: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    max_rel_jump: float = DEFAULT_MAX_REL_JUMP,
):
    """Camera-frame mesh of a z-depth map: one vertex per valid pixel (row-major order), placed at
    d K^-1 [u, v, 1] for the integer pixel (u, v); faces from `grid_faces` (discontinuities cut);
    vertex colours from `image` ((H, W, 3) float in [0, 1] or uint8; grey without one).
    Returns a trimesh.Trimesh (process=False, so vertices stay in pixel order)."""
    import trimesh

    d, valid = _valid_depth(depth, mask)
    H, W = d.shape
    if (intrinsics.width, intrinsics.height) != (W, H):
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the depth map is {W}x{H}")
    vertices = (intrinsics.pixel_rays() * d[..., None])[valid]
    faces = grid_faces(d, valid, max_rel_jump)
    return trimesh.Trimesh(vertices, faces, vertex_colors=_colors_rgba(image, valid), process=False)


def integrated_depth(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    mask: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    lam: float | None = None,
    **bini_options: Any,
) -> np.ndarray:
    """Depth through normals + BiNI with the input depth as prior (metric scale kept).

    Without `normals` they are derived from the depth itself (recon.normals.normals_from_depth),
    so BiNI acts as an edge-aware smoother of the depth; predicted normals (OpenCV, camera-
    facing) add real detail. Pixels with depth but no valid normal keep their input depth.
    Returns (H, W) float64, NaN where the input has no depth."""
    from recon import bini
    from recon.normals import normals_from_depth

    d, valid = _valid_depth(depth, mask)
    if normals is None:
        normals, ok = normals_from_depth(d, intrinsics, valid)
    else:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != d.shape + (3,):
            raise ValueError(f"normals have shape {normals.shape}, expected {d.shape + (3,)}")
        ok = valid & np.isfinite(normals).all(axis=-1) & (np.abs(normals).sum(axis=-1) > 0)
    if not ok.any():
        raise ValueError("no pixel with both valid depth and a valid normal to integrate")
    prior = np.where(valid, d, np.nan)
    out = bini.integrate(normals, ok, intrinsics, depth_prior=prior, lam=lam, **bini_options)
    keep = valid & ~np.isfinite(out)
    out[keep] = d[keep]
    return out


def view_mesh(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    image: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    method: str = "bini",
    normals: np.ndarray | None = None,
    max_rel_jump: float = DEFAULT_MAX_REL_JUMP,
    **bini_options: Any,
):
    """Camera-frame mesh of one view: `method` "bini" integrates first (`integrated_depth`),
    "raw" meshes the depth as it is."""
    if method == "bini":
        depth = integrated_depth(depth, intrinsics, mask, normals, **bini_options)
    elif method != "raw":
        raise ValueError(f"view mesh method must be 'bini' or 'raw', got {method!r}")
    return depth_to_mesh(depth, intrinsics, image, mask, max_rel_jump)


# --------------------------------------------------------------------------------------------
# scene meshes
# --------------------------------------------------------------------------------------------


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def _scene_views(scene, images):
    n = len(scene.view_names)
    if images is not None and len(images) != n:
        raise ValueError(f"{len(images)} images for {n} scene views")
    views = []
    for k in range(n):
        d, valid = _valid_depth(scene.depth[k], None)
        if scene.masks is not None and k < len(scene.masks) and scene.masks[k] is not None:
            m = np.asarray(scene.masks[k], dtype=bool)
            if m.shape == d.shape:
                valid &= m
        img = None if images is None else images[k]
        views.append((d, valid, img))
    return views


def _covered(points_world: np.ndarray, earlier: list, tol: float) -> np.ndarray:
    """Which world points lie on a surface already meshed by an earlier view (they project
    inside that view's valid mask with a consistent depth)."""
    covered = np.zeros(len(points_world), bool)
    for cam, T, d, valid in earlier:
        Tinv = np.linalg.inv(T)
        pc = _transform(points_world, Tinv)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(cam.fx * pc[:, 0] / z + cam.cx)
            v = np.round(cam.fy * pc[:, 1] / z + cam.cy)
        inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = np.flatnonzero(inside)
        ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
        ok = valid[vi, ui] & (np.abs(d[vi, ui] - z[idx]) <= tol * z[idx])
        covered[idx[ok]] = True
    return covered


def _clean(mesh, min_component_faces: int):
    """Drop degenerate and duplicate faces, small connected pieces and unused vertices."""
    import trimesh

    if len(mesh.faces) == 0:
        return mesh
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    if min_component_faces > 1 and len(mesh.faces):
        labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
        counts = np.bincount(labels)
        mesh.update_faces(counts[labels] >= min_component_faces)
    mesh.remove_unreferenced_vertices()
    return mesh


def build_scene_mesh(scene, images: Sequence[np.ndarray] | None = None, method: str = "bini", **options: Any):
    """Fused mesh of a reconstructed Scene (world frame), or None for method "none" or when
    nothing could be meshed (a warning says why).

    scene: recon.scene.Scene (cam_to_world 4x4, intrinsics, depth, masks at working resolution).
    images: per-view (H, W, 3) float32 RGB at the same resolution (vertex colours), or None.
    method:
      "bini"    per-view meshes of BiNI-integrated depth (depth as prior, normals from the depth),
                faces across discontinuities cut, moved to the world frame; surface parts that an
                earlier view already meshed are dropped (overlap), then the result is cleaned.
      "poisson" screened Poisson (Open3D) through the fused points with normals; the low-density
                "balloon" beyond the data is trimmed and the mesh cropped to the data's box.
      "tsdf"    TSDF fusion (Open3D UniformTSDFVolume; the scalable volume returns empty meshes on
                Open3D 0.20) with metric-float depth settings (depth_scale 1, truncation above
                the largest depth), marching cubes.
    options: max_rel_jump (0.05), fuse_tol (0.02, relative depth agreement for the overlap
      test), min_component_faces (20), bini (dict of recon.bini options, e.g. lam; max_iter
      defaults to SCENE_BINI_MAX_ITER here), poisson_depth
      (9), density_quantile (0.02), tsdf_resolution (256), voxel_size (auto).
    """
    method = str(method).lower()
    if method not in MESH_METHODS:
        raise ValueError(f"mesh method must be one of {MESH_METHODS}, got {method!r}")
    if method == "none":
        return None
    if len(scene.view_names) == 0:
        logger.warning("scene mesh: the scene has no views")
        return None
    views = _scene_views(scene, images)
    if not any(v[1].any() for v in views):
        logger.warning("scene mesh: no view has valid depth")
        return None
    if method == "bini":
        mesh = _fused_view_meshes(scene, views, **options)
    elif method == "poisson":
        mesh = _poisson_mesh(scene, views, **options)
    else:
        mesh = _tsdf_mesh(scene, views, **options)
    if mesh is None or len(mesh.faces) == 0:
        logger.warning("scene mesh (%s): no faces survived", method)
        return None
    return mesh


def _fused_view_meshes(scene, views, max_rel_jump: float = DEFAULT_MAX_REL_JUMP, fuse_tol: float = 0.02,
                       min_component_faces: int = 20, bini: dict | None = None, integrate: bool = True, **_):
    import trimesh

    from calib.parallel import run_forked

    bini_options = {"max_iter": SCENE_BINI_MAX_ITER, **(bini or {})}

    def integrate_view(k: int):
        d, valid, _ = views[k]
        try:
            return integrated_depth(d, scene.intrinsics[k], valid, **bini_options)
        except ValueError as exc:
            return exc

    # the views' integrations are independent: spread over the cores, then fused in order
    todo = [k for k, v in enumerate(views) if integrate and v[1].any()]
    if len(todo) > 1:
        from recon import bini

        bini.load_kernels()  # once here, not in every forked process
    integrated = dict(zip(todo, run_forked([partial(integrate_view, k) for k in todo])))
    parts = []
    earlier = []
    for k, (d, valid, img) in enumerate(views):
        if not valid.any():
            logger.info("scene mesh: view %s has no valid depth", scene.view_names[k])
            continue
        cam = scene.intrinsics[k]
        T = np.asarray(scene.cam_to_world[k], dtype=np.float64)
        dk = integrated.get(k, d)
        if isinstance(dk, ValueError):
            logger.warning("scene mesh: BiNI failed on view %s (%s); using the raw depth", scene.view_names[k], dk)
            dk = d
        m = depth_to_mesh(dk, cam, img, valid, max_rel_jump)
        if len(m.faces) == 0:
            continue
        world = _transform(np.asarray(m.vertices), T)
        if earlier:
            cov = _covered(world, earlier, fuse_tol)
            keep = ~cov[m.faces].all(axis=1)
            faces = m.faces[keep]
        else:
            faces = m.faces
        parts.append(trimesh.Trimesh(world, faces, vertex_colors=m.visual.vertex_colors, process=False))
        dk_valid = np.isfinite(dk) & (dk > 0) & valid
        earlier.append((cam, T, np.where(dk_valid, dk, 0.0), dk_valid))
    if not parts:
        return None
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    return _clean(mesh, min_component_faces)


def _world_points(scene, views, with_normals: bool):
    from recon.normals import normals_from_depth

    pts, cols, nrm = [], [], []
    for k, (d, valid, img) in enumerate(views):
        if not valid.any():
            continue
        cam = scene.intrinsics[k]
        T = np.asarray(scene.cam_to_world[k], dtype=np.float64)
        ok = valid
        if with_normals:
            n, ok = normals_from_depth(d, cam, valid)
            nrm.append(n[ok].astype(np.float64) @ T[:3, :3].T)
        pts.append(_transform((cam.pixel_rays() * d[..., None])[ok], T))
        if img is not None:
            c = np.asarray(img)[..., :3][ok].astype(np.float64)
            cols.append(c / 255.0 if np.asarray(img).dtype == np.uint8 else c)
        else:
            cols.append(np.full((int(ok.sum()), 3), 0.8))
    if not pts:
        return None, None, None
    return np.concatenate(pts), np.concatenate(cols), (np.concatenate(nrm) if with_normals else None)


def _to_trimesh(o3d_mesh):
    import trimesh

    v = np.asarray(o3d_mesh.vertices)
    f = np.asarray(o3d_mesh.triangles)
    colors = None
    if o3d_mesh.has_vertex_colors():
        c = np.clip(np.round(np.asarray(o3d_mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)
        colors = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], axis=1)
    return trimesh.Trimesh(v, f, vertex_colors=colors, process=False)


def _poisson_mesh(scene, views, poisson_depth: int = 9, density_quantile: float = 0.02, voxel_size: float | None = None,
                  min_component_faces: int = 20, **_):
    import open3d as o3d

    pts, cols, nrm = _world_points(scene, views, with_normals=True)
    if pts is None or len(pts) < 100:
        logger.warning("scene mesh (poisson): too few points with normals")
        return None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.clip(cols, 0, 1))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    voxel = voxel_size or extent / 1000.0
    if voxel > 0:
        pcd = pcd.voxel_down_sample(voxel)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(poisson_depth))
    densities = np.asarray(densities)
    if densities.size and len(mesh.triangles):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    lo, hi = pts.min(0), pts.max(0)
    pad = 0.02 * max(extent, 1e-9)  # scalar: a flat scene has a zero extent along one axis
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))
    return _clean(_to_trimesh(mesh), min_component_faces)


def _tsdf_mesh(scene, views, tsdf_resolution: int = 256, voxel_size: float | None = None, min_component_faces: int = 20,
               **_):
    import open3d as o3d

    pts, _, _ = _world_points(scene, views, with_normals=False)
    if pts is None:
        return None
    lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    length = float((hi - lo).max()) * 1.1
    if not length > 0:
        return None
    res = int(tsdf_resolution)
    if voxel_size:
        res = int(np.clip(np.ceil(length / voxel_size), 16, 1024))
    voxel = length / res
    origin = (lo + hi) / 2 - length / 2
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=res, sdf_trunc=4.0 * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=origin.reshape(3, 1),
    )
    for k, (d, valid, img) in enumerate(views):
        if not valid.any():
            continue
        cam = scene.intrinsics[k]
        depth32 = np.ascontiguousarray(np.where(valid, d, 0.0).astype(np.float32))
        if img is None:
            rgb = np.full(d.shape + (3,), 200, np.uint8)
        else:
            rgb = np.asarray(img)[..., :3]
            rgb = rgb if rgb.dtype == np.uint8 else np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(depth32),
            depth_scale=1.0, depth_trunc=float(d[valid].max()) * 1.01 + 1e-6, convert_rgb_to_intensity=False,
        )
        intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        extrinsic = np.linalg.inv(np.asarray(scene.cam_to_world[k], dtype=np.float64))  # world -> camera
        volume.integrate(rgbd, intr, extrinsic)
    mesh = volume.extract_triangle_mesh()
    if len(mesh.triangles) == 0:
        return None
    return _clean(_to_trimesh(mesh), min_component_faces)


# --------------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _atomic(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def gltf_mesh(mesh):
    """A copy of `mesh` in glTF axes (y up): vertices rotated by diag(1, -1, -1)."""
    out = mesh.copy()
    out.apply_transform(OPENCV_TO_GLTF)
    return out


def export_mesh(mesh, out_dir_or_stem: str | Path, obj: bool = False) -> dict[str, Path]:
    """Write `mesh` as PLY (binary, vertex colours) and GLB (y-up, for viewers), and OBJ with
    `obj=True`. An existing directory gets mesh.ply / mesh.glb / mesh.obj; any other path is a
    stem (a .ply/.glb/.obj suffix is dropped). Files are written under temporary names and
    renamed. Returns {"ply": path, "glb": path[, "obj": path]}."""
    if mesh is None:
        raise ValueError("export_mesh: there is no mesh to write")
    target = Path(out_dir_or_stem)
    if target.is_dir():
        stem = target / "mesh"
    elif target.suffix.lower() in (".ply", ".glb", ".obj"):
        stem = target.with_suffix("")
    else:
        stem = target
    written: dict[str, Path] = {}
    formats = ["ply", "glb"] + (["obj"] if obj else [])
    for fmt in formats:
        path = stem.with_name(stem.name + "." + fmt)
        data = (gltf_mesh(mesh) if fmt == "glb" else mesh).export(file_type=fmt)
        with _atomic(path) as tmp:
            tmp.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
        written[fmt] = path
    return written
