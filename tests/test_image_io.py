"""calib.image_io: pixel values of every mode, EXIF orientation, and clear errors for bad files."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from calib.image_io import ImageReadError, LoadedImage, as_rgb_float, list_images, read_image, rgb_to_gray

RNG = np.random.default_rng(3)
RGB8 = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)  # H=5, W=7


def save(array_or_image, path: Path, **kwargs) -> Path:
    image = array_or_image if isinstance(array_or_image, Image.Image) else Image.fromarray(array_or_image)
    image.save(path, **kwargs)
    return path


def exif_with_orientation(orientation: int) -> Image.Exif:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif


# --- pixel values -------------------------------------------------------------------------
def test_rgb8_exact(tmp_path):
    image = read_image(save(RGB8, tmp_path / "rgb.png"))
    assert image.rgb.dtype == np.float32 and image.rgb.shape == (5, 7, 3)
    np.testing.assert_array_equal(image.rgb, RGB8.astype(np.float32) / 255)
    assert image.alpha is None and image.exif_orientation == 1 and image.original_mode == "RGB"
    assert (image.width, image.height) == (7, 5)
    np.testing.assert_array_equal(image.uint8(), RGB8)
    np.testing.assert_allclose(image.gray, (RGB8 @ np.array([0.299, 0.587, 0.114])) / 255, atol=1e-6)


def test_gray_to_three_equal_channels(tmp_path):
    gray = RGB8[..., 0]
    image = read_image(save(gray, tmp_path / "gray.png"))
    assert image.original_mode == "L" and image.rgb.shape == (5, 7, 3)
    for c in range(3):
        np.testing.assert_array_equal(image.rgb[..., c], gray.astype(np.float32) / 255)


def test_one_bit(tmp_path):
    bits = RGB8[..., 0] > 128
    image = read_image(save(Image.fromarray(bits).convert("1"), tmp_path / "bits.png"))
    np.testing.assert_array_equal(image.rgb[..., 1], bits.astype(np.float32))


def test_rgba_alpha_and_premultiplied(tmp_path):
    alpha = RNG.integers(0, 256, (5, 7), dtype=np.uint8)
    alpha[0, 0], alpha[1, 1] = 0, 255
    rgba = np.dstack([RGB8, alpha])
    image = read_image(save(rgba, tmp_path / "rgba.png"))
    np.testing.assert_array_equal(image.alpha, alpha.astype(np.float32) / 255)
    expected = RGB8.astype(np.float32) / 255 * (alpha.astype(np.float32) / 255)[..., None]
    np.testing.assert_allclose(image.rgb, expected, atol=1e-7)
    assert np.all(image.rgb[0, 0] == 0)
    np.testing.assert_array_equal(image.rgb[1, 1], RGB8[1, 1].astype(np.float32) / 255)


def test_gray_alpha(tmp_path):
    la = np.dstack([RGB8[..., 0], np.full((5, 7), 51, np.uint8)])
    image = read_image(save(Image.fromarray(la, "LA"), tmp_path / "la.png"))
    np.testing.assert_allclose(image.alpha, 0.2, atol=1e-7)
    np.testing.assert_allclose(image.rgb[..., 2], RGB8[..., 0] / 255 * 0.2, atol=1e-6)


def _palette_image() -> tuple[Image.Image, np.ndarray, np.ndarray]:
    palette = np.array([[0, 0, 0], [255, 0, 0], [10, 200, 30], [40, 50, 60]], np.uint8)
    index = RNG.integers(0, 4, (5, 7), dtype=np.uint8)
    index[0, 0], index[0, 1] = 2, 3
    image = Image.fromarray(index, "P")
    image.putpalette(palette.flatten().tolist() + [0] * (768 - palette.size))
    return image, index, palette


def test_palette_without_transparency(tmp_path):
    pil, index, palette = _palette_image()
    image = read_image(save(pil, tmp_path / "p.png"))
    assert image.original_mode == "P" and image.alpha is None
    np.testing.assert_array_equal(image.rgb, palette[index].astype(np.float32) / 255)


def test_palette_with_transparency(tmp_path):
    pil, index, palette = _palette_image()
    image = read_image(save(pil, tmp_path / "pt.png", transparency=2))  # index 2 transparent
    transparent = index == 2
    np.testing.assert_array_equal(image.alpha, np.where(transparent, 0.0, 1.0).astype(np.float32))
    expected = palette[index].astype(np.float32) / 255 * (~transparent)[..., None]
    np.testing.assert_array_equal(image.rgb, expected)
    assert np.all(image.rgb[0, 0] == 0)


def test_palette_gif_with_transparency(tmp_path):
    pil, index, _ = _palette_image()
    image = read_image(save(pil, tmp_path / "pt.gif", transparency=3))
    np.testing.assert_array_equal(image.alpha == 0, index == 3)


def test_16bit_png_scaled_by_65535(tmp_path):
    values = (RNG.integers(0, 65536, (5, 7))).astype(np.uint16)
    values[0, 0], values[0, 1] = 0, 65535
    image = read_image(save(values, tmp_path / "g16.png"))
    assert image.original_mode.startswith("I;16")
    np.testing.assert_array_equal(image.rgb[..., 0], values.astype(np.float32) / 65535)
    assert image.rgb[0, 1, 2] == 1.0


def test_16bit_png_from_opencv(tmp_path):
    cv2 = pytest.importorskip("cv2")
    values = (RNG.integers(0, 65536, (5, 7))).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "cv16.png"), values)
    np.testing.assert_array_equal(read_image(tmp_path / "cv16.png").rgb[..., 1], values / np.float32(65535))


def test_int32_mode_I(tmp_path):
    sixteen = RNG.integers(0, 65536, (5, 7)).astype(np.int32)
    image = read_image(save(Image.fromarray(sixteen, "I"), tmp_path / "i.tif"))
    assert image.original_mode == "I"
    np.testing.assert_allclose(image.rgb[..., 0], sixteen / 65535, atol=1e-7)
    wide = sixteen * 1000  # beyond 16 bits: scaled by the int32 range
    image = read_image(save(Image.fromarray(wide, "I"), tmp_path / "iw.tif"))
    np.testing.assert_allclose(image.rgb[..., 0], wide / (2**31 - 1), atol=1e-6)


def test_float_tiff(tmp_path):
    values = RNG.random((5, 7)).astype(np.float32)
    image = read_image(save(Image.fromarray(values, "F"), tmp_path / "f.tif"))
    assert image.original_mode == "F"
    np.testing.assert_array_equal(image.rgb[..., 0], values)
    # values above 1 (e.g. linear radiance) are normalised by the maximum
    image = read_image(save(Image.fromarray(values * 40, "F"), tmp_path / "f40.tif"))
    np.testing.assert_allclose(image.rgb[..., 0], values / values.max(), atol=1e-6)


def test_cmyk_jpeg(tmp_path):
    cmyk = Image.new("CMYK", (8, 8), (0, 255, 255, 0))  # red
    image = read_image(save(cmyk, tmp_path / "cmyk.jpg", quality=100))
    np.testing.assert_allclose(image.rgb.mean(axis=(0, 1)), [1, 0, 0], atol=0.02)


# --- EXIF orientation ---------------------------------------------------------------------
DISPLAYED = {  # EXIF spec: how the stored array a is shown
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1, :],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),  # rotate 90 deg clockwise to display
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),
    8: lambda a: np.rot90(a, 1),  # rotate 90 deg counter-clockwise
}


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_png_exact(tmp_path, orientation):
    path = save(RGB8, tmp_path / "o.png", exif=exif_with_orientation(orientation))
    image = read_image(path)
    assert image.exif_orientation == orientation
    np.testing.assert_array_equal(image.uint8(), DISPLAYED[orientation](RGB8))


@pytest.mark.parametrize("orientation, marked_at", [(3, (34, 20)), (6, (20, 4)), (8, (2, 34))])
def test_orientation_jpeg_marked_pixel(tmp_path, orientation, marked_at):
    """A 40x24 black JPEG with a white 2x2 block at (u, v) = (4..5, 2..3): where it lands."""
    array = np.zeros((24, 40, 3), np.uint8)
    array[2:4, 4:6] = 255
    plain = read_image(save(array, tmp_path / "plain.jpg", quality=95))
    image = read_image(save(array, tmp_path / "o.jpg", quality=95, exif=exif_with_orientation(orientation)))
    assert image.exif_orientation == orientation
    expected = DISPLAYED[orientation](array)
    assert image.rgb.shape == expected.shape
    np.testing.assert_allclose(image.rgb, expected / 255.0, atol=0.25)
    np.testing.assert_array_equal(image.rgb, DISPLAYED[orientation](plain.rgb))  # same decoded pixels
    block = np.argwhere(image.gray > 0.5)
    u, v = block[:, 1].min(), block[:, 0].min()  # top-left of the block in the displayed image
    assert (u, v) == marked_at


def test_invalid_orientation_ignored(tmp_path):
    for value in (0, 9, 300):
        image = read_image(save(RGB8, tmp_path / f"bad{value}.png", exif=exif_with_orientation(value)))
        assert image.exif_orientation == 1
        np.testing.assert_array_equal(image.uint8(), RGB8)


@pytest.mark.filterwarnings("ignore:Corrupt EXIF data")
def test_corrupt_exif_still_reads(tmp_path):
    garbage = b"Exif\x00\x00II*\x00\x08\x00\x00\x00" + bytes(RNG.integers(0, 256, 40, dtype=np.uint8))
    path = save(RGB8, tmp_path / "ce.jpg", exif=garbage, quality=100)
    image = read_image(path)
    assert image.exif_orientation == 1 and image.rgb.shape == (5, 7, 3)


# --- errors -------------------------------------------------------------------------------
def _raises_naming(path: Path, match: str, **kwargs) -> None:
    with pytest.raises(ImageReadError) as info:
        read_image(path, **kwargs)
    message = str(info.value)
    assert path.name in message and match in message
    assert "\n" not in message


def test_missing_and_empty(tmp_path):
    _raises_naming(tmp_path / "missing.png", "does not exist")
    (tmp_path / "empty.jpg").write_bytes(b"")
    _raises_naming(tmp_path / "empty.jpg", "empty")
    (tmp_path / "folder.png").mkdir()
    _raises_naming(tmp_path / "folder.png", "not a regular file")


def test_text_file_named_jpg(tmp_path):
    (tmp_path / "notes.jpg").write_text("this is not an image\n" * 10)
    _raises_naming(tmp_path / "notes.jpg", "not a recognised image format")


@pytest.mark.parametrize("suffix", ["png", "jpg"])
@pytest.mark.parametrize("fraction", [0.02, 0.5, 0.9])
def test_truncated(tmp_path, suffix, fraction):
    noise = RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    data = save(noise, tmp_path / f"full.{suffix}").read_bytes()
    cut = tmp_path / f"cut.{suffix}"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ImageReadError, match="cut"):
        read_image(cut)


def test_over_large_by_max_pixels(tmp_path):
    path = save(np.zeros((30, 40, 3), np.uint8), tmp_path / "big.png")
    _raises_naming(path, "exceeds the limit of 1000 pixels", max_pixels=1000)
    assert read_image(path, max_pixels=1200).rgb.shape == (30, 40, 3)


def _forged_png(path: Path, width: int, height: int) -> Path:
    """A tiny PNG whose header claims width x height pixels."""
    data = bytearray(save(np.zeros((1, 1, 3), np.uint8), path).read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path.write_bytes(bytes(data))
    return path


def test_decompression_bomb_refused_before_decoding(tmp_path):
    path = _forged_png(tmp_path / "bomb.png", 100_000, 100_000)
    _raises_naming(path, "decompression bomb")
    path = _forged_png(tmp_path / "tall.png", 1_000, 150_000)  # 150 MP: below Pillow's error, above 100 px
    _raises_naming(path, "exceeds the limit", max_pixels=100)


def test_pillow_guard_not_stricter_than_max_pixels(tmp_path, monkeypatch):
    """Regression: Pillow's own guard (2 x MAX_IMAGE_PIXELS, 179 MP by default) used to refuse
    images that our documented limit (MAX_PIXELS, 200 MP) accepts."""
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # scaled-down stand-in for the default
    path = save(np.zeros((50, 50, 3), np.uint8), tmp_path / "fine.png")  # 2500 px > 2 x 1000
    assert read_image(path, max_pixels=2500).rgb.shape == (50, 50, 3)


# --- list_images --------------------------------------------------------------------------
def test_list_images(tmp_path):
    for name in ("b.PNG", "a.jpg", "c.tiff", "d.JPEG", ".hidden.jpg"):
        save(RGB8, tmp_path / name, format="PNG")
    for name in ("notes.txt", "depth.npy", "cameras.json"):
        (tmp_path / name).write_text("x")
    (tmp_path / "dir.jpg").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["a.jpg", "b.PNG", "c.tiff", "d.JPEG"]


def test_list_images_uses_images_subfolder(tmp_path):
    save(RGB8, tmp_path / "top.jpg")
    (tmp_path / "images").mkdir()
    save(RGB8, tmp_path / "images" / "inner.png")
    (tmp_path / "images" / "readme.md").write_text("x")
    assert list_images(tmp_path) == [tmp_path / "images" / "inner.png"]


def test_list_images_missing_folder(tmp_path):
    with pytest.raises(ImageReadError, match="nowhere"):
        list_images(tmp_path / "nowhere")


# --- arrays -------------------------------------------------------------------------------
def test_as_rgb_float(tmp_path):
    path = save(RGB8, tmp_path / "a.png")
    expected = RGB8.astype(np.float32) / 255
    np.testing.assert_array_equal(as_rgb_float(path), expected)
    np.testing.assert_array_equal(as_rgb_float(str(path)), expected)
    loaded = read_image(path)
    assert isinstance(loaded, LoadedImage) and as_rgb_float(loaded) is loaded.rgb
    np.testing.assert_array_equal(as_rgb_float(RGB8), expected)
    np.testing.assert_array_equal(as_rgb_float(RGB8.astype(np.uint16) * 257), expected)
    np.testing.assert_array_equal(as_rgb_float(RGB8[..., 0])[..., 2], expected[..., 0])
    rgba = np.dstack([expected, np.full((5, 7), 0.5, np.float32)])
    np.testing.assert_allclose(as_rgb_float(rgba), expected * 0.5)
    for bad in (np.zeros((5, 7, 2)), np.zeros((0, 7, 3)), np.zeros(5)):
        with pytest.raises(ImageReadError):
            as_rgb_float(bad)


def test_rgb_to_gray_weights():
    rgb = np.array([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]], np.float32)
    np.testing.assert_allclose(rgb_to_gray(rgb)[0], [0.299, 0.587, 0.114], atol=1e-7)
    assert rgb_to_gray(rgb).dtype == np.float32 and rgb_to_gray(rgb.astype(np.float64)).dtype == np.float64


def test_to_gray_uint8():
    from calib.image_io import to_gray_uint8

    rgb = np.array([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.2, 0.2, 0.2]]], np.float32)
    assert to_gray_uint8(rgb).tolist() == [[76, 150, 29, 51]]  # round(255 x weight)
    gray_u8 = np.array([[0, 7, 255]], np.uint8)
    assert to_gray_uint8(gray_u8) is gray_u8  # uint8 gray is taken as it is
    assert to_gray_uint8(np.array([[-0.1, 0.2, 1.3]])).tolist() == [[0, 51, 255]]  # clipped


def test_16bit_colour_png_keeps_full_precision(tmp_path):
    import cv2

    values = np.random.default_rng(1).integers(0, 65536, (6, 9, 3)).astype(np.uint16)
    path = tmp_path / "rgb16.png"
    cv2.imwrite(str(path), values[..., ::-1])
    image = read_image(path)
    assert np.abs(image.rgb - values / 65535.0).max() < 1e-6
    rgba = np.concatenate([values, np.full((6, 9, 1), 32768, np.uint16)], axis=2)
    cv2.imwrite(str(tmp_path / "rgba16.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    image = read_image(tmp_path / "rgba16.png")
    assert np.allclose(image.alpha, 32768 / 65535.0)
    assert np.abs(image.rgb - values / 65535.0 * (32768 / 65535.0)).max() < 1e-6
