"""Pinhole intrinsics and the one place where pixel conventions are converted.

Convention inside the project (OpenCV): the centre of pixel (u, v) has coordinates (u, v);
the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]. COLMAP and the DM-Calib ray generator put
pixel centres at (u + 0.5, v + 0.5); conversions happen here and nowhere else.
Camera axes: x right, y down, z forward.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Offset that maps an OpenCV pixel coordinate to COLMAP's (pixel centres at +0.5).
COLMAP_PIXEL_OFFSET = 0.5

JSON_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention) for an image of `width` x `height` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        width, height = int(self.width), int(self.height)
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """From a 3x3 matrix (skew must be zero)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got {K.shape}")
        if abs(K[0, 1]) > 1e-9 * max(1.0, abs(K[0, 0])):
            raise ValueError("skewed intrinsics are not supported")
        return cls(K[0, 0] / K[2, 2], K[1, 1] / K[2, 2], K[0, 2] / K[2, 2], K[1, 2] / K[2, 2], width, height)

    @classmethod
    def from_fov(cls, hfov_deg: float, width: int, height: int, aspect: float = 1.0) -> "Intrinsics":
        """Square-pixel camera with the given horizontal field of view and a centred principal point."""
        fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(fx, fx * aspect, (width - 1) / 2, (height - 1) / 2, width, height)

    @classmethod
    def centred(cls, focal: float, width: int, height: int) -> "Intrinsics":
        """Square pixels, principal point at the image centre ((W-1)/2, (H-1)/2)."""
        return cls(focal, focal, (width - 1) / 2, (height - 1) / 2, width, height)

    # --- matrices and angles ------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> np.ndarray:
        return np.array(
            [[1 / self.fx, 0.0, -self.cx / self.fx], [0.0, 1 / self.fy, -self.cy / self.fy], [0.0, 0.0, 1.0]]
        )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view in degrees, over the full image extent [-0.5, W-0.5]."""
        left = self.cx + 0.5
        right = self.width - 0.5 - self.cx
        return math.degrees(math.atan(left / self.fx) + math.atan(right / self.fx))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view in degrees."""
        top = self.cy + 0.5
        bottom = self.height - 0.5 - self.cy
        return math.degrees(math.atan(top / self.fy) + math.atan(bottom / self.fy))

    # --- projection ---------------------------------------------------------------------
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates."""
        points_cam = np.asarray(points_cam, dtype=np.float64)
        z = points_cam[..., 2]
        u = self.fx * points_cam[..., 0] / z + self.cx
        v = self.fy * points_cam[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def unproject(self, pixels: np.ndarray, depth: np.ndarray | float = 1.0) -> np.ndarray:
        """(N, 2) pixels and z-depth -> (N, 3) camera-frame points."""
        pixels = np.asarray(pixels, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        x = (pixels[..., 0] - self.cx) / self.fx
        y = (pixels[..., 1] - self.cy) / self.fy
        return np.stack([x * depth, y * depth, np.ones_like(x) * depth], axis=-1)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) rays K^-1 [u, v, 1] (z = 1) for every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)

    # --- image transforms ---------------------------------------------------------------
    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        """Intrinsics after resizing the image by (sx, sy); width/height are rounded.

        Resizing maps the continuous coordinate x + 0.5 to sx * (x + 0.5), so
        c' = sx * (c + 0.5) - 0.5 and f' = sx * f.
        """
        sy = sx if sy is None else sy
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            max(1, round(self.width * sx)),
            max(1, round(self.height * sy)),
        )

    def resized_to(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics after resizing the full image to exactly `width` x `height`."""
        sx, sy = width / self.width, height / self.height
        scaled = self.scaled(sx, sy)
        return Intrinsics(scaled.fx, scaled.fy, scaled.cx, scaled.cy, width, height)

    def cropped(self, left: int, top: int, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the window [left, left + width) x [top, top + height) (may extend outside)."""
        return Intrinsics(self.fx, self.fy, self.cx - left, self.cy - top, width, height)

    def padded(self, left: int = 0, top: int = 0, right: int = 0, bottom: int = 0) -> "Intrinsics":
        """Intrinsics after adding borders of the given sizes (in pixels)."""
        return Intrinsics(
            self.fx, self.fy, self.cx + left, self.cy + top, self.width + left + right, self.height + top + bottom
        )

    def rotated90(self, times: int = 1) -> "Intrinsics":
        """Intrinsics after rotating the image counter-clockwise by 90 degrees `times` times
        (as numpy.rot90 / PIL's ROTATE_90 do)."""
        k = times % 4
        cam = self
        for _ in range(k):
            # counter-clockwise: new u = v, new v = W - 1 - u
            cam = Intrinsics(cam.fy, cam.fx, cam.cy, cam.width - 1 - cam.cx, cam.height, cam.width)
        return cam

    # --- COLMAP ------------------------------------------------------------------------
    def to_colmap_params(self) -> tuple[str, list[float]]:
        """(model name, params) in COLMAP's pixel convention."""
        return "PINHOLE", [self.fx, self.fy, self.cx + COLMAP_PIXEL_OFFSET, self.cy + COLMAP_PIXEL_OFFSET]

    def to_pycolmap(self, camera_id: int | None = None):
        """A pycolmap.Camera (PINHOLE), principal point shifted to COLMAP's +0.5 convention."""
        import pycolmap

        model, params = self.to_colmap_params()
        kwargs: dict[str, Any] = dict(model=model, width=self.width, height=self.height, params=params)
        if camera_id is not None:
            kwargs["camera_id"] = camera_id
        return pycolmap.Camera(**kwargs)

    @classmethod
    def from_colmap(cls, model: str, params, width: int, height: int) -> "Intrinsics":
        """From a COLMAP camera model name and parameters (PINHOLE, SIMPLE_PINHOLE; the
        distortion-free part of SIMPLE_RADIAL/RADIAL/OPENCV is taken with a warning-free drop)."""
        p = [float(x) for x in params]
        model = model.upper()
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"):
            fx, fy, cx, cy = p[:4]
        else:
            raise ValueError(f"unsupported COLMAP camera model {model}")
        return cls(fx, fy, cx - COLMAP_PIXEL_OFFSET, cy - COLMAP_PIXEL_OFFSET, width, height)

    @classmethod
    def from_pycolmap(cls, camera) -> "Intrinsics":
        model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
        return cls.from_colmap(model, list(camera.params), camera.width, camera.height)

    # --- JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, float | int]:
        """The project's one intrinsics format: {fx, fy, cx, cy, width, height}, OpenCV pixels."""
        return asdict(self)

    def to_json(self) -> dict[str, float | int]:
        return self.to_dict()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Intrinsics":
        missing = [k for k in JSON_KEYS if k not in data]
        if missing:
            raise ValueError(f"intrinsics object lacks keys {missing}; expected {list(JSON_KEYS)}")
        return cls(*(data[k] for k in JSON_KEYS))

    @classmethod
    def from_json(cls, text_or_dict: str | dict[str, Any]) -> "Intrinsics":
        data = json.loads(text_or_dict) if isinstance(text_or_dict, str) else text_or_dict
        return cls.from_dict(data)

    def __repr__(self) -> str:
        return (
            f"Intrinsics(fx={self.fx:.3f}, fy={self.fy:.3f}, cx={self.cx:.3f}, cy={self.cy:.3f}, "
            f"width={self.width}, height={self.height})"
        )
