"""calib.exif: focal length in pixels from EXIF, on the shared EXIF samples and synthetic JPEGs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, TiffImagePlugin

from calib.camera import Intrinsics
from calib.exif import FULL_FRAME_DIAGONAL_MM, apply_exif_orientation, exif_focal_info, intrinsics_from_exif
from calib.image_io import ImageReadError, read_image

DIAG = math.hypot(36.0, 24.0)  # 43.27 mm

TAG_ORIENTATION, EXIF_IFD = 0x0112, 0x8769
FOCAL, FOCAL_35, FP_X, FP_Y, FP_UNIT, EXIF_W, EXIF_H = 0x920A, 0xA405, 0xA20E, 0xA20F, 0xA210, 0xA002, 0xA003


def f35_px(f35: float, w: int, h: int) -> float:
    return f35 / DIAG * math.hypot(w, h)


def write_jpeg(path: Path, size: tuple[int, int], orientation: int | None = None, **tags) -> Path:
    """A small JPEG with the given Exif-IFD tags (keyword names as in the constants above)."""
    codes = dict(focal=FOCAL, f35=FOCAL_35, fpx=FP_X, fpy=FP_Y, unit=FP_UNIT, ew=EXIF_W, eh=EXIF_H)
    exif = Image.Exif()
    if orientation is not None:
        exif[TAG_ORIENTATION] = orientation
    ifd = exif.get_ifd(EXIF_IFD)
    for name, value in tags.items():
        ifd[codes[name]] = value
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path, exif=exif, quality=90)
    return path


# --- shared EXIF samples ------------------------------------------------------------------
@pytest.fixture(scope="module")
def samples(shared_datasets: Path) -> Path:
    root = shared_datasets / "exif_samples"
    if not root.is_dir():
        pytest.skip("exif_samples absent")
    return root


def jpg(samples: Path, name: str) -> Path:
    return samples / "exif-samples" / "jpg" / name


# file, rule, expected fx, fy (oriented image), width, height (oriented), hand-computed from the tags
FOCAL_PLANE_CASES = [
    # 10.8125 mm * 3106.80 px/inch / 25.4; fy from FocalPlaneYResolution 3096.77 px/inch
    ("exif-org/canon-ixus.jpg", "focal_plane", 10.8125 * 3106.7961 / 25.4, 10.8125 * 3096.7742 / 25.4, 640, 480),
    # unit 3 = cm: 5.8 mm * 2151 px/cm / 10
    ("exif-org/fujifilm-dx10.jpg", "focal_plane", 5.8 * 2151 / 10, 5.8 * 2151 / 10, 1024, 768),
    ("tests/22-canon_tags.jpg", "focal_plane", 5.8 * 7142.8571 / 25.4, 5.8 * 7142.8571 / 25.4, 1600, 1200),
    # Orientation 6: stored 2048x1536 -> portrait 1536x2048, fx from FocalPlaneYResolution
    ("hdr/canon_hdr_NO.jpg", "focal_plane", 57.019002 * 8439.56 / 25.4, 57.019002 * 8427.9833 / 25.4, 1536, 2048),
    # recorded at 2272 px, stored at 480 px: 21.3125 mm * 8114.29 px/inch / 25.4 * 480 / 2272
    ("Canon_PowerShot_S40.jpg", "focal_plane_rescaled", 1438.41, 1438.41, 480, 360),
]


@pytest.mark.parametrize("name, rule, fx, fy, width, height", FOCAL_PLANE_CASES)
def test_focal_plane_samples(samples, name, rule, fx, fy, width, height):
    info = exif_focal_info(jpg(samples, name))
    k = intrinsics_from_exif(jpg(samples, name))
    assert info.rule == rule
    assert (k.width, k.height) == (width, height)
    assert k.fx == pytest.approx(fx, rel=1e-4)
    assert k.fy == pytest.approx(fy, rel=1e-4)
    assert (k.cx, k.cy) == ((width - 1) / 2, (height - 1) / 2)


def test_canon_s40_rescale_is_applied(samples):
    info = exif_focal_info(jpg(samples, "Canon_PowerShot_S40.jpg"))
    assert (info.exif_image_width, info.exif_image_height, info.width) == (2272, 1704, 480)
    unscaled = 21.3125 * 8114.2857 / 25.4
    assert info.fx == pytest.approx(unscaled * 480 / 2272, rel=1e-4)  # 1438 px, not 6808


# focal-plane results against the makers' 35 mm equivalents of the same zoom position
# (Digital IXUS 5.4-10.8 mm = 35-70 mm; SD300 5.8-17.4 = 35-105; S40 7.1-21.3 = 35-105;
#  SX60 HS 3.8-247 mm = 21-1365 mm)
@pytest.mark.parametrize(
    "name, f35",
    [
        ("exif-org/canon-ixus.jpg", 70.0),
        ("tests/22-canon_tags.jpg", 35.0),
        ("Canon_PowerShot_S40.jpg", 105.0),
        ("hdr/canon_hdr_NO.jpg", 57.019 * 21 / 3.8),
    ],
)
def test_focal_plane_agrees_with_spec_35mm(samples, name, f35):
    k = intrinsics_from_exif(jpg(samples, name))
    assert k.fx == pytest.approx(f35_px(f35, k.width, k.height), rel=0.03)


THIRTY_FIVE_CASES = [
    ("tests/35-empty.jpg", 38, 2164, 1626),
    ("tests/87_OSError.jpg", 90, 1488, 2240),  # portrait as stored (orientation 1)
    ("gps/DSCN0010.jpg", 112, 640, 480),
    ("gps/DSCN0012.jpg", 28, 640, 480),
    ("gps/DSCN0021.jpg", 77, 640, 480),
    ("tests/32-lens_data.jpeg", 157, 200, 133),  # ExifImageWidth = 0, no focal-plane res
    ("Konica_Minolta_DiMAGE_Z3.jpg", 35, 70, 100),  # tiny thumbnail, ExifImageWidth updated
]


@pytest.mark.parametrize("name, f35, width, height", THIRTY_FIVE_CASES)
def test_35mm_samples(samples, name, f35, width, height):
    info = exif_focal_info(jpg(samples, name))
    k = info.intrinsics()
    assert info.rule == "35mm_diagonal"
    assert info.focal_length_35mm == f35
    assert (k.width, k.height) == (width, height)
    assert k.fx == k.fy == pytest.approx(f35_px(f35, width, height), rel=1e-9)
    # 100 / 70 is no usual sensor aspect: the thumbnail was cropped, flagged for the caller
    assert any("aspect ratio" in note for note in info.notes) == name.startswith("Konica")


def test_35mm_sample_values(samples):
    """Hand-computed numbers: F35 / 43.27 * hypot(W, H)."""
    expected = {"tests/35-empty.jpg": 2377.3, "tests/87_OSError.jpg": 5593.9, "tests/32-lens_data.jpeg": 871.6}
    for name, f in expected.items():
        assert intrinsics_from_exif(jpg(samples, name)).fx == pytest.approx(f, abs=0.1)
    assert exif_focal_info(jpg(samples, "tests/32-lens_data.jpeg")).exif_image_width is None  # 0 = unknown


def test_dscn_zoom_series_consistent(samples):
    """Three zoom positions: f_px / FocalLength is the same (the 35 mm values and FocalLength agree)."""
    ratios = []
    for name, focal in [("gps/DSCN0010.jpg", 24.0), ("gps/DSCN0012.jpg", 6.0), ("gps/DSCN0021.jpg", 16.6)]:
        info = exif_focal_info(jpg(samples, name))
        assert info.focal_length_mm == pytest.approx(focal)
        ratios.append(info.fx / focal)
    assert max(ratios) / min(ratios) < 1.01  # 86.3, 86.3, 85.8 px/mm
    assert intrinsics_from_exif(jpg(samples, "gps/DSCN0010.jpg")).fx / intrinsics_from_exif(
        jpg(samples, "gps/DSCN0012.jpg")
    ).fx == pytest.approx(112 / 28)


def test_nikon_e950_without_sensor_size_is_none(samples):
    path = jpg(samples, "exif-org/nikon-e950.jpg")
    info = exif_focal_info(path)
    assert intrinsics_from_exif(path) is None
    assert info.focal_length_mm == pytest.approx(12.8)
    assert (info.exif_image_width, info.width) == (1600, 800)
    assert info.rule is None and "sensor size unknown" in info.reason


def test_no_exif_and_orientation_only(samples):
    assert intrinsics_from_exif(jpg(samples, "xmp/no_exif.jpg")) is None
    path = jpg(samples, "orientation/landscape_6.jpg")
    info = exif_focal_info(path)
    assert intrinsics_from_exif(path) is None
    assert info.orientation == 6 and (info.oriented_width, info.oriented_height) == (600, 450)
    assert read_image(path).rgb.shape == (450, 600, 3)


def test_orientation_6_matches_read_image(samples):
    path = jpg(samples, "hdr/canon_hdr_NO.jpg")
    k = intrinsics_from_exif(path)
    image = read_image(path)
    assert image.exif_orientation == 6
    assert image.rgb.shape[:2] == (k.height, k.width) == (2048, 1536)


def test_sceaux_against_calibrated_K(samples):
    """Kodak Z612, K.txt f = 2905.88 px: the diagonal 35 mm rule is within 2 % (-1.4 %)."""
    rows = (samples / "sceaux_castle" / "images" / "K.txt").read_text().split()
    K = np.array([float(x) for x in rows]).reshape(3, 3)
    for name in ("100_7100.JPG", "100_7101.JPG"):
        info = exif_focal_info(samples / "sceaux_castle" / "images" / name)
        k = info.intrinsics()
        assert info.rule == "35mm_diagonal"
        assert k.fx / K[0, 0] - 1 == pytest.approx(-0.014, abs=0.002)
        assert abs(k.fx / K[0, 0] - 1) < 0.02
        assert abs(35 / 36 * 2832 / K[0, 0] - 1) > 0.05  # the width rule would miss by 5.3 %
        assert abs(k.cx - K[0, 2]) <= 0.5 and abs(k.cy - K[1, 2]) <= 0.5


def test_every_sample_to_json(samples):
    for path in sorted(samples.rglob("*")):
        if path.suffix.lower() not in (".jpg", ".jpeg"):
            continue
        data = json.loads(json.dumps(exif_focal_info(path).to_json()))
        assert data["width"] > 0 and data["reason"]


# --- synthetic files: exact values -------------------------------------------------------
W, H = 64, 48


@pytest.mark.parametrize(
    "unit, mm_per_unit", [(2, 25.4), (3, 10.0), (4, 1.0), (5, 0.001), (None, 25.4)]  # None: EXIF default inch
)
def test_focal_plane_units(tmp_path, unit, mm_per_unit):
    # resolution chosen so that the sensor is 5.12 mm wide (W pixels at 12.5 px/mm)
    res = 12.5 * mm_per_unit
    tags = dict(focal=6.0, fpx=res, fpy=res * 1.01, ew=W, eh=H)
    if unit is not None:
        tags["unit"] = unit
    info = exif_focal_info(write_jpeg(tmp_path / "u.jpg", (W, H), **tags))
    assert info.rule == "focal_plane"
    assert info.fx == pytest.approx(6.0 * 12.5, rel=1e-6)
    assert info.fy == pytest.approx(6.0 * 12.5 * 1.01, rel=1e-6)


def test_unit_without_absolute_meaning_falls_back(tmp_path):
    path = write_jpeg(tmp_path / "u1.jpg", (W, H), focal=6.0, fpx=12.5, unit=1, ew=W, eh=H, f35=40)
    info = exif_focal_info(path)
    assert info.rule == "35mm_diagonal" and info.fx == pytest.approx(f35_px(40, W, H))
    path = write_jpeg(tmp_path / "u1b.jpg", (W, H), focal=6.0, fpx=12.5, unit=1, ew=W, eh=H)
    assert intrinsics_from_exif(path) is None


def test_downscaled_focal_plane_rescaled(tmp_path):
    # recorded at 4x the size: 6 mm * 50 px/mm at 256 px -> 75 px at 64 px
    path = write_jpeg(tmp_path / "d.jpg", (W, H), focal=6.0, fpx=500.0, unit=3, ew=4 * W, eh=4 * H)
    info = exif_focal_info(path)
    assert info.rule == "focal_plane_rescaled"
    assert info.fx == pytest.approx(75.0) and info.fy == pytest.approx(75.0)


def test_cropped_focal_plane_rejected(tmp_path):
    # ExifImageWidth/Height of another aspect ratio: the image was cropped, resolution unusable
    path = write_jpeg(tmp_path / "c.jpg", (W, H), focal=6.0, fpx=500.0, unit=3, ew=4 * W, eh=4 * W)
    info = exif_focal_info(path)
    assert info.rule is None and intrinsics_from_exif(path) is None
    assert any("cropped" in note for note in info.notes)


def test_swapped_exif_dimensions(tmp_path):
    # stored 48x64 while ExifImageWidth/Height say 64x48: pixels rotated, sensor x is stored y
    path = write_jpeg(tmp_path / "s.jpg", (H, W), focal=6.0, fpx=125.0, fpy=130.0, unit=3, ew=W, eh=H)
    info = exif_focal_info(path)
    assert info.rule == "focal_plane_rotated"
    assert info.fx == pytest.approx(6.0 * 13.0) and info.fy == pytest.approx(6.0 * 12.5)


@pytest.mark.parametrize("orientation, swapped", [(1, False), (3, False), (6, True), (8, True), (5, True), (2, False)])
def test_orientation_swaps_size_and_focals(tmp_path, orientation, swapped):
    path = write_jpeg(tmp_path / "o.jpg", (W, H), orientation, focal=6.0, fpx=125.0, fpy=150.0, unit=3, ew=W, eh=H)
    k = intrinsics_from_exif(path)
    fx, fy = 6.0 * 12.5, 6.0 * 15.0
    expected = (H, W, fy, fx) if swapped else (W, H, fx, fy)
    assert (k.width, k.height) == expected[:2]
    assert (k.fx, k.fy) == pytest.approx(expected[2:])
    assert (k.cx, k.cy) == ((k.width - 1) / 2, (k.height - 1) / 2)
    assert read_image(path).rgb.shape[:2] == (k.height, k.width)
    stored = Intrinsics(fx, fy, (W - 1) / 2, (H - 1) / 2, W, H)
    assert apply_exif_orientation(stored, orientation) == k


def test_orientation_6_with_35mm(tmp_path):
    path = write_jpeg(tmp_path / "o6.jpg", (W, H), 6, focal=4.0, f35=28)
    k = intrinsics_from_exif(path)
    assert (k.width, k.height) == (H, W) and k.fx == k.fy == pytest.approx(f35_px(28, W, H))


def test_missing_exif_width_plausible_is_used(tmp_path):
    # no ExifImageWidth; sensor width 64 / 12.5 = 5.12 mm is plausible and F35 agrees
    f35 = 6.0 * 12.5 / math.hypot(W, H) * DIAG  # exactly consistent 35 mm value
    path = write_jpeg(tmp_path / "m.jpg", (W, H), focal=6.0, fpx=125.0, unit=3, f35=round(f35))
    info = exif_focal_info(path)
    assert info.rule == "focal_plane" and info.fx == pytest.approx(75.0)
    assert info.agreement == pytest.approx(f35 / round(f35), rel=1e-6)
    # ExifImageWidth = 0 is the same as missing
    path = write_jpeg(tmp_path / "m0.jpg", (W, H), focal=6.0, fpx=125.0, unit=3, ew=0, eh=0)
    assert exif_focal_info(path).rule == "focal_plane"


def test_missing_exif_width_disagreeing_uses_35mm(tmp_path):
    # the file was downscaled 4x without ExifImageWidth: focal plane gives 4x too much
    path = write_jpeg(tmp_path / "m.jpg", (W, H), focal=6.0, fpx=500.0, unit=3, f35=round(6 * 50 / 4 / 80 * DIAG))
    info = exif_focal_info(path)
    assert info.rule == "35mm_diagonal"
    assert info.candidates["focal_plane"] == pytest.approx(300.0)
    assert info.fx == pytest.approx(f35_px(round(6 * 50 / 4 / 80 * DIAG), W, H))


def test_thumbnail_without_rescale_info_is_none(tmp_path):
    # 64 px wide with the resolution of a 4000 px / 6 mm sensor and no ExifImageWidth: 0.1 mm sensor
    path = write_jpeg(tmp_path / "t.jpg", (W, H), focal=6.0, fpx=4000 / 0.6, unit=3)
    info = exif_focal_info(path)
    assert intrinsics_from_exif(path) is None
    assert any("sensor width" in note for note in info.notes)


@pytest.mark.parametrize(
    "tags",
    [
        dict(focal=0.0, fpx=125.0, unit=3, ew=W, eh=H),  # FocalLength 0 = unknown
        dict(focal=-5.0, fpx=125.0, unit=3, ew=W, eh=H),
        dict(focal=TiffImagePlugin.IFDRational(0, 0), fpx=125.0, unit=3, ew=W, eh=H),  # NaN rational
        dict(focal=1e6, fpx=125.0, unit=3, ew=W, eh=H),
        dict(focal=6.0, fpx=0.0, unit=3, ew=W, eh=H),
        dict(focal=6.0, f35=0),  # F35 = 0 = unknown
        dict(focal=6.0, f35=65535),
        dict(focal=0.5, fpx=0.8, unit=4, ew=W, eh=H),  # 80 mm sensor, 0.5 mm lens: 178 deg FoV
        dict(focal=100.0, f35=10),  # crop factor 0.1
        dict(ew=W, eh=H),
    ],
)
def test_unusable_values_give_none(tmp_path, tags):
    path = write_jpeg(tmp_path / "x.jpg", (W, H), **tags)
    info = exif_focal_info(path)
    assert intrinsics_from_exif(path) is None
    assert info.fx is None and info.rule is None and info.reason


def test_absurd_crop_factor_ignores_35mm_but_keeps_focal_plane(tmp_path):
    path = write_jpeg(tmp_path / "a.jpg", (W, H), focal=6.0, fpx=125.0, unit=3, ew=W, eh=H, f35=500)
    info = exif_focal_info(path)
    assert info.rule == "focal_plane" and info.fx == pytest.approx(75.0)
    assert "35mm_diagonal" not in info.candidates


def test_35mm_only_without_focal_length(tmp_path):
    path = write_jpeg(tmp_path / "f.jpg", (W, H), f35=50)
    assert intrinsics_from_exif(path).fx == pytest.approx(50 / FULL_FRAME_DIAGONAL_MM * 80.0)


def test_no_exif_png_and_json(tmp_path):
    path = tmp_path / "plain.png"
    Image.new("RGB", (W, H)).save(path)
    info = exif_focal_info(path)
    assert intrinsics_from_exif(path) is None and info.orientation == 1
    assert json.loads(json.dumps(info.to_json()))["reason"].startswith("no FocalLength")


def test_png_with_exif(tmp_path):
    exif = Image.Exif()
    exif[TAG_ORIENTATION] = 8  # (Pillow's PNG writer drops an Exif whose IFD0 is empty)
    exif.get_ifd(EXIF_IFD).update({FOCAL: 6.0, FP_X: 125.0, FP_Y: 150.0, FP_UNIT: 3, EXIF_W: W, EXIF_H: H})
    path = tmp_path / "e.png"
    Image.new("RGB", (W, H)).save(path, exif=exif)
    k = intrinsics_from_exif(path)
    assert (k.width, k.height, k.fx, k.fy) == (H, W, pytest.approx(90.0), pytest.approx(75.0))
    assert read_image(path).rgb.shape == (W, H, 3)


def test_unreadable_files_raise(tmp_path):
    missing = tmp_path / "missing.jpg"
    with pytest.raises(ImageReadError, match="missing.jpg"):
        intrinsics_from_exif(missing)
    text = tmp_path / "notes.jpg"
    text.write_text("not a picture\n")
    with pytest.raises(ImageReadError, match="notes.jpg"):
        intrinsics_from_exif(text)
    good = write_jpeg(tmp_path / "good.jpg", (256, 192), focal=6.0, f35=40)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ImageReadError, match="cut.jpg"):
        intrinsics_from_exif(cut)
    assert exif_focal_info(cut, verify=False).rule == "35mm_diagonal"  # header alone is readable


# --- orientation of intrinsics against Pillow's transposes --------------------------------
TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


@pytest.mark.parametrize("orientation", range(1, 9))
def test_apply_exif_orientation_moves_principal_point_like_pillow(orientation):
    k = Intrinsics(40.0, 55.0, 9.0, 4.0, 20, 12)  # off-centre principal point on a pixel
    image = np.zeros((12, 20), np.uint8)
    image[4, 9] = 255
    pil = Image.fromarray(image)
    if orientation != 1:
        pil = pil.transpose(TRANSPOSE[orientation])
    moved = np.asarray(pil)
    v, u = np.argwhere(moved == 255)[0]
    out = apply_exif_orientation(k, orientation)
    assert (out.width, out.height) == (moved.shape[1], moved.shape[0])
    assert (out.cx, out.cy) == (u, v)
    assert (out.fx, out.fy) == ((55.0, 40.0) if orientation >= 5 else (40.0, 55.0))
