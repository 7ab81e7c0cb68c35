"""Final bundle adjustment of one hypothesis: principal points freed where the data allow, Manhattan
line terms where available, the set-wide decision whether principal points leave the centre (Wald
test), and the final focal lengths from the point reprojections."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from calib.bundle import solve
from calib.multiview.manhattan import assign_segments, line_sigmas, manhattan_frame
from calib.multiview.options import MultiViewOptions
from calib.multiview.prepare import Prepared
from calib.multiview.reconstruction import Reconstruction

logger = logging.getLogger(__name__)


def final_bundle_adjustment(prep: Prepared, rec: Reconstruction, reference: int, opt: MultiViewOptions,
            rng: np.random.Generator) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray | None]:
    """Final bundle adjustment: principal points free where allowed, Manhattan line terms where
    available; principal points the data do not pin down are reset to the prior (centre).
    Returns (report, registered indices, pp_free mask, R_M)."""
    from calib.bundle import line_residuals_px

    n = prep.n
    refine_f = ~prep.known_mask
    refine_c = ~prep.known_mask & rec.registered
    if opt.estimate_principal_point is False or (
        opt.estimate_principal_point is None and int(rec.registered.sum()) < opt.pp_min_views
    ):
        refine_c[:] = False
    if not refine_c.any():
        # principal points held: back to the prior (centre) and the cameras re-fitted around it
        # (robust bundle adjustment first, then outliers and tracks re-evaluated)
        moved = not np.allclose(rec.c[~prep.known_mask], prep.c0[~prep.known_mask])
        rec.c[~prep.known_mask] = prep.c0[~prep.known_mask]
        if moved:
            prob, regs, tids = rec.ba_problem(refine_c, refine_f, reference, rng)
            if len(tids) >= 8:
                solve(prob, max_iterations=40, tol=1e-6)
                rec.store(prob, regs, tids)
            rec.retriangulate_all()
    lines = {k: v for k, v in prep.vanishing.items() if v.segments is not None and len(v.segments) >= opt.min_line_segments}
    R_M = manhattan_frame(rec, lines) if lines and refine_c.any() else None

    def build(refine_c: np.ndarray, loose: bool, R_M_cur):
        prob, regs, tids = rec.ba_problem(refine_c, refine_f, reference, rng)
        if R_M_cur is None:
            return prob, regs, tids
        segs, cams, axes = [], [], []
        for pos, i in enumerate(regs):
            vr = lines.get(int(i))
            if vr is None:
                continue
            a = assign_segments(rec.R[i], rec.f[i], rec.c[i], R_M_cur, vr, 1.5, loose, opt.loose_assign_deg)
            keep = a >= 0
            if keep.sum() < opt.min_line_segments:
                continue
            segs.append(vr.segments[keep])
            cams.append(np.full(int(keep.sum()), pos))
            axes.append(a[keep])
        if segs and opt.manhattan_axes < 3:
            cat_axes = np.concatenate(axes)
            support = np.bincount(cat_axes, minlength=3)
            keep_axes = np.argsort(-support)[: opt.manhattan_axes]
            for q in range(len(segs)):
                m = np.isin(axes[q], keep_axes)
                segs[q], cams[q], axes[q] = segs[q][m], cams[q][m], axes[q][m]
        if segs:
            prob.R_M = R_M_cur.copy()
            prob.seg = np.concatenate(segs)
            prob.seg_cam = np.concatenate(cams)
            prob.seg_axis = np.concatenate(axes)
            prob.sigma_line = 1.0
            base = max(0.5, 1.4826 * float(np.median(line_residuals_px(prob))))
            prob.sigma_line = line_sigmas(prob.seg, prob.seg_cam, prob.seg_axis, base, opt.vp_sigma_rad)
        return prob, regs, tids

    R_cur = R_M
    for loose in ([True, False, False] if R_M is not None else [False]):
        prob, regs, tids = build(refine_c, loose, R_cur)
        if len(tids) < 8:
            return None, regs, refine_c, R_cur
        solve(prob, max_iterations=25, tol=1e-5)
        rec.store(prob, regs, tids)
        if prob.has_lines:
            R_cur = prob.R_M.copy()
        rec.filter_outliers()
    prob, regs, tids = build(refine_c, False, R_cur)
    report = solve(prob, max_iterations=40, tol=1e-6, covariance=True)
    rec.store(prob, regs, tids)
    if prob.has_lines:
        R_cur = prob.R_M.copy()
    if refine_c.any() and opt.estimate_principal_point is None:
        # Decide for the set, not per image: partial resets bias the others through the common
        # mode (a shared principal-point shift plus a global rotation). Principal points are
        # estimated when at least one image's centre is rejected (Wald test) by a clear margin
        # (offset > pp_min_offset of the image: small offsets of real cameras trade a little
        # e_b for a better-conditioned focal length); images whose principal point stays
        # unbounded (sigma > pp_max_sigma) keep the centre.
        cov = report.intrinsics_cov
        bounded, decisive = {}, False
        for pos, i in enumerate(regs):
            if not refine_c[i]:
                continue
            C = cov[pos, 1:3, 1:3]
            d = rec.c[i] - prep.c0[i]
            long_side = max(prep.work[i])
            sig = math.sqrt(max(C[0, 0], C[1, 1])) if np.all(np.isfinite(C)) else math.inf
            try:
                chi2 = float(d @ np.linalg.solve(C, d)) if math.isfinite(sig) else 0.0
            except np.linalg.LinAlgError:
                chi2 = 0.0
            bounded[int(i)] = math.isfinite(sig) and sig < opt.pp_max_sigma * long_side
            # "clearly off-centre": significant even along the least certain direction (the line
            # terms' errors are correlated, so a thin covariance ellipse alone is not evidence)
            offset = float(np.linalg.norm(d))
            clear = (
                bounded[int(i)]
                and chi2 > opt.pp_test_chi2
                and offset > math.sqrt(opt.pp_test_chi2) * sig
                and offset > opt.pp_min_offset * long_side
            )
            decisive |= clear
            logger.debug("image %d: pp offset %s px, sigma %.1f px, chi2 %.1f%s", i, d.round(1), sig, chi2,
                         " (clearly off-centre)" if clear else "")
        reset = False
        for i, ok in bounded.items():
            if not (ok and decisive):
                refine_c[i] = False
                rec.c[i] = prep.c0[i]
                reset = True
        if reset:
            # lines serve the principal points; with none left free, the focal lengths come from
            # the point reprojections alone (the line terms carry correlated model errors)
            prob, regs, tids = build(refine_c, False, R_cur if refine_c.any() else None)
            report = solve(prob, max_iterations=40, tol=1e-6, covariance=True)
            rec.store(prob, regs, tids)
            if prob.has_lines:
                R_cur = prob.R_M.copy()
    if opt.focal_from_points and prob.has_lines:
        # the line terms fix the principal points; the focal lengths come from the reprojection of
        # the points with those principal points held (line errors are correlated and biased f
        # by ~1% on Herz-Jesu); the principal-point covariance is the line-aided one
        cov_lines = report.intrinsics_cov
        rec.retriangulate_all()
        for final in (False, True):
            prob, regs, tids = build(np.zeros(n, dtype=bool), False, None)
            report = solve(prob, max_iterations=40, tol=1e-6, covariance=final)
            rec.store(prob, regs, tids)
            if not final:
                rec.filter_outliers()
        report.intrinsics_cov[:, 1:, 1:] = cov_lines[:, 1:, 1:]
        report.intrinsics_cov[:, 0, 1:] = report.intrinsics_cov[:, 1:, 0] = 0.0
        report.rms_line = float("nan")
    return report, regs, refine_c, R_cur
