"""The result type of the multi-view self-calibration (`MultiViewResult`) and its assembly from the
winning hypothesis (intrinsics back in the input frame, uncertainties, confidences, reasons)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.camera import Intrinsics
from calib.multiview.initialise import pair_focal_estimates
from calib.multiview.options import MultiViewOptions

if TYPE_CHECKING:
    from calib.multiview.prepare import Prepared
    from calib.multiview.selection import Hypothesis

logger = logging.getLogger(__name__)


@dataclass
class MultiViewResult:
    """Per-image outcome (lists indexed like the input images).

    intrinsics: in each input image's own pixel frame, None where not constrained.
    focal_sigma_rel: 1-sigma relative focal uncertainty from the bundle adjustment.
    pp_sigma_px: 1-sigma principal-point uncertainty (input pixels), inf where kept at the centre.
    pair_focals: Bougnoux estimates (input pixels) from each pair the image is part of.
    unconstrained: {index: reason}.
    """

    intrinsics: list[Intrinsics | None]
    confidence: list[float]
    principal_point_estimated: list[bool]
    focal_sigma_rel: list[float]
    pp_sigma_px: list[float]
    pair_focals: list[list[float]]
    unconstrained: dict[int, str]
    cam_from_world: list[np.ndarray | None]
    stats: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        def fin(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "intrinsics": [None if k is None else k.to_dict() for k in self.intrinsics],
            "confidence": list(self.confidence),
            "principal_point_estimated": list(self.principal_point_estimated),
            "focal_sigma_rel": [fin(x) for x in self.focal_sigma_rel],
            "pp_sigma_px": [fin(x) for x in self.pp_sigma_px],
            "pair_focals": self.pair_focals,
            "unconstrained": {str(k): v for k, v in self.unconstrained.items()},
            "stats": self.stats,
        }


def empty_result(n: int, reasons: dict[int, str]) -> MultiViewResult:
    for k in range(n):
        reasons.setdefault(k, "not constrained")
    return MultiViewResult([None] * n, [0.0] * n, [False] * n, [math.inf] * n, [math.inf] * n,
                           [[] for _ in range(n)], reasons, [None] * n)


def assemble_result(prep: Prepared, best: Hypothesis, known: dict[int, Intrinsics], all_hyps: list[Hypothesis],
            timings: dict[str, float], seconds: float, opt: MultiViewOptions) -> MultiViewResult:
    n = prep.n
    rec, report = best.rec, best.report
    unconstrained = dict(best.unconstrained)
    intr: list[Intrinsics | None] = [None] * n
    conf = [0.0] * n
    pp_est = [False] * n
    sig_f = [math.inf] * n
    sig_c = [math.inf] * n
    cam_from_world: list[np.ndarray | None] = [None] * n
    cov = report.intrinsics_cov
    for pos, i in enumerate(best.regs):
        i = int(i)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rec.R[i], rec.t[i]
        cam_from_world[i] = T
        if prep.known_mask[i]:
            intr[i] = known[i]
            conf[i] = 1.0
            continue
        w, h = prep.work[i]
        sig_f[i] = float(math.sqrt(max(cov[pos, 0, 0], 0.0)))
        if not sig_f[i] < opt.max_focal_sigma:
            unconstrained[i] = (f"registered, but the views leave its focal length unconstrained "
                                f"(sigma {100 * sig_f[i]:.0f} %; too little parallax or too few views)")
            sig_f[i] = math.inf
            continue
        cam = Intrinsics(rec.f[i], rec.f[i], rec.c[i, 0], rec.c[i, 1], w, h)
        intr[i] = cam.resized_to(*prep.sizes[i])
        if best.pp_free[i]:
            sig_c[i] = float(math.sqrt(max(cov[pos, 1, 1], cov[pos, 2, 2], 0.0)) / prep.scale[i])
        pp_est[i] = bool(best.pp_free[i])
        n_obs = int(report.n_obs_per_camera[pos])
        # 0.9 at a precise focal, 0.64 at a 2 % sigma, 0.4 at 4 %; fewer than 100 observations scale it down
        conf[i] = float(0.9 / math.sqrt(1.0 + (sig_f[i] / 0.02) ** 2) * min(1.0, n_obs / 100.0))
    for i in range(n):
        if intr[i] is None and i not in unconstrained:
            unconstrained[i] = "not registered in the reconstruction"
    pair_est = pair_focal_estimates(n, prep.pairs, 1.0)
    pair_focals = [[float(e[0] / prep.scale[k]) for e in pair_est[k]] for k in range(n)]
    stats = {
        "n_pairs": len(prep.pairs),
        "n_points": int(np.sum(~np.isnan(rec.points[:, 0]))),
        "rms_px": float(report.rms_point),
        "rms_line_px": float(report.rms_line) if math.isfinite(report.rms_line) else None,
        "manhattan": best.R_M is not None,
        "reference_image": int(best.reference),
        "hypothesis": best.name,
        "hypothesis_scores": {h.name: h.score for h in all_hyps},
        "principal_point_check": best.pp_check,
        "seconds": timings,
    }
    logger.info("multiview: %d/%d images calibrated (%s start), %d points, rms %.2f px, %.1f s",
                sum(x is not None for x in intr), n, best.name, stats["n_points"], stats["rms_px"], seconds)
    return MultiViewResult(intr, conf, pp_est, sig_f, sig_c, pair_focals, unconstrained, cam_from_world, stats)
