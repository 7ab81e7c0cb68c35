"""The result type of every depth source (`depth.estimate`, `depth.dmdepth.DMDepth`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics


@dataclass
class DepthResult:
    """Metric depth of one image.

    depth: (H, W) float32 z-depth in metres along the optical axis, 0 where invalid.
    valid: (H, W) bool, pixels with depth.
    source: where it came from ("file:<path>", "dmcalib:<depth UNet folder>").
    intrinsics: the camera the depth belongs to (OpenCV pixels), when known.
    """

    depth: np.ndarray
    valid: np.ndarray
    source: str
    intrinsics: Intrinsics | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    def points(self) -> np.ndarray:
        """(N, 3) camera-frame points (OpenCV axes, metres) of the valid pixels, row-major."""
        if self.intrinsics is None:
            raise ValueError("DepthResult.points() needs intrinsics")
        return (self.intrinsics.pixel_rays() * self.depth[..., None].astype(np.float64))[self.valid]

    def to_json(self) -> dict[str, Any]:
        d = self.depth[self.valid]
        return {
            "source": self.source,
            "width": self.width,
            "height": self.height,
            "units": "metres",
            "valid_fraction": float(self.valid.mean()),
            "depth_min": float(d.min()) if d.size else None,
            "depth_median": float(np.median(d)) if d.size else None,
            "depth_max": float(d.max()) if d.size else None,
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics is not None else None,
            **self.info,
        }
