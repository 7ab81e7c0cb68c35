"""Stage 4 of the main job (`recon.pipeline`): the bundle-adjustment refinement and the checks of
the intrinsics it holds.

`refinement` adjusts poses and points on the feature tracks from the aligned poses, with the
intrinsics held except the guessed views' (field-of-view prior). Then, in this order:
- the model selection (`recon.model_selection`): focal lengths / principal points freed where a
  likelihood-ratio test says the tracks reject the cue (`_select_intrinsics_stage`);
- the comparison with a self-calibrated reconstruction (`recon.self_calibration`,
  `_self_calibration_stage`; the peer SfM is started early, `_start_self_calibrated_peer`); when it
  replaces the cue, `recon.pipeline` rebuilds the reconstruction with its intrinsics;
- the held principal points tested and freed where the tracks reject them
  (`recon.principal_point_check`, `_free_principal_points_stage`), whose latest tests the pose
  status reads (`_principal_point_stage`).

View indices are positions in the pipeline's list of usable views; intrinsics are at the
working (features') resolution unless said otherwise.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from calib.camera import Intrinsics
from calib.registry import base_source, is_given_source
from recon.inputs import InputView, ReconOptions

logger = logging.getLogger(__name__)


def guessed_views(views: list[InputView], idx: Sequence[int], opts: ReconOptions) -> list[int]:
    """Views whose intrinsics are only the field-of-view prior: their focal length and principal
    point are refined, anchored by the calibrated views - unless nothing anchors them (every view
    a guess) or `optimize_focal` frees all focal lengths anyway."""
    guess = [k for k in idx if base_source(views[k].source) == "prior"]
    if opts.optimize_focal or len(guess) == len(idx):
        return []
    return guess



def _subset_result(res, idx: list[int]):
    """RefineResult restricted/re-indexed to the views `idx` (for per-view helpers)."""
    from recon.refine import RefineResult

    remap = {k: n for n, k in enumerate(idx)}
    tracks = []
    for tr in res.tracks:
        t = np.array([[remap[int(v)], int(kp)] for v, kp in tr if int(v) in remap], dtype=np.int64)
        tracks.append(t)
    return RefineResult([res.cam_to_world[k] for k in idx], res.points, tracks)


@dataclass
class Refinement:
    """Outcome of the refinement stage: the bundle-adjustment result (None when not run), the
    final pose and working-resolution intrinsics per reconstructed view index, and the views
    whose intrinsics it changed."""

    result: Any
    cam_to_world: dict[int, np.ndarray]
    feature_intrinsics: list[Intrinsics]
    changed: set[int]
    self_calibration: Any = None  # recon.self_calibration.SelfCalibrationCheck, when it ran
    #: the held principal points' tests the forward selection ended with (recon.principal_point_check)
    principal_points: Any = None


def refinement(views: list[InputView], work, pm, scene, recon_idx: list[int], opts: ReconOptions,
               timings: dict[str, float], peer: Any = None,
               start_intrinsics: Mapping[int, Intrinsics] | None = None) -> Refinement:
    """Bundle adjustment over the feature tracks, initialised by the aligned poses; intrinsics
    held fixed except the views whose intrinsics are only a guess (or all focal lengths with
    `optimize_focal`). Then model selection (`opts.select_intrinsics`, recon.model_selection):
    the same adjustment with focal lengths / principal points freed, kept per view only where a
    likelihood-ratio test says the tracks reject the cue; the adjustment is then run again with
    the chosen intrinsics (observations the wrong cue had rejected come back). Rescales each
    view's depth map (in `scene`, in place) to the refined poses. start_intrinsics: {view:
    working-resolution intrinsics} the adjustment starts from instead of the view's own (the
    guessed views' values the incremental registration found its poses with)."""
    from recon.refine import depth_scale_corrections, refine_poses

    aligned = dict(zip(recon_idx, scene.cam_to_world))
    feat_cams = [w.intrinsics for w in work]
    if opts.optimize_focal:  # focal estimates from the alignment flow back to the working resolution
        for k, cam in zip(recon_idx, scene.intrinsics):
            feat_cams[k] = cam.resized_to(work[k].intrinsics.width, work[k].intrinsics.height)
    final = dict(aligned)
    guessed = guessed_views(views, recon_idx, opts)
    for k, cam in (start_intrinsics or {}).items():
        feat_cams[k] = cam
    if guessed:
        logger.info("intrinsics of %s are a prior guess: refined in the bundle adjustment",
                    ", ".join(views[k].name for k in guessed))
    changed: set[int] = set()
    if not (opts.refine and len(recon_idx) >= 2):
        return Refinement(None, final, feat_cams, changed)
    t0 = time.perf_counter()
    init = [aligned.get(k, np.eye(4)) for k in range(len(work))]
    res = refine_poses(init, feat_cams, pm.features, pm.geometries, views=recon_idx,
                       refine_focal=opts.optimize_focal, free_intrinsics_views=guessed)
    timings["refine_s"] = time.perf_counter() - t0
    if not res.ok:
        logger.warning("pose refinement skipped: %s", res.message)
        return Refinement(res, final, feat_cams, changed)
    refined: list[int] = []
    if opts.select_intrinsics and not opts.optimize_focal:
        res, refined = _select_intrinsics_stage(views, pm, res, feat_cams, recon_idx, guessed, timings)
    for k in recon_idx:
        final[k] = res.cam_to_world[k]
    check = None
    if _wants_self_calibration(views, opts):
        check = _self_calibration_stage(views, work, pm, res, feat_cams, recon_idx, guessed, opts, timings, peer)
    pp_tests = None
    if opts.select_intrinsics and not opts.optimize_focal and not (check is not None and check.replaced):
        res, pp_freed, pp_tests = _free_principal_points_stage(views, pm, res, feat_cams, recon_idx, guessed, timings)
        refined = sorted(set(refined) | set(pp_freed))
        for k in recon_idx:
            final[k] = res.cam_to_world[k]
    if res.intrinsics is not None or refined:
        for k in sorted(set(recon_idx if opts.optimize_focal else guessed) | set(refined)):
            if res.intrinsics is not None and k not in refined:
                feat_cams[k] = res.intrinsics[k]
            changed.add(k)
            n = recon_idx.index(k)
            scene.intrinsics[n] = feat_cams[k].resized_to(scene.intrinsics[n].width, scene.intrinsics[n].height)
    scales = depth_scale_corrections(scene.depth, scene.intrinsics, _subset_result(res, recon_idx),
                                     [pm.features[k] for k in recon_idx], [feat_cams[k] for k in recon_idx])
    for n, s in enumerate(scales):
        scene.depth[n] = (scene.depth[n] * s).astype(np.float32)
    return Refinement(res, final, feat_cams, changed, check, pp_tests)


def _is_given(view: InputView) -> bool:
    return is_given_source(view.source)


def _self_calibration_enabled(opts: ReconOptions) -> bool:
    return opts.self_calibration and opts.select_intrinsics and opts.refine and not opts.optimize_focal


def _wants_self_calibration(views: list[InputView], opts: ReconOptions) -> bool:
    return _self_calibration_enabled(opts) and not all(_is_given(v) for v in views)


def _start_self_calibrated_peer(views: list[InputView], work, opts: ReconOptions):
    """The self-calibrating SfM of recon.self_calibration on every working image, started in a
    thread (pycolmap releases the GIL) so that it runs beside the pairs and the alignment; a
    future, or None when the comparison will not run."""
    if not _wants_self_calibration(views, opts):
        return None
    from concurrent.futures import ThreadPoolExecutor

    from recon.self_calibration import self_calibrated_peer

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="selfcal")
    future = pool.submit(self_calibrated_peer, [w.image for w in work], opts.seed)
    pool.shutdown(wait=False)  # the one task runs on; nothing else is queued
    return future


def _with_refined_guesses(feat_cams: list[Intrinsics], res, guessed: list[int]) -> list[Intrinsics]:
    """A copy of `feat_cams` with the guessed views' intrinsics as the adjustment `res` refined them."""
    cams = list(feat_cams)
    if res.intrinsics is not None:
        for k in guessed:
            cams[k] = res.intrinsics[k]
    return cams


def _self_calibration_stage(views: list[InputView], work, pm, res, feat_cams: list[Intrinsics], recon_idx: list[int],
                            guessed: list[int], opts: ReconOptions, timings: dict[str, float], peer=None):
    """recon.self_calibration on the cue model left by the model selection (guessed views with their
    refined values); the views whose intrinsics were given are held in both models. peer: the
    future of `_start_self_calibrated_peer`."""
    from recon.self_calibration import compare_with_self_calibration

    t0 = time.perf_counter()
    cams = _with_refined_guesses(feat_cams, res, guessed)
    tested = [k for k in recon_idx if not _is_given(views[k])]
    if peer is not None and len(recon_idx) < len(work):
        peer = None  # views were left out: the alternative is built on the reconstructed ones alone
    check = compare_with_self_calibration(pm.features, pm.raw_matches, recon_idx, cams, res.cam_to_world,
                                          [w.image for w in work], tested, seed=opts.seed, peer=peer)
    timings["self_calibration_s"] = time.perf_counter() - t0
    if check.poses is not None and check.poses.ambiguous:  # (never when replaced: the test separated them)
        logger.warning("poses uncertain: the tracks fit the cue's reconstruction and the self-calibrated one equally "
                       "well (statistic %.1f within +-%.1f), and their relative rotations differ by up to %.1f deg "
                       "(views %s most); a cue error the residuals cannot see is possible", check.statistic,
                       check.threshold, check.poses.max_rel_rot_deg,
                       ", ".join(views[k].name for k in check.poses.most_disagreeing()))
    return check


def _precision_confidence(view: InputView) -> float:
    """The confidence the cue's own precision claims: a multi-view estimate's bundle-adjustment
    precision before the corroboration (calib.auto.corroborated_confidence; the selection tests
    against that precision and takes the estimators' disagreement as its own evidence, in
    `cue_suspects`), else the reported confidence."""
    cand = (view.candidates or {}).get(base_source(view.source)) or {}
    return float(cand.get("precision_confidence", view.confidence))


def _adjust_again(pm, cam_to_world, feat_cams: list[Intrinsics], recon_idx: list[int], guessed: list[int]):
    """The final adjustment run again from `cam_to_world` with `feat_cams` held (the guessed views
    free), after a stage changed some views' intrinsics; where it succeeds, the guessed views'
    refined values go into `feat_cams` (in place). Returns the recon.refine.RefineResult."""
    from recon.refine import refine_poses

    again = refine_poses(cam_to_world, feat_cams, pm.features, pm.geometries, views=recon_idx,
                         free_intrinsics_views=guessed)
    if again.ok and again.intrinsics is not None:
        for k in guessed:
            feat_cams[k] = again.intrinsics[k]
    return again


def _select_intrinsics_stage(views: list[InputView], pm, res, feat_cams: list[Intrinsics], recon_idx: list[int],
                             guessed: list[int], timings: dict[str, float]):
    """Model selection after the fixed-cue adjustment. Updates `feat_cams` (in place) for the views
    whose cue the tests reject, re-runs the adjustment with them and returns (result, those views).
    The result carries the selection report (`RefineResult.selection`, names instead of indices)."""
    from recon.model_selection import cue_focal_sigma, cue_suspects, select_intrinsics

    t0 = time.perf_counter()
    precision = {k: _precision_confidence(views[k]) for k in recon_idx}
    suspects = cue_suspects({k: views[k].candidates for k in recon_idx}, {k: views[k].source for k in recon_idx},
                            precision)
    sigmas = {k: cue_focal_sigma(views[k].source, precision[k]) for k in recon_idx}
    unanchored = all(base_source(views[k].source) == "prior" for k in recon_idx)
    from recon.refine import build_tracks

    try:
        sel = select_intrinsics(res, feat_cams, pm.features, recon_idx, guessed, suspects, sigmas, unanchored,
                                all_tracks=build_tracks(len(pm.features), pm.geometries, recon_idx),
                                exact=[k for k in recon_idx if _is_given(views[k])])
    except ValueError as exc:
        logger.warning("model selection of the intrinsics skipped: %s", exc)
        res.selection = {"skipped": str(exc)}
        return res, []
    report = sel.to_json()
    names = {str(k): views[k].name for k in recon_idx}
    report["decisions"] = {names[k]: v for k, v in report["decisions"].items()}
    report["per_view"] = {names[k]: v for k, v in report["per_view"].items()}
    for t in report["tests"]:
        t["views"] = [views[k].name for k in t["views"]]
        t["per_view_statistic"] = {names[k]: v for k, v in t["per_view_statistic"].items()}
    pd = sel.pose_disagreement
    if pd is not None:
        report["pose_disagreement"] = pd.to_json(lambda k: views[k].name)
        if pd.ambiguous:
            logger.warning("poses uncertain: the tracks do not reject the intrinsic cue, but they fit every focal length "
                           "freed as well, with poses up to %.1f deg apart (views %s most)", pd.max_rel_rot_deg,
                           ", ".join(views[k].name for k in pd.most_disagreeing()))
    refined = sel.refined
    if refined:
        for k in refined:
            feat_cams[k] = sel.intrinsics[k]
        logger.info("intrinsic cue rejected by the tracks for %s: %s", ", ".join(views[k].name for k in refined),
                    "; ".join(f"{views[k].name} focal {100 * sel.per_view[k]['focal_change']:+.1f} %, "
                              f"principal point moved {sel.per_view[k]['principal_point_shift_px']:.1f} px"
                              for k in refined))
        again = _adjust_again(pm, sel.cam_to_world, feat_cams, recon_idx, guessed)
        if again.ok:
            res = again
        else:
            res.cam_to_world = sel.cam_to_world
    report["seconds"] = time.perf_counter() - t0
    res.selection = report
    res.joint_models = sel.joint_models
    timings["select_intrinsics_s"] = report["seconds"]
    return res, refined


def _held_principal_points(views: list[InputView], recon_idx: list[int], guessed: list[int],
                           decisions: Mapping[str, str]) -> list[int]:
    """The views whose principal point the poses hold at an estimate: not given, not a guess (free
    anyway), not freed by the model selection (its decision names the principal point)."""
    return [k for k in recon_idx if k not in guessed and not _is_given(views[k])
            and "principal point" not in str(decisions.get(views[k].name, ""))]


def _free_principal_points_stage(views: list[InputView], pm, res, feat_cams: list[Intrinsics], recon_idx: list[int],
                                 guessed: list[int], timings: dict[str, float]):
    """recon.principal_point_check.free_rejected_principal_points after the model selection: the held
    principal points the tracks reject are freed one view at a time (the worst first). Updates
    `feat_cams` in place, re-runs the adjustment with them and returns (result, freed views, the held
    principal points' latest tests); the selection report's decisions say which views and why."""
    from recon.principal_point_check import free_rejected_principal_points

    t0 = time.perf_counter()
    decisions = dict((res.selection or {}).get("decisions") or {})
    candidates = _held_principal_points(views, recon_idx, guessed, decisions)
    cams = _with_refined_guesses(feat_cams, res, guessed)
    freed = free_rejected_principal_points(res, cams, pm.features, recon_idx, candidates, guessed)
    timings["free_principal_points_s"] = time.perf_counter() - t0
    if not freed.views:
        return res, [], freed.last_tests()
    for k in freed.views:
        feat_cams[k] = freed.intrinsics[k]
    again = _adjust_again(pm, freed.cam_to_world, feat_cams, recon_idx, guessed)
    if not again.ok:
        logger.warning("principal points of %s not freed: the adjustment with them failed (%s)",
                       ", ".join(views[k].name for k in freed.views), again.message)
        for k in freed.views:
            feat_cams[k] = cams[k]
        return res, [], None
    steps = [step.to_json({k: views[k].name for k in recon_idx}) for step in freed.steps]
    for k, step in zip(freed.views, freed.steps):
        t = next(t for t in step.tests if t.view == k)
        decisions[views[k].name] = "refined (focal + principal point: the tracks reject the held principal point)"
        logger.info("%s: the tracks reject its held principal point (statistic %.1f > %.1f); freed, it moved "
                    "%.1f px", views[k].name, t.test.statistic, t.test.threshold, t.shift_px)
    again.selection = {**(res.selection or {}), "decisions": decisions, "principal_point_steps": steps}
    again.joint_models = res.joint_models
    return again, list(freed.views), freed.last_tests()


def _principal_point_stage(views: list[InputView], pm, ref: Refinement, recon_idx: list[int], opts: ReconOptions,
                           timings: dict[str, float]):
    """recon.principal_point_check on the final adjustment: every held principal point of a view
    whose intrinsics were estimated (not given, not a guess, not freed by the model selection);
    the forward selection's latest tests where it ran (`Refinement.principal_points`: a view it did
    not reject is not tested again); None when the refinement did not run."""
    from recon.principal_point_check import check_held_principal_points

    res = ref.result
    if res is None or not res.ok or opts.optimize_focal:
        return None
    if ref.principal_points is not None:
        timings["principal_point_check_s"] = 0.0
        return ref.principal_points
    t0 = time.perf_counter()
    guessed = guessed_views(views, recon_idx, opts)
    candidates = _held_principal_points(views, recon_idx, guessed, (res.selection or {}).get("decisions") or {})
    check = check_held_principal_points(res, ref.feature_intrinsics, pm.features, recon_idx, candidates, guessed)
    timings["principal_point_check_s"] = time.perf_counter() - t0
    return check


def alternative_cameras(views: list[InputView], recon_idx: list[int], cam_to_world: list[np.ndarray], check
                        ) -> dict[str, Any] | None:
    """The self-calibrated model the tracks fit as well as the output's when their poses differ by
    more than AMBIGUOUS_POSES_DEG (an ambiguous comparison, `check.poses.ambiguous`), else None: per
    view both models hold, its intrinsics at the image's own resolution and its poses moved onto the
    output's frame by the similarity that maps its camera centres (and axes) best onto the output's
    (`recon.metrics.align_cameras_sim3`). {"names", "intrinsics", "cam_to_world",
    "disagreement_deg", "why"}; `recon.export` writes it as alternative_cameras.json."""
    from recon.metrics import align_cameras_sim3

    if check is None or check.replaced or check.poses is None or not check.poses.ambiguous:
        return None
    alt = check.compared_poses.get("self-calibrated") or {}
    idx = [k for k in recon_idx if k in alt and k in check.alternative_intrinsics]
    if len(idx) < 2:
        return None
    final = dict(zip(recon_idx, cam_to_world))
    s, R, t = align_cameras_sim3([alt[k] for k in idx], [final[k] for k in idx])
    poses = []
    for k in idx:
        T = np.eye(4)
        T[:3, :3] = R @ np.asarray(alt[k])[:3, :3]
        T[:3, 3] = s * R @ np.asarray(alt[k])[:3, 3] + t
        poses.append(T)
    intr = [check.alternative_intrinsics[k].resized_to(views[k].rgb.shape[1], views[k].rgb.shape[0]) for k in idx]
    gap = float(check.poses.max_rel_rot_deg)
    return {"names": [views[k].name for k in idx], "intrinsics": intr, "cam_to_world": poses, "disagreement_deg": gap,
            "why": (f"the tracks fit this self-calibrated model as well as the output (statistic "
                    f"{check.statistic:.1f}, chi2 threshold {check.threshold:.1f}), and their relative rotations "
                    f"differ by up to {gap:.2f} deg: either may be right")}


def _named_poses(views: list[InputView], check) -> dict[str, dict[str, np.ndarray]]:
    """The self-calibrated comparison's pose sets ({"cue"|"self-calibrated"|"peer": {name: cam-to-world}}),
    for the benchmarks: the error of each beside the final one says which model the data favoured."""
    return {label: {views[k].name: T for k, T in poses.items()} for label, poses in check.compared_poses.items()}


def _discredited_with_replaced(views: list[InputView], recon_idx: list[int], check) -> list[int]:
    """Views whose multi-view cue falls with the replaced ones: calib's multi-view estimate is one
    joint bundle adjustment of the views that share tracks, so when the self-calibrated comparison
    rejects it on the views it could test, the estimate is rejected as a whole, and a view it
    could not test (the self-calibrating SfM did not register it) keeps no more support than a
    guess. Views whose cue came from an independent estimator (vanishing points, EXIF, a given
    file) keep it."""
    def joint(k: int) -> bool:
        return base_source(views[k].source) == "multiview"

    if not any(joint(k) for k in check.intrinsics):
        return []
    return [k for k in recon_idx if k not in check.intrinsics and joint(k)]
