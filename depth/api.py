"""`depth.estimate`: metric depth for one image, from a depth file given by the user or the
DM-Calib one-step diffusion depth model (`depth.dmdepth`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calib.camera import Intrinsics
from depth.io import read_depth
from depth.result import DepthResult


class DepthModelUnavailable(ValueError):
    """The learned depth model was asked for but cannot be used (kept for callers that catch it)."""


def _image_size(image) -> tuple[int, int]:
    """(width, height) of a path, LoadedImage or array."""
    from calib.image_io import LoadedImage, read_image

    if isinstance(image, LoadedImage):
        return image.width, image.height
    if isinstance(image, (str, Path)):
        loaded = read_image(image)
        return loaded.width, loaded.height
    arr = np.asarray(image)
    if arr.ndim < 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"image must be a path or an (H, W[, C]) array, got shape {arr.shape}")
    return int(arr.shape[1]), int(arr.shape[0])


#: Name of the learned depth source for `estimate(..., source=...)`.
DMCALIB_SOURCE = "dmcalib"
_MODEL_CACHE: dict[tuple, Any] = {}


def load_dmdepth(weights=None, base=None, device: str = "cpu", dtype=None, allow_pickled_decoder: bool = False,
                 max_side: int = 768):
    """A DMDepth model, loaded once per (weights, base, device, dtype, ...) and kept (one entry)."""
    from depth.dmdepth import DMDepth

    key = (str(weights), str(base), str(device), str(dtype), bool(allow_pickled_decoder), int(max_side))
    if key not in _MODEL_CACHE:
        _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = DMDepth.from_pretrained(weights, base=base, device=device, dtype=dtype,
                                                    allow_pickled_decoder=allow_pickled_decoder, max_side=max_side)
    return _MODEL_CACHE[key]


def estimate(
    image,
    intrinsics: Intrinsics | None,
    depth_file: str | Path | None = None,
    weights: str | Path | None = None,
    depth_scale: float | None = None,
    source: str | Path | None = None,
    base: str | Path | None = None,
    device: str = "cpu",
    dtype: Any = None,
    domain: str = "outdoor",
    scale_10: bool = True,
    domain_specify: bool = True,
    allow_pickled_decoder: bool = False,
    processing_res: int = 768,
    model: Any = None,
    **options: Any,
) -> DepthResult:
    """Metric depth for `image` (a path, LoadedImage or (H, W, 3) array).

    source: "dmcalib" (the DM-Calib depth model, `depth.dmdepth.DMDepth`) or a depth FILE; the
        older spellings `depth_file=FILE` and `weights=DIR` (which means "dmcalib") still work.
    depth file: a depth map of the image's size (.npy/.npz metres, 16-bit PNG/TIFF with
        `depth_scale` units per metre (default 1000), float TIFF, .pfm); see depth.io.read_depth.
    dmcalib: needs `intrinsics`; weights (DM-Calib folder, else $DMCALIB_WEIGHTS), base (SD 2.1
        folder, else $DMCALIB_BASE), device, dtype, domain ("indoor" | "outdoor" | "object"),
        scale_10, domain_specify as `DMDepth.estimate`; processing_res (long side, 768 as trained);
        `model` reuses a loaded DMDepth.
    Exactly one source is needed. Raises ValueError (DepthReadError, calib.sd_components.CheckpointError
    for missing weights) with a one-line reason.
    """
    if options:
        raise ValueError(f"unknown depth options: {sorted(options)}")
    use_model = weights is not None or model is not None or (source is not None and str(source) == DMCALIB_SOURCE)
    if source is not None and str(source) != DMCALIB_SOURCE:
        if depth_file is not None:
            raise ValueError("pass the depth file either as source= or as depth_file=, not both")
        depth_file = source
    if depth_file is not None and use_model:
        raise ValueError("pass either a depth file or the DM-Calib depth model (weights), not both")
    width, height = _image_size(image)
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (width, height):
        raise ValueError(
            f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the image is {width}x{height}"
        )
    if use_model:
        if intrinsics is None:
            raise ValueError("the DM-Calib depth model needs the image's intrinsics (its Camera Image is built from them)")
        if model is None:
            model = load_dmdepth(weights, base, device, dtype, allow_pickled_decoder, max_side=processing_res)
        return model.estimate(image, intrinsics, domain=domain, scale_10=scale_10, domain_specify=domain_specify)
    if depth_file is None:
        raise ValueError(
            "no depth source: pass depth_file= (--depth FILE: a .npy/.png/.pfm depth map of the image) "
            "or source=\"dmcalib\" with weights= (--weights DIR: the DM-Calib depth model)"
        )
    depth, valid = read_depth(depth_file, depth_scale=depth_scale, expected_size=(width, height))
    info = {"depth_scale": depth_scale} if depth_scale is not None else {}
    return DepthResult(depth, valid, f"file:{depth_file}", intrinsics, info)
