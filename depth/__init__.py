"""Metric depth per image: read a depth map given by the user, or (with weights) the
DM-Calib one-step diffusion depth model (`depth.DMDepth`). Entry point:
`depth.estimate(image, intrinsics, source="dmcalib" | FILE, ...)`; metrics in `depth.metrics`."""

from __future__ import annotations

from typing import Any

__all__ = ["estimate", "DepthResult", "DMDepth"]


def estimate(image, intrinsics, **options: Any):
    """Metric depth for one image; see `depth.api.estimate`."""
    from depth.api import estimate as _estimate

    return _estimate(image, intrinsics, **options)


def __getattr__(name: str):
    if name == "DepthResult":
        from depth.api import DepthResult

        return DepthResult
    if name == "DMDepth":
        from depth.dmdepth import DMDepth

        return DMDepth
    raise AttributeError(name)
