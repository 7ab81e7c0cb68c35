"""Model selection of the multi-view self-calibration: one hypothesis reconstructed and refined from
its start, the consistency score that ranks hypotheses on the same data, and the check that
estimated principal points explain the tracks better than the centre."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.geometry import camera_matrices, triangulate_observations
from calib.multiview.options import MultiViewOptions
from calib.multiview.prepare import Prepared
from calib.multiview.reconstruction import Reconstruction, reconstruct_incremental
from calib.multiview.refine import final_bundle_adjustment
from calib.multiview.tracks import Tracks

logger = logging.getLogger(__name__)


@dataclass
class Hypothesis:
    name: str
    rec: Reconstruction
    reference: int
    pp_free: np.ndarray
    R_M: np.ndarray | None
    report: Any
    regs: np.ndarray
    unconstrained: dict[int, str]
    score: float = math.inf
    pp_check: dict[str, Any] | None = None  # the tracks-only model comparison, when it ran


def multi_view_observations(tracks: Tracks, min_views: int) -> np.ndarray:
    """Mask of the track observations whose track is seen in at least `min_views` images."""
    length = np.bincount(tracks.obs_track, minlength=tracks.n_tracks)
    return length[tracks.obs_track] >= min_views


def consistency_score(prep: Prepared, rec: Reconstruction, R_M: np.ndarray | None, tau: float = 2.0,
                      lines: bool = True, min_views: int = 2) -> float:
    """Truncated squared error (px²) of every track observation and (with `lines`) every line
    segment under a hypothesis' cameras - the same data for every hypothesis, so lower is better.
    Tracks are re-triangulated (DLT) from the hypothesis' registered cameras; what it cannot
    explain costs tau². `min_views`: only tracks seen in at least that many images count, and a
    track is explained only where that many of its views are registered."""
    tr = prep.tracks
    total = 0.0
    in_data = multi_view_observations(tr, min_views)
    sel = rec.registered[tr.obs_img] & in_data
    counts = np.bincount(tr.obs_track[sel], minlength=tr.n_tracks)
    n_obs_all = int(np.count_nonzero(in_data))
    ok_track = counts >= max(2, min_views)
    idx = np.flatnonzero(sel & ok_track[tr.obs_track])
    explained = 0
    if len(idx):
        cams = tr.obs_img[idx]
        uv = rec.uv[idx]
        xn = np.column_stack([(uv[:, 0] - rec.c[cams, 0]) / rec.f[cams], (uv[:, 1] - rec.c[cams, 1]) / rec.f[cams]])
        P = np.concatenate([rec.R[cams], rec.t[cams][:, :, None]], axis=2)
        order = np.argsort(tr.obs_track[idx], kind="stable")
        sorted_tracks = tr.obs_track[idx][order]
        starts = np.flatnonzero(np.diff(sorted_tracks)) + 1
        groups = np.split(order, starts)  # the observations of each track
        X = np.full((tr.n_tracks, 3), np.nan)  # NaN: at infinity (not explained)
        X[sorted_tracks[np.r_[0, starts]]] = triangulate_observations([xn[g] for g in groups], [P[g] for g in groups])
        Xc = np.einsum("kij,kj->ki", rec.R[cams], X[tr.obs_track[idx]]) + rec.t[cams]
        z = Xc[:, 2]
        proj = Xc[:, :2] / np.where(z > 1e-12, z, 1e-12)[:, None] * rec.f[cams][:, None] + rec.c[cams]
        err = np.linalg.norm(proj - uv, axis=1)
        err[~(z > 0) | ~np.isfinite(err)] = np.inf
        total += float(np.sum(np.minimum(err, tau) ** 2))
        explained = len(idx)
    total += (n_obs_all - explained) * tau**2
    for i, vr in (prep.vanishing.items() if lines else ()):
        if vr.segments is None or len(vr.segments) == 0:
            continue
        if R_M is None or not rec.registered[i]:
            total += len(vr.segments) * tau**2
            continue
        from calib.vanishing import _endpoint_residuals

        K = camera_matrices(rec.f[i], rec.c[i])
        vps = (K @ rec.R[i] @ R_M).T
        r = np.min(np.abs(np.stack([_endpoint_residuals(vps, vr.segments, np.full(len(vr.segments), k))
                                    for k in range(3)])), axis=0)
        total += float(np.sum(np.minimum(r, tau) ** 2))
    return total


def run_hypothesis(prep: Prepared, name: str, f: np.ndarray, c: np.ndarray, has_f: np.ndarray,
                   opt: MultiViewOptions, reasons: dict[int, str]) -> tuple["Hypothesis | None", dict[int, str]]:
    """Reconstruct and refine one start -> (hypothesis or None, the reasons of unconstrained images)."""
    rng = np.random.default_rng(opt.seed)
    try:
        rec, reference, reasons = reconstruct_incremental(prep, f, c, has_f, opt, rng)
        if rec is None:
            logger.debug("hypothesis %s: reconstruction failed", name)
            return None, reasons
        report, regs, pp_free, R_M = final_bundle_adjustment(prep, rec, reference, opt, rng)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
        logger.warning("multi-view: the %s start failed numerically (%s)", name, exc)
        return None, reasons
    if report is None:
        return None, reasons
    hyp = Hypothesis(name, rec, reference, pp_free, R_M, report, regs, reasons)
    hyp.score = consistency_score(prep, rec, R_M)
    logger.debug("hypothesis %s: score %.1f, %d registered", name, hyp.score, len(regs))
    return hyp, reasons


def check_principal_points_by_points(prep: Prepared, best: "Hypothesis", hyps: list, opt: MultiViewOptions
                                      ) -> "Hypothesis":
    """Model selection by the point reprojections alone. The line terms that move principal points
    off the centre carry correlated model errors (a misassigned or not quite orthogonal direction
    on a facade slides every principal point and focal length together), so the estimated
    principal points stay only if the tracks are explained clearly better with them than by the
    same start reconstructed with every principal point at the centre: by more than
    `pp_points_chi2_per_image` x sigma^2 per freed image (sigma^2: the mean truncated squared
    reprojection error of the estimated model). Both are judged on the tracks seen in
    `pp_points_min_views` (3) or more images: a two-view track tests only its pair's epipolar
    geometry, and false matches on repeated structure along the epipolar lines fit it."""
    from dataclasses import replace

    start = next(h for h in hyps if h[0] == best.name)
    alt, _ = run_hypothesis(prep, best.name + "+centre", start[1], start[2], start[3],
                            replace(opt, estimate_principal_point=False), {})
    if alt is None:
        return best
    min_views = opt.pp_points_min_views
    score_est = consistency_score(prep, best.rec, None, lines=False, min_views=min_views)
    score_centre = consistency_score(prep, alt.rec, None, lines=False, min_views=min_views)
    n_free = int(np.count_nonzero(best.pp_free))
    n_data = int(np.count_nonzero(multi_view_observations(prep.tracks, min_views)))  # the observations judged
    sigma2 = max(score_est / max(1, n_data), 1e-4)
    margin = opt.pp_points_chi2_per_image * n_free * sigma2
    logger.debug("principal points by the tracks: estimated %.1f px^2, centre %.1f px^2 (margin %.1f)",
                 score_est, score_centre, margin)
    kept_estimated = bool(score_centre > score_est + margin)
    kept, other = (best, alt) if kept_estimated else (alt, best)
    both = kept.rec.registered & other.rec.registered
    ratio = np.where(both, other.rec.f / np.where(both, kept.rec.f, 1.0), np.nan)
    check = {"tracks_cost_estimated_px2": score_est, "tracks_cost_centre_px2": score_centre, "margin_px2": margin,
             "kept_estimated": kept_estimated, "tracks_min_views": min_views, "observations": n_data,
             # per image: the focal of the model not kept over the kept one's (None: not in both)
             "other_over_kept_focal": [float(r) if np.isfinite(r) else None for r in ratio]}
    if not check["kept_estimated"]:
        logger.info("multi-view: the estimated principal points do not explain the tracks better than the "
                    "centre (%.1f vs %.1f px^2); they stay at the centre", score_est, score_centre)
        alt.pp_check = check
        return alt
    best.pp_check = check
    return best
