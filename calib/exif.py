"""Intrinsics from EXIF metadata: focal length in pixels, principal point at the image centre.

Two rules, in this order (the first that gives a plausible, consistent value wins):

1. Focal plane ("focal_plane", "focal_plane_rescaled", "focal_plane_rotated"):
   f_px = FocalLength [mm] * FocalPlaneXResolution [px/unit] / (mm per unit)
   (unit 2 = inch = 25.4 mm (the EXIF default), 3 = cm = 10 mm, 4 = mm, 5 = um), with
   FocalPlaneYResolution for fy when present (else fy = fx). The resolution refers to the image
   as the camera recorded it, ExifImageWidth x ExifImageHeight, in the *stored* (un-rotated)
   orientation, so it is compared with the stored pixel size, not the displayed one:
   - equal -> used as is;
   - same aspect ratio, other size (the file was resized after capture) -> scaled by
     width / ExifImageWidth (and height / ExifImageHeight for fy);
   - swapped (pixels rotated by software that kept the old dimensions) -> axes swapped;
   - anything else (cropped?) -> not usable.
   ExifImageWidth 0 or missing gives no rescale information: the stored size is taken as the
   recorded one only if that is plausible, i.e. the implied sensor width is 1-80 mm and, when
   the 35 mm equivalent is present, the two rules agree within 20 %; otherwise rule 2.
   A verified focal-plane value is kept even when the 35 mm value disagrees (noted).
2. 35 mm equivalent ("35mm_diagonal"): f_px = FocalLengthIn35mmFilm / 43.27 * hypot(W, H).
   CIPA DC-008 (Exif 2.3) defines the 35 mm equivalent through the diagonal of the 36 x 24 mm
   frame (43.27 mm), and the calibrated Sceaux Castle camera (Kodak Z612, K.txt f = 2905.88 px)
   agrees: diagonal rule -1.4 %, width rule F35 / 36 * max(W, H) -5.3 %. The rule assumes the
   image shows the whole frame (no crop); it does not depend on resizing.

Principal point: ((W - 1) / 2, (H - 1) / 2), OpenCV pixels. The EXIF orientation is applied, so
the intrinsics are those of the image as `calib.image_io.read_image` returns it (width/height and
fx/fy swapped for orientations 5-8). Files without usable focal information give None, never a
guess; unreadable files raise `calib.image_io.ImageReadError`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from calib.camera import Intrinsics
from calib.image_io import ImageReadError, exif_orientation, open_image_file

logger = logging.getLogger(__name__)

TAG_MAKE = 0x010F
TAG_MODEL = 0x0110
TAG_EXIF_IFD = 0x8769
TAG_FOCAL_LENGTH = 0x920A
TAG_FOCAL_LENGTH_35MM = 0xA405
TAG_FOCAL_PLANE_X_RES = 0xA20E
TAG_FOCAL_PLANE_Y_RES = 0xA20F
TAG_FOCAL_PLANE_UNIT = 0xA210
TAG_EXIF_IMAGE_WIDTH = 0xA002
TAG_EXIF_IMAGE_HEIGHT = 0xA003

#: millimetres per FocalPlaneResolutionUnit (2 inch, 3 cm; 4 mm and 5 um from TIFF/EP and DNG).
MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
#: diagonal of the 36 x 24 mm frame (43.27 mm).
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

# plausibility bounds (anything outside is treated as absent)
FOCAL_MM_RANGE = (0.5, 3000.0)
FOCAL_35MM_RANGE = (3.0, 6000.0)
CROP_FACTOR_RANGE = (0.2, 20.0)  # F35 / FocalLength
SENSOR_WIDTH_MM_RANGE = (1.0, 80.0)  # implied by ExifImageWidth / focal-plane resolution
DIAGONAL_FOV_DEG_RANGE = (0.2, 170.0)
#: largest relative disagreement between the two rules accepted without a rescale check.
AGREEMENT_TOLERANCE = 0.20


@dataclass
class ExifFocalInfo:
    """What was read from a file's EXIF and which rule produced the focal length.

    width/height: stored (un-rotated) pixel size; oriented_width/height: as read_image returns it.
    focal_length_mm, focal_length_35mm: tags as read (None when absent or absurd).
    focal_plane_x_res/y_res: pixels per `focal_plane_unit` (2 inch, 3 cm, 4 mm, 5 um).
    rule: "focal_plane", "focal_plane_rescaled", "focal_plane_rotated", "35mm_diagonal" or None.
    fx, fy: focal lengths in pixels for the oriented image (None when no rule applies).
    candidates: focal length in pixels (stored x axis) from each rule that could be evaluated.
    agreement: focal-plane fx / 35 mm fx when both exist (1.0 = perfect agreement).
    reason: one line saying why this rule, or why nothing; notes: other observations.
    """

    path: str
    width: int
    height: int
    orientation: int = 1
    make: str | None = None
    model: str | None = None
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None
    focal_plane_x_res: float | None = None
    focal_plane_y_res: float | None = None
    focal_plane_unit: int | None = None
    exif_image_width: int | None = None
    exif_image_height: int | None = None
    rule: str | None = None
    fx: float | None = None
    fy: float | None = None
    candidates: dict[str, float] = field(default_factory=dict)
    agreement: float | None = None
    reason: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def swaps_axes(self) -> bool:
        return self.orientation in (5, 6, 7, 8)

    @property
    def oriented_width(self) -> int:
        return self.height if self.swaps_axes else self.width

    @property
    def oriented_height(self) -> int:
        return self.width if self.swaps_axes else self.height

    def intrinsics(self) -> Intrinsics | None:
        """Intrinsics of the oriented image (centred principal point), or None."""
        if self.fx is None or self.fy is None:
            return None
        w, h = self.oriented_width, self.oriented_height
        return Intrinsics(self.fx, self.fy, (w - 1) / 2, (h - 1) / 2, w, h)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["oriented_width"], data["oriented_height"] = self.oriented_width, self.oriented_height
        return data


def intrinsics_from_exif(path: str | Path) -> Intrinsics | None:
    """Intrinsics (OpenCV pixels, orientation applied) from a file's EXIF, or None when the
    EXIF holds no usable focal information. Raises ImageReadError for unreadable files."""
    return exif_focal_info(path).intrinsics()


def exif_focal_info(path: str | Path, verify: bool = True) -> ExifFocalInfo:
    """Read the focal-related EXIF of `path` and apply the rules of this module.

    verify: also decode the pixels (JPEG at 1/8 scale, ~10 ms) so that a truncated or corrupt
    file raises ImageReadError here, as read_image would.
    """
    path = Path(path)
    with open_image_file(path) as im:
        width, height = im.size
        if verify:
            if im.format in ("JPEG", "MPO"):
                im.draft(None, (max(1, width // 8), max(1, height // 8)))
            im.load()  # errors become ImageReadError in open_image_file
        orientation = exif_orientation(im)
        try:
            exif = im.getexif()
            exif_ifd = exif.get_ifd(TAG_EXIF_IFD)
        except Exception as exc:  # noqa: BLE001 - Pillow raises assorted types on corrupt EXIF
            info = ExifFocalInfo(str(path), width, height, orientation, reason=f"unreadable EXIF ({exc})")
            return info
    info = ExifFocalInfo(str(path), width, height, orientation)

    def tag(number: int) -> Any:
        value = exif_ifd.get(number)
        return exif.get(number) if value is None else value  # TIFF/EP puts some tags in IFD0

    info.make, info.model = _text(exif.get(TAG_MAKE)), _text(exif.get(TAG_MODEL))
    raw_focal, raw_35 = _number(tag(TAG_FOCAL_LENGTH)), _number(tag(TAG_FOCAL_LENGTH_35MM))
    info.focal_length_mm = _in_range(raw_focal, FOCAL_MM_RANGE, "FocalLength", info.notes)
    info.focal_length_35mm = _in_range(raw_35, FOCAL_35MM_RANGE, "FocalLengthIn35mmFilm", info.notes)
    info.focal_plane_x_res = _positive(_number(tag(TAG_FOCAL_PLANE_X_RES)))
    info.focal_plane_y_res = _positive(_number(tag(TAG_FOCAL_PLANE_Y_RES)))
    unit = _number(tag(TAG_FOCAL_PLANE_UNIT))
    info.focal_plane_unit = int(unit) if unit is not None else None
    info.exif_image_width = _positive_int(_number(tag(TAG_EXIF_IMAGE_WIDTH)))
    info.exif_image_height = _positive_int(_number(tag(TAG_EXIF_IMAGE_HEIGHT)))
    _decide(info)
    logger.debug("%s: EXIF focal rule %s (%s)", path.name, info.rule, info.reason)
    return info


# --- rules ------------------------------------------------------------------------------
def _decide(info: ExifFocalInfo) -> None:
    """Fill info.rule / fx / fy / candidates / agreement / reason."""
    w, h = info.width, info.height
    focal, f35 = info.focal_length_mm, info.focal_length_35mm
    if focal is not None and f35 is not None:
        crop = f35 / focal
        if not CROP_FACTOR_RANGE[0] <= crop <= CROP_FACTOR_RANGE[1]:
            info.notes.append(f"FocalLengthIn35mmFilm / FocalLength = {crop:.3g} is absurd; 35 mm value ignored")
            f35 = None

    plane = _focal_plane_rule(info, focal)  # (fx, fy, rule, verified) in the stored frame
    f35_px = f35 / FULL_FRAME_DIAGONAL_MM * math.hypot(w, h) if f35 is not None else None
    if plane is not None:
        info.candidates["focal_plane"] = plane[0]
    if f35_px is not None:
        info.candidates["35mm_diagonal"] = f35_px
    if plane is not None and f35_px is not None:
        info.agreement = plane[0] / f35_px

    chosen: tuple[float, float, str] | None = None
    if plane is not None:
        fx, fy, rule, verified = plane
        disagree = info.agreement is not None and abs(info.agreement - 1) > AGREEMENT_TOLERANCE
        if verified:
            chosen = (fx, fy, rule)
            info.reason = "focal length x focal-plane resolution"
            if rule != "focal_plane":
                how = "rescaled" if rule.endswith("rescaled") else "swapped"
                info.reason += f" (ExifImageWidth/Height {how})"
            if disagree:
                info.notes.append(
                    f"focal-plane and 35 mm rules disagree (ratio {info.agreement:.3f}); kept the focal-plane value"
                )
        elif not disagree:
            chosen = (fx, fy, rule)
            info.reason = "focal length x focal-plane resolution (no ExifImageWidth: assumed not resized)"
        else:
            info.notes.append(
                f"no ExifImageWidth and the focal-plane value disagrees with the 35 mm one (ratio "
                f"{info.agreement:.3f}): image probably resized, focal-plane rule not used"
            )
    if chosen is None and f35_px is not None:
        chosen = (f35_px, f35_px, "35mm_diagonal")
        info.reason = f"35 mm equivalent {f35:g} mm over the 43.27 mm diagonal (assumes an uncropped frame)"
        aspect = max(w, h) / min(w, h)
        if min(abs(aspect / usual - 1) for usual in (1.0, 5 / 4, 4 / 3, 3 / 2, 16 / 9)) > 0.02:
            info.notes.append(f"aspect ratio {aspect:.3f} is not a usual sensor's: if cropped, f is underestimated")
    if chosen is None:
        if focal is None and f35 is None:
            info.reason = "no FocalLength or FocalLengthIn35mmFilm in EXIF"
        elif info.focal_plane_x_res is None and f35 is None:
            info.reason = "FocalLength without FocalPlaneXResolution or FocalLengthIn35mmFilm (sensor size unknown)"
        else:
            info.reason = "no usable focal information in EXIF"
        if info.notes:
            info.reason += "; " + "; ".join(info.notes)
        return

    fx, fy, rule = chosen
    fov = math.degrees(2 * math.atan(0.5 * math.hypot(w, h) / math.sqrt(fx * fy)))
    if not DIAGONAL_FOV_DEG_RANGE[0] <= fov <= DIAGONAL_FOV_DEG_RANGE[1]:
        info.reason = f"implausible result: diagonal field of view {fov:.3g} deg from rule {rule}"
        return
    if info.swaps_axes:
        fx, fy = fy, fx
    info.rule, info.fx, info.fy = rule, fx, fy


def _focal_plane_rule(info: ExifFocalInfo, focal: float | None) -> tuple[float, float, str, bool] | None:
    """(fx, fy, rule, verified) of the stored image from the focal-plane resolution, or None.
    verified = ExifImageWidth/Height were present and matched the image up to scale."""
    if focal is None or info.focal_plane_x_res is None:
        return None
    unit = 2 if info.focal_plane_unit is None else info.focal_plane_unit  # EXIF default: inch
    if unit not in MM_PER_UNIT:
        info.notes.append(f"FocalPlaneResolutionUnit {unit} has no absolute unit; focal-plane rule not used")
        return None
    px_per_mm_x = info.focal_plane_x_res / MM_PER_UNIT[unit]
    px_per_mm_y = px_per_mm_x
    if info.focal_plane_y_res is not None:
        ratio = info.focal_plane_y_res / info.focal_plane_x_res
        if 0.5 <= ratio <= 2.0:
            px_per_mm_y = info.focal_plane_y_res / MM_PER_UNIT[unit]
        else:
            info.notes.append(f"FocalPlaneYResolution / X = {ratio:.3g} is absurd; fy = fx")

    w, h = info.width, info.height
    ew, eh = info.exif_image_width, info.exif_image_height
    recorded_width = ew if ew is not None else w  # sensor-axis width the resolution refers to
    sensor_mm = recorded_width / px_per_mm_x
    if not SENSOR_WIDTH_MM_RANGE[0] <= sensor_mm <= SENSOR_WIDTH_MM_RANGE[1]:
        info.notes.append(
            f"implied sensor width {sensor_mm:.3g} mm is implausible (resized without ExifImageWidth, or a "
            f"wrong unit); focal-plane rule not used"
        )
        return None

    swapped, verified, rule = False, True, "focal_plane"
    if ew is None:
        verified = False
        sx = sy = 1.0
    elif eh is None:
        sx = sy = w / ew
        rule = "focal_plane" if ew == w else "focal_plane_rescaled"
    elif (ew, eh) == (w, h):
        sx = sy = 1.0
    elif _same_aspect(ew, eh, w, h):
        sx, sy = w / ew, h / eh
        rule = "focal_plane_rescaled"
    elif ew != eh and _same_aspect(eh, ew, w, h):
        swapped, rule = True, "focal_plane_rotated"
        sx, sy = w / eh, h / ew
        info.notes.append("ExifImageWidth/Height are swapped relative to the stored pixels; sensor axes swapped")
    else:
        info.notes.append(
            f"ExifImageWidth/Height {ew}x{eh} do not match the image {w}x{h} up to scale (cropped?); "
            f"focal-plane rule not used"
        )
        return None
    if swapped:
        return focal * px_per_mm_y * sx, focal * px_per_mm_x * sy, rule, verified
    return focal * px_per_mm_x * sx, focal * px_per_mm_y * sy, rule, verified


def _same_aspect(ew: int, eh: int, w: int, h: int) -> bool:
    """Whether w x h is ew x eh resized (height within rounding or 1 %)."""
    return abs(eh * w / ew - h) <= max(1.0, 0.01 * h)


# --- orientation ------------------------------------------------------------------------
def apply_exif_orientation(intrinsics: Intrinsics, orientation: int) -> Intrinsics:
    """Intrinsics of the stored image -> those of the image displayed with EXIF `orientation`
    (the transposes that read_image applies; mirrors keep fx, fy and move the principal point)."""
    k, w, h = intrinsics, intrinsics.width, intrinsics.height
    if orientation == 2:  # mirrored left-right
        return Intrinsics(k.fx, k.fy, w - 1 - k.cx, k.cy, w, h)
    if orientation == 3:
        return k.rotated90(2)
    if orientation == 4:  # mirrored top-bottom
        return Intrinsics(k.fx, k.fy, k.cx, h - 1 - k.cy, w, h)
    if orientation == 5:  # transpose: (u, v) -> (v, u)
        return Intrinsics(k.fy, k.fx, k.cy, k.cx, h, w)
    if orientation == 6:  # displayed after a 90 deg clockwise rotation
        return k.rotated90(3)
    if orientation == 7:  # transverse: (u, v) -> (H-1-v, W-1-u)
        return Intrinsics(k.fy, k.fx, h - 1 - k.cy, w - 1 - k.cx, h, w)
    if orientation == 8:  # displayed after a 90 deg counter-clockwise rotation
        return k.rotated90(1)
    return k


# --- tag parsing ------------------------------------------------------------------------
def _number(value: Any) -> float | None:
    """A finite float from an EXIF value (rational, int, 1-tuple, numeric string), else None."""
    if isinstance(value, (tuple, list)):
        value = value[0] if len(value) > 0 else None
    if value is None or isinstance(value, bytes):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def _positive(value: float | None) -> float | None:
    return value if value is not None and value > 0 else None


def _positive_int(value: float | None) -> int | None:
    return int(round(value)) if value is not None and value >= 1 else None


def _in_range(value: float | None, bounds: tuple[float, float], name: str, notes: list[str]) -> float | None:
    if value is None:
        return None
    if bounds[0] <= value <= bounds[1]:
        return value
    if value != 0:  # 0 is the EXIF code for "unknown"
        notes.append(f"{name} = {value:g} mm is outside [{bounds[0]:g}, {bounds[1]:g}]; ignored")
    return None


def _text(value: Any) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("latin-1", errors="replace")
    if not isinstance(value, str):
        return None
    value = value.replace("\x00", " ").strip()
    return value or None


__all__ = ["ExifFocalInfo", "ImageReadError", "apply_exif_orientation", "exif_focal_info", "intrinsics_from_exif"]
