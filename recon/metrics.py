"""Pose and geometry error measures against ground truth (or pseudo ground truth).

Conventions: poses are camera-to-world 4x4 (OpenCV camera axes); all pairwise measures run
over the unordered pairs (i, j), i < j, in `itertools.combinations` order.

- relative rotation error of pair (i, j): geodesic angle between the estimated and the GT
  relative rotations R_i^T R_j (camera j -> camera i); invariant to any global similarity.
- camera-centre error: after the Sim(3) `align_cameras_sim3` maps the estimated world onto the
  GT world, ||s R C_est + t - C_gt||, absolute (GT units) and as a fraction of the scene extent.
  Scene extent = the largest distance between two GT camera centres (so 1 % means 1 % of the
  camera rig's diameter; for 2 views it is the baseline).
- relative distance error: see `relative_distance_report`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from recon.procrustes import umeyama

PoseInput = Sequence[np.ndarray] | np.ndarray


def _as_poses(name: str, poses: PoseInput) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be a list of 4x4 camera-to-world matrices, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _check_pair(est: PoseInput, gt: PoseInput, min_views: int = 2) -> tuple[np.ndarray, np.ndarray]:
    e, g = _as_poses("est_c2w", est), _as_poses("gt_c2w", gt)
    if e.shape[0] != g.shape[0]:
        raise ValueError(f"est has {e.shape[0]} poses, gt has {g.shape[0]}")
    if e.shape[0] < min_views:
        raise ValueError(f"need at least {min_views} poses, got {e.shape[0]}")
    return e, g


def pair_indices(n_views: int) -> list[tuple[int, int]]:
    """The unordered pairs (i, j), i < j, in the order the pairwise measures use."""
    return list(itertools.combinations(range(n_views), 2))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle(s) in degrees of (..., 3, 3) rotation matrices (numerically safe near 0)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    ang = np.degrees(Rotation.from_matrix(flat).magnitude())
    return ang.reshape(R.shape[:-2])


def relative_rotation_errors(est_c2w: PoseInput, gt_c2w: PoseInput) -> np.ndarray:
    """(n(n-1)/2,) degrees: angle between estimated and GT relative rotations for every pair i < j."""
    e, g = _check_pair(est_c2w, gt_c2w)
    pairs = pair_indices(e.shape[0])
    i, j = np.array(pairs).T
    rel_e = np.einsum("nji,njk->nik", e[i, :3, :3], e[j, :3, :3])  # R_i^T R_j
    rel_g = np.einsum("nji,njk->nik", g[i, :3, :3], g[j, :3, :3])
    return rotation_angle_deg(np.einsum("nji,njk->nik", rel_e, rel_g))


def relative_translation_angle_errors(est_c2w: PoseInput, gt_c2w: PoseInput) -> np.ndarray:
    """(n(n-1)/2,) degrees: angle between the estimated and GT directions of camera j's centre
    seen from camera i (in camera i's frame), sign-sensitive (0..180); needs no scale alignment."""
    e, g = _check_pair(est_c2w, gt_c2w)
    out = []
    for i, j in pair_indices(e.shape[0]):
        de = e[i, :3, :3].T @ (e[j, :3, 3] - e[i, :3, 3])
        dg = g[i, :3, :3].T @ (g[j, :3, 3] - g[i, :3, 3])
        ne, ng = np.linalg.norm(de), np.linalg.norm(dg)
        if ne == 0 or ng == 0:
            out.append(float("nan"))
            continue
        out.append(math.degrees(math.acos(float(np.clip(de @ dg / (ne * ng), -1.0, 1.0)))))
    return np.array(out)


def scene_extent(gt_c2w: PoseInput) -> float:
    """Largest distance between two GT camera centres (the normaliser of centre errors)."""
    g = _as_poses("gt_c2w", gt_c2w)
    C = g[:, :3, 3]
    if len(C) < 2:
        raise ValueError("scene extent needs at least 2 cameras")
    d = np.linalg.norm(C[:, None] - C[None], axis=2)
    return float(d.max())


def align_cameras_sim3(est_c2w: PoseInput, gt_c2w: PoseInput) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) (s, R, t) with C_gt ~ s R C_est + t, fitted by Umeyama on camera centres.

    With 2 views, or when the centres are collinear, the centres do not fix the rotation; as
    DUSt3R's `align_multiple_poses`, points on each camera's axes are added: C + eps * z-axis
    (and C + eps * y-axis, so that cameras looking along their baseline still fix the roll),
    eps = median pairwise centre distance / 100 in each world's own units.
    """
    e, g = _check_pair(est_c2w, gt_c2w)
    Ce, Cg = e[:, :3, 3], g[:, :3, 3]
    if e.shape[0] >= 3:
        try:
            return umeyama(Ce, Cg)
        except ValueError:
            pass  # collinear centres: use the axis points too

    def with_axes(P: np.ndarray, C: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(C[:, None] - C[None], axis=2)[np.triu_indices(len(C), 1)]
        eps = float(np.median(d)) / 100.0 if d.size and np.median(d) > 0 else 1e-2
        return np.concatenate([C, C + eps * P[:, :3, 2], C + eps * P[:, :3, 1]])

    return umeyama(with_axes(e, Ce), with_axes(g, Cg))


def camera_centre_errors(
    est_c2w: PoseInput, gt_c2w: PoseInput, *, extent: float | None = None, normalise: bool = True
) -> np.ndarray:
    """Per-view camera-centre errors after `align_cameras_sim3`.

    normalise=True: fraction of the scene extent (default: `scene_extent(gt_c2w)`; pass the
    dataset's own extent to override); False: absolute, in GT units.
    """
    e, g = _check_pair(est_c2w, gt_c2w)
    s, R, t = align_cameras_sim3(e, g)
    err = np.linalg.norm(s * e[:, :3, 3] @ R.T + t - g[:, :3, 3], axis=1)
    if not normalise:
        return err
    ext = scene_extent(g) if extent is None else float(extent)
    if not ext > 0:
        raise ValueError(f"scene extent must be positive, got {ext}")
    return err / ext


@dataclass
class PoseErrors:
    """Pose errors of an estimated rig against GT (degrees; centre errors in GT units and % extent)."""

    view_names: list[str]
    pairs: list[tuple[int, int]]
    rel_rot_err_deg: np.ndarray  # per pair
    rel_trans_angle_deg: np.ndarray  # per pair
    centre_err: np.ndarray  # per view, GT units
    centre_err_pct: np.ndarray  # per view, % of extent
    abs_rot_err_deg: np.ndarray  # per view, after the Sim(3) alignment
    extent: float
    sim3_scale: float
    sim3_R: np.ndarray
    sim3_t: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return len(self.view_names)

    @property
    def max_rel_rot_deg(self) -> float:
        return float(self.rel_rot_err_deg.max())

    @property
    def mean_rel_rot_deg(self) -> float:
        return float(self.rel_rot_err_deg.mean())

    @property
    def median_rel_rot_deg(self) -> float:
        return float(np.median(self.rel_rot_err_deg))

    @property
    def max_centre_err_pct(self) -> float:
        return float(self.centre_err_pct.max())

    @property
    def mean_centre_err_pct(self) -> float:
        return float(self.centre_err_pct.mean())

    @property
    def median_centre_err_pct(self) -> float:
        return float(np.median(self.centre_err_pct))

    def to_json(self) -> dict[str, Any]:
        return {
            "n_views": self.n_views,
            "max_rel_rot_deg": self.max_rel_rot_deg,
            "mean_rel_rot_deg": self.mean_rel_rot_deg,
            "median_rel_rot_deg": self.median_rel_rot_deg,
            "max_rel_trans_angle_deg": float(np.nanmax(self.rel_trans_angle_deg)),
            "median_rel_trans_angle_deg": float(np.nanmedian(self.rel_trans_angle_deg)),
            "max_centre_err_pct": self.max_centre_err_pct,
            "mean_centre_err_pct": self.mean_centre_err_pct,
            "median_centre_err_pct": self.median_centre_err_pct,
            "max_centre_err": float(self.centre_err.max()),
            "extent": self.extent,
            "extent_definition": "max distance between two GT camera centres",
            "sim3_est_to_gt": {"scale": self.sim3_scale, "R": self.sim3_R.tolist(), "t": self.sim3_t.tolist()},
            "per_view": {
                name: {
                    "centre_err": float(self.centre_err[k]),
                    "centre_err_pct": float(self.centre_err_pct[k]),
                    "abs_rot_err_deg": float(self.abs_rot_err_deg[k]),
                }
                for k, name in enumerate(self.view_names)
            },
            "per_pair": [
                {
                    "i": self.view_names[i],
                    "j": self.view_names[j],
                    "rel_rot_err_deg": float(self.rel_rot_err_deg[n]),
                    "rel_trans_angle_deg": float(self.rel_trans_angle_deg[n]),
                }
                for n, (i, j) in enumerate(self.pairs)
            ],
            **self.extra,
        }


def pose_error_report(
    est_c2w: PoseInput | Mapping[str, np.ndarray],
    gt_c2w: PoseInput | Mapping[str, np.ndarray],
    view_names: Sequence[str] | None = None,
    *,
    extent: float | None = None,
) -> PoseErrors:
    """All pose errors of `est_c2w` against `gt_c2w` (lists of 4x4 camera-to-world, same order).

    Both may instead be {name: 4x4} mappings; then the views present in both are compared, in
    the estimate's order. `extent` overrides the default scene extent (see module docstring).
    """
    if isinstance(est_c2w, Mapping) or isinstance(gt_c2w, Mapping):
        if not (isinstance(est_c2w, Mapping) and isinstance(gt_c2w, Mapping)):
            raise ValueError("est_c2w and gt_c2w must both be mappings or both be sequences")
        names = [n for n in est_c2w if n in gt_c2w]
        e, g = _check_pair([est_c2w[n] for n in names], [gt_c2w[n] for n in names])
    else:
        e, g = _check_pair(est_c2w, gt_c2w)
        names = list(view_names) if view_names is not None else [str(k) for k in range(e.shape[0])]
        if len(names) != e.shape[0]:
            raise ValueError(f"{len(names)} view names for {e.shape[0]} poses")
    ext = scene_extent(g) if extent is None else float(extent)
    s, R, t = align_cameras_sim3(e, g)
    centre = np.linalg.norm(s * e[:, :3, 3] @ R.T + t - g[:, :3, 3], axis=1)
    abs_rot = rotation_angle_deg(np.einsum("ij,njk,nlk->nil", R, e[:, :3, :3], g[:, :3, :3]))
    return PoseErrors(
        view_names=list(names),
        pairs=pair_indices(e.shape[0]),
        rel_rot_err_deg=relative_rotation_errors(e, g),
        rel_trans_angle_deg=relative_translation_angle_errors(e, g),
        centre_err=centre,
        centre_err_pct=100.0 * centre / ext,
        abs_rot_err_deg=np.atleast_1d(abs_rot),
        extent=ext,
        sim3_scale=float(s),
        sim3_R=R,
        sim3_t=t,
    )


@dataclass
class DistanceErrors:
    """Relative distance error statistics over point pairs (see `relative_distance_report`)."""

    median: float
    mean: float
    scale: float
    n_pairs: int
    n_points: int

    def to_json(self) -> dict[str, Any]:
        return {
            "median_rel_dist_err": self.median,
            "mean_rel_dist_err": self.mean,
            "scale_est_to_gt": self.scale,
            "n_pairs": self.n_pairs,
            "n_points": self.n_points,
            "definition": "median over point pairs of |s*d_est - d_gt| / d_gt, s = median(d_gt / d_est)",
        }


def relative_distance_report(
    points_est: np.ndarray, points_gt: np.ndarray, n_pairs: int | None = 10000, seed: int = 0
) -> DistanceErrors:
    """Scale-free error of the geometry from distances between corresponding points.

    points_est, points_gt: (N, 3) corresponding points (rows with a non-finite value in either
    are dropped). Point pairs: all N(N-1)/2 pairs when `n_pairs` is None or at least that many,
    else `n_pairs` pairs (a, b), a != b, drawn uniformly with replacement (numpy Generator `seed`).
    Pairs with d_gt = 0 are dropped. With d = ||X_a - X_b||, the global scale is
    s = median(d_gt / d_est) over pairs with d_est > 0 and each pair's error is
    |s d_est - d_gt| / d_gt; `median` (the headline figure) and `mean` summarise them.
    """
    e = np.asarray(points_est, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(points_gt, dtype=np.float64).reshape(-1, 3)
    if e.shape != g.shape:
        raise ValueError(f"points_est {e.shape} and points_gt {g.shape} must correspond")
    keep = np.isfinite(e).all(1) & np.isfinite(g).all(1)
    e, g = e[keep], g[keep]
    n = e.shape[0]
    if n < 2:
        raise ValueError(f"relative distance error needs at least 2 finite corresponding points, got {n}")
    total = n * (n - 1) // 2
    if n_pairs is None or n_pairs >= total:
        a, b = np.triu_indices(n, 1)
    else:
        if n_pairs < 1:
            raise ValueError(f"n_pairs must be >= 1, got {n_pairs}")
        rng = np.random.default_rng(seed)
        a = rng.integers(0, n, size=int(n_pairs))
        b = (a + rng.integers(1, n, size=int(n_pairs))) % n
    d_est = np.linalg.norm(e[a] - e[b], axis=1)
    d_gt = np.linalg.norm(g[a] - g[b], axis=1)
    ok = d_gt > 0
    d_est, d_gt = d_est[ok], d_gt[ok]
    pos = d_est > 0
    if not pos.any():
        raise ValueError("all estimated points coincide; relative distance error undefined")
    s = float(np.median(d_gt[pos] / d_est[pos]))
    err = np.abs(s * d_est - d_gt) / d_gt
    return DistanceErrors(float(np.median(err)), float(np.mean(err)), s, int(err.size), n)


def relative_distance_error(
    points_est: np.ndarray, points_gt: np.ndarray, n_pairs: int | None = 10000, seed: int = 0
) -> float:
    """Median relative distance error (a fraction; see `relative_distance_report`)."""
    return relative_distance_report(points_est, points_gt, n_pairs=n_pairs, seed=seed).median


#: disagreement (deg, max relative rotation) of two models the test cannot separate above which
#: the poses are reported as ambiguous (`PoseDisagreement.ambiguous`; recon.self_calibration and
#: recon.model_selection): the pose suite's accuracy target for the centred protocol
AMBIGUOUS_POSES_DEG = 1.0


@dataclass
class PoseDisagreement:
    """How far apart the poses of two models adjusted on the same tracks are (the intrinsic cue
    held, and a self-calibrated model): max_rel_rot_deg over every pair of the views in both (the
    angle between the two relative rotations; gauge-free), per_view_deg the median over the pairs
    with that view (a view whose every pair disagrees stands out). `ambiguous`: the test between
    the two models separated neither, and they disagree by more than AMBIGUOUS_POSES_DEG - the
    poses are then uncertain by about that angle, whichever model is kept."""

    max_rel_rot_deg: float
    per_view_deg: dict[int, float]
    ambiguous: bool = False

    def most_disagreeing(self, n: int = 2) -> list[int]:
        """The n views with the largest per-view disagreement, largest first."""
        return sorted(self.per_view_deg, key=lambda k: -self.per_view_deg[k])[:n]

    def to_json(self, name) -> dict[str, Any]:
        return {"max_rel_rot_deg": self.max_rel_rot_deg, "ambiguous": self.ambiguous,
                "ambiguous_above_deg": AMBIGUOUS_POSES_DEG,
                "per_view_deg": {name(k): v for k, v in self.per_view_deg.items()}}


def pose_disagreement(a: Mapping[int, np.ndarray], b: Mapping[int, np.ndarray]) -> PoseDisagreement:
    """Relative-rotation disagreement of two camera-to-world pose sets over the views in both."""
    views = sorted(set(a) & set(b))
    if len(views) < 2:
        return PoseDisagreement(float("nan"), {})
    errs = relative_rotation_errors([a[v] for v in views], [b[v] for v in views])
    per_pair: dict[int, list[float]] = {v: [] for v in views}
    for (i, j), e in zip(pair_indices(len(views)), errs):
        per_pair[views[i]].append(float(e))
        per_pair[views[j]].append(float(e))
    return PoseDisagreement(float(np.max(errs)), {v: float(np.median(e)) for v, e in per_pair.items()})


def poses_ambiguous(statistic: float, threshold: float, disagreement_deg: float) -> bool:
    """The test separates neither model (|statistic| <= threshold: neither explains the tracks
    clearly better) and their poses are more than AMBIGUOUS_POSES_DEG apart."""
    return bool(abs(statistic) <= threshold and disagreement_deg > AMBIGUOUS_POSES_DEG)
