"""Metric depth per image: read a depth map given by the user, or (with weights) the
DM-Calib one-step diffusion depth model. Entry point: `depth.estimate(image, intrinsics, ...)`."""

from __future__ import annotations

from typing import Any

__all__ = ["estimate", "DepthResult"]


def estimate(image, intrinsics, **options: Any):
    """Metric depth for one image; see `depth.api.estimate`."""
    from depth.api import estimate as _estimate

    return _estimate(image, intrinsics, **options)


def __getattr__(name: str):
    if name == "DepthResult":
        from depth.api import DepthResult

        return DepthResult
    raise AttributeError(name)
