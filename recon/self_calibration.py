"""The self-calibrated alternative: does a reconstruction that calibrates itself explain the
tracks clearly better than the one built on the intrinsic cue?

Model selection (`recon.model_selection`) frees intrinsics around the solution the cue led to.
A cue far off (a focal length 2x wrong, a principal point moved by a misread vanishing point)
bends the whole reconstruction into another basin, and freeing the focal length from there runs
off instead of coming back (seen on the suite's toy_room and castle runs). The alternative is
therefore built independently of the cue: pycolmap's incremental SfM with one self-calibrating
camera per image (its own SIFT, matching and mapping; principal points at the image centre) -
the self-calibrating peer of the benchmarks, run on the working-resolution images.

Both are judged on the same data, which neither the cue nor the alternative chose: our ratio-test
matches verified by a fundamental matrix per pair (MAGSAC++, no intrinsics involved; the
essential-matrix verification of the pipeline used the cue, so its inliers favour it), merged
into tracks, of which those seen in three or more views are used when there are enough
(`judged_tracks`). Each model is bundle-adjusted on those tracks from its own cameras - the cue's with
its intrinsics fixed, the alternative's with every focal length free - and scored by the
truncated squared reprojection error over every observation of every track (an observation a
model cannot explain costs TAU_PX^2), so that both pay for the same observations.

Decision: a likelihood-ratio test as in the model selection, with the cue as the smaller model
(its intrinsics held) and the alternative as the larger one (n free focal lengths): the cue is
replaced only if (C_cue - C_alt) / sigma^2 > chi^2(n, TEST_LEVEL), sigma^2 the alternative's
per-coordinate residual variance (robust, floored at the keypoint accuracy). A cue that is right
fits as well with fewer free parameters and is kept; one that is wrong pays for it in every
observation it cannot explain. The comparison covers the views both reconstructions registered
(a view the alternative did not register keeps its cue).

How far apart the two models' poses are is reported as well (`PoseDisagreement`): where the test
cannot separate them (|statistic| within the threshold), the tracks support both, and the angle
between their relative rotations is the uncertainty the data leave in the poses - a wrong cue
that the residuals cannot see shows up there (castle-P19 3 views every 3rd, centred, seed 2: cue
12 % off on one view, both models at the same cost and 4.5 deg apart; the result is 3.2 deg off).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from calib.camera import Intrinsics
from recon.features import Features, TwoViewGeometry
from recon.metrics import PoseDisagreement, pose_disagreement, poses_ambiguous
from recon.model_selection import SIGMA_FLOOR_PX, TEST_LEVEL, chi2_threshold
from recon.refine import _reprojection_errors, _run_ba, build_tracks, triangulate_tracks

logger = logging.getLogger(__name__)

#: residual (px, working resolution) above which an observation counts as unexplained: the final
#: outlier threshold of the refinement (recon.refine.refine_poses' final_max_error_px)
TAU_PX = 2.0
#: fundamental-matrix RANSAC threshold (px) and the inliers a pair needs to contribute
F_THRESHOLD_PX = 1.0
F_MIN_INLIERS = 15
#: observations a triangulation may be off before the adjustments (px): loose, as the cue's
#: cameras can be far off before their own adjustment on these tracks
START_MAX_ERROR_PX = 8.0
#: tracks seen in at least three views, when there are this many, are the data both models are
#: judged on (see `judged_tracks`)
MIN_MULTI_VIEW_TRACKS = 30
@dataclass
class SelfCalibrationCheck:
    """Outcome of `compare_with_self_calibration`. decision: "kept" (the cue explains the tracks
    as well), "replaced" (the self-calibrated model explains them clearly better) or "not run"
    (`reason` says why). Costs in px^2 over the same observations; the replacement intrinsics and
    poses are per view index (working resolution) when replaced."""

    decision: str
    reason: str = ""
    cost_cue_px2: float = float("nan")
    cost_alternative_px2: float = float("nan")
    sigma2_px2: float = float("nan")
    statistic: float = float("nan")
    threshold: float = float("nan")
    df: int = 0
    observations: int = 0
    intrinsics: dict[int, Intrinsics] = field(default_factory=dict)
    cam_to_world: dict[int, np.ndarray] = field(default_factory=dict)
    focal_ratio: dict[int, float] = field(default_factory=dict)  # alternative / cue
    peer_seconds: float = float("nan")
    poses: PoseDisagreement | None = None  # the two models' poses compared, when both were adjusted
    #: the poses behind the decision, per view index (cam-to-world, working frame): "cue" and
    #: "self-calibrated" as bundle-adjusted on the judged tracks, "peer" the self-calibrating SfM's own
    compared_poses: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    #: the self-calibrated model's intrinsics as adjusted on the judged tracks (working resolution;
    #: the cue's where they were given), beside its poses in `compared_poses`
    alternative_intrinsics: dict[int, Intrinsics] = field(default_factory=dict)

    @property
    def replaced(self) -> bool:
        return self.decision == "replaced"

    def to_json(self, names: Mapping[int, str] | None = None) -> dict[str, Any]:
        name = (lambda k: names[k]) if names else str  # noqa: E731
        return {"decision": self.decision, "reason": self.reason, "cost_cue_px2": self.cost_cue_px2,
                "cost_alternative_px2": self.cost_alternative_px2, "sigma2_px2": self.sigma2_px2,
                "statistic": self.statistic, "chi2_threshold": self.threshold, "df": self.df,
                "level": TEST_LEVEL, "observations": self.observations, "peer_seconds": self.peer_seconds,
                "focal_ratio_alternative_to_cue": {name(k): v for k, v in self.focal_ratio.items()},
                "intrinsics": {name(k): c.to_dict() for k, c in self.intrinsics.items()},
                "pose_disagreement": None if self.poses is None else self.poses.to_json(name)}


def fundamental_tracks(features: Sequence[Features], raw_matches: Mapping[tuple[int, int], np.ndarray],
                       views: Sequence[int], threshold_px: float = F_THRESHOLD_PX,
                       min_inliers: int = F_MIN_INLIERS) -> list[np.ndarray]:
    """Tracks (as recon.refine.build_tracks) from the raw matches of the pairs among `views`,
    each pair verified by a fundamental matrix (OpenCV USAC MAGSAC++): no intrinsics involved."""
    import cv2

    allowed = set(int(v) for v in views)
    geos: dict[tuple[int, int], TwoViewGeometry] = {}
    for (a, b), m in raw_matches.items():
        if a not in allowed or b not in allowed or len(m) < max(min_inliers, 8):
            continue
        p1 = features[a].keypoints[m[:, 0]].astype(np.float64)
        p2 = features[b].keypoints[m[:, 1]].astype(np.float64)
        try:
            F, mask = cv2.findFundamentalMat(p1, p2, cv2.USAC_MAGSAC, threshold_px, 0.9999, 10000)
        except cv2.error:
            continue
        if F is None or mask is None or int(mask.sum()) < min_inliers:
            continue
        inl = m[mask.reshape(-1).astype(bool)]
        geos[(a, b)] = TwoViewGeometry(True, matches=inl, num_matches=len(m), num_inliers=len(inl))
    return build_tracks(len(features), geos, sorted(allowed))


def judged_tracks(tracks: Sequence[np.ndarray]) -> tuple[list[np.ndarray], str]:
    """The tracks the comparison is made on: those seen in three or more views when there are
    MIN_MULTI_VIEW_TRACKS of them, else all. A two-view track has one residual degree of freedom
    (its distance to the epipolar line), and false matches along an epipolar line - repeated
    windows on a facade - satisfy any epipolar geometry near the one that selected them: on
    castle-P19 they made the cue's model (whose poses were fitted to the same matches) look
    better than the ground truth. A third view checks them by the trifocal geometry."""
    multi = [t for t in tracks if len(t) >= 3]
    if len(multi) >= MIN_MULTI_VIEW_TRACKS:
        return multi, f"{len(multi)} tracks seen in 3+ views"
    return list(tracks), f"{len(tracks)} tracks (too few seen in 3+ views: {len(multi)})"


def self_calibrated_peer(images: Sequence[np.ndarray], seed: int = 0) -> tuple[dict[int, np.ndarray],
                                                                               dict[int, Intrinsics], float]:
    """pycolmap incremental SfM (one self-calibrating camera per image) on the given RGB images
    (float in [0, 1] or uint8, the working resolution) -> ({index: cam_to_world}, {index:
    Intrinsics (distortion dropped)}, seconds) of the registered images."""
    import cv2

    from recon.colmap import run_pycolmap_sfm

    with tempfile.TemporaryDirectory(prefix="selfcal_") as tmp:
        paths = []
        for k, img in enumerate(images):
            arr = np.asarray(img)
            if arr.dtype != np.uint8:
                arr = np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)
            path = Path(tmp) / f"view{k:04d}.png"
            cv2.imwrite(str(path), cv2.cvtColor(arr, cv2.COLOR_RGB2BGR))
            paths.append(path)
        side = max(max(np.asarray(i).shape[:2]) for i in images)
        # one thread throughout (run_pycolmap_sfm's default): the same images give the same
        # alternative every time
        res = run_pycolmap_sfm(paths, camera_mode="per_image", work_dir=Path(tmp) / "work", max_image_size=side,
                               num_threads=1, seed=seed)
    index = {p.name: k for k, p in enumerate(paths)}
    return ({index[n]: T for n, T in res.cam_to_world.items()},
            {index[n]: c for n, c in res.intrinsics.items()}, res.seconds)


def _truncated_cost(tracks, features, intrinsics, c2w, tau: float) -> tuple[float, np.ndarray, int]:
    """Sum over every observation of min(e^2, tau^2) (px^2) after re-triangulating each track
    with the given cameras (observations beyond tau dropped and re-triangulated; a dropped one
    costs tau^2). Returns (cost, squared errors of the explained observations, observations)."""
    n_obs = int(sum(len(t) for t in tracks))
    kept, pts = triangulate_tracks(tracks, features, intrinsics, c2w, max_error_px=tau, min_angle_deg=0.5)
    errs = _reprojection_errors(kept, pts, features, intrinsics, c2w) if kept else []
    e2 = np.concatenate([np.asarray(e) ** 2 for e in errs]) if errs else np.zeros(0)
    e2 = np.minimum(e2, tau ** 2)
    return float(e2.sum() + (n_obs - len(e2)) * tau ** 2), e2, n_obs


def _adjusted(tracks, features, intrinsics: list[Intrinsics], c2w: list[np.ndarray], free: Sequence[int]
              ) -> tuple[list[np.ndarray], list[Intrinsics]] | None:
    """Bundle adjustment of `tracks` from the cameras (c2w, intrinsics) with the focal lengths of
    `free` refined; None when too little triangulates or a focal length runs off."""
    from recon.model_selection import focal_ran_off

    kept, pts = triangulate_tracks(tracks, features, intrinsics, c2w, max_error_px=START_MAX_ERROR_PX,
                                   min_angle_deg=0.5)
    if len(kept) < 10:
        return None
    try:
        new_c2w, _, _, new_intr = _run_ba(kept, pts, features, intrinsics, c2w, list(free), True, False, 1.0, 100)
    except ValueError:
        return None
    return None if focal_ran_off(intrinsics, new_intr) else (new_c2w, new_intr)


def compare_with_self_calibration(
    features: Sequence[Features],
    raw_matches: Mapping[tuple[int, int], np.ndarray],
    views: Sequence[int],
    cue_intrinsics: Sequence[Intrinsics],
    cue_cam_to_world: Sequence[np.ndarray],
    images: Sequence[np.ndarray],
    tested: Sequence[int],
    seed: int = 0,
    peer: Any = None,
) -> SelfCalibrationCheck:
    """The test of the module docstring. views: the reconstructed view indices; cue_intrinsics /
    cue_cam_to_world: the cue model's cameras per view index (working resolution; guessed views
    may already carry refined values); images: the working-resolution images per view index;
    tested: the views whose cue is questioned (not given intrinsics) - their number is the df.
    peer: the `self_calibrated_peer` result on ALL the images, or a future of it (the pipeline
    starts it in a thread while the pairs and the alignment run); None: computed here on the
    reconstructed views."""
    views = [int(v) for v in views]
    tested = [int(v) for v in tested if int(v) in views]
    if not tested:
        return SelfCalibrationCheck("not run", "every view's intrinsics are given")
    try:
        if peer is None:
            peer_c2w, peer_intr, seconds = self_calibrated_peer([images[v] for v in views], seed=seed)
            peer_c2w = {views[pos]: T for pos, T in peer_c2w.items()}
            peer_intr = {views[pos]: c for pos, c in peer_intr.items()}
        else:
            peer_c2w, peer_intr, seconds = peer.result() if hasattr(peer, "result") else peer
    except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
        return SelfCalibrationCheck("not run", f"self-calibrating SfM failed ({exc})")
    missing = [v for v in views if v not in peer_c2w]
    views = [v for v in views if v in peer_c2w]  # compared on the views both registered
    tested = [v for v in tested if v in peer_c2w]
    if len(views) < 2 or not tested:
        return SelfCalibrationCheck("not run", f"the self-calibrating SfM did not register views {missing}",
                                    peer_seconds=seconds)
    tracks = fundamental_tracks(features, raw_matches, views)
    if len(tracks) < 20:
        among = " among the views both registered" if missing else ""
        return SelfCalibrationCheck("not run", f"only {len(tracks)} tracks verified without intrinsics{among}",
                                    peer_seconds=seconds)
    tracks, data = judged_tracks(tracks)
    n = len(features)
    eye = np.eye(4)
    cue_cams = list(cue_intrinsics)
    cue_pose = [np.asarray(cue_cam_to_world[k]) if k in views else eye for k in range(n)]
    alt_cams, alt_pose = list(cue_cams), list(cue_pose)
    for v in views:
        alt_pose[v] = peer_c2w[v]
        if v in tested:  # given intrinsics are held in both models
            c = peer_intr[v]  # the peer's camera at our working resolution (the same images)
            alt_cams[v] = Intrinsics(c.fx, c.fy, c.cx, c.cy, cue_cams[v].width, cue_cams[v].height)
    cue_fit = _adjusted(tracks, features, cue_cams, cue_pose, free=[])
    alt_fit = _adjusted(tracks, features, alt_cams, alt_pose, free=tested)
    if cue_fit is None or alt_fit is None:
        which = "the cue's" if cue_fit is None else "the self-calibrated"
        return SelfCalibrationCheck("not run", f"{which} adjustment on the verified tracks failed",
                                    peer_seconds=seconds)
    cost_cue, _, n_obs = _truncated_cost(tracks, features, cue_cams, cue_fit[0], TAU_PX)
    cost_alt, e2_alt, _ = _truncated_cost(tracks, features, alt_fit[1], alt_fit[0], TAU_PX)
    # per-coordinate variance: e^2 = ex^2 + ey^2 ~ sigma^2 chi^2(2), median 1.386 sigma^2
    sigma2 = max(float(np.median(e2_alt)) / 1.386 if len(e2_alt) else SIGMA_FLOOR_PX ** 2, SIGMA_FLOOR_PX ** 2)
    df = len(tested)
    statistic = (cost_cue - cost_alt) / sigma2
    threshold = chi2_threshold(df, TEST_LEVEL)
    subset = f"; views {views}, the self-calibrating SfM did not register views {missing}" if missing else ""
    check = SelfCalibrationCheck(
        "replaced" if statistic > threshold else "kept",
        ("the self-calibrated model explains the tracks clearly better" if statistic > threshold
         else "the cue explains the tracks as well as the self-calibrated model") + f" ({data}{subset})",
        cost_cue, cost_alt, sigma2, float(statistic), threshold, df, n_obs,
        focal_ratio={v: float(alt_fit[1][v].fx / cue_cams[v].fx) for v in views}, peer_seconds=seconds)
    check.compared_poses = {"cue": {v: cue_fit[0][v] for v in views},
                            "self-calibrated": {v: alt_fit[0][v] for v in views},
                            "peer": {v: np.asarray(peer_c2w[v]) for v in views}}
    check.poses = pose_disagreement(check.compared_poses["cue"], check.compared_poses["self-calibrated"])
    check.alternative_intrinsics = {v: alt_fit[1][v] for v in views}
    check.poses.ambiguous = poses_ambiguous(statistic, threshold, check.poses.max_rel_rot_deg)
    if check.replaced:
        check.intrinsics = {v: alt_fit[1][v] for v in tested}
        check.cam_to_world = {v: alt_fit[0][v] for v in views}
    logger.info("self-calibrated alternative: cue %.1f px^2, self-calibrated %.1f px^2 over %d observations "
                "(statistic %.1f vs chi2(%d, %.3f) = %.1f) -> %s; their poses differ by %.2f deg", cost_cue, cost_alt,
                n_obs, statistic, df, TEST_LEVEL, threshold, check.decision, check.poses.max_rel_rot_deg)
    return check
