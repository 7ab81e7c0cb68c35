"""Files of a reconstruction: cameras.json, a COLMAP model, the coloured point cloud, per-view
depth maps, scene.glb (points + camera frusta) and the fused mesh; alternative_cameras.json (the
cameras.json format) where the tracks fit a self-calibrated model as well, with poses more than
1 deg apart.

Poses are camera-to-world 4x4 (OpenCV camera axes) in every file written here, except COLMAP's
own files (world-to-camera, as COLMAP defines). Intrinsics in cameras.json and the COLMAP model
are at each image's own (full) resolution, OpenCV pixel centres (COLMAP's +0.5 at its boundary).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

#: Dense points added to the COLMAP model (each observed at its source pixel) beside the tracks.
COLMAP_DENSE_POINTS = 30_000
#: Points of scene.glb (a preview).
GLB_MAX_POINTS = 300_000
#: what cameras.json and alternative_cameras.json say of their intrinsics
INTRINSICS_RESOLUTION = "each image's own (full) resolution, OpenCV pixels"


def pair_table(result) -> list[dict[str, Any]]:
    """One row per verified or attempted pair of a Reconstruction: names, matches, inliers, the
    median triangulation angle and its status (used / matched / dropped, with the reason)."""
    names = [v.name for v in result.views]
    used = {(min(p.i, p.j), max(p.i, p.j)): p for p in result.pointmaps.pairs}
    sparse_only = set(getattr(result.pointmaps, "sparse_only", []))
    rows = []
    for (a, b), geo in sorted(result.pointmaps.geometries.items()):
        row: dict[str, Any] = {
            "i": names[a], "j": names[b],
            "matches": geo.num_matches, "inliers": geo.num_inliers,
            "median_tri_angle_deg": round(float(geo.median_tri_angle_deg), 3),
        }
        if (a, b) in used:
            row["status"] = "used"
            row["generator"] = used[(a, b)].info.get("generator", result.pointmaps.method)
            row["valid_fraction_i"] = round(float(used[(a, b)].valid_i.mean()), 4)
        elif (a, b) in sparse_only:
            row["status"] = "matched"
            row["reason"] = "verified; matches used by the refinement only (not among the strongest partners)"
        else:
            row["status"] = "dropped"
            row["reason"] = result.pointmaps.dropped.get(f"{a}_{b}", geo.reason)
        rows.append(row)
    return rows


def _track_observations(result) -> tuple[list, list, list]:
    """Refined sparse tracks as COLMAP observations at full resolution: points, colours, obs."""
    obs_pts, obs_cols, obs_list = [], [], []
    if result.refine is None or not result.refine.ok:
        return obs_pts, obs_cols, obs_list
    feats = result.pointmaps.features
    remap = {k: n for n, k in enumerate(result.recon_idx)}
    for tr, X in zip(result.refine.tracks, result.refine.points):
        ob = []
        col = []
        for v, kp in tr:
            v = int(v)
            if v not in remap:
                continue
            wk = feats[v].size
            full = result.views[v].rgb.shape
            sx, sy = full[1] / wk[0], full[0] / wk[1]
            u, w = feats[v].keypoints[int(kp)]
            uf, vf = (u + 0.5) * sx - 0.5, (w + 0.5) * sy - 0.5
            ob.append((remap[v], float(uf), float(vf)))
            rgb = result.views[v].rgb
            col.append(rgb[int(np.clip(round(vf), 0, full[0] - 1)), int(np.clip(round(uf), 0, full[1] - 1))])
        if len(ob) >= 2:
            obs_pts.append(X)
            obs_cols.append(np.clip(np.round(np.mean(col, 0) * 255), 0, 255).astype(np.uint8))
            obs_list.append(ob)
    return obs_pts, obs_cols, obs_list


def write_mesh(out: Path, result, method: str) -> dict[str, Any]:
    """mesh.ply + mesh.glb fused from the depth maps; a failed mesh never loses the rest."""
    if method == "none":
        return {"method": "none"}
    from recon.mesh import build_scene_mesh, export_mesh

    t0 = time.perf_counter()
    try:
        mesh = build_scene_mesh(result.scene, result.align_images, method=method)
        if mesh is None:
            return {"method": method, "written": False, "message": "no mesh produced"}
        export_mesh(mesh, out)
    except Exception as exc:  # noqa: BLE001 - a failed mesh must not lose the reconstruction
        logger.warning("mesh step failed: %s: %s", type(exc).__name__, exc)
        return {"method": method, "written": False, "message": f"{type(exc).__name__}: {exc}"}
    return {"method": method, "written": True, "vertices": int(len(mesh.vertices)),
            "faces": int(len(mesh.faces)), "seconds": time.perf_counter() - t0}


def write_reconstruction(out: str | Path, result, mesh: str = "bini", seed: int = 0) -> dict[str, Any]:
    """Write every file of a Reconstruction into the existing folder `out` (no report).

    Returns {"num_points", "mesh" (what the mesh step did), "timings" (write_points_colmap_s,
    mesh_s)}."""
    from recon.colmap import scene_to_reconstruction, write_colmap_model
    from recon.io import cameras_json, write_depth, write_glb, write_json, write_ply
    from recon.refine import fused_point_cloud

    out = Path(out)
    t0 = time.perf_counter()
    scene = result.scene
    names = result.names
    full_cams = [result.views[k].intrinsics for k in result.recon_idx]
    sources = [result.views[k].source for k in result.recon_idx]
    write_json(out / "cameras.json", cameras_json(
        names, full_cams, result.cam_to_world, sources, scene.metric, result.skipped,
        extra={"intrinsics_resolution": INTRINSICS_RESOLUTION}))
    alternative = result.info.get("alternative_cameras")
    if alternative:  # the other model the tracks fit as well (recon.refinement_stage.alternative_cameras)
        n_alt = len(alternative["names"])
        write_json(out / "alternative_cameras.json", cameras_json(
            alternative["names"], alternative["intrinsics"], alternative["cam_to_world"],
            ["self-calibration (alternative)"] * n_alt, scene.metric,
            extra={"intrinsics_resolution": INTRINSICS_RESOLUTION,
                   "frame": "the output's (cameras.json), by a similarity fitted on the camera centres and axes",
                   "disagreement_deg": alternative["disagreement_deg"], "why": alternative["why"]}))
    pts, cols, src = fused_point_cloud(scene, result.align_images)
    write_ply(out / "points.ply", pts, cols)
    # COLMAP model: refined sparse tracks (full observations) + a subsample of the dense cloud
    # (each point observed at its source pixel)
    obs_pts, obs_cols, obs_list = _track_observations(result)
    n_dense = min(len(pts), COLMAP_DENSE_POINTS)
    if n_dense:
        sel = np.random.default_rng(seed).choice(len(pts), n_dense, replace=False)
        for s in sel:
            k, v, u = (int(x) for x in src[s])
            cam = scene.intrinsics[k]
            full = full_cams[k]
            sx, sy = full.width / cam.width, full.height / cam.height
            obs_pts.append(pts[s])
            obs_cols.append(cols[s])
            obs_list.append([(k, (u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5)])
    rec = scene_to_reconstruction(names, result.cam_to_world, full_cams,
                                  np.array(obs_pts).reshape(-1, 3), np.array(obs_cols).reshape(-1, 3), obs_list)
    write_colmap_model(rec, out / "colmap")
    for name, d in zip(names, scene.depth):
        write_depth(out / "depth", Path(name).stem, d)
    cams = [(T, c) for T, c in zip(result.cam_to_world, scene.intrinsics)]
    sub = np.random.default_rng(0).choice(len(pts), min(len(pts), GLB_MAX_POINTS), replace=False) if len(pts) else []
    write_glb(out / "scene.glb", pts[sub] if len(pts) else pts, cols[sub] if len(pts) else cols, cams)
    timings = {"write_points_colmap_s": time.perf_counter() - t0}
    t1 = time.perf_counter()
    mesh_info = write_mesh(out, result, mesh)
    timings["mesh_s"] = time.perf_counter() - t1
    return {"num_points": int(len(pts)), "mesh": mesh_info, "timings": timings}
