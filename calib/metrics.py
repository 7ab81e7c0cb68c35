"""Intrinsics error metrics of the calibration literature (WildCamera, DiffCalib, DM-Calib).

e_f = max(|f'x - fx| / fx, |f'y - fy| / fy) and e_b = max(2 |c'x - cx| / w, 2 |c'y - cy| / h), with the
ground truth (fx, fy, cx, cy, w, h) in the denominators; plus the absolute horizontal-FoV error in
degrees. Estimate and ground truth must refer to the same image frame (same width and height):
rescale first (e.g. `Intrinsics.resized_to`), never add letterbox offsets (DM-Calib issue #1).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np

from calib.camera import Intrinsics

__all__ = ["IntrinsicsError", "intrinsics_errors", "summarize"]

_FIELDS = ("e_f", "e_b", "hfov_err_deg")


@dataclass(frozen=True)
class IntrinsicsError:
    """e_f (relative focal error, unitless), e_b (principal-point error relative to half the image
    size, unitless), hfov_err_deg (|HFoV' - HFoV| in degrees)."""

    e_f: float
    e_b: float
    hfov_err_deg: float

    def to_json(self) -> dict[str, float]:
        return asdict(self)


def intrinsics_errors(est: Intrinsics, gt: Intrinsics) -> IntrinsicsError:
    """Errors of `est` against ground truth `gt`, both in the same w x h pixel frame."""
    if (est.width, est.height) != (gt.width, gt.height):
        raise ValueError(
            f"estimate is for {est.width}x{est.height} but ground truth for {gt.width}x{gt.height}; "
            "convert both to one image frame first"
        )
    e_f = max(abs(est.fx - gt.fx) / gt.fx, abs(est.fy - gt.fy) / gt.fy)
    e_b = max(2.0 * abs(est.cx - gt.cx) / gt.width, 2.0 * abs(est.cy - gt.cy) / gt.height)
    return IntrinsicsError(float(e_f), float(e_b), float(abs(est.hfov_deg - gt.hfov_deg)))


def summarize(errors: Iterable[IntrinsicsError]) -> dict[str, object]:
    """{"n": N, "e_f": {"mean", "median", "max"}, "e_b": {...}, "hfov_err_deg": {...}}; just {"n": 0} if empty."""
    errors = list(errors)
    summary: dict[str, object] = {"n": len(errors)}
    if not errors:
        return summary
    for name in _FIELDS:
        values = np.array([getattr(e, name) for e in errors], dtype=np.float64)
        summary[name] = {
            "mean": float(values.mean()),
            "median": float(np.median(values)),
            "max": float(values.max()),
        }
    return summary
