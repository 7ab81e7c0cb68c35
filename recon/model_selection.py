"""Model selection in the final bundle adjustment: keep the intrinsic cue, or free it?

The reconstruction holds each view's intrinsics (the `calibrate` cue) fixed. A wrong cue then
bends the poses. After the fixed-intrinsics bundle adjustment (model M0) the same adjustment is
run again from its solution, over the SAME tracks and observations, with more intrinsics free:

- M1: one focal length per view (square pixels), principal points held;
- M2: focal length and principal point per view.

M0 is nested in M1 and M1 in M2 (each starts at the smaller model's optimum, so its cost can only
drop). The larger model is kept only when the drop of the robust cost passes a likelihood-ratio
test: (C_small - C_large) / sigma^2 > chi^2(df, 0.999), df = the number of freed parameters and
sigma^2 the per-coordinate residual variance of the larger model (its sum of squared residuals over
2N - p, N observations and p parameters). The cost is Ceres' Cauchy cost of the adjustment (scale
1 px): sum log(1 + e^2) ~ sum e^2 for the inlier residuals left after the outlier rounds, so under
the smaller model the statistic is approximately chi^2(df). sigma is bounded below by the keypoint
localisation accuracy (SIGMA_FLOOR_PX): a test at sub-pixel residuals would call any detector bias
significant. The principal point is tested on its
own (M2 against the model chosen so far), and only on views whose focal length was freed: it is
freed only where the tracks reject the cue and constrain the principal point beyond what the focal
length alone explains - and only where the free intrinsics are identifiable at all
(`intrinsics_identifiable`, the self-calibration count: two views never determine a principal
point). The principal points this module leaves held are tested afterwards, one view at a time,
by `recon.principal_point_check`.

Per view or jointly: first one JOINT test (every cue view's focal length free, df = their number)
asks whether the tracks reject the cue at all; each view's share of the joint drop (its own
observations' cost change) is reported. Then FORWARD SELECTION frees one view at a time: each
step fits every remaining candidate freed alone (on top of the views freed so far), takes the one
with the largest statistic and tests it (df = 1, level Bonferroni-corrected over the remaining
candidates); it stops at the first step whose best candidate fails. Why not keep the joint model: freeing every focal
length together lets a common focal scale drift along the weakly constrained focal/depth direction
(+2 % on all five views of the synthetic scene with one 15 % wrong view; poses four times worse
than freeing that one view). The views kept anchor the scale. Independent evidence narrows the
search where the joint test fails: views whose cue is SUSPECT (estimators that disagree, low
multi-view confidence) are still tried one by one (df = 1 has more power for one wrong view among
many right ones than the joint df = n). A cue is not ground truth but a measurement with a claimed precision (its confidence; the
multi-view estimator's focal sigma): each one-view step therefore tests the CONSISTENCY of the two
measurements of that focal length, the cue and the tracks with it freed - the change d against
sqrt(cue_sigma^2 + s_tracks^2) - rather than "the cue is exact" (`_account_for_cue_sigma`). A cue
1.4 % off that claims 1 % is kept; one 14 % off that claims 1 % is replaced. Given intrinsics
(a file, ground truth) claim sigma 0: the plain likelihood-ratio test.
The report gives each test's statistic and threshold, and
per view the decision, the focal-length change and the principal-point shift.

Views whose intrinsics are only a guess (the field-of-view prior) are free in every model already
(refine_poses' `free_intrinsics_views`); they enter no df.

Every model here starts at the solution the cue led to. A cue far enough off puts the poses in
another basin, from which a freed focal length runs off (FOCAL_RANGE; such a fit counts as no fit)
instead of coming back: `recon.self_calibration` then compares the chosen model with an
independently built self-calibrated reconstruction.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics
from calib.registry import base_source
from recon.metrics import PoseDisagreement, pose_disagreement, poses_ambiguous
from recon.refine import (
    RefineResult,
    _reprojection_errors,
    _run_ba,
    triangulate_tracks,
)

logger = logging.getLogger(__name__)

#: significance level of the likelihood-ratio tests (false-positive rate per scene and test)
TEST_LEVEL = 0.999
#: scale (px) of the Cauchy loss of the adjustments; the cost below uses the same
LOSS_SCALE_PX = 1.0
#: lower bound of the residual sigma the tests divide by (px, features' resolution): the keypoint
#: localisation accuracy of SIFT on real images. Below it the residuals no longer measure image
#: noise but the detector's own systematic offsets (shared by the observations of a track, so
#: not independent), and every sub-pixel misfit would look significant: on a clean render
#: (sigma 0.12 px) freeing three exact focal lengths "explained" 2.6 px^2 of 4600 observations by
#: a common +4 % focal drift along the weak focal/depth direction.
SIGMA_FLOOR_PX = 0.5


@dataclass
class ModelTest:
    """One likelihood-ratio test: `larger` (freeing `freed` on `views`) against `smaller`.
    Costs are sum log(1 + e^2/s^2) * s^2 over every observation (px^2); sigma2 per coordinate."""

    smaller: str
    larger: str
    views: list[int]
    df: int
    cost_smaller: float
    cost_larger: float
    sigma2_px2: float
    statistic: float
    threshold: float
    accepted: bool
    per_view_statistic: dict[int, float] = field(default_factory=dict)
    # one-view tests against a cue with a claimed sigma (_account_for_cue_sigma)
    statistic_tracks_only: float | None = None
    cue_sigma: float | None = None
    focal_change: float | None = None

    def to_json(self) -> dict[str, Any]:
        extra = ({"statistic_tracks_only": self.statistic_tracks_only, "cue_focal_sigma": self.cue_sigma,
                  "focal_change": self.focal_change} if self.cue_sigma is not None else {})
        return extra | {"smaller": self.smaller, "larger": self.larger, "views": self.views, "df": self.df,
                "cost_smaller_px2": self.cost_smaller, "cost_larger_px2": self.cost_larger,
                "sigma2_px2": self.sigma2_px2, "statistic": self.statistic, "chi2_threshold": self.threshold,
                "level": TEST_LEVEL, "accepted": self.accepted,
                "per_view_statistic": {str(k): v for k, v in self.per_view_statistic.items()}}


@dataclass
class IntrinsicsSelection:
    """The chosen model. intrinsics / cam_to_world / points are its solution (features' resolution);
    decisions: {view: "kept" | "refined (focal)" | "refined (focal + principal point)" | "guess refined"};
    per_view: {view: focal change (relative), principal-point shift (px), suspect reason, ...}."""

    model: str
    intrinsics: list[Intrinsics]
    cam_to_world: list[np.ndarray]
    points: np.ndarray
    tracks: list[np.ndarray]
    decisions: dict[int, str]
    tests: list[ModelTest]
    per_view: dict[int, dict[str, Any]]
    sigma_px: float = float("nan")
    #: the cue's model against every cue focal length freed (the joint test's two fits): where that
    #: test does not reject the cue, the tracks support both, and this is how far their poses differ
    pose_disagreement: PoseDisagreement | None = None
    #: the two models of the joint test, as fitted on the same tracks: {"cue fixed" | "focal free":
    #: (intrinsics, cam_to_world)} (features' resolution; absent when the joint fit failed)
    joint_models: dict[str, tuple[list[Intrinsics], list[np.ndarray]]] = field(default_factory=dict)

    @property
    def refined(self) -> list[int]:
        """Cue views whose intrinsics the chosen model changed."""
        return sorted(k for k, d in self.decisions.items() if d.startswith(("refined", "replaced")))

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "level": TEST_LEVEL, "residual_sigma_px": self.sigma_px,
                "decisions": {str(k): v for k, v in self.decisions.items()},
                "tests": [t.to_json() for t in self.tests],
                "per_view": {str(k): v for k, v in self.per_view.items()},
                "pose_disagreement": None if self.pose_disagreement is None else self.pose_disagreement.to_json(str)}


def chi2_threshold(df: int, level: float = TEST_LEVEL) -> float:
    """The `level` quantile of chi^2 with `df` degrees of freedom: 2 P^-1(df / 2, level), P the
    regularised lower incomplete gamma function - what scipy.stats.chi2.ppf computes (to the bit),
    without importing scipy.stats (0.4 s at start-up)."""
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(0.5 * max(1, int(df)), level))


def _robust_cost(errors: Sequence[np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """(total Cauchy cost, per-observation costs, per-observation squared errors), flat in track order."""
    e = np.concatenate(errors) if len(errors) else np.zeros(0)
    e2 = np.where(np.isfinite(e), e * e, 1e6)
    c = LOSS_SCALE_PX ** 2 * np.log1p(e2 / LOSS_SCALE_PX ** 2)
    return float(c.sum()), c, e2


@dataclass
class _Fit:
    name: str
    intrinsics: list[Intrinsics]
    cam_to_world: list[np.ndarray]
    points: np.ndarray
    cost: float
    obs_cost: np.ndarray
    obs_e2: np.ndarray
    n_params: int
    n_extra: int  # intrinsic parameters freed


#: a freed focal length that leaves [start / FOCAL_RANGE, start x FOCAL_RANGE] has run off along an
#: unconstrained direction (too few views or too little parallax): that model is not a fit
FOCAL_RANGE = 10.0


def focal_ran_off(start: Sequence[Intrinsics], result: Sequence[Intrinsics]) -> bool:
    """True when a focal length of `result` is not finite or left [start / FOCAL_RANGE, start x
    FOCAL_RANGE] (an adjustment that diverged along an unconstrained direction)."""
    ratios = np.array([b.fx / a.fx for a, b in zip(start, result)])
    return not (np.isfinite(ratios).all() and (ratios > 1 / FOCAL_RANGE).all() and (ratios < FOCAL_RANGE).all())


def _fit(name, tracks, start: _Fit | RefineResult, features, intrinsics, variable, focal, pp,
         n_extra_params, reference: Sequence[Intrinsics] | None = None) -> _Fit | None:
    """The adjustment with the cameras `variable` free (focal / principal point), from `start`;
    None when it diverges (a focal length not positive, not finite or off by FOCAL_RANGE from
    `reference`, the cue: measured from each step's start instead, a chain of freed models could
    walk 10x per step - castle 5 every 2nd, random, seed 4 ended 16x the cue)."""
    try:
        c2w, pts, _, intr = _run_ba(tracks, start.points, features, intrinsics, start.cam_to_world, variable, focal,
                                    pp, LOSS_SCALE_PX, 100)
    except ValueError as exc:  # calib.camera.Intrinsics rejects a non-positive focal length
        logger.info("model selection: %s diverged (%s)", name, exc)
        return None
    ref = list(intrinsics) if reference is None else list(reference)
    if focal_ran_off(ref, intr):
        logger.info("model selection: %s diverged (focal ratios to the %s %s)", name,
                    "start" if reference is None else "cue", [round(b.fx / a.fx, 3) for a, b in zip(ref, intr)])
        return None
    cost, oc, e2 = _robust_cost(_reprojection_errors(tracks, pts, features, intr, c2w))
    n_params = 3 * len(tracks) + 6 * _n_views(tracks) - 7 + n_extra_params
    return _Fit(name, intr, c2w, pts, cost, oc, e2, n_params, n_extra_params)


def _focal_df(cam: Intrinsics) -> int:
    """Focal parameters a freed camera gets (one with square pixels, see refine._ba_camera)."""
    return 1 if abs(cam.fx / cam.fy - 1.0) < 1e-9 else 2


#: observations farther than this (fraction of the long side) from the fixed solution's
#: reprojection are left out of the models' comparison
EVAL_MAX_ERROR = 0.05

#: a cue principal point farther from the image centre than this (fraction of the half width /
#: height, the e_b measure) is a claim tested against the centred alternative
OFF_CENTRE = 0.05


def _pp_offset(cam: Intrinsics) -> float:
    """max(2 |cx - (w-1)/2| / w, 2 |cy - (h-1)/2| / h)."""
    return max(2 * abs(cam.cx - (cam.width - 1) / 2) / cam.width, 2 * abs(cam.cy - (cam.height - 1) / 2) / cam.height)


#: known intrinsic parameters a metric reconstruction needs: the projective-to-metric upgrade
#: has 15 - 7 = 8 degrees of freedom, and each view's known intrinsics give one constraint each
#: (self-calibration counting: Pollefeys, Koch & Van Gool 1999, "n x known >= 8")
METRIC_UPGRADE_DOF = 8
#: known parameters of one square-pixel, zero-skew camera: held (all 5), focal length free (skew,
#: aspect ratio and principal point: 4), focal length and principal point free (2)
KNOWN_HELD, KNOWN_FOCAL_FREE, KNOWN_ALL_FREE = 5, 4, 2


def intrinsics_identifiable(n_views: int, focal_free: Sequence[int], all_free: Sequence[int]) -> bool:
    """Whether the tracks can determine the free intrinsics of `n_views` views at all (generic
    counting): `all_free` views have focal length and principal point free, `focal_free` the focal
    length alone, the others are held. Two views, one held and one with its principal point free:
    5 + 2 = 7 < 8 - the fundamental matrix leaves a one-parameter family of principal points and
    rotations that fit the tracks equally well (Bougnoux's two focal lengths are all two views
    give), so a freed principal point there drifts wherever the misfit pulls it."""
    pp, f = set(all_free), set(focal_free) - set(all_free)
    known = KNOWN_HELD * (n_views - len(pp) - len(f)) + KNOWN_FOCAL_FREE * len(f) + KNOWN_ALL_FREE * len(pp)
    return known >= METRIC_UPGRADE_DOF


def _n_views(tracks) -> int:
    return len({int(v) for tr in tracks for v in tr[:, 0]})


def _test(smaller: _Fit, larger: _Fit, views: list[int], df: int, obs_view: np.ndarray,
          level: float = TEST_LEVEL) -> ModelTest:
    # robust per-coordinate variance: e^2 = ex^2 + ey^2 ~ sigma^2 chi^2(2), median 1.386 sigma^2
    # (the observations include the outliers a loose threshold lets through)
    dof_factor = 2 * len(obs_view) / max(1, 2 * len(obs_view) - larger.n_params)
    sigma2 = max(float(np.median(larger.obs_e2)) / 1.386 * dof_factor, 1e-12)
    sigma2_test = max(sigma2, SIGMA_FLOOR_PX ** 2)
    stat = (smaller.cost - larger.cost) / sigma2_test
    thr = chi2_threshold(df, level)
    drop = smaller.obs_cost - larger.obs_cost
    per_view = {int(v): float(drop[obs_view == v].sum() / sigma2_test) for v in np.unique(obs_view)}
    return ModelTest(smaller.name, larger.name, sorted(views), int(df), smaller.cost, larger.cost, sigma2,
                     float(stat), thr, bool(stat > thr), per_view)


def _account_for_cue_sigma(t: ModelTest, focal_change: float, cue_sigma: float) -> None:
    """Turn a one-view focal test into a consistency test of two measurements of that focal length:
    the cue (relative sigma `cue_sigma`, as its estimator claims) and the tracks with it freed
    (relative sigma s_t, from the likelihood-ratio statistic: stat = d^2 / s_t^2 for the change d).
    Under "the cue is right within its claimed sigma", d ~ N(0, cue_sigma^2 + s_t^2), so the
    statistic becomes d^2 / (cue_sigma^2 + s_t^2) = stat / (1 + stat * cue_sigma^2 / d^2)."""
    if cue_sigma <= 0 or focal_change == 0 or t.statistic <= 0:
        return
    t.statistic_tracks_only = t.statistic
    t.cue_sigma = cue_sigma
    t.focal_change = focal_change
    t.statistic = t.statistic / (1.0 + t.statistic * cue_sigma ** 2 / focal_change ** 2)
    t.accepted = bool(t.statistic > t.threshold)


def cue_focal_sigma(source: str, confidence: float) -> float:
    """The relative focal sigma a cue's confidence claims: the multi-view estimator's mapping
    confidence = 0.9 / sqrt(1 + (sigma / 2 %)^2) inverted (calib.multiview.result), applied to
    every estimated source; 0 for given intrinsics (a file, ground truth) and for confidence >= 0.9."""
    base = base_source(source)
    if base in ("file", "given") or base.startswith("given") or not np.isfinite(confidence):
        return 0.0
    if confidence <= 0:
        return float("inf")
    return float(0.02 * np.sqrt(max((0.9 / min(confidence, 0.9)) ** 2 - 1.0, 0.0)))


def select_intrinsics(
    fixed: RefineResult,
    intrinsics: Sequence[Intrinsics],
    features: Sequence[Any],
    views: Sequence[int],
    guessed: Sequence[int] = (),
    suspects: dict[int, str] | None = None,
    cue_sigma: dict[int, float] | None = None,
    unanchored: bool = False,
    all_tracks: Sequence[np.ndarray] | None = None,
    exact: Sequence[int] = (),
) -> IntrinsicsSelection:
    """Choose between the cue held fixed and freed intrinsics by likelihood-ratio tests (module doc).

    fixed: the `refine_poses` result with the cue held; all_tracks: every track of the verified
    pairs (the observations every model is judged on, triangulated from the fixed solution; None:
    the fixed result's surviving tracks); intrinsics: the intrinsics it used (features' resolution); views: the
    reconstructed view indices; guessed: views free in every model (prior guesses); suspects:
    {view: why its cue is doubtful} from independent evidence; cue_sigma: {view: the cue's own
    relative focal sigma} (0 or absent: the cue is taken as exact); unanchored: every cue is only a
    guess (the field-of-view prior on every view) - when the joint test rejects them and no single
    view is to blame, all are freed together; exact: views whose intrinsics were GIVEN (a file,
    ground truth), never tested. Every model starts at the fixed solution; the returned one is
    the largest model whose test passed.
    """
    suspects = dict(suspects or {})
    tracks, start_points = list(fixed.tracks), fixed.points
    if all_tracks is not None:
        # the observations every model is judged on: all tracks, triangulated with the fixed
        # solution and kept up to a loose threshold (the robust cost bounds the outliers' weight);
        # the fixed adjustment's own outlier rounds drop whole views whose cue is far off
        side = max(max(c.width, c.height) for c in intrinsics)
        tracks, start_points = triangulate_tracks(all_tracks, features, list(intrinsics), fixed.cam_to_world,
                                                  max_error_px=max(8.0, EVAL_MAX_ERROR * side))
        if len(tracks) < 10:
            tracks, start_points = list(fixed.tracks), fixed.points
    fixed = RefineResult(fixed.cam_to_world, start_points, tracks)
    guess = sorted(int(v) for v in guessed)
    held = {int(v) for v in exact}
    cue = [int(v) for v in views if int(v) not in guess and int(v) not in held
           and any(int(v) in tr[:, 0] for tr in tracks)]
    obs_view = np.concatenate([tr[:, 0] for tr in tracks]) if tracks else np.zeros(0, np.int64)
    cue0 = list(intrinsics)  # every freed focal length is judged against the cue it started from
    m0 = _fit("cue fixed", tracks, fixed, features, cue0, guess, True, True, 3 * len(guess), cue0)
    if m0 is None:
        raise ValueError("the adjustment with the cue fixed diverged (the guessed views' focal lengths ran off)")
    tests: list[ModelTest] = []
    best, freed, freed_pp = m0, [], False
    disagreement = None
    if cue:
        # joint test: does freeing every cue view's focal length explain the tracks better?
        df_all = sum(_focal_df(intrinsics[v]) for v in cue)
        m_all = _fit(f"focal free (views {cue})", tracks, m0, features, m0.intrinsics, guess + cue, True, False,
                     3 * len(guess) + df_all, cue0)
        joint = _test(m0, m_all, cue, df_all, obs_view) if m_all is not None else None
        if joint is not None:
            tests.append(joint)
            model_views = sorted({int(v) for v in obs_view})
            disagreement = pose_disagreement({v: m0.cam_to_world[v] for v in model_views},
                                             {v: m_all.cam_to_world[v] for v in model_views})
            disagreement.ambiguous = poses_ambiguous(joint.statistic, joint.threshold, disagreement.max_rel_rot_deg)
        # forward selection, one view at a time (largest share of the joint drop first): freeing
        # all focal lengths together lets a common focal scale drift along the weakly constrained
        # focal/depth direction, so only views whose own test passes are freed; the others anchor
        # the scale. Bonferroni over the candidates keeps the per-scene level.
        joint_accepted = joint is not None and joint.accepted
        # a joint fit that diverged tests nothing: every view is then tried on its own
        remaining = list(cue) if joint is None or joint_accepted else [v for v in cue if v in suspects]
        while remaining:
            level = 1.0 - (1.0 - TEST_LEVEL) / len(remaining)
            trials = []
            for v in remaining:
                df = _focal_df(intrinsics[v])
                m1 = _fit(f"focal free (views {sorted(freed + [v])})", tracks, best, features, best.intrinsics,
                          guess + freed + [v], True, False, best.n_extra + df, cue0)
                if m1 is None:
                    continue
                t = _test(best, m1, [v], df, obs_view, level)
                _account_for_cue_sigma(t, m1.intrinsics[v].fx / intrinsics[v].fx - 1.0,
                                       float((cue_sigma or {}).get(v, 0.0)))
                trials.append((t, m1, v))
            if not trials:
                break
            t, m1, v = max(trials, key=lambda x: x[0].statistic - x[0].threshold)
            tests.append(t)
            if not t.accepted:
                break
            best, freed = m1, sorted(freed + [v])
            remaining.remove(v)
        if unanchored and joint_accepted and not freed:
            # every cue is a guess: nothing anchors the focal scale, so the jointly freed model,
            # which the tracks prefer, is kept (the self-calibrating setting, chosen by the data)
            best, freed = m_all, list(cue)
    # principal point: tested on its own, against the model chosen so far, and only for views whose
    # focal length the tracks already reject (a principal point is the weakest-constrained
    # intrinsic; freeing it where even the focal length fits lets it absorb pose error)
    pp_views = freed
    n_model = len({int(v) for v in views})
    pp_untested = ""
    if pp_views and not intrinsics_identifiable(n_model, [], guess + pp_views):
        pp_untested = (f"not tested: {n_model} views do not determine it (known intrinsic parameters below "
                       f"{METRIC_UPGRADE_DOF})")
        logger.info("model selection: principal points of views %s %s", pp_views, pp_untested)
        pp_views = []
    if pp_views:
        extra = best.n_extra + 2 * len(pp_views)
        m2 = _fit(f"focal + principal point free (views {pp_views})", tracks, best, features, best.intrinsics,
                  guess + pp_views, True, True, extra, cue0)
        if m2 is not None:
            t = _test(best, m2, pp_views, 2 * len(pp_views), obs_view)
            tests.append(t)
            if t.accepted:
                best, freed, freed_pp = m2, pp_views, True
    # an off-centre principal point is a claim of the cue the tracks must support: the alternative
    # with those principal points at the image centre (focal free, the self-calibrating peer's
    # camera) is compared by the residuals; the cue's principal points count as 2 fitted
    # parameters per view (the calibration estimated them from the same images)
    centred: list[int] = []
    off = [v for v in cue if v not in freed and _pp_offset(intrinsics[v]) > OFF_CENTRE]
    if off:
        start = list(best.intrinsics)
        for v in off:
            c = start[v]
            start[v] = Intrinsics(c.fx, c.fy, (c.width - 1) / 2.0, (c.height - 1) / 2.0, c.width, c.height)
        mc = _fit(f"principal points centred, focal free (views {off})", tracks, best, features, start,
                  guess + freed + off, True, False, best.n_extra + sum(_focal_df(intrinsics[v]) for v in off), cue0)
        if mc is not None:
            t = _test(mc, best, off, 2 * len(off), obs_view)  # the cue (larger) against the centred model
            t.smaller, t.larger = mc.name, best.name
            tests.append(t)
            if not t.accepted:  # the cue's principal points do not earn their place
                best, centred = mc, off
    decisions: dict[int, str] = {}
    per_view: dict[int, dict[str, Any]] = {}
    for v in sorted(int(k) for k in views):
        before, after = intrinsics[v], best.intrinsics[v]
        if v in guess:
            decisions[v] = "guess refined"
        elif v in centred:
            decisions[v] = "replaced (principal point centred, focal refined)"
        elif v in freed:
            decisions[v] = "refined (focal + principal point)" if freed_pp else "refined (focal)"
        else:
            decisions[v] = "kept"
        per_view[v] = {"focal_change": float(after.fx / before.fx - 1.0),
                       "principal_point_shift_px": float(np.hypot(after.cx - before.cx, after.cy - before.cy)),
                       "observations": int((obs_view == v).sum())}
        if v in suspects:
            per_view[v]["suspect"] = suspects[v]
        if pp_untested and v in freed:
            per_view[v]["principal_point"] = pp_untested
    sigma = float(np.sqrt(tests[-1].sigma2_px2)) if tests else float("nan")
    for t in tests:
        logger.info("model selection: %s vs %s on views %s: statistic %.1f vs chi2(%d, %.3f) = %.1f -> %s",
                    t.larger, t.smaller, t.views, t.statistic, t.df, TEST_LEVEL, t.threshold,
                    "free" if t.accepted else "keep")
    joint_models = {}
    if cue and m_all is not None:
        joint_models = {"cue fixed": (list(m0.intrinsics), list(m0.cam_to_world)),
                        "focal free": (list(m_all.intrinsics), list(m_all.cam_to_world))}
    return IntrinsicsSelection(best.name, best.intrinsics, best.cam_to_world, best.points, tracks, decisions, tests,
                               per_view, sigma, disagreement, joint_models)


def cue_suspects(candidates: dict[int, dict[str, dict[str, Any]]], sources: dict[int, str],
                 confidences: dict[int, float], disagreement: float = 0.05,
                 min_confidence: float = 0.5) -> dict[int, str]:
    """{view: reason} of views whose cue independent evidence doubts: another estimator's focal
    length (confidence >= 0.3) differs from the chosen one by more than `disagreement`
    (relative), or the chosen estimate's confidence is below `min_confidence`."""
    out: dict[int, str] = {}
    for v, cands in candidates.items():
        reasons = []
        chosen_name = base_source(sources.get(v, ""))
        chosen = (cands.get(chosen_name) or {}).get("intrinsics")
        if chosen:
            for name, c in cands.items():
                if name == chosen_name or not c.get("intrinsics") or name == "prior":
                    continue
                if float(c.get("confidence", 0.0)) < 0.3:
                    continue
                ratio = float(c["intrinsics"]["fx"]) / float(chosen["fx"])
                if abs(ratio - 1.0) > disagreement:
                    reasons.append(f"{name} focal differs by {100 * (ratio - 1):+.1f} %")
        conf = confidences.get(v, float("nan"))
        if np.isfinite(conf) and conf < min_confidence:
            reasons.append(f"confidence {conf:.2f} < {min_confidence}")
        if reasons:
            out[v] = "; ".join(reasons)
    return out
