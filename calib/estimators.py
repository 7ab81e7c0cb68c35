"""The weight-free calibration methods behind `calib.registry`: given intrinsics, EXIF,
multi-view self-calibration, vanishing points, a calibration pattern and the field-of-view prior.

Each `estimate_*` takes a `CalibrationRequest` and returns one `Estimate | None` per image, in
the image's own pixel frame (OpenCV convention). They only measure; `calib.auto.calibrate`
composes them into the automatic chain (order, confidence thresholds, cross-checks).
"""

from __future__ import annotations

import logging
from typing import Any

from calib.prior import PRIOR_CONFIDENCE, PRIOR_HFOV_LONG_SIDE_DEG, prior_intrinsics
from calib.registry import CalibrationRequest, Estimate

logger = logging.getLogger(__name__)

#: Confidence of an EXIF focal length (the 35 mm rules are approximate; crops are unknown).
EXIF_CONFIDENCE = 0.8


def estimate_file(req: CalibrationRequest) -> list[Estimate | None]:
    """Intrinsics given by file name (`options["given"]`: {name: Intrinsics}), rescaled to the
    image's size when given for another resolution."""
    given = req.options.get("given") or {}
    out: list[Estimate | None] = []
    for name, size in zip(req.names, req.sizes):
        cam = given.get(name)
        if cam is None:
            out.append(None)
            continue
        note = ""
        if (cam.width, cam.height) != size:
            note = f"given intrinsics are for {cam.width}x{cam.height}; rescaled to the image's {size[0]}x{size[1]}"
            cam = cam.resized_to(*size)
        out.append(Estimate(cam, 1.0, note))
    return out


def estimate_exif(req: CalibrationRequest) -> list[Estimate | None]:
    """EXIF focal length of image files (arrays carry no metadata: None)."""
    from pathlib import Path

    from calib.exif import intrinsics_from_exif

    out: list[Estimate | None] = []
    for name, image in zip(req.names, req.inputs):
        if not isinstance(image, Path):
            out.append(None)
            continue
        try:
            cam = intrinsics_from_exif(image)
        except Exception as exc:  # noqa: BLE001 - unreadable metadata falls down the chain
            logger.warning("%s: EXIF could not be read (%s)", name, exc)
            cam = None
        out.append(None if cam is None else Estimate(cam, EXIF_CONFIDENCE))
    return out


def estimate_pattern(req: CalibrationRequest) -> list[Estimate | None]:
    """One camera for the whole chessboard / ChArUco set (`options["pattern_size"]`,
    `options["charuco"]`). Views whose board was not used still get the set's calibration when
    their size matches, at half the confidence, with the reason in the note."""
    from calib.pattern import calibrate_pattern

    result = calibrate_pattern(req.inputs, pattern_size=req.options.get("pattern_size", (9, 6)),
                               charuco=req.options.get("charuco"))
    out: list[Estimate | None] = []
    for k, size in enumerate(req.sizes):
        if k in result.used and result.intrinsics is not None:
            note = f"{result.board}, rms {result.rms_px:.3f} px over {len(result.used)} views"
            out.append(Estimate(result.intrinsics, result.confidence, note))
        elif result.intrinsics is not None and (result.intrinsics.width, result.intrinsics.height) == size:
            # same camera, board not usable in this view: the set's calibration still applies
            note = f"{result.rejected.get(k, 'board not used')}; the set's calibration applies"
            out.append(Estimate(result.intrinsics, 0.5 * result.confidence, note, {"partial": True}))
        else:
            out.append(Estimate(None, 0.0, result.rejected.get(k, "pattern calibration failed")))
    return out


def multiview_calibration(req: CalibrationRequest, initial: dict[int, Any] | None = None) -> Any | None:
    """`calib.multiview.calibrate_multiview` over every image of the request, the known ones as
    anchors (`options["multiview_options"]` or MultiViewOptions(max_side)), `initial`
    ({index: Intrinsics}, e.g. a learned estimate) as an extra start; None when it failed."""
    from calib.multiview import MultiViewOptions, calibrate_multiview

    options = req.options.get("multiview_options") or MultiViewOptions(max_side=req.options.get("max_side", 1600))
    try:
        extra = {"initial": initial} if initial else {}
        return calibrate_multiview(req.inputs, options=options, known=dict(req.known), **extra)
    except Exception as exc:  # noqa: BLE001 - any failure falls down the chain
        logger.warning("multi-view calibration failed (%s); falling back", exc)
        return None


def multiview_estimates(req: CalibrationRequest, mv: Any | None) -> list[Estimate | None]:
    """Per-image Estimates of a multi-view result (None for the anchors)."""
    out: list[Estimate | None] = []
    for k in range(len(req)):
        if k in req.known:
            out.append(None)
        elif mv is not None and mv.intrinsics[k] is not None:
            note = "principal point estimated" if mv.principal_point_estimated[k] else "principal point at the centre"
            # the focal of the other principal-point model (centred vs estimated) over this one's
            ratios = (mv.stats.get("principal_point_check") or {}).get("other_over_kept_focal") or []
            ratio = ratios[k] if k < len(ratios) else None
            out.append(Estimate(mv.intrinsics[k], mv.confidence[k], note, {"other_pp_model_focal_ratio": ratio}))
        else:
            reason = "multi-view calibration failed" if mv is None else mv.unconstrained.get(k, "not constrained")
            out.append(Estimate(None, 0.0, reason))
    return out


def estimate_multiview(req: CalibrationRequest) -> list[Estimate | None]:
    """Multi-view self-calibration of the images not in `known` (needs two or more images)."""
    if len(req) < 2:
        logger.warning("multi-view calibration needs at least two overlapping images; got one")
        return [Estimate(None, 0.0, "needs at least two overlapping images")]
    return multiview_estimates(req, multiview_calibration(req))


def vanishing_calibration(image: Any, name: str, max_side: int) -> Any | None:
    """`calib.vanishing.calibrate_vanishing` of one image; None when it failed."""
    from calib.vanishing import calibrate_vanishing

    try:
        return calibrate_vanishing(image, max_side=max_side)
    except Exception as exc:  # noqa: BLE001 - a failed estimator falls through to the prior
        logger.warning("%s: vanishing-point calibration failed (%s)", name, exc)
        return None


def vanishing_estimate(vp: Any | None) -> Estimate | None:
    if vp is None:
        return None
    note = f"{vp.n_orthogonal} orthogonal directions"
    if vp.principal_point_estimated:
        note += ", principal point estimated"
    return Estimate(vp.intrinsics, vp.confidence, note, {"n_orthogonal": vp.n_orthogonal})


def estimate_vanishing(req: CalibrationRequest) -> list[Estimate | None]:
    """Vanishing-point calibration of every image on its own."""
    max_side = req.options.get("max_side", 1600)
    return [vanishing_estimate(vanishing_calibration(image, name, max_side))
            for image, name in zip(req.inputs, req.names)]


def estimate_prior(req: CalibrationRequest) -> list[Estimate | None]:
    """The field-of-view guess (`options["prior_hfov_deg"]`, default 60 deg across the long side)."""
    hfov = req.options.get("prior_hfov_deg", PRIOR_HFOV_LONG_SIDE_DEG)
    return [Estimate(prior_intrinsics(*size, hfov_long_side_deg=hfov), PRIOR_CONFIDENCE,
                     f"guess: {hfov:g} deg across the long side") for size in req.sizes]
