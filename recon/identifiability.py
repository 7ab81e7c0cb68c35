"""What the feature tracks alone can determine: first-order (Cramer-Rao) bounds on the poses and
intrinsics at the TRUE cameras.

A benchmark run says how far one estimate landed; it does not say whether any estimator could have
done better with the same data. This module answers that for a set of views with known cameras:
the tracks are triangulated with the true cameras, and the bundle adjustment's Gauss-Newton
information at that point (points eliminated, the first observed pose fixed, the scale gauge
removed by a pseudo-inverse: `calib.bundle.parameter_covariance`) is inverted with three freedoms:

- "intrinsics held": the true K known (what a perfect cue gives);
- "focal free": every focal length unknown, principal points known (a centred crop whose cue holds
  the principal point at the image centre);
- "focal and principal point free": what the tracks determine on their own (a random-point crop,
  whose principal point no single-view cue in the project recovers).

The standard deviation of each relative rotation (the RMS angle of w_j - R_ij w_i, R_ij the
relative rotation, w the camera-frame increments of R <- exp(w) R) is, to first order, a lower
bound on the accuracy of ANY unbiased estimator from these tracks with that freedom; where it is
several degrees, no choice between models on the tracks reaches a 1-2 deg target there, and the
information must come from the cue. A principal-point shift of d px trades against a rotation of
about d / f, so free principal points typically leave rotations open by degrees. Where the data
do not determine some combination of the free parameters at all (two views with free principal
points, two cameras whose optical axes meet with free focal lengths - Bougnoux's singularity -,
cameras all aimed at one point: critical motions for self-calibration), the bound is inf rather
than that direction being projected out (`calib.bundle.parameter_covariance(unidentified_as_inf=True)`).

At a reconstruction's own final model (no truth), `assess_principal_point_sensitivity` gives the
report's `poses.principal_point_sensitivity`: the largest turn of a relative rotation per px of one
held principal point's error, and whether the tracks would determine the rotations with the
estimated principal points free.

Residual sigma: the residual RMS at the true cameras (degrees of freedom counted, at least
`sigma_px`), i.e. keypoint noise plus the ground truth's own error, which makes the bounds err on
the large side where the ground truth is imperfect; every bound scales linearly with it, their
ratios do not. Outliers are removed by the true cameras (observations more than `max_error_px`
off), which makes them err on the small side: an estimator has to find its outliers itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from calib.bundle import CAM_DOF, BundleProblem, parameter_covariance, point_residuals_px, solve
from calib.camera import Intrinsics
from recon.features import Features

#: the freedoms compared: label -> (focal lengths free, principal points free)
FREEDOMS: dict[str, tuple[bool, bool]] = {
    "intrinsics held": (False, False),
    "focal free": (True, False),
    "focal and principal point free": (True, True),
}


@dataclass
class PoseBound:
    """First-order standard deviations under one freedom. rotation_sd_deg: per view pair (i, j),
    i < j, the RMS relative rotation angle (deg); focal_sd: per view, of log f (relative);
    principal_point_sd_px: per view, the larger axis of the principal point's 1-sigma ellipse (px);
    nan where the quantity is held."""

    freedom: str
    rotation_sd_deg: dict[tuple[int, int], float]
    focal_sd: dict[int, float] = field(default_factory=dict)
    principal_point_sd_px: dict[int, float] = field(default_factory=dict)

    @property
    def max_rotation_sd_deg(self) -> float:
        return max(self.rotation_sd_deg.values(), default=float("nan"))

    def to_json(self, names: Sequence[str] | None = None) -> dict[str, Any]:
        name = (lambda k: names[k]) if names else str  # noqa: E731
        return {"freedom": self.freedom, "max_rotation_sd_deg": self.max_rotation_sd_deg,
                "rotation_sd_deg": {f"{name(i)}-{name(j)}": v for (i, j), v in self.rotation_sd_deg.items()},
                "focal_sd": {name(k): v for k, v in self.focal_sd.items()},
                "principal_point_sd_px": {name(k): v for k, v in self.principal_point_sd_px.items()}}


def problem_at_cameras(tracks: Sequence[np.ndarray], features: Sequence[Features], intrinsics: Sequence[Intrinsics],
                       cam_to_world: Sequence[np.ndarray], sigma_px: float = 0.05,
                       max_error_px: float = 2.0) -> tuple[BundleProblem, int]:
    """A bundle problem at the given cameras (square pixels: fx is the focal) over `tracks`
    ((L, 2) arrays of (view, keypoint)), triangulated with those cameras; observations more than
    `max_error_px` off are dropped, then the points (only) are adjusted. Returns (problem, number of
    tracks kept). Poses are camera-to-world (OpenCV axes); pixels at the features' resolution."""
    from recon.refine import triangulate_tracks

    kept, pts = triangulate_tracks(tracks, features, intrinsics, cam_to_world, max_error_px=max_error_px,
                                   min_angle_deg=1.0)
    if len(kept) < 10:
        raise ValueError(f"too few tracks consistent with the cameras ({len(kept)})")
    p = problem_at_model(kept, pts, features, intrinsics, cam_to_world, max(float(sigma_px), 0.5))
    solve(p, max_iterations=10)  # every camera fixed: the points move to their optimum
    # the residual sigma (degrees of freedom counted) sets the whitening and the robust scale
    r = point_residuals_px(p)
    inl = r < 3.0 * p.robust_scale * p.sigma_point
    dof = max(1, 2 * int(inl.sum()) - 3 * len(p.points))
    p.sigma_point = max(float(sigma_px), float(np.sqrt(np.sum(r[inl] ** 2) / dof)))
    solve(p, max_iterations=10)
    return p, len(kept)


def problem_at_model(tracks: Sequence[np.ndarray], points: np.ndarray, features: Sequence[Features],
                     intrinsics: Sequence[Intrinsics], cam_to_world: Sequence[np.ndarray],
                     sigma_px: float = 0.5) -> BundleProblem:
    """A bundle problem at a model as it is: `tracks` ((L, 2) arrays of (view, keypoint)) with their
    world `points`, the cameras as given (square pixels: fx is the focal; cam-to-world, OpenCV
    axes), every camera held (set refine_f / refine_c / fixed_pose to use it)."""
    w2c = [np.linalg.inv(np.asarray(T, np.float64)) for T in cam_to_world]
    obs = np.concatenate([np.asarray(tr, np.int64) for tr in tracks])
    obs_cam, obs_kp = obs[:, 0], obs[:, 1]
    obs_pt = np.repeat(np.arange(len(tracks), dtype=np.int64), [len(tr) for tr in tracks])
    obs_uv = np.empty((len(obs), 2))
    for v in np.unique(obs_cam):
        at = obs_cam == v
        obs_uv[at] = features[int(v)].keypoints[obs_kp[at]]
    n = len(cam_to_world)
    return BundleProblem(
        R=np.stack([T[:3, :3] for T in w2c]), t=np.stack([T[:3, 3] for T in w2c]),
        f=np.array([float(k.fx) for k in intrinsics]), c=np.array([[k.cx, k.cy] for k in intrinsics], np.float64),
        points=np.asarray(points, np.float64).reshape(-1, 3).copy(), obs_cam=obs_cam.copy(), obs_pt=obs_pt,
        obs_uv=obs_uv, refine_f=np.zeros(n, bool), refine_c=np.zeros(n, bool),
        fixed_pose=np.ones(n, bool), sigma_point=float(sigma_px))


def _with_freedom(problem: BundleProblem, free_focal: np.ndarray, free_pp: np.ndarray
                  ) -> tuple[BundleProblem, np.ndarray]:
    """A copy of `problem` with the given focal lengths and principal points free and every pose
    free but the first observed one (the gauge); cameras without observations stay as they are.
    Returns (copy, mask of the observed cameras)."""
    p = problem.copy()
    observed = np.isin(np.arange(p.n_cams), p.obs_cam)
    p.refine_f[:] = np.asarray(free_focal, bool) & observed
    p.refine_c[:] = np.asarray(free_pp, bool) & observed
    p.fixed_pose[:] = ~observed
    p.fixed_pose[int(np.flatnonzero(observed)[0])] = True
    return p, observed


def _relative_turn(p: BundleProblem, delta: np.ndarray, undetermined: np.ndarray, i: int, j: int) -> float:
    """The change (deg) of the relative rotation of views i, j under a parameter change `delta`
    (one vector: its norm; a matrix of unit changes: its spectral norm), w_j - R_ij w_i for the
    camera-frame rotation increments w; inf where a rotation involved is not determined."""
    ri, rj = slice(i * CAM_DOF, i * CAM_DOF + 3), slice(j * CAM_DOF, j * CAM_DOF + 3)
    if undetermined[ri].any() or undetermined[rj].any():
        return float("inf")
    turn = delta[rj] - (p.R[j] @ p.R[i].T) @ delta[ri]
    return float(np.degrees(np.linalg.norm(turn, 2 if turn.ndim == 2 else None)))


def pose_bound(problem: BundleProblem, freedom: str, views: Sequence[int] | None = None,
               free_views: Sequence[int] | None = None) -> PoseBound:
    """First-order standard deviations of the relative rotations and the free intrinsics of
    `problem` (at its current state) with `freedom` (a key of FREEDOMS) for `free_views` (default
    every camera; the others' intrinsics held), the first observed pose fixed (cameras without
    observations held). `views` restricts the pairs reported (default all cameras)."""
    refine_f, refine_c = FREEDOMS[freedom]
    n = problem.n_cams
    chosen = np.ones(n, bool) if free_views is None else np.isin(np.arange(n), [int(v) for v in free_views])
    p, _ = _with_freedom(problem, refine_f & chosen, refine_c & chosen)
    cov = parameter_covariance(p, unidentified_as_inf=True)
    views = list(range(n)) if views is None else [int(v) for v in views]

    def block(i: int, j: int, a: int, b: int) -> np.ndarray:
        return cov[i * CAM_DOF + a:i * CAM_DOF + b, j * CAM_DOF + a:j * CAM_DOF + b]

    def rot(i: int, j: int) -> np.ndarray:  # the rotation increments' covariance (zero for the fixed pose)
        return np.zeros((3, 3)) if p.fixed_pose[i] or p.fixed_pose[j] else block(i, j, 0, 3)

    out = PoseBound(freedom, {})
    for a, i in enumerate(views):
        for j in views[a + 1:]:
            blocks = (rot(j, j), rot(i, i), rot(j, i), rot(i, j))
            if not all(np.isfinite(b).all() for b in blocks):
                out.rotation_sd_deg[(i, j)] = float("inf")
                continue
            Rij = p.R[j] @ p.R[i].T
            c = blocks[0] + Rij @ blocks[1] @ Rij.T - blocks[2] @ Rij.T - Rij @ blocks[3]
            out.rotation_sd_deg[(i, j)] = float(np.degrees(np.sqrt(max(np.trace(c), 0.0))))
    for i in views:
        if not chosen[i]:
            continue
        if refine_f:
            v = cov[i * CAM_DOF + 6, i * CAM_DOF + 6]
            out.focal_sd[i] = float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("inf")
        if refine_c:
            c = block(i, i, 7, 9)
            out.principal_point_sd_px[i] = float(np.sqrt(np.linalg.eigvalsh(c).max())) if np.isfinite(c).all() \
                else float("inf")
    return out


def pose_bounds(problem: BundleProblem, views: Sequence[int] | None = None) -> dict[str, PoseBound]:
    """`pose_bound` for every freedom of FREEDOMS."""
    return {label: pose_bound(problem, label, views) for label in FREEDOMS}


def _principal_point_response(problem: BundleProblem, free_focal: np.ndarray, free_pp: np.ndarray):
    """The first-order response of the adjustment to the held principal points: (p, response,
    undetermined, held) with `response` (len(params), 2 * len(held)) the shift of every camera
    parameter per px of each held principal point's x and y (d_a = -S_aa^+ S_ab d_b, the reduced
    information S of `calib.bundle.reduced_information`, poses free but the first observed one),
    `undetermined` the parameters a null direction other than the scale involves, `held` the
    cameras whose principal points are perturbed (observed and not free). Cameras without
    observations stay as they are."""
    from calib.bundle import reduced_information, scaled_eigh, unidentified_parameters

    # every observed principal point in the system: the held ones are the perturbed block
    p, observed = _with_freedom(problem, free_focal, np.ones(problem.n_cams, bool))
    S, free = reduced_information(p)
    held = [int(i) for i in np.flatnonzero(observed & ~np.asarray(free_pp, bool))]
    b_cols = [i * CAM_DOF + k for i in held for k in (7, 8)]
    b = np.zeros(len(free), bool)
    b[b_cols] = True
    a = free & ~b
    d, evals, evecs, keep = scaled_eigh(S[np.ix_(a, a)])
    rhs = -S[np.ix_(a, np.array(b_cols, dtype=int))] if b_cols else np.zeros((int(a.sum()), 0))
    response = np.zeros((len(free), len(b_cols)))
    response[a] = (evecs[:, keep] @ ((evecs[:, keep].T @ (rhs / d[:, None])) / evals[keep][:, None])) / d[:, None]
    undetermined = np.zeros(len(free), bool)
    undetermined[a] = unidentified_parameters(p, a, d, evecs[:, ~keep])
    return p, response, undetermined, held


def centre_bias(problem: BundleProblem, centres: np.ndarray, freedom: str = "focal free",
                views: Sequence[int] | None = None) -> dict[tuple[int, int], float]:
    """First-order bias of each relative rotation (deg, per view pair i < j) when every principal
    point is held at `centres` ((N, 2) px, e.g. the image centres) instead of its value in
    `problem` (the truth), with `freedom`'s focal lengths free (its principal points must be held):
    the adjustment's shift of the other parameters, d_a = -S_aa^+ S_ab d_b for the principal-point
    change d_b, from the reduced information S (`calib.bundle.reduced_information`). This is what a
    self-calibration that assumes centred principal points (pycolmap's, or a cue held at the centre)
    turns the cameras by, before any noise; inf where the freed parameters are not determined."""
    refine_f, refine_c = FREEDOMS[freedom]
    if refine_c:
        raise ValueError("centre_bias: the freedom must hold the principal points")
    n = problem.n_cams
    p, response, undetermined, held = _principal_point_response(problem, np.full(n, refine_f), np.zeros(n, bool))
    db = np.concatenate([np.asarray(centres[i], np.float64) - p.c[i] for i in held])
    da = response @ db
    views = [int(v) for v in (held if views is None else views)]
    out: dict[tuple[int, int], float] = {}
    for k, i in enumerate(views):
        for j in views[k + 1:]:
            out[(i, j)] = _relative_turn(p, da, undetermined, i, j)
    return out


def principal_point_sensitivity(problem: BundleProblem, free_views: Sequence[int] = ()) -> tuple[float, int | None]:
    """How far the poses rest on the held principal points: the largest turn (deg) of a relative
    rotation per px of ONE held principal point's error, in its worst direction, with the rest of
    the adjustment following (first order; `free_views` have their focal length and principal
    point free, the others are held). Returns (deg per px, that view), (inf, view) where the
    rotations are not determined, (nan, None) with no held principal point."""
    n = problem.n_cams
    free = np.zeros(n, bool)
    free[[int(v) for v in free_views]] = True
    p, response, undetermined, held = _principal_point_response(problem, free, free)
    observed = [int(i) for i in np.unique(p.obs_cam)]
    worst, worst_view = float("nan"), None
    for col, v in enumerate(held):
        cols = response[:, 2 * col:2 * col + 2]
        for k, i in enumerate(observed):
            for j in observed[k + 1:]:
                turn = _relative_turn(p, cols, undetermined, i, j)
                if not turn <= worst:  # also replaces the initial nan
                    worst, worst_view = turn, v
    return worst, worst_view


@dataclass
class PrincipalPointSensitivity:
    """How far a reconstruction's poses rest on its held principal points (first order, at the
    model itself - no ground truth): `deg_per_px`, the largest turn of a relative rotation per px
    of one held principal point's error (worst view `view`, worst direction); `determined`, whether
    the tracks would determine the rotations with every estimated principal point (and focal
    length) free - False means they carry no information on those principal points, and the
    poses are only as right as the principal points held."""

    deg_per_px: float
    view: str | None
    determined: bool

    def to_json(self) -> dict[str, Any]:
        return {"deg_per_px": self.deg_per_px, "view": self.view, "principal_points_determined": self.determined}

    def summary(self) -> str:
        turn = "undetermined" if not np.isfinite(self.deg_per_px) else f"{self.deg_per_px:.3f} deg"
        return (f"a held principal point off by 1 px turns the poses by up to {turn} ({self.view}); the tracks "
                + ("determine" if self.determined else "do not determine") + " the estimated principal points")


def assess_principal_point_sensitivity(refined: Any, features: Sequence[Features], intrinsics: Sequence[Intrinsics],
                                       names: Sequence[str], free_views: Sequence[int] = (),
                                       estimated_views: Sequence[int] = ()) -> PrincipalPointSensitivity | None:
    """`principal_point_sensitivity` at a final adjustment `refined` (recon.refine.RefineResult:
    poses in the features' order, the surviving tracks and their points); intrinsics at the
    features' resolution; free_views: views whose focal length and principal point the adjustment
    refines (guesses); estimated_views: views whose intrinsics were not given. None with too few
    tracks or no held principal point."""
    tracks = list(getattr(refined, "tracks", None) or [])
    if len(tracks) < 10:
        return None
    problem = problem_at_model(tracks, refined.points, features, intrinsics, refined.cam_to_world)
    per_px, view = principal_point_sensitivity(problem, free_views)
    if view is None:
        return None
    open_views = sorted(set(int(v) for v in estimated_views) | set(int(v) for v in free_views))
    determined = True
    if open_views:
        seen = [int(k) for k in np.unique(problem.obs_cam)]
        bound = pose_bound(problem, "focal and principal point free", seen, free_views=open_views)
        determined = bool(np.isfinite(bound.max_rotation_sd_deg))
    return PrincipalPointSensitivity(float(per_px), names[view], determined)
