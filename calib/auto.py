"""`calibrate(images, method="auto")`: per-image intrinsics from the best available source.

The automatic chain, per image, takes the first source that answers:
given intrinsics (a file or `known`) > EXIF > DM-Calib (only when weights are configured) >
multi-view self-calibration (when >= 2 images overlap; images already resolved anchor it; taken
when its confidence >= 0.2) > vanishing points (two or more orthogonal directions, confidence >= 0.3)
> a multi-view estimate of lower confidence (its focal sigma is still <= 15 %) > a field-of-view
prior (`calib.prior`, always flagged as a guess). Each result records its source, a confidence
in [0, 1] and the values of every other candidate that was computed (in "auto" the
vanishing-point estimate of every image is computed as a cross-check: a multi-view focal that
disagrees with a confident one by more than 30 % keeps its value with half the confidence, and a
low-confidence one that a confident one confirms within 5 % is taken). A multi-view confidence is
reported at its bundle adjustment's precision only when the estimate is corroborated (the
vanishing points and the other principal-point model give the same focal length within 5 %), at
0.6 of it otherwise (`corroborated_confidence`): a precise estimate can still be biased.
Intrinsics are in each image's own pixel frame (EXIF orientation applied), OpenCV convention.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib import estimators, registry
from calib.camera import Intrinsics
from calib.prior import PRIOR_CONFIDENCE, PRIOR_HFOV_LONG_SIDE_DEG, prior_intrinsics
from calib.registry import CalibrationError

logger = logging.getLogger(__name__)

#: "auto" and every registered method (calib.registry)
METHODS = ("auto", *registry.names())
#: the methods the chain below composes itself; any other registered method runs alone
CHAIN_METHODS = ("file", "exif", "dmcalib", "pattern", "multiview", "vanishing", "prior")

__all__ = [
    "CalibrationResult", "CalibrationError", "calibrate", "prior_intrinsics", "read_intrinsics_file",
    "write_intrinsics_file", "METHODS", "PRIOR_CONFIDENCE", "PRIOR_HFOV_LONG_SIDE_DEG",
]

#: Multi-view results below this confidence (focal sigma > ~4 %) fall through to the next source.
MIN_MULTIVIEW_CONFIDENCE = 0.2
#: Vanishing-point results below this confidence fall through to the prior.
MIN_VANISHING_CONFIDENCE = 0.3
#: A multi-view focal that disagrees with a confident vanishing-point focal by more than this
#: factor keeps its value but has its confidence halved (and a note says so).
DISAGREEMENT_FACTOR = 1.3
#: A low-confidence multi-view focal that a confident vanishing-point focal confirms within this
#: factor is taken (its confidence raised to MIN_MULTIVIEW_CONFIDENCE): two independent estimators
#: agree, and the multi-view one also carries the jointly estimated principal point.
AGREEMENT_FACTOR = 1.05
#: A multi-view focal is corroborated when the other estimates agree within this (relative; the
#: tolerance the confidence speaks of: e_f <= 5 %), see `corroborated_confidence`.
CORROBORATION_TOLERANCE = 0.05
#: The share of its precision's confidence an uncorroborated multi-view estimate reports.
UNCORROBORATED_FACTOR = 0.6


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
    from calib.image_io import LoadedImage, as_rgb_float, exif_orientation, open_image_file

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


def corroborated_confidence(precision: float, multiview: Intrinsics, vanishing: Intrinsics | None,
                            vanishing_confidence: float, other_pp_model_focal_ratio: float | None,
                            checked: bool = True) -> tuple[float, str]:
    """(reported confidence, note) of a multi-view estimate whose bundle adjustment claims
    `precision` (calib.multiview.result: 0.9 at a precise focal length).

    The adjustment's sigma is a precision: it does not cover a bias of the data (a misassigned
    facade direction slides every focal length and principal point together; the suite's
    castle-P19 runs had sigmas of 0.3-0.9 % at errors of 5-39 %). The estimate is CORROBORATED when
    (1) an independent estimator, the image's own vanishing points (confidence >=
    MIN_VANISHING_CONFIDENCE), gives the same focal length within CORROBORATION_TOLERANCE, and (2)
    the focal length does not hang on the principal-point model: the alternative model of the
    multi-view model check (principal points at the centre vs estimated; both explain the tracks)
    gives the same focal length within the same tolerance. A corroborated estimate keeps its
    precision's confidence; any other keeps UNCORROBORATED_FACTOR of it, at most 0.9 x 0.6 = 0.54
    (about one half of the uncorroborated estimates precise enough for 0.7 were within 5 % over the
    default calibration suite; the corroborated ones all were, docs/calibration_reliability.md)."""
    tol = math.log1p(CORROBORATION_TOLERANCE)
    reasons = []
    if not checked:
        reasons.append("the vanishing points were not computed")
    elif vanishing is None or vanishing_confidence < MIN_VANISHING_CONFIDENCE:
        reasons.append("no confident vanishing-point focal to compare with")
    elif abs(math.log(multiview.fx / vanishing.fx)) > tol:
        reasons.append(f"the vanishing-point focal differs by {100 * (vanishing.fx / multiview.fx - 1):+.1f} %")
    if other_pp_model_focal_ratio is not None and abs(math.log(other_pp_model_focal_ratio)) > tol:
        reasons.append(f"the other principal-point model's focal differs by {100 * (other_pp_model_focal_ratio - 1):+.1f} %")
    if not reasons:
        return precision, (f"multiview focal corroborated (vanishing points within "
                           f"{100 * CORROBORATION_TOLERANCE:.0f} %, independent of the principal-point model)")
    reported = precision * UNCORROBORATED_FACTOR
    return reported, (f"multiview focal not corroborated ({'; '.join(reasons)}): confidence {precision:.2f} "
                      f"x {UNCORROBORATED_FACTOR} = {reported:.2f}")


def _candidate(cam: Intrinsics | None, confidence: float, note: str = "") -> dict[str, Any]:
    return {"intrinsics": None if cam is None else cam.to_dict(), "confidence": float(confidence), "note": note}


def _dmcalib_configured(options: dict[str, Any]) -> bool:
    """DM-Calib weights given (option or its environment variable)."""
    env = registry.get("dmcalib").weights_env
    return options.get("dmcalib_weights") is not None or bool(env and os.environ.get(env))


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
    charuco: Any = None,
    multiview_options: Any = None,
    vanishing_candidates: bool = True,
    **method_options: Any,
) -> list[CalibrationResult]:
    """Per-image intrinsics (in each image's pixel frame as `read_image` returns it).

    images: paths, LoadedImages or arrays (arrays are named image_000, ...).
    method: "auto" (the chain in the module docstring) or one registered method alone
    (`calib.registry`: "file", "exif", "dmcalib", "multiview", "vanishing", "pattern" (one camera
    for the whole chessboard or ChArUco set; `charuco=calib.pattern.CharucoSpec(...)`), "prior",
    or any method registered later). A single method that cannot answer for an image falls back
    to the prior, flagged.
    intrinsics_file / known: given intrinsics by file name; they win in "auto" and anchor the
    multi-view calibration of the others. max_side: working resolution (long side, px) of the
    geometric estimators. vanishing_candidates: in "auto", also record the vanishing-point
    estimate of images another source answered (a cross-check; ~1 s per image).
    dmcalib_weights (or the DMCALIB_WEIGHTS environment variable): the learned calibrator's
    checkpoint folder; in "auto" it is used only when configured. Further keyword options
    (`dmcalib_base`, `device`, `steps`, `ensemble`, ...) are passed to the registered method.
    """
    if method != "auto" and method not in registry.names():
        raise CalibrationError(f"unknown calibration method {method!r}; choose from {', '.join(METHODS)}")
    if len(images) == 0:
        raise CalibrationError("no images to calibrate")
    names, sizes, inputs = _names_and_sizes(images)
    n = len(images)
    given: dict[str, Intrinsics] = dict(known or {})
    if intrinsics_file is not None:
        given.update(read_intrinsics_file(intrinsics_file))
    options: dict[str, Any] = dict(method_options, given=given, dmcalib_weights=dmcalib_weights, max_side=max_side,
                                   prior_hfov_deg=prior_hfov_deg, pattern_size=pattern_size, charuco=charuco,
                                   multiview_options=multiview_options)
    chosen: list[tuple[Intrinsics, str, float] | None] = [None] * n
    candidates: list[dict[str, dict[str, Any]]] = [dict() for _ in range(n)]
    notes: list[list[str]] = [[] for _ in range(n)]

    def request(known_: dict[int, Intrinsics] | None = None) -> registry.CalibrationRequest:
        return registry.CalibrationRequest(inputs, names, sizes, dict(known_ or {}), options)

    def take(k: int, cam: Intrinsics, source: str, confidence: float) -> None:
        if chosen[k] is None:
            chosen[k] = (cam, source, confidence)

    def record(k: int, source: str, est: Any, note_failure: bool = False) -> None:
        candidates[k][source] = _candidate(est.intrinsics, est.confidence, est.note)
        if est.intrinsics is not None:
            take(k, est.intrinsics, source, est.confidence)
        elif note_failure:
            notes[k].append(est.note)

    if method in ("auto", "file"):
        for k, est in enumerate(registry.get("file").estimate(request())):
            if est is not None:
                if est.note:
                    notes[k].append(est.note)
                candidates[k]["file"] = _candidate(est.intrinsics, est.confidence)
                take(k, est.intrinsics, "file", est.confidence)

    if method in ("auto", "exif"):
        for k, est in enumerate(registry.get("exif").estimate(request())):
            if est is not None:
                record(k, "exif", est)

    # the learned estimate: taken at once for a single image (or method "dmcalib"); with several
    # images it also starts the multi-view bundle adjustment, and the more confident of the two wins
    learned: dict[int, Any] = {}
    if method == "dmcalib" or (method == "auto" and _dmcalib_configured(options)):
        open_ = [k for k in range(n) if chosen[k] is None]
        if open_:
            defer = method == "auto" and n >= 2
            for k, est in enumerate(registry.get("dmcalib").estimate(request())):
                if est is None or k not in open_:
                    continue
                if defer and est.intrinsics is not None:
                    candidates[k]["dmcalib"] = _candidate(est.intrinsics, est.confidence, est.note)
                    learned[k] = est
                else:
                    record(k, "dmcalib", est, note_failure=True)

    if method == "pattern":
        for k, est in enumerate(registry.get("pattern").estimate(request())):
            if est.intrinsics is None:
                notes[k].append(est.note)
                continue
            record(k, "pattern", est)
            if est.extra.get("partial"):
                notes[k].append(est.note)

    vanishing: dict[int, Any] = {}

    def run_vanishing(k: int):
        if k not in vanishing:
            vanishing[k] = estimators.vanishing_calibration(inputs[k], names[k], max_side)
        return vanishing[k]

    if method in ("auto", "multiview"):
        open_ = [k for k in range(n) if chosen[k] is None]
        if open_ and n >= 2:
            anchors = {k: chosen[k][0] for k in range(n) if chosen[k] is not None}
            mv_request = request(anchors)
            mv_estimates = estimators.multiview_estimates(
                mv_request, estimators.multiview_calibration(mv_request, initial={k: e.intrinsics for k, e in learned.items()}))
            for k in open_:
                est = mv_estimates[k]
                if est.intrinsics is not None:
                    conf = est.confidence
                    vp = run_vanishing(k) if method == "auto" and vanishing_candidates else None
                    if vp is not None and vp.intrinsics is not None and vp.confidence >= 0.4:
                        ratio = est.intrinsics.fx / vp.intrinsics.fx
                        if max(ratio, 1 / ratio) > DISAGREEMENT_FACTOR:
                            conf *= 0.5
                            notes[k].append(
                                f"multiview focal {est.intrinsics.fx:.1f} px disagrees with the vanishing-point "
                                f"focal {vp.intrinsics.fx:.1f} px by {max(ratio, 1 / ratio):.2f}x; confidence halved"
                            )
                        elif max(ratio, 1 / ratio) <= AGREEMENT_FACTOR and conf < MIN_MULTIVIEW_CONFIDENCE:
                            conf = MIN_MULTIVIEW_CONFIDENCE
                            notes[k].append(
                                f"multiview focal confirmed by the vanishing points (within "
                                f"{100 * (max(ratio, 1 / ratio) - 1):.1f} %); confidence raised to {conf:.2f}"
                            )
                    reported = conf
                    if method == "auto":
                        reported, why = corroborated_confidence(
                            conf, est.intrinsics, None if vp is None else vp.intrinsics,
                            0.0 if vp is None else vp.confidence,
                            est.extra.get("other_pp_model_focal_ratio"), vanishing_candidates)
                        notes[k].append(why)
                    candidates[k]["multiview"] = dict(_candidate(est.intrinsics, reported, est.note),
                                                      precision_confidence=float(conf))
                    # the choice below goes by the precision (as the thresholds were set); the
                    # result reports the corroborated confidence
                    if k in learned and learned[k].confidence >= conf:
                        notes[k].append(f"dmcalib (confidence {learned[k].confidence:.2f}) preferred to multiview "
                                        f"(confidence {conf:.2f})")
                        take(k, learned[k].intrinsics, "dmcalib", learned[k].confidence)
                    elif conf >= MIN_MULTIVIEW_CONFIDENCE or method == "multiview" or k in learned:
                        take(k, est.intrinsics, "multiview", reported)
                    else:
                        notes[k].append(f"multiview: confidence {conf:.2f} too low (focal poorly constrained)")
                else:
                    candidates[k]["multiview"] = _candidate(None, 0.0, est.note)
                    notes[k].append(f"multiview: {est.note}")
        elif n < 2 and method in ("auto", "multiview"):
            msg = "multiview: needs at least two overlapping images"
            candidates[0]["multiview"] = _candidate(None, 0.0, msg)
            notes[0].append(msg)
            if method == "multiview":
                logger.warning("multi-view calibration needs at least two overlapping images; got one")

    for k, est in learned.items():  # multi-view gave nothing for these images
        take(k, est.intrinsics, "dmcalib", est.confidence)

    if method in ("auto", "vanishing"):
        for k in range(n):
            if chosen[k] is not None and not (method == "auto" and vanishing_candidates):
                continue
            est = estimators.vanishing_estimate(run_vanishing(k))
            if est is None:
                continue
            candidates[k]["vanishing"] = _candidate(est.intrinsics, est.confidence, est.note)
            if est.intrinsics is not None and est.confidence >= MIN_VANISHING_CONFIDENCE:
                take(k, est.intrinsics, "vanishing", est.confidence)
            elif chosen[k] is None:
                notes[k].append(f"vanishing: {est.extra['n_orthogonal']} orthogonal directions, "
                                f"confidence {est.confidence:.2f}")

    if method != "auto" and method not in CHAIN_METHODS:
        # a method registered beyond the built-in chain: run it alone
        for k, est in enumerate(registry.get(method).estimate(request())):
            if est is not None:
                record(k, method, est, note_failure=True)

    if method == "auto":
        # a multi-view estimate below the confidence threshold (focal sigma 4-15 %) is still a
        # measurement of this image, far closer than a field-of-view guess: it goes before the prior
        for k in range(n):
            mv_cand = candidates[k].get("multiview")
            if chosen[k] is None and mv_cand and mv_cand["intrinsics"] is not None:
                notes[k].append("multiview taken despite its low confidence (better than the field-of-view prior)")
                take(k, Intrinsics.from_dict(mv_cand["intrinsics"]), "multiview", float(mv_cand["confidence"]))

    results = []
    for k, prior in enumerate(registry.get("prior").estimate(request())):
        candidates[k]["prior"] = _candidate(prior.intrinsics, prior.confidence, prior.note)
        if chosen[k] is None:
            if method not in ("auto", "prior"):
                notes[k].append(f"{method} could not calibrate this image; using the field-of-view prior")
            if method != "prior":
                logger.warning("%s: no estimator could calibrate this image; using the field-of-view prior (a guess)", names[k])
            chosen[k] = (prior.intrinsics, "prior", prior.confidence)
        cam, source, confidence = chosen[k]
        results.append(CalibrationResult(names[k], cam, source, float(np.clip(confidence, 0.0, 1.0)), candidates[k], notes[k]))
    return results
