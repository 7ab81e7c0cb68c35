"""Report of a `run_sparse_recon` run: report.json (machine-readable), report.md (human-readable)
and cameras.png (camera plot; estimated cameras Sim(3)-aligned onto the ground truth when
SCENE_DIR/gt/cameras.json exists), errors.png (per-view / per-pair errors against gt).

Pose errors against gt: relative rotation error over all view pairs (degrees) and camera-centre
error after a Sim(3) fit of the estimated centres onto the gt centres, in % of the scene extent
(the largest distance between two gt camera centres), see recon.metrics. Relative distance
error (when gt/depth/<stem>.npy exists): median over random point pairs of the dense cloud of
|s d_est - d_gt| / d_gt with the median scale s (recon.metrics.relative_distance_report).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipelines._common import write_json
from recon.export import pair_table

logger = logging.getLogger("pipelines.report")


def evaluate_against_gt(result, scene_dir: Path | None) -> dict[str, Any]:
    """Pose errors (and the relative distance error when gt depth exists) of a reconstruction."""
    if scene_dir is None:
        return {}
    gt_file = Path(scene_dir) / "gt" / "cameras.json"
    if not gt_file.is_file():
        return {}
    from recon.io import read_cameras_json
    from recon.metrics import pose_error_report

    try:
        gt_poses, gt_cams = read_cameras_json(gt_file)
    except (ValueError, KeyError, OSError) as exc:
        logger.warning("%s: unreadable ground truth (%s)", gt_file, exc)
        return {"error": f"unreadable ground truth: {exc}"}
    names = result.names
    est = {n: T for n, T in zip(names, result.cam_to_world) if n in gt_poses}
    out: dict[str, Any] = {"file": str(gt_file)}
    if len(est) >= 2:
        pe = pose_error_report(est, {n: gt_poses[n] for n in est})
        out["poses"] = pe.to_json()
        aligned = result.info.get("aligned_cam_to_world")
        if aligned is not None:
            pa = pose_error_report({n: T for n, T in zip(names, aligned) if n in gt_poses},
                                   {n: gt_poses[n] for n in est})
            out["poses_before_refinement"] = {k: pa.to_json()[k] for k in
                                              ("max_rel_rot_deg", "mean_rel_rot_deg", "max_centre_err_pct",
                                               "mean_centre_err_pct")}
        out["missing_views"] = [n for n in gt_poses if n not in est]
    dist = relative_distance_vs_gt(result, Path(scene_dir), gt_poses, gt_cams)
    if dist is not None:
        out["relative_distance"] = dist
    return out


def relative_distance_vs_gt(result, scene_dir: Path, gt_poses, gt_cams, max_points: int = 20000,
                            seed: int = 0) -> dict[str, Any] | None:
    """Relative distance error of the dense reconstruction against gt depth + gt poses."""
    import cv2

    from recon.metrics import relative_distance_report

    scene = result.scene
    est_pts, gt_pts = [], []
    for k, name in enumerate(scene.view_names):
        f = scene_dir / "gt" / "depth" / f"{Path(name).stem}.npy"
        if not f.is_file() or name not in gt_poses:
            continue
        cam = scene.intrinsics[k]
        gd = np.load(f).astype(np.float32)
        gd = cv2.resize(gd, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        gcam = gt_cams[name].resized_to(cam.width, cam.height)
        ok = np.asarray(scene.masks[k], bool) & (scene.depth[k] > 0) & (gd > 0) & np.isfinite(gd)
        if not ok.any():
            continue
        vv, uu = np.nonzero(ok)
        est_pts.append(scene.points_world(k)[vv, uu])
        Pc = gcam.unproject(np.stack([uu, vv], 1).astype(np.float64), gd[vv, uu])
        T = gt_poses[name]
        gt_pts.append(Pc @ T[:3, :3].T + T[:3, 3])
    if not est_pts:
        return None
    e, g = np.concatenate(est_pts), np.concatenate(gt_pts)
    if len(e) > max_points:
        sel = np.random.default_rng(seed).choice(len(e), max_points, replace=False)
        e, g = e[sel], g[sel]
    if len(e) < 2:
        return None
    return relative_distance_report(e, g, n_pairs=20000, seed=seed).to_json()


def build_report(result, opts, scene_dir: Path | None, num_points: int = 0, mesh: dict | None = None,
                 ignored: Sequence[str] = (), extra_timings: dict[str, float] | None = None) -> dict[str, Any]:
    """The report.json document of a run."""
    scene = result.scene
    images = {}
    for n, k in enumerate(result.recon_idx):
        v = result.views[k]
        images[v.name] = {
            "intrinsics": v.intrinsics.to_dict(),
            "intrinsics_source": v.source,
            "intrinsics_confidence": v.confidence,
            "calibration_notes": list(v.notes),
            "cam_to_world": np.asarray(result.cam_to_world[n]).tolist(),
            "depth_resolution": [scene.intrinsics[n].width, scene.intrinsics[n].height],
            "valid_depth_fraction": float(np.mean(scene.masks[n])),
            "refinement_observations": (result.refine.per_view_observations[k]
                                        if result.refine is not None and result.refine.per_view_observations else None),
        }
    align_info = scene.info or {}
    opt = align_info.get("optimizer", {}) if isinstance(align_info, dict) else {}
    rep: dict[str, Any] = {
        "scene_dir": str(scene_dir) if scene_dir is not None else None,
        "num_images": result.info.get("num_input_images",
                                      len(result.views) + len([s for s in result.skipped
                                                               if s not in {v.name for v in result.views}])),
        "num_reconstructed": len(result.recon_idx),
        "units": "metres" if scene.metric else "arbitrary",
        "pose_convention": "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)",
        "images": images,
        "skipped": dict(result.skipped),
        "ignored_files": list(ignored),
        "pair_graph": {"graph": opts.graph, "generator": result.pointmaps.method,
                       "generator_description": _generator_description(result.pointmaps.method),
                       **({"generator_info": result.pointmaps.info} if getattr(result.pointmaps, "info", None) else {}),
                       "pairs": pair_table(result)},
        "calibration_methods": _calibration_descriptions(v["intrinsics_source"] for v in images.values()),
        "alignment": {
            "loss": float(scene.loss),
            "iterations": opt.get("iterations"),
            "optimizer": (align_info.get("options", {}) or {}).get("optimizer") if isinstance(align_info, dict) else None,
            "optimize_focal": opts.optimize_focal,
            "initialisation": (align_info.get("initialisation", "global alignment")
                               if isinstance(align_info, dict) else "global alignment"),
            "note": align_info.get("alignment_error") or align_info.get("optimize_focal_fallback")
            if isinstance(align_info, dict) else None,
        },
        "refinement": result.refine.to_json() if result.refine is not None else {"ok": False, "message": "not run"},
        "self_calibration": result.info.get("self_calibration"),
        "principal_point_check": result.info.get("principal_point_check"),
        "poses": result.pose_reliability.to_json() if result.pose_reliability is not None else None,
        "alternative_cameras": "alternative_cameras.json" if result.info.get("alternative_cameras") else None,
        "num_points": int(num_points),
        "mesh": mesh or {},
        "timings": {**result.timings, **(extra_timings or {})},
        "pointmap_timings": result.pointmaps.timings,
        "options": opts.to_json(),
        "resolutions": {"working_max_side": opts.max_side, "alignment_max_side": opts.align_side},
    }
    gt = evaluate_against_gt(result, scene_dir)
    if gt:
        rep["ground_truth"] = gt
    return rep


def _generator_description(name: str) -> str:
    from recon import generators

    try:
        return generators.get(name).description
    except ValueError:
        return ""


def _calibration_descriptions(sources) -> dict[str, str]:
    """{method: one-line description} of the calibration methods behind the given sources
    ("multiview+refined" -> multiview)."""
    from calib import registry

    out = {}
    for source in sources:
        base = registry.base_source(source)
        if base in registry.names():
            out[base] = registry.get(base).description
    return dict(sorted(out.items()))


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return "nan" if not np.isfinite(x) else f"{x:.{nd}f}"
    return str(x)


def report_markdown(rep: dict[str, Any]) -> str:
    """report.md text."""
    lines = ["# Sparse-view reconstruction report", ""]
    lines.append(f"Scene: `{rep.get('scene_dir')}` - {rep['num_reconstructed']} of {rep['num_images']} images "
                 f"reconstructed; units: {rep['units']}; poses {rep['pose_convention']}.")
    lines.append("")
    poses = rep.get("poses")
    if poses:  # recon.pose_reliability: what the pipeline's own checks say of the poses
        lines += [f"Poses **{poses['status']}**" + (f": {'; '.join(poses['reasons'])}." if poses["reasons"] else "."),
                  ""]
        pps = poses.get("principal_point_sensitivity")
        if pps:  # recon.identifiability.PrincipalPointSensitivity
            turn = pps["deg_per_px"]
            lines += ["A held principal point off by 1 px turns the poses by up to "
                      + (f"{turn:.3f} deg" if turn is not None and np.isfinite(turn) else "an undetermined angle")
                      + f" ({pps['view']}); the tracks "
                      + ("determine" if pps["principal_points_determined"] else "do **not** determine")
                      + " the estimated principal points.", ""]
        if rep.get("alternative_cameras"):
            lines += [f"The other model is in `{rep['alternative_cameras']}` (same format as cameras.json).", ""]
    gt = rep.get("ground_truth", {})
    if gt.get("poses"):
        pe = gt["poses"]
        lines += ["## Errors against ground truth", "",
                  "| measure | value |", "|---|---|",
                  f"| max relative rotation error (deg) | {_fmt(pe['max_rel_rot_deg'])} |",
                  f"| mean relative rotation error (deg) | {_fmt(pe['mean_rel_rot_deg'])} |",
                  f"| max camera-centre error (% of extent) | {_fmt(pe['max_centre_err_pct'])} |",
                  f"| mean camera-centre error (% of extent) | {_fmt(pe['mean_centre_err_pct'])} |"]
        before = gt.get("poses_before_refinement")
        if before:
            lines.append(f"| before refinement: max rel. rotation (deg) / max centre (%) | "
                         f"{_fmt(before['max_rel_rot_deg'])} / {_fmt(before['max_centre_err_pct'])} |")
        if gt.get("relative_distance"):
            lines.append(f"| median relative distance error | {_fmt(gt['relative_distance']['median_rel_dist_err'], 4)} |")
        lines += ["", "Centre errors after a Sim(3) fit onto the gt centres; extent = largest gt camera distance.",
                  "![cameras](cameras.png)", ""]
    lines += ["## Cameras", "", "| image | fx | fy | cx | cy | size | source | confidence | valid depth |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, e in rep["images"].items():
        k = e["intrinsics"]
        lines.append(f"| {name} | {k['fx']:.2f} | {k['fy']:.2f} | {k['cx']:.2f} | {k['cy']:.2f} | "
                     f"{k['width']}x{k['height']} | {e['intrinsics_source']} | {_fmt(e['intrinsics_confidence'], 2)} | "
                     f"{100 * e['valid_depth_fraction']:.1f}% |")
    if rep.get("calibration_methods"):
        lines += [""] + [f"- {name}: {desc}" for name, desc in rep["calibration_methods"].items()]
    noted = {name: e["calibration_notes"] for name, e in rep["images"].items() if e.get("calibration_notes")}
    if noted:  # why each source and confidence (e.g. whether a multi-view focal was corroborated)
        lines += ["", "Calibration notes:", ""] + [f"- {name}: {'; '.join(notes)}" for name, notes in noted.items()]
    if not gt.get("poses"):
        lines += ["", "![cameras](cameras.png)"]
    if rep["skipped"]:
        lines += ["", "## Skipped images", ""]
        lines += [f"- `{n}`: {r}" for n, r in rep["skipped"].items()]
    if rep.get("ignored_files"):
        lines += ["", f"Ignored non-image files: {', '.join(rep['ignored_files'])}"]
    pg = rep["pair_graph"]
    lines += ["", f"## Pair graph ({pg['graph']}, generator {pg['generator']})", ""]
    if pg.get("generator_description"):
        lines += [f"Generator: {pg['generator_description']}"
                  + (f"; checkpoint `{pg['generator_info']['checkpoint']}`"
                     if isinstance(pg.get("generator_info"), dict) and pg["generator_info"].get("checkpoint") else ""),
                  ""]
    lines += ["| pair | status | matches | inliers | median tri. angle (deg) | note |", "|---|---|---|---|---|---|"]
    for p in pg["pairs"]:
        note = p.get("reason", p.get("generator", ""))
        lines.append(f"| {p['i']} - {p['j']} | {p['status']} | {p['matches']} | {p['inliers']} | "
                     f"{p['median_tri_angle_deg']:.2f} | {note} |")
    al, rf = rep["alignment"], rep["refinement"]
    lines += ["", "## Alignment and refinement", "",
              f"- initialisation: {al.get('initialisation')}" + (f" ({al['note']})" if al.get("note") else ""),
              f"- global alignment loss: {_fmt(al['loss'], 6)} ({_fmt(al.get('iterations'))} iterations, "
              f"optimize focal: {al['optimize_focal']})",
              f"- bundle-adjustment refinement ({rf.get('intrinsics', '')}): "
              + (f"{rf['num_points']} tracks, {rf['num_observations']} observations, mean reprojection error "
                 f"{_fmt(rf['initial_mean_reprojection_error_px'])} -> {_fmt(rf['final_mean_reprojection_error_px'])} px"
                 if rf.get("ok") else f"not applied ({rf.get('message', '')})"),
              *_intrinsics_lines(rep),
              f"- points in points.ply: {rep['num_points']}",
              f"- mesh: {rep['mesh'].get('method', '-')}"
              + ("" if rep["mesh"].get("written", rep["mesh"].get("method") == "none")
                 else f" (not written: {rep['mesh'].get('message', '')})"),
              "", "## Timings (s)", "", "| step | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in rep["timings"].items() if isinstance(v, (int, float))]
    lines.append("")
    return "\n".join(lines)


def _intrinsics_lines(rep: dict[str, Any]) -> list[str]:
    """What became of each view's intrinsic cue (kept / refined / replaced) and the comparison with
    the self-calibrated reconstruction, as report lines."""
    lines = []
    sel = (rep.get("refinement") or {}).get("intrinsics_selection") or {}
    if sel.get("decisions"):
        lines.append("- intrinsics: " + ", ".join(f"{n} {d}" for n, d in sel["decisions"].items()))
    spd = sel.get("pose_disagreement")
    if spd and spd.get("ambiguous"):
        lines.append(f"- AMBIGUOUS poses: the tracks do not reject the cue, but they fit every focal length freed as well, "
                     f"with poses up to {spd['max_rel_rot_deg']:.2f} deg apart")
    sc = rep.get("self_calibration")
    if sc:
        lines.append(f"- self-calibrated alternative: {sc['decision']} ({sc['reason']}"
                     + (f"; statistic {sc['statistic']:.1f} vs chi2({sc['df']}) {sc['chi2_threshold']:.1f}"
                        if sc.get("df") else "") + ")")
        pd = sc.get("pose_disagreement")
        if pd and pd.get("max_rel_rot_deg") is not None:
            lines.append(f"- poses of the two models differ by up to {pd['max_rel_rot_deg']:.2f} deg (relative rotation)"
                         + (": AMBIGUOUS - the tracks fit both equally well, so the poses are uncertain by about "
                            "that much" if pd.get("ambiguous") else ""))
    return lines


def _view_axes(C: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plot axes: up = mean of the cameras' up directions (-y, OpenCV), h1 = main horizontal
    direction of the camera centres, h2 = up x h1."""
    up = -Y.mean(0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-9 else np.array([0.0, -1.0, 0.0])
    D = C - C.mean(0)
    D = D - np.outer(D @ up, up)
    if len(C) > 1 and np.abs(D).sum() > 0:
        h1 = np.linalg.svd(D, full_matrices=False)[2][0]
    else:
        h1 = np.cross(up, [0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.cross(up, [1.0, 0.0, 0.0])
    h1 = h1 - (h1 @ up) * up
    h1 /= np.linalg.norm(h1)
    return h1, np.cross(up, h1), up


def plot_cameras(path: Path, names: Sequence[str], est: Sequence[np.ndarray], gt: dict[str, np.ndarray] | None = None,
                 sim3: dict[str, Any] | None = None) -> Path:
    """cameras.png: top view and side view of the camera centres with viewing directions, in
    axes fitted to the rig (up = mean camera up direction); gt cameras in grey when given
    (estimates mapped onto them by the Sim(3) `sim3` = {scale, R, t})."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    E = np.array([np.asarray(T) for T in est])
    if sim3 is not None:
        s, R, t = float(sim3["scale"]), np.array(sim3["R"]), np.array(sim3["t"])
        C, Z, Y = s * E[:, :3, 3] @ R.T + t, E[:, :3, 2] @ R.T, E[:, :3, 1] @ R.T
    else:
        C, Z, Y = E[:, :3, 3], E[:, :3, 2], E[:, :3, 1]
    G = np.array([gt[n] for n in names if n in gt]) if gt else None
    ref_C, ref_Y = (G[:, :3, 3], G[:, :3, 1]) if G is not None and len(G) else (C, Y)
    h1, h2, up = _view_axes(ref_C, ref_Y)
    allc = C if G is None else np.concatenate([C, G[:, :3, 3]])
    span = float(np.ptp(allc, axis=0).max()) if len(allc) > 1 else 1.0
    L = 0.12 * (span if span > 0 else 1.0)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8))
    for ax, (a, b), title in zip(axes, ((h1, h2), (h1, up)), ("top view", "side view (up = camera up)")):
        if G is not None:
            gc, gz = G[:, :3, 3], G[:, :3, 2]
            ax.scatter(gc @ a, gc @ b, c="0.6", s=40, marker="s", label="ground truth")
            for c, z in zip(gc, gz):
                ax.plot([c @ a, (c + L * z) @ a], [c @ b, (c + L * z) @ b], c="0.6")
        ax.scatter(C @ a, C @ b, c="tab:red", s=25, label="estimated")
        for c, z, n in zip(C, Z, names):
            ax.plot([c @ a, (c + L * z) @ a], [c @ b, (c + L * z) @ b], c="tab:red")
            ax.annotate(Path(n).stem, (c @ a, c @ b), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_errors(path: Path, pe: dict[str, Any]) -> Path:
    """errors.png: per-view centre error (% extent) and per-pair relative rotation error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    pv = pe["per_view"]
    axes[0].bar(range(len(pv)), [v["centre_err_pct"] for v in pv.values()], color="tab:blue")
    axes[0].set_xticks(range(len(pv)), [Path(n).stem for n in pv], rotation=60, fontsize=7)
    axes[0].set_ylabel("centre error (% of extent)")
    pp = pe["per_pair"]
    axes[1].bar(range(len(pp)), [p["rel_rot_err_deg"] for p in pp], color="tab:orange")
    axes[1].set_xticks(range(len(pp)), [f"{Path(p['i']).stem}-{Path(p['j']).stem}" for p in pp], rotation=90,
                       fontsize=6)
    axes[1].set_ylabel("relative rotation error (deg)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(out: Path, rep: dict[str, Any], result, scene_dir: Path | None) -> None:
    """report.json, report.md, cameras.png (and errors.png with gt) into `out`."""
    gt = rep.get("ground_truth", {})
    gt_poses = None
    if gt.get("poses"):
        from recon.io import read_cameras_json

        gt_poses, _ = read_cameras_json(Path(scene_dir) / "gt" / "cameras.json")
    try:
        names = result.names
        est = list(result.cam_to_world)
        sim3 = gt["poses"]["sim3_est_to_gt"] if gt.get("poses") else None
        plot_cameras(out / "cameras.png", names, est, gt_poses, sim3)
        if gt.get("poses"):
            plot_errors(out / "errors.png", gt["poses"])
    except Exception as exc:  # noqa: BLE001 - a plotting problem must not lose the run
        logger.warning("camera plot failed: %s", exc)
    (out / "report.md").write_text(report_markdown(rep))
    write_json(out / "report.json", rep)
