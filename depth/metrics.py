"""The paper's depth metrics (AbsRel, SqRel, RMSE, RMSE-log, δ1–δ3, SILog) for one predicted
depth map against ground truth, metric or after median scaling. Pure numpy.

Conventions: depths are z-depth in metres; a ground-truth pixel counts when it is finite and > 0
(and inside [min_depth, max_depth] when those are given); a predicted pixel counts when it is
finite and > 0. After the optional median alignment the prediction is clipped to
[min_depth, max_depth] (Monodepth2 / Marigold evaluation practice). Logs are natural logs.

    abs_rel  = mean(|p − g| / g)
    sq_rel   = mean((p − g)² / g)
    rmse     = sqrt(mean((p − g)²))                         metres
    rmse_log = sqrt(mean((ln p − ln g)²))
    δk       = mean(max(p / g, g / p) < 1.25^k), k = 1, 2, 3
    silog    = 100 · sqrt(mean(e²) − mean(e)²), e = ln p − ln g   (scale-invariant log error)

Scale alignment ("scale"): p ← p · median(g) / median(p) over the evaluated pixels of the image.
Over a data set, `aggregate` averages the per-image metrics (each image weighs the same) and
sums the pixel counts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["ALIGNMENTS", "METRIC_KEYS", "DepthMetrics", "aggregate", "depth_metrics", "evaluation_mask"]

METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "silog")
ALIGNMENTS = ("metric", "scale")


@dataclass(frozen=True)
class DepthMetrics:
    """Depth errors of one image (or the per-image mean over a set); `pixels` evaluated pixels."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    delta1: float
    delta2: float
    delta3: float
    silog: float
    pixels: int

    def to_json(self) -> dict[str, float | int]:
        return asdict(self)


def evaluation_mask(
    pred: np.ndarray,
    gt: np.ndarray,
    min_depth: float | None = None,
    max_depth: float | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels with valid ground truth (finite, > 0, within [min_depth, max_depth]) and a valid
    prediction (finite, > 0), restricted to `mask` when given."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
        if min_depth is not None:
            ok &= gt >= min_depth
        if max_depth is not None:
            ok &= gt <= max_depth
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    return ok


def depth_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    alignment: str = "metric",
    min_depth: float | None = 1e-3,
    max_depth: float | None = None,
    mask: np.ndarray | None = None,
) -> DepthMetrics:
    """Metrics of `pred` against `gt` (same (H, W) shape, metres) on `evaluation_mask`.

    alignment: "metric" (as predicted) or "scale" (median scaling per image). Raises ValueError
    when no pixel can be evaluated.
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    ok = evaluation_mask(pred, gt, min_depth, max_depth, mask)
    if not ok.any():
        raise ValueError("no pixel with both valid ground truth and a valid prediction")
    p = np.asarray(pred, dtype=np.float64)[ok]
    g = np.asarray(gt, dtype=np.float64)[ok]
    if alignment == "scale":
        p = p * (np.median(g) / np.median(p))
    if min_depth is not None or max_depth is not None:
        p = np.clip(p, min_depth if min_depth is not None else None, max_depth)
    diff = p - g
    log_diff = np.log(p) - np.log(g)
    ratio = np.maximum(p / g, g / p)
    silog_var = max(float(np.mean(log_diff**2) - np.mean(log_diff) ** 2), 0.0)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(diff) / g)),
        sq_rel=float(np.mean(diff**2 / g)),
        rmse=float(np.sqrt(np.mean(diff**2))),
        rmse_log=float(np.sqrt(np.mean(log_diff**2))),
        delta1=float(np.mean(ratio < 1.25)),
        delta2=float(np.mean(ratio < 1.25**2)),
        delta3=float(np.mean(ratio < 1.25**3)),
        silog=float(100.0 * np.sqrt(silog_var)),
        pixels=int(ok.sum()),
    )


def aggregate(per_image: Sequence[DepthMetrics]) -> DepthMetrics:
    """Mean of the per-image metrics (each image weighs the same); pixels summed."""
    if not per_image:
        raise ValueError("no per-image metrics to aggregate")
    means = {k: float(np.mean([getattr(m, k) for m in per_image])) for k in METRIC_KEYS}
    return DepthMetrics(**means, pixels=int(sum(m.pixels for m in per_image)))
