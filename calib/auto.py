"""`calibrate(images, method="auto")`: per-image intrinsics from the best available source.

The automatic chain, per image, takes the first source that answers:
given intrinsics (a file or `known`) > EXIF > DM-Calib (only when weights are configured) >
multi-view self-calibration (when >= 2 images overlap; images already resolved anchor it) >
vanishing points (when two or more orthogonal directions are found) > a field-of-view prior
(always flagged as a guess). Each result records its source, a confidence in [0, 1] and the
values of every other candidate that was computed.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

METHODS = ("auto", "file", "exif", "dmcalib", "multiview", "vanishing", "pattern", "prior")

#: The field-of-view prior: 60 degrees across the long image side (DUSt3R's focal_base, close to
#: a phone's main camera at ~26-28 mm equivalent), principal point at the centre.
PRIOR_HFOV_LONG_SIDE_DEG = 60.0
PRIOR_CONFIDENCE = 0.05
#: Vanishing-point results below this confidence fall through to the prior.
MIN_VANISHING_CONFIDENCE = 0.3


@dataclass
class CalibrationResult:
    """Intrinsics of one image and where they came from.

    source: "file", "exif", "dmcalib", "multiview", "vanishing", "pattern" or "prior".
    confidence: in [0, 1]; the prior is always PRIOR_CONFIDENCE.
    candidates: {source: {"intrinsics": {...} | None, "confidence": float, "note": str}} of every
    estimator that was run for this image, the chosen one included.
    """

    image: str
    intrinsics: Intrinsics
    source: str
    confidence: float
    candidates: dict[str, dict[str, Any]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def is_guess(self) -> bool:
        return self.source == "prior"

    def to_json(self) -> dict[str, Any]:
        return {
            "image": self.image,
            "intrinsics": self.intrinsics.to_dict(),
            "source": self.source,
            "confidence": self.confidence,
            "candidates": self.candidates,
            "notes": list(self.notes),
        }


class CalibrationError(ValueError):
    """A calibration method cannot run with the given input or options."""


def prior_intrinsics(width: int, height: int, hfov_long_side_deg: float = PRIOR_HFOV_LONG_SIDE_DEG) -> Intrinsics:
    """The documented guess: square pixels, `hfov_long_side_deg` across the long side, centred."""
    focal = 0.5 * max(width, height) / math.tan(math.radians(hfov_long_side_deg) / 2)
    return Intrinsics.centred(focal, width, height)


def read_intrinsics_file(path: str | Path) -> dict[str, Intrinsics]:
    """{file name: Intrinsics} from an intrinsics.json (the format `calibrate -o` writes)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: intrinsics file not found") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object mapping image file names to intrinsics")
    if "images" in data and isinstance(data["images"], dict):  # a cameras.json
        data = {k: v["intrinsics"] for k, v in data["images"].items()}
    out = {}
    for name, entry in data.items():
        try:
            out[name] = Intrinsics.from_dict(entry)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: entry {name!r}: {exc}") from None
    return out


def write_intrinsics_file(path: str | Path, results: Sequence[CalibrationResult]) -> Path:
    """Write {file name: {fx, fy, cx, cy, width, height, source, confidence}} atomically."""
    import os
    import tempfile

    path = Path(path)
    payload = {
        r.image: dict(r.intrinsics.to_dict(), source=r.source, confidence=round(float(r.confidence), 4))
        for r in results
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
        fh.write("\n")
    os.replace(tmp, path)
    return path


def _names_and_sizes(images: Sequence[Any]) -> tuple[list[str], list[tuple[int, int]], list[Any]]:
    """Display names, (width, height) as read (EXIF orientation applied) and loaded inputs."""
    from calib.image_io import LoadedImage, as_rgb_float, open_image_file, exif_orientation

    names, sizes, inputs = [], [], []
    for k, image in enumerate(images):
        if isinstance(image, (str, Path)):
            path = Path(image)
            with open_image_file(path) as im:
                w, h = im.size
                if exif_orientation(im) in (5, 6, 7, 8):
                    w, h = h, w
            names.append(path.name)
            sizes.append((w, h))
            inputs.append(path)
        elif isinstance(image, LoadedImage):
            names.append(image.path.name if image.path else f"image_{k:03d}")
            sizes.append((image.width, image.height))
            inputs.append(image)
        else:
            rgb = as_rgb_float(image)
            names.append(f"image_{k:03d}")
            sizes.append((rgb.shape[1], rgb.shape[0]))
            inputs.append(rgb)
    return names, sizes, inputs


def _candidate(cam: Intrinsics | None, confidence: float, note: str = "") -> dict[str, Any]:
    return {"intrinsics": None if cam is None else cam.to_dict(), "confidence": float(confidence), "note": note}


def calibrate(
    images: Sequence[Any],
    method: str = "auto",
    *,
    intrinsics_file: str | Path | None = None,
    known: dict[str, Intrinsics] | None = None,
    dmcalib_weights: str | Path | None = None,
    max_side: int = 1600,
    prior_hfov_deg: float = PRIOR_HFOV_LONG_SIDE_DEG,
    pattern_size: tuple[int, int] = (9, 6),
    multiview_options: Any = None,
) -> list[CalibrationResult]:
    """Per-image intrinsics (in each image's pixel frame as `read_image` returns it).

    images: paths, LoadedImages or arrays (arrays are named image_000, ...).
    method: "auto" (the chain in the module docstring) or one source alone: "file", "exif",
    "dmcalib", "multiview", "vanishing", "pattern" (one camera for the whole chessboard set) or
    "prior". A single method that cannot answer for an image falls back to the prior, flagged.
    intrinsics_file / known: given intrinsics by file name; they win in "auto".
    """
    if method not in METHODS:
        raise CalibrationError(f"unknown calibration method {method!r}; choose from {', '.join(METHODS)}")
    if len(images) == 0:
        raise CalibrationError("no images to calibrate")
    if method == "dmcalib" or dmcalib_weights is not None:
        raise CalibrationError(
            "the DM-Calib diffusion calibrator is not available in this version yet; "
            "use --method auto (EXIF, multi-view, vanishing points, prior) meanwhile"
        )
    names, sizes, inputs = _names_and_sizes(images)
    n = len(images)
    given: dict[str, Intrinsics] = dict(known or {})
    if intrinsics_file is not None:
        given.update(read_intrinsics_file(intrinsics_file))
    chosen: list[tuple[Intrinsics, str, float] | None] = [None] * n
    candidates: list[dict[str, dict[str, Any]]] = [dict() for _ in range(n)]
    notes: list[list[str]] = [[] for _ in range(n)]

    def take(k: int, cam: Intrinsics, source: str, confidence: float) -> None:
        if chosen[k] is None:
            chosen[k] = (cam, source, confidence)

    if method in ("auto", "file"):
        for k, name in enumerate(names):
            cam = given.get(name)
            if cam is None:
                continue
            if (cam.width, cam.height) != sizes[k]:
                notes[k].append(
                    f"given intrinsics are for {cam.width}x{cam.height}; rescaled to the image's {sizes[k][0]}x{sizes[k][1]}"
                )
                cam = cam.resized_to(*sizes[k])
            candidates[k]["file"] = _candidate(cam, 1.0)
            take(k, cam, "file", 1.0)

    if method in ("auto", "exif"):
        from calib.exif import intrinsics_from_exif

        for k, image in enumerate(inputs):
            if not isinstance(image, Path):
                continue
            cam = intrinsics_from_exif(image)
            if cam is not None:
                candidates[k]["exif"] = _candidate(cam, 0.8)
                take(k, cam, "exif", 0.8)

    if method == "pattern":
        from calib.pattern import calibrate_pattern

        result = calibrate_pattern(inputs, pattern_size=pattern_size)
        for k in range(n):
            if result.intrinsics is not None and (result.intrinsics.width, result.intrinsics.height) == sizes[k]:
                candidates[k]["pattern"] = _candidate(result.intrinsics, result.confidence, f"rms {result.rms_px:.3f} px")
                take(k, result.intrinsics, "pattern", result.confidence)
            else:
                notes[k].append(result.rejected.get(k, "pattern calibration failed"))

    if method in ("auto", "multiview"):
        open_ = [k for k in range(n) if chosen[k] is None]
        if len(open_) >= 1 and n >= 2:
            from calib.multiview import calibrate_multiview

            anchors = {k: chosen[k][0] for k in range(n) if chosen[k] is not None}
            try:
                mv = calibrate_multiview(inputs, options=multiview_options, known=anchors)
            except Exception as exc:  # noqa: BLE001 - any failure falls down the chain
                logger.warning("multi-view calibration failed (%s); falling back", exc)
                mv = None
            for k in open_:
                if mv is not None and mv.intrinsics[k] is not None:
                    candidates[k]["multiview"] = _candidate(mv.intrinsics[k], mv.confidence[k])
                    take(k, mv.intrinsics[k], "multiview", mv.confidence[k])
                else:
                    reason = "multi-view calibration failed" if mv is None else mv.unconstrained.get(k, "not constrained")
                    candidates[k]["multiview"] = _candidate(None, 0.0, reason)
                    notes[k].append(f"multiview: {reason}")
        elif n < 2 and method == "multiview":
            notes[0].append("multiview: needs at least two overlapping images")

    if method in ("auto", "vanishing"):
        from calib.vanishing import calibrate_vanishing

        for k in range(n):
            if chosen[k] is not None:
                continue
            try:
                vp = calibrate_vanishing(inputs[k], max_side=max_side)
            except Exception as exc:  # noqa: BLE001 - a failed estimator falls through to the prior
                logger.warning("%s: vanishing-point calibration failed (%s)", names[k], exc)
                continue
            candidates[k]["vanishing"] = _candidate(vp.intrinsics, vp.confidence, f"{vp.n_orthogonal} orthogonal directions")
            if vp.intrinsics is not None and vp.confidence >= MIN_VANISHING_CONFIDENCE:
                take(k, vp.intrinsics, "vanishing", vp.confidence)
            else:
                notes[k].append(f"vanishing: {vp.n_orthogonal} orthogonal directions, confidence {vp.confidence:.2f}")

    results = []
    for k in range(n):
        prior = prior_intrinsics(*sizes[k], hfov_long_side_deg=prior_hfov_deg)
        candidates[k]["prior"] = _candidate(prior, PRIOR_CONFIDENCE, f"guess: {prior_hfov_deg:g} deg across the long side")
        if chosen[k] is None:
            if method not in ("auto", "prior"):
                notes[k].append(f"{method} could not calibrate this image; using the field-of-view prior")
            logger.warning("%s: no estimator could calibrate this image; using the field-of-view prior (a guess)", names[k])
            chosen[k] = (prior, "prior", PRIOR_CONFIDENCE)
        cam, source, confidence = chosen[k]
        results.append(CalibrationResult(names[k], cam, source, float(np.clip(confidence, 0.0, 1.0)), candidates[k], notes[k]))
    return results
