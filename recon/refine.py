"""Final pose refinement: bundle adjustment over the SIFT tracks with the intrinsics held FIXED.

The global alignment of dense pointmaps gives good but not tight poses (dense disparities are
noisy at depth edges). This step takes the aligned poses as initialisation, builds feature tracks
from the inlier matches of every verified pair, triangulates them, and runs pycolmap's bundle
adjustment (Ceres, Cauchy loss) over poses and points only: focal lengths and principal points are
constant, exactly as given. Outlier observations are removed between rounds.

Poses are camera-to-world 4x4 (OpenCV axes) in and out; pixels are OpenCV pixels at the
resolution of the features (the working resolution).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics
from calib.geometry import triangulate_linear
from recon.features import Features, TwoViewGeometry, triangulate_rays, unit_rays
from recon.pycolmap_bridge import (
    c2w_from_rigid,
    image_cam_from_world,
    quiet_pycolmap,
    rigid_from_c2w,
)

logger = logging.getLogger(__name__)


def build_tracks(
    n_views: int, geometries: Mapping[tuple[int, int], TwoViewGeometry], views: Sequence[int] | None = None
) -> list[np.ndarray]:
    """Union-find over the inlier matches of the usable pairs -> tracks as (L, 2) int arrays of
    (view, keypoint index). Tracks that see one view twice (inconsistent matches) are dropped.
    `views` restricts to a subset of view indices."""
    allowed = set(range(n_views) if views is None else views)
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(x):
        root = x
        while parent.get(root, root) != root:
            root = parent[root]
        while parent.get(x, x) != root:
            parent[x], x = root, parent[x]
        return root

    for (a, b), geo in geometries.items():
        if not geo.ok or a not in allowed or b not in allowed:
            continue
        for ka, kb in geo.matches:
            na, nb = (a, int(ka)), (b, int(kb))
            parent.setdefault(na, na)
            parent.setdefault(nb, nb)
            ra, rb = find(na), find(nb)
            if ra != rb:
                parent[rb] = ra
    groups: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in parent:
        groups.setdefault(find(node), []).append(node)
    tracks = []
    for members in groups.values():
        vs = [m[0] for m in members]
        if len(members) >= 2 and len(set(vs)) == len(vs):
            tracks.append(np.array(sorted(members), dtype=np.int64))
    return tracks


def _world_to_cam(c2w: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(c2w)
    return T[:3, :4]


def triangulate_tracks(
    tracks: Sequence[np.ndarray],
    features: Sequence[Features],
    intrinsics: Sequence[Intrinsics],
    cam_to_world: Sequence[np.ndarray],
    max_error_px: float = 4.0,
    min_angle_deg: float = 1.0,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Linear (DLT) triangulation of each track in normalised coordinates, then removal of
    observations whose reprojection error exceeds `max_error_px` (and re-triangulation).
    Returns (kept tracks, (T, 3) world points); tracks whose rays meet under less than
    `min_angle_deg` or that end with < 2 observations are dropped."""
    P = np.array([_world_to_cam(T) for T in cam_to_world])
    centres = np.array([np.asarray(T)[:3, 3] for T in cam_to_world])
    kept_tracks: list[np.ndarray] = []
    kept_points: list[np.ndarray] = []
    work = list(tracks)
    for _ in range(2):
        by_len: dict[int, list[np.ndarray]] = {}
        for tr in work:
            by_len.setdefault(len(tr), []).append(tr)
        retry: list[np.ndarray] = []
        for L, group in by_len.items():
            arr = np.stack(group)  # (n, L, 2)
            n = arr.shape[0]
            uv = np.zeros((n, L, 2))
            xn = np.zeros((n, L, 2))
            for o in range(L):
                views = arr[:, o, 0]
                kps = arr[:, o, 1]
                for v in np.unique(views):
                    sel = views == v
                    pts = features[v].keypoints[kps[sel]]
                    uv[sel, o] = pts
                    K = intrinsics[v]
                    xn[sel, o, 0] = (pts[:, 0] - K.cx) / K.fx
                    xn[sel, o, 1] = (pts[:, 1] - K.cy) / K.fy
            Xh = triangulate_linear(xn, P[arr[:, :, 0]])
            with np.errstate(divide="ignore", invalid="ignore"):
                X = Xh[:, :3] / Xh[:, 3:4]
            err = np.full((n, L), np.inf)
            for o in range(L):
                views = arr[:, o, 0]
                for v in np.unique(views):
                    sel = views == v
                    Xc = X[sel] @ P[v][:, :3].T + P[v][:, 3]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        proj = intrinsics[v].project(Xc)
                        e = np.linalg.norm(proj - uv[sel, o], axis=1)
                    err[sel, o] = np.where((Xc[:, 2] > 0) & np.isfinite(e), e, np.inf)
            good_obs = err < max_error_px
            for t in range(n):
                g = good_obs[t]
                if g.all():
                    rays = X[t] - centres[arr[t, :, 0]]
                    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
                    cos = rays @ rays.T
                    if np.degrees(np.arccos(np.clip(cos.min(), -1, 1))) >= min_angle_deg:
                        kept_tracks.append(arr[t])
                        kept_points.append(X[t])
                elif g.sum() >= 2:
                    retry.append(arr[t][g])
        work = retry
        if not work:
            break
    pts = np.array(kept_points).reshape(-1, 3)
    return kept_tracks, pts


@dataclass
class RefineResult:
    """Outcome of `refine_poses`. cam_to_world: refined 4x4 per view (input order); points: (N, 3)
    world points of the surviving tracks; tracks: their (view, keypoint) observations;
    errors in working-resolution pixels."""

    cam_to_world: list[np.ndarray]
    points: np.ndarray
    tracks: list[np.ndarray]
    initial_error_px: float = float("nan")
    final_error_px: float = float("nan")
    num_observations: int = 0
    per_view_observations: list[int] = field(default_factory=list)
    rounds: list[dict[str, Any]] = field(default_factory=list)
    ok: bool = True
    message: str = ""
    intrinsics: list[Intrinsics] | None = None  # refined intrinsics (when any were freed)
    free_views: list[int] = field(default_factory=list)
    selection: dict[str, Any] | None = None  # recon.model_selection.IntrinsicsSelection.to_json()
    #: recon.model_selection.IntrinsicsSelection.joint_models (the joint test's two fitted models)
    joint_models: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "message": self.message,
            "num_points": int(len(self.points)),
            "num_observations": self.num_observations,
            "per_view_observations": self.per_view_observations,
            "initial_mean_reprojection_error_px": self.initial_error_px,
            "final_mean_reprojection_error_px": self.final_error_px,
            "rounds": self.rounds,
            "intrinsics": ("fixed (focal lengths and principal points not refined)" if self.intrinsics is None
                           else "focal lengths refined, principal points fixed" if not self.free_views
                           else f"fixed, except views {sorted(self.free_views)} (guessed intrinsics: focal "
                                "length and principal point refined)"),
            **({"intrinsics_selection": self.selection} if self.selection is not None else {}),
        }


def _reprojection_errors(tracks, points, features, intrinsics, cam_to_world) -> list[np.ndarray]:
    """Per track, the reprojection error (px) of each observation (inf behind the camera)."""
    if not len(tracks):
        return []
    P = [_world_to_cam(T) for T in cam_to_world]
    lens = np.array([len(t) for t in tracks])
    flat = np.concatenate(tracks)
    X = np.asarray(points)[np.repeat(np.arange(len(tracks)), lens)]
    err = np.full(len(flat), np.inf)
    for v in np.unique(flat[:, 0]):
        sel = flat[:, 0] == v
        Xc = X[sel] @ P[v][:, :3].T + P[v][:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(intrinsics[v].project(Xc) - features[v].keypoints[flat[sel, 1]], axis=1)
        err[sel] = np.where((Xc[:, 2] > 0) & np.isfinite(e), e, np.inf)
    return np.split(err, np.cumsum(lens)[:-1])


def _ba_camera(cam: Intrinsics, camera_id: int, free: bool):
    """The pycolmap camera of one view in the bundle adjustment: PINHOLE when its intrinsics are
    held; a freed camera with square pixels (fx = fy, as every estimator here returns) becomes
    SIMPLE_PINHOLE, so one focal length is refined rather than two independent ones that a few
    views cannot tell apart."""
    import pycolmap

    if free and abs(cam.fx / cam.fy - 1.0) < 1e-9:
        return pycolmap.Camera(model="SIMPLE_PINHOLE", width=cam.width, height=cam.height, camera_id=camera_id,
                               params=[cam.fx, cam.cx + COLMAP_PIXEL_OFFSET, cam.cy + COLMAP_PIXEL_OFFSET])
    return cam.to_pycolmap(camera_id=camera_id)


def _bundle_adjust(tracks, points, features, intrinsics, cam_to_world, loss_scale_px, max_iterations,
                   refine_focal=False, num_threads=1, refine_pp=False, free_views=frozenset()):
    """One pycolmap bundle adjustment (the `refine_poses` flags): every view's intrinsics free
    with `refine_focal` / `refine_pp`, else only `free_views` (focal length and principal point)."""
    used = {int(v) for tr in tracks for v in tr[:, 0]}
    if refine_focal or refine_pp:
        variable, focal, pp = used, bool(refine_focal or free_views), bool(refine_pp or free_views)
    else:
        variable, focal, pp = {int(v) for v in free_views}, True, True
    return _run_ba(tracks, points, features, intrinsics, cam_to_world, variable, focal, pp, loss_scale_px,
                   max_iterations, num_threads)


def _run_ba(tracks, points, features, intrinsics, cam_to_world, variable, refine_focal, refine_pp,
            loss_scale_px=1.0, max_iterations=100, num_threads=1):
    """Bundle adjustment (Ceres via pycolmap, Cauchy loss of scale `loss_scale_px`) over poses and
    points; the cameras in `variable` also refine their focal length (`refine_focal`) and/or
    principal point (`refine_pp`) - pycolmap applies both flags to every variable camera. The
    others keep their intrinsics exactly. Returns (cam_to_world, points, summary, intrinsics)."""
    import pycolmap


    rec = pycolmap.Reconstruction()
    used_views = sorted({int(v) for tr in tracks for v in tr[:, 0]})
    variable = {int(v) for v in variable} & set(used_views) if (refine_focal or refine_pp) else set()
    for v in used_views:
        rec.add_camera_with_trivial_rig(_ba_camera(intrinsics[v], v + 1, v in variable))
        kp = features[v].keypoints + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(name=f"view{v}", keypoints=kp.astype(np.float64), camera_id=v + 1, image_id=v + 1)
        rec.add_image_with_trivial_frame(image, rigid_from_c2w(cam_to_world[v]))
    point_ids = []
    for tr, X in zip(tracks, points):
        track = pycolmap.Track([pycolmap.TrackElement(int(v) + 1, int(k)) for v, k in tr])
        point_ids.append(rec.add_point3D(np.asarray(X, np.float64), track, np.zeros(3, np.uint8)))
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = bool(variable) and bool(refine_focal)
    opts.refine_principal_point = bool(variable) and bool(refine_pp)
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = float(loss_scale_px)
    opts.ceres.solver_options.max_num_iterations = int(max_iterations)
    opts.ceres.solver_options.function_tolerance = 1e-8
    opts.ceres.solver_options.num_threads = int(num_threads)
    config = pycolmap.BundleAdjustmentConfig()
    for v in used_views:
        config.add_image(v + 1)
        if v not in variable:
            config.set_constant_cam_intrinsics(v + 1)
    for pid in point_ids:
        config.add_variable_point(pid)
    if len(used_views) >= 2:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_bundle_adjuster(opts, config, rec)
    summary = adjuster.solve()
    new_c2w = [np.array(T, dtype=np.float64) for T in cam_to_world]
    for v in used_views:
        image = rec.image(v + 1)
        new_c2w[v] = c2w_from_rigid(image_cam_from_world(image))
    new_points = np.array([rec.point3D(pid).xyz for pid in point_ids]).reshape(-1, 3)
    new_intr = list(intrinsics)
    for v in variable:
        new_intr[v] = Intrinsics.from_pycolmap(rec.camera(v + 1))
    return new_c2w, new_points, summary, new_intr


def refine_poses(
    cam_to_world: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    features: Sequence[Features],
    geometries: Mapping[tuple[int, int], TwoViewGeometry],
    views: Sequence[int] | None = None,
    init_max_error_px: float = 8.0,
    final_max_error_px: float = 2.0,
    rounds: int = 3,
    max_iterations: int = 100,
    refine_focal: bool = False,
    refine_principal_point: bool = False,
    free_intrinsics_views: Sequence[int] = (),
) -> RefineResult:
    """Bundle adjustment with fixed intrinsics over the tracks of the verified pairs.

    cam_to_world: initial poses (from the global alignment), one per view in the features' order;
    intrinsics: at the features' resolution; views: the indices to refine (others are kept as
    they are and get no observations). Observation thresholds shrink from `init_max_error_px`
    to `final_max_error_px` over the rounds. `refine_focal` frees the focal lengths (the "no
    intrinsic cue" setting); principal points stay fixed unless `refine_principal_point`.
    `free_intrinsics_views`: views whose focal length (one, square pixels) and principal point are
    refined while the others stay fixed (for intrinsics that are only a guess, e.g. the
    field-of-view prior; the fixed views anchor them).
    """
    quiet_pycolmap()
    intrinsics = list(intrinsics)
    n = len(cam_to_world)
    c2w = [np.asarray(T, dtype=np.float64) for T in cam_to_world]
    tracks = build_tracks(n, geometries, views)
    if not tracks:
        return RefineResult(c2w, np.zeros((0, 3)), [], ok=False, message="no feature tracks")
    # first pass without a threshold tells how far off the initial poses are
    _, pts0 = triangulate_tracks(tracks, features, intrinsics, c2w, max_error_px=np.inf, min_angle_deg=0.0)
    e0 = np.concatenate(_reprojection_errors(tracks, pts0, features, intrinsics, c2w)) if len(pts0) == len(tracks) \
        else np.array([init_max_error_px])
    e0 = e0[np.isfinite(e0)]
    side = max(max(k.width, k.height) for k in intrinsics)
    start = float(np.clip(3.0 * np.median(e0) if e0.size else init_max_error_px, init_max_error_px, 0.05 * side))
    thresholds = np.geomspace(start, final_max_error_px, max(2, rounds))
    tracks, points = triangulate_tracks(tracks, features, intrinsics, c2w, max_error_px=thresholds[0])
    if len(tracks) < 10:
        return RefineResult(c2w, points, tracks, ok=False,
                            message=f"too few consistent tracks to refine ({len(tracks)})")
    errs = _reprojection_errors(tracks, points, features, intrinsics, c2w)
    initial = float(np.mean(np.concatenate(errs)))
    log: list[dict[str, Any]] = []
    for r, thr in enumerate(thresholds):
        c2w_new, points_new, summary, intrinsics = _bundle_adjust(
            tracks, points, features, intrinsics, c2w, 1.0, max_iterations, refine_focal,
            refine_pp=refine_principal_point, free_views=frozenset(int(v) for v in free_intrinsics_views))
        errs = _reprojection_errors(tracks, points_new, features, intrinsics, c2w_new)
        c2w, points = c2w_new, points_new
        # drop bad observations; re-triangulate tracks that lost some
        next_thr = thresholds[min(r + 1, len(thresholds) - 1)]
        keep_tracks, keep_points, redo = [], [], []
        for tr, X, e in zip(tracks, points, errs):
            good = e < next_thr
            if good.all():
                keep_tracks.append(tr)
                keep_points.append(X)
            elif good.sum() >= 2:
                redo.append(tr[good])
        if redo:
            t2, p2 = triangulate_tracks(redo, features, intrinsics, c2w, max_error_px=next_thr)
            keep_tracks += t2
            keep_points += list(p2)
        all_err = np.concatenate(errs)
        log.append({
            "round": r + 1,
            "num_points": len(tracks),
            "mean_error_px": float(np.mean(all_err[np.isfinite(all_err)])),
            "median_error_px": float(np.median(all_err[np.isfinite(all_err)])),
            "termination": str(getattr(summary, "termination_type", "")),
        })
        tracks, points = keep_tracks, np.array(keep_points).reshape(-1, 3)
        if len(tracks) < 10:
            break
    errs = _reprojection_errors(tracks, points, features, intrinsics, c2w)
    flat = np.concatenate(errs) if errs else np.zeros(0)
    per_view = [0] * n
    for tr in tracks:
        for v in tr[:, 0]:
            per_view[int(v)] += 1
    return RefineResult(
        c2w, points, tracks, initial, float(np.mean(flat)) if flat.size else float("nan"),
        int(flat.size), per_view, log, free_views=sorted(int(v) for v in free_intrinsics_views),
        intrinsics=intrinsics if (refine_focal or refine_principal_point or len(free_intrinsics_views)) else None,
    )


def depth_scale_corrections(
    depths: Sequence[np.ndarray],
    depth_intrinsics: Sequence[Intrinsics],
    result: RefineResult,
    features: Sequence[Features],
    feature_intrinsics: Sequence[Intrinsics],
) -> list[float]:
    """Per-view factor s_k making view k's dense depth agree with the refined sparse points:
    s_k = median(z_refined / z_dense) over view k's track observations (1.0 where < 10 samples)."""
    scales = []
    by_view: dict[int, list[tuple[int, np.ndarray]]] = {}
    for tr, X in zip(result.tracks, result.points):
        for v, k in tr:
            by_view.setdefault(int(v), []).append((int(k), X))
    for v, depth in enumerate(depths):
        obs = by_view.get(v, [])
        if len(obs) < 10 or depth is None:
            scales.append(1.0)
            continue
        kps = features[v].keypoints[[k for k, _ in obs]]
        Xw = np.array([X for _, X in obs])
        P = _world_to_cam(result.cam_to_world[v])
        z = Xw @ P[2, :3] + P[2, 3]
        fi, di = feature_intrinsics[v], depth_intrinsics[v]
        sx, sy = di.width / fi.width, di.height / fi.height
        u = np.clip(np.round((kps[:, 0] + 0.5) * sx - 0.5).astype(int), 0, di.width - 1)
        w = np.clip(np.round((kps[:, 1] + 0.5) * sy - 0.5).astype(int), 0, di.height - 1)
        zd = depth[w, u]
        ok = (zd > 0) & (z > 0) & np.isfinite(zd)
        scales.append(float(np.median(z[ok] / zd[ok])) if ok.sum() >= 10 else 1.0)
    return scales


# --------------------------------------------------------------------------------------------
# dense cloud after alignment / refinement
# --------------------------------------------------------------------------------------------
def fused_point_cloud(
    scene,
    images: Sequence[np.ndarray] | None = None,
    rel_tol: float = 0.02,
    min_support: int = 1,
    max_points: int | None = 2_000_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Confidence-filtered, multi-view-consistent world points of a Scene.

    A pixel of view k is kept when it is in `scene.masks[k]` and, projected into at least
    `min_support` other views, lands on a pixel whose depth agrees within `rel_tol` (relative);
    with a single view only the mask applies. images: per view (H, W, 3) float [0, 1] at the
    scene resolution for colours. Returns (points (N, 3), colors (N, 3) uint8, source (N, 3) int
    rows of (view, v, u))."""
    n = len(scene.view_names)
    pts_all, col_all, src_all = [], [], []
    c2w = [np.asarray(T) for T in scene.cam_to_world]
    w2c = [np.linalg.inv(T) for T in c2w]
    for k in range(n):
        mask = np.asarray(scene.masks[k], bool) & (scene.depth[k] > 0)
        if not mask.any():
            continue
        vv, uu = np.nonzero(mask)
        P = scene.points_world(k)[vv, uu]
        support = np.zeros(len(P), np.int32)
        for m in range(n):
            if m == k:
                continue
            cam = scene.intrinsics[m]
            Pc = P @ w2c[m][:3, :3].T + w2c[m][:3, 3]
            z = Pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = cam.project(Pc)
            ui = np.round(uv[:, 0]).astype(np.int64, copy=False) if len(uv) else np.zeros(0, np.int64)
            vi = np.round(uv[:, 1]).astype(np.int64, copy=False) if len(uv) else np.zeros(0, np.int64)
            inside = (z > 0) & (ui >= 0) & (vi >= 0) & (ui < cam.width) & (vi < cam.height)
            dm = np.zeros(len(P))
            dm[inside] = scene.depth[m][vi[inside], ui[inside]]
            ok = inside & (dm > 0) & (np.abs(z - dm) <= rel_tol * dm)
            support += ok
        keep = support >= min_support if n > 1 else np.ones(len(P), bool)
        pts_all.append(P[keep])
        if images is not None:
            col_all.append(np.clip(np.round(np.asarray(images[k])[vv[keep], uu[keep]] * 255), 0, 255).astype(np.uint8))
        else:
            col_all.append(np.full((int(keep.sum()), 3), 200, np.uint8))
        src_all.append(np.stack([np.full(int(keep.sum()), k), vv[keep], uu[keep]], 1))
    if not pts_all:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.int64)
    pts = np.concatenate(pts_all)
    cols = np.concatenate(col_all)
    src = np.concatenate(src_all)
    if max_points is not None and len(pts) > max_points:
        sel = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        sel.sort()
        pts, cols, src = pts[sel], cols[sel], src[sel]
    return pts, cols, src


# --------------------------------------------------------------------------------------------
# fallback initialisation (when the global alignment cannot place every view)
# --------------------------------------------------------------------------------------------
@dataclass
class IncrementalInit:
    """Poses from incremental registration. cam_to_world[k] is None for unregistered views;
    `reasons` says why a view could not be registered."""

    cam_to_world: list[np.ndarray | None]
    registered: list[int]
    reasons: dict[int, str] = field(default_factory=dict)
    seed_pair: tuple[int, int] | None = None
    intrinsics: list[Intrinsics] | None = None  # with guessed views' intrinsics refined
    placements: dict[int, str] = field(default_factory=dict)  # views placed by a pair's relative pose: how

    def to_json(self) -> dict[str, Any]:
        return {"registered": self.registered, "seed_pair": self.seed_pair,
                "unregistered": {str(k): v for k, v in self.reasons.items()},
                "placed_by_pair": {str(k): v for k, v in self.placements.items()}}


def _restrict(tracks: Sequence[np.ndarray], allowed: set[int]) -> list[np.ndarray]:
    out = []
    for tr in tracks:
        sub = tr[np.isin(tr[:, 0], list(allowed))]
        if len(sub) >= 2:
            out.append(sub)
    return out


def incremental_init(
    intrinsics: Sequence[Intrinsics],
    features: Sequence[Features],
    geometries: Mapping[tuple[int, int], TwoViewGeometry],
    views: Sequence[int] | None = None,
    min_pnp_inliers: int = 15,
    pnp_error_px: float = 4.0,
    guessed: Sequence[int] = (),
    local_ba: bool = True,
    refine_focal: bool = False,
) -> IncrementalInit:
    """Classic incremental registration with fixed intrinsics, used as the bundle adjustment's
    initialisation when the global alignment fails: the verified pair with the most inliers
    (weighted by triangulation angle) fixes two cameras (unit baseline), its tracks are
    triangulated, then each further view is registered by PnP RANSAC (OpenCV SQPnP) on the
    tracks it shares with the model, and new tracks are triangulated. `guessed` views (intrinsics
    only a prior) are avoided for the initial pair and get their intrinsics refined by the local
    bundle adjustment (`local_ba`) that follows each registration; `.intrinsics` returns them.
    `refine_focal` frees every view's focal length in those adjustments (no intrinsic cue)."""

    n = len(intrinsics)
    allowed = set(range(n) if views is None else views)
    tracks = build_tracks(n, geometries, sorted(allowed))
    c2w: list[np.ndarray | None] = [None] * n
    ok = [(k, g) for k, g in geometries.items() if g.ok and k[0] in allowed and k[1] in allowed]
    if not ok:
        return IncrementalInit(c2w, [], {v: "no verified pair" for v in allowed})
    guess = set(int(v) for v in guessed)
    intrinsics = list(intrinsics)

    def seed_score(kg):
        (i, j), geo = kg
        trust = 0.1 ** len({i, j} & guess)
        return trust * geo.num_inliers * min(1.0, geo.median_tri_angle_deg / 10.0)

    (a, b), g = max(ok, key=seed_score)
    c2w[a] = np.eye(4)
    c2w[b] = g.cam2_to_cam1
    reg = {a, b}
    reasons: dict[int, str] = {}
    placements: dict[int, str] = {}
    memo: dict[tuple[int, int], str] = {}  # `_reproduced` per pair, kept across the rounds
    while True:
        sub = _restrict(tracks, reg)
        kept, pts = triangulate_tracks(sub, features, intrinsics, [T if T is not None else np.eye(4) for T in c2w],
                                       max_error_px=pnp_error_px, min_angle_deg=0.5)
        # 3-D point of each (view, keypoint) observation of a triangulated track
        point_of: dict[tuple[int, int], np.ndarray] = {}
        for tr_sub, X in zip(kept, pts):
            for v, kp in tr_sub:
                point_of[(int(v), int(kp))] = X
        lookup: dict[int, list[tuple[int, np.ndarray]]] = {}
        for tr in tracks:
            key = None
            for v, kp in tr:
                if (int(v), int(kp)) in point_of:
                    key = (int(v), int(kp))
                    break
            if key is None:
                continue
            X = point_of[key]
            for v, kp in tr:
                if int(v) not in reg and int(v) in allowed:
                    lookup.setdefault(int(v), []).append((int(kp), X))
        candidates = sorted(lookup.items(), key=lambda kv: -len(kv[1]))
        if not candidates or len(candidates[0][1]) < max(6, min_pnp_inliers):
            # A chain of pairs without common tracks (wide baselines: a-b and b-c verified, a-c
            # not): place the best-linked view by its pair's relative pose instead of PnP.
            # (not for guessed intrinsics: the pair's essential matrix used the guess, so its
            # rotation is as wrong as the guess, and nothing else constrains that view)
            placed = _place_by_pair(allowed - reg - guess, reg - guess, c2w, geometries, features, intrinsics,
                                    kept, pts, min_pnp_inliers, memo=memo)
            if placed is None:
                for v in allowed - reg:
                    n_corr = len(lookup.get(v, ()))
                    reasons[v] = (f"only {n_corr} 2D-3D correspondences" if n_corr
                                  else "shares no triangulated track with the registered views")
                break
            v, T, how = placed
            logger.info("view %d registered by %s", v, how)
            placements[v] = how
        else:
            v, corr = candidates[0]
            T, why = _pnp_c2w(corr, features[v], intrinsics[v], pnp_error_px, min_pnp_inliers)
            if T is None:
                reasons[v] = why
                for u, _ in candidates[1:]:
                    reasons.setdefault(u, "not reached before registration stopped")
                break
        c2w[v] = T
        reg.add(v)
        reasons.pop(v, None)
        if local_ba and len(reg) >= 3:
            res = refine_poses([T if T is not None else np.eye(4) for T in c2w], intrinsics, features, geometries,
                               views=sorted(reg), rounds=2, init_max_error_px=2 * pnp_error_px,
                               free_intrinsics_views=sorted(guess & reg), refine_focal=refine_focal)
            if res.ok:
                for k in reg:
                    c2w[k] = res.cam_to_world[k]
                if res.intrinsics is not None:
                    intrinsics = list(res.intrinsics)
        if reg == allowed:
            break
    out = IncrementalInit(c2w, sorted(reg), {k: r for k, r in reasons.items() if k not in reg}, (a, b),
                          placements=placements)
    out.intrinsics = intrinsics
    return out


def _pnp_c2w(corr: Sequence[tuple[int, np.ndarray]], feats: Features, cam: Intrinsics, error_px: float,
             min_inliers: int) -> tuple[np.ndarray | None, str]:
    """Camera-to-world pose from (keypoint index, world point) correspondences
    (calib.geometry.pnp_cam_to_world) -> (pose, "") or (None, why)."""
    from calib.geometry import pnp_cam_to_world

    obj = np.array([X for _, X in corr], dtype=np.float64)
    img = feats.keypoints[[kp for kp, _ in corr]].astype(np.float64)
    T, n_inl = pnp_cam_to_world(obj, img, cam.K, error_px, iterations=2000, confidence=0.9999,
                                min_inliers=min_inliers)
    return (T, "") if T is not None else (None, f"PnP found {n_inl} inliers (< {min_inliers})")


#: inliers a pair needs to place a view by its relative pose alone. Nothing cross-checks such a
#: registration (no track links the view to the model), so only a strong pair is trusted: in the
#: default pose suite every placement from a pair of >= 120 inliers was within 1.8 deg, while
#: pairs of 37-97 inliers gave three wrong ones out of six (5.9-22.9 deg: false essential matrices
#: fitted to repeated structure at 0.4 px)
CHAIN_MIN_INLIERS = 100
#: a weaker pair places a view only if its relative pose is found again from the matches at this
#: looser Lowe ratio, within CHAIN_AGREEMENT_DEG in rotation and baseline direction (`_reproduced`).
#: Measured on 41 verified pairs of 30-99 inliers (Herz-Jesu 3 views every 3rd and 5 consecutive,
#: castle-P19 3 every 3rd and 5 every 2nd, both zooms, seeds 0-4, true K): the five pairs 10-45 deg
#: wrong (planar twins, repeated windows) moved 5.5-49 deg when re-estimated; of the pairs that
#: stayed within 1 deg, the worst was 6.7 deg off (castle) - no worse than pairs of >= 100 inliers
#: on castle (up to 10.4 deg)
#: (a check against the pipeline's default ratio, StereoOptions.ratio = 0.8: pairs matched at 0.9
#: or looser are re-verified on about the same matches, which only catches RANSAC's instability)
CHAIN_CHECK_RATIO = 0.9
CHAIN_AGREEMENT_DEG = 1.0
#: neighbourhood (fraction of the image's long side) in which a pair's point borrows the depth
#: of the model's points seen in the same view, to scale a pair placed by its relative pose
PAIR_SCALE_RADIUS = 0.05


def _place_by_pair(unregistered: set[int], reg: set[int], c2w: list, geometries, features, intrinsics,
                   kept: Sequence[np.ndarray], pts: np.ndarray, min_inliers: int,
                   memo: dict[tuple[int, int], str] | None = None
                   ) -> tuple[int, np.ndarray, str] | None:
    """Camera-to-world pose of the unregistered view with the strongest verified pair to a
    registered view r, from that pair's relative pose (rotation and baseline direction are exact
    up to the pair's noise). The baseline's length is not observed when no track links the pair
    to the model; it is taken from depth: the pair's points, triangulated at unit baseline, are
    compared in view r with the depths of the model's points within PAIR_SCALE_RADIUS of them in
    the image (depth is locally smooth), median ratio; with no such neighbours, the ratio of the
    median depths in view r (a cruder guess, said so in the returned description). None when no
    unregistered view has a verified pair with a registered one of CHAIN_MIN_INLIERS inliers, or of
    `min_inliers` whose relative pose `_reproduced` confirms (the strongest pair that qualifies).
    `memo` keeps `_reproduced`'s outcome per pair across the registration's rounds (it depends only
    on the calibrated views' intrinsics, which do not change)."""
    from scipy.spatial import cKDTree

    memo = {} if memo is None else memo

    options = []
    for (i, j), g in geometries.items():
        if not g.ok or g.num_inliers < min_inliers:
            continue
        if i in reg and j in unregistered:
            options.append((i, j, (i, j), g))
        elif j in reg and i in unregistered:
            options.append((j, i, (i, j), g))
    best, check = None, ""
    for r, v, key, g in sorted(options, key=lambda o: -o[3].num_inliers):
        if g.num_inliers >= CHAIN_MIN_INLIERS:
            best = (r, v, g, key)
            break
        if key not in memo:
            memo[key] = _reproduced(g, features[key[0]], features[key[1]], intrinsics[key[0]], intrinsics[key[1]],
                                    min_inliers)
        check = memo[key]
        if check:
            best = (r, v, g, key)
            break
    if best is None:
        return None
    r, v, g, (i, j) = best
    # pose of v in r's frame at unit baseline (TwoViewGeometry: X_j = R X_i + t)
    T_rel = g.cam2_to_cam1 if i == r else np.vstack([np.column_stack([g.R, g.t]), [0, 0, 0, 1]])
    kp_i = features[i].keypoints[g.matches[:, 0]].astype(np.float64)
    kp_j = features[j].keypoints[g.matches[:, 1]].astype(np.float64)
    X_i, _ = triangulate_rays(unit_rays(intrinsics[i], kp_i), unit_rays(intrinsics[j], kp_j), g.R, g.t)
    X_r = X_i if i == r else X_i @ g.R.T + g.t  # the pair's points in camera r
    kp_r, z_pair = (kp_i if i == r else kp_j), X_r[:, 2]
    ok = np.isfinite(z_pair) & (z_pair > 0)
    # the model's points seen in view r: pixel and depth in r's camera frame
    w2c = np.linalg.inv(c2w[r])
    pix, z_model = [], []
    for tr, X in zip(kept, pts):
        hit = tr[tr[:, 0] == r]
        if len(hit):
            pix.append(features[r].keypoints[int(hit[0, 1])])
            z_model.append(float(w2c[2, :3] @ X + w2c[2, 3]))
    z_model = np.asarray(z_model)
    good = z_model > 0
    if ok.sum() < 3 or good.sum() < 3:
        return None
    pix = np.asarray(pix, dtype=np.float64)[good]
    z_model = z_model[good]
    radius = PAIR_SCALE_RADIUS * max(intrinsics[r].width, intrinsics[r].height)
    near = cKDTree(pix).query_ball_point(kp_r[ok], radius)
    ratios = [np.median(z_model[nb]) / z for nb, z in zip(near, z_pair[ok]) if nb]
    if len(ratios) >= 3:
        s = float(np.median(ratios))
        how = (f"the relative pose of pair ({i}, {j}) ({g.num_inliers} inliers; no common track: baseline from "
               f"the depths of {len(ratios)} nearby model points)")
    else:
        s = float(np.median(z_model) / np.median(z_pair[ok]))
        how = (f"the relative pose of pair ({i}, {j}) ({g.num_inliers} inliers; no common track and no nearby "
               f"model points: baseline from the median depths, a guess)")
    if check:
        how = how[:-1] + f"; {check})"
    T = T_rel.copy()
    T[:3, 3] *= s
    return v, np.asarray(c2w[r]) @ T, how


def _reproduced(g: TwoViewGeometry, f_i: Features, f_j: Features, cam_i: Intrinsics, cam_j: Intrinsics,
                min_inliers: int) -> str:
    """A weaker pair's relative pose is trusted for a chained placement only if it is found again
    from a larger match set: the pair re-matched at Lowe ratio CHAIN_CHECK_RATIO (more matches,
    more of them off the dominant plane) and re-verified must give the same rotation and baseline
    direction within CHAIN_AGREEMENT_DEG. A planar twin or a fit to repeated structure flips to
    another motion; a well-determined pose does not. Returns the description, "" when not."""
    from calib.features import match_features
    from recon.features import estimate_two_view
    from recon.metrics import rotation_angle_deg

    m = match_features(f_i, f_j, ratio=CHAIN_CHECK_RATIO)
    h = estimate_two_view(f_i, f_j, cam_i, cam_j, m, min_inliers=min_inliers, min_tri_angle_deg=0.0)
    if h.R is None or h.t is None or h.num_inliers < g.num_inliers:
        return ""
    rot = float(rotation_angle_deg(h.R @ g.R.T))
    tdir = float(np.degrees(np.arccos(np.clip(float(np.dot(h.t, g.t)), -1, 1))))
    if max(rot, tdir) > CHAIN_AGREEMENT_DEG:
        logger.info("pair not reproduced at ratio %.2f: %.2f deg rotation, %.2f deg baseline apart", CHAIN_CHECK_RATIO,
                    rot, tdir)
        return ""
    return (f"reproduced from {h.num_inliers} inliers at ratio {CHAIN_CHECK_RATIO} within {rot:.2f} deg rotation, "
            f"{tdir:.2f} deg baseline")


def depth_from_pairs(
    pairs: Sequence[Any], cam_to_world: Mapping[int, np.ndarray], intrinsics: Mapping[int, Intrinsics],
    min_conf: float = 3.0,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Per-view depth from the pairwise pointmaps once the poses are known (fallback for the
    global alignment): each pair's points are scaled by the ratio of the known camera distance
    to the pair's own baseline, view j's points are moved into camera j with the pair's relative
    pose, and the candidates of a pixel are fused by their median. Returns (depth, conf, mask)
    dicts keyed by view index, at the pointmaps' resolution."""
    cand: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for p in pairs:
        if p.i not in cam_to_world or p.j not in cam_to_world or p.cam_j_to_cam_i is None:
            continue
        base = float(np.linalg.norm(p.cam_j_to_cam_i[:3, 3]))
        dist = float(np.linalg.norm(cam_to_world[p.j][:3, 3] - cam_to_world[p.i][:3, 3]))
        if base <= 0 or dist <= 0:
            continue
        s = dist / base
        zi = np.where(p.valid_i, p.points_i_in_i[..., 2] * s, 0.0)
        Tji = np.linalg.inv(p.cam_j_to_cam_i)
        Pj = p.points_j_in_i.reshape(-1, 3) @ Tji[:3, :3].T + Tji[:3, 3]
        zj = np.where(p.valid_j, Pj[:, 2].reshape(p.valid_j.shape) * s, 0.0)
        cand.setdefault(p.i, []).append((zi.astype(np.float32), np.where(p.valid_i, p.conf_i, 0.0)))
        cand.setdefault(p.j, []).append((zj.astype(np.float32), np.where(p.valid_j, p.conf_j, 0.0)))
    depth, conf, mask = {}, {}, {}
    for v, cam in intrinsics.items():
        if v not in cand:
            depth[v] = np.zeros((cam.height, cam.width), np.float32)
            conf[v] = np.zeros_like(depth[v])
            mask[v] = np.zeros(depth[v].shape, bool)
            continue
        Z = np.stack([z for z, _ in cand[v]])
        C = np.stack([c for _, c in cand[v]])
        Zm = np.where(Z > 0, Z, np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels -> NaN -> 0 below
            d = np.nanmedian(Zm, axis=0) if len(Z) > 1 else Zm[0]
        d = np.nan_to_num(d, nan=0.0).astype(np.float32)
        c = C.max(0).astype(np.float32)
        depth[v], conf[v], mask[v] = d, c, (d > 0) & (c > min_conf)
    return depth, conf, mask
