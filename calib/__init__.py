"""Single-image camera intrinsics: the Intrinsics type, the Camera Image, EXIF and geometric
estimators, and (with weights) the DM-Calib diffusion calibrator.

Entry point: `calib.calibrate(images, method="auto", **options) -> list[CalibrationResult]`.
Nothing heavy is imported until a method needs it.
"""

from __future__ import annotations

from typing import Any

from calib.camera import Intrinsics

__all__ = ["Intrinsics", "calibrate", "CalibrationResult"]


def calibrate(images, method: str = "auto", **options: Any):
    """Estimate per-image intrinsics; see `calib.auto.calibrate`."""
    from calib.auto import calibrate as _calibrate

    return _calibrate(images, method=method, **options)


def __getattr__(name: str):
    if name == "CalibrationResult":
        from calib.auto import CalibrationResult

        return CalibrationResult
    raise AttributeError(name)
