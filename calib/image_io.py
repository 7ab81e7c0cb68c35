"""The project's one image reader: EXIF orientation applied, any mode to RGB float32 in [0, 1].

Handles grayscale, RGBA (composited on black, alpha returned separately), palette, 16-bit and
float images; rejects unreadable, empty, truncated and absurdly large files with an
`ImageReadError` whose message names the file and the problem.
"""

from __future__ import annotations

import logging
import struct
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import PIL.Image

logger = logging.getLogger(__name__)

#: Largest image accepted, in pixels (a decompression-bomb guard; ~ 16k x 12k).
MAX_PIXELS = 200_000_000
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm")


class ImageReadError(ValueError):
    """An image file could not be used; the message names the file and why."""


@dataclass
class LoadedImage:
    """An image as the project uses it.

    rgb: (H, W, 3) float32 in [0, 1], EXIF orientation applied.
    alpha: (H, W) float32 in [0, 1] or None when the file has no alpha channel.
    exif_orientation: the EXIF Orientation tag that was applied (1 = none).
    original_mode: PIL mode of the file (e.g. "RGB", "L", "I;16", "RGBA").
    """

    path: Path | None
    rgb: np.ndarray
    alpha: np.ndarray | None
    exif_orientation: int
    original_mode: str

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def gray(self) -> np.ndarray:
        """(H, W) float32 luminance (ITU-R BT.601 weights)."""
        return rgb_to_gray(self.rgb)

    def uint8(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return to_uint8(self.rgb)


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (H, W) luminance with the ITU-R BT.601 weights 0.299, 0.587, 0.114, float32
    (float64 input stays float64). The project's one grayscale conversion."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.float64:
        rgb = rgb.astype(np.float32)
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def working_gray(image: Any, max_side: int) -> tuple[np.ndarray, int, int]:
    """Grayscale float32 copy of `image` (path, LoadedImage or array) downscaled (INTER_AREA) so
    that its long side is at most `max_side` -> (gray, full width, full height)."""
    import cv2

    rgb = as_rgb_float(image)
    H, W = rgb.shape[:2]
    gray = rgb_to_gray(rgb)
    s = min(1.0, max_side / max(W, H))
    if s < 1.0:
        gray = cv2.resize(gray, (round(W * s), round(H * s)), interpolation=cv2.INTER_AREA)
    return gray, W, H


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] -> uint8 (rounded, clipped)."""
    return np.clip(np.round(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) gray, float in [0, 1] (or uint8 gray, returned as it is) -> (H, W)
    uint8 gray: `rgb_to_gray`, then `to_uint8`."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = rgb_to_gray(image)
    return image if image.dtype == np.uint8 else to_uint8(image)


def is_image_file(path: str | Path) -> bool:
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder (or of its `images/` subfolder), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageReadError(f"{folder}: not a directory")
    if (folder / "images").is_dir():
        folder = folder / "images"
    return sorted(p for p in folder.iterdir() if p.is_file() and is_image_file(p) and not p.name.startswith("."))


def _pixels_to_float(array: np.ndarray, mode: str) -> np.ndarray:
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    if array.dtype == np.uint16 or mode.startswith("I;16"):
        return array.astype(np.float32) / 65535.0
    if np.issubdtype(array.dtype, np.integer):
        # 32-bit integer images ("I" mode) are almost always 16-bit data in disguise.
        peak = 65535.0 if array.max(initial=0) <= 65535 else float(np.iinfo(array.dtype).max)
        return np.clip(array.astype(np.float32) / peak, 0, 1)
    if np.issubdtype(array.dtype, np.floating):
        finite = np.nan_to_num(array.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
        peak = float(finite.max(initial=0.0))
        return np.clip(finite / peak if peak > 1.0 else finite, 0, 1)
    if array.dtype == bool:
        return array.astype(np.float32)
    raise ImageReadError(f"unsupported pixel type {array.dtype}")


def _raise_pillow_bomb_limit(max_pixels: int) -> None:
    """Make Pillow's own decompression-bomb guard no stricter than ours.

    Pillow refuses images over 2 * Image.MAX_IMAGE_PIXELS (~179 MP by default) inside
    Image.open, i.e. before our `max_pixels` check could accept a legitimate 200 MP photo.
    Pillow documents this global as the application's setting; we only ever raise it,
    and only as far as the project's own limit MAX_PIXELS.
    """
    from PIL import Image

    wanted = (min(max_pixels, MAX_PIXELS) + 1) // 2
    if Image.MAX_IMAGE_PIXELS is not None and Image.MAX_IMAGE_PIXELS < wanted:
        Image.MAX_IMAGE_PIXELS = wanted


@contextmanager
def open_image_file(path: str | Path, max_pixels: int = MAX_PIXELS) -> Iterator["PIL.Image.Image"]:
    """Open an image file with Pillow (lazily: pixels not decoded yet) after the checks that
    read_image makes; any decoding problem inside the `with` block becomes an ImageReadError
    ("<file>: <problem>"). The yielded image is in the stored (un-rotated) orientation."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise ImageReadError(f"{path}: file does not exist")
    if not path.is_file():
        raise ImageReadError(f"{path}: not a regular file")
    if path.stat().st_size == 0:
        raise ImageReadError(f"{path}: file is empty")
    _raise_pillow_bomb_limit(max_pixels)
    try:
        with warnings.catch_warnings():
            # our own max_pixels check below is the guard; Pillow's hard error stays active
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                if w * h > max_pixels:
                    raise ImageReadError(f"{path}: image of {w}x{h} pixels exceeds the limit of {max_pixels} pixels")
                if w == 0 or h == 0:
                    raise ImageReadError(f"{path}: image has zero size")
                yield im
    except ImageReadError:
        raise
    except Image.DecompressionBombError as exc:
        raise ImageReadError(f"{path}: refused as a possible decompression bomb ({exc})") from None
    except UnidentifiedImageError:
        raise ImageReadError(f"{path}: not a recognised image format (corrupt or not an image)") from None
    except (OSError, SyntaxError, ValueError, EOFError, struct.error) as exc:
        raise ImageReadError(f"{path}: cannot decode image ({exc})") from None


def exif_orientation(im) -> int:
    """EXIF Orientation (1..8) of an open PIL image; 1 when absent, invalid or unreadable."""
    try:
        value = im.getexif().get(0x0112, 1)
        if isinstance(value, (tuple, list)):
            value = value[0] if value else 1
        orientation = int(value or 1)
    except Exception as exc:  # noqa: BLE001 - Pillow's EXIF parser raises assorted types on corrupt data
        logger.warning("%s: unreadable EXIF data ignored (%s)", getattr(im, "filename", "image"), exc)
        return 1
    return orientation if 1 <= orientation <= 8 else 1


def read_image(path: str | Path, max_pixels: int = MAX_PIXELS) -> LoadedImage:
    """Read an image file as RGB float32 in [0, 1] with EXIF orientation applied.

    Raises ImageReadError (message: "<file>: <problem>") for missing, empty, truncated,
    corrupt or over-large files.
    """
    from PIL import Image

    # the transposes of ImageOps.exif_transpose, applied here so that the orientation we
    # report is exactly the one applied (and corrupt EXIF only loses the rotation)
    transpose = {
        2: Image.Transpose.FLIP_LEFT_RIGHT,
        3: Image.Transpose.ROTATE_180,
        4: Image.Transpose.FLIP_TOP_BOTTOM,
        5: Image.Transpose.TRANSPOSE,
        6: Image.Transpose.ROTATE_270,
        7: Image.Transpose.TRANSVERSE,
        8: Image.Transpose.ROTATE_90,
    }
    path = Path(path)
    with open_image_file(path, max_pixels) as im:
        orientation = exif_orientation(im)
        if _is_16bit_colour_png(path, im):
            return _read_16bit_colour_png(path, orientation, transpose)
        im.load()
        if orientation != 1:
            im = im.transpose(transpose[orientation])
        return _convert(path, im, orientation)


def _is_16bit_colour_png(path: Path, im) -> bool:
    """Pillow decodes 16-bit RGB/RGBA PNGs at 8 bits; detect them from the IHDR chunk."""
    if im.format != "PNG":
        return False
    with open(path, "rb") as fh:
        header = fh.read(26)
    return len(header) == 26 and header[24] == 16 and header[25] in (2, 6)


def _read_16bit_colour_png(path: Path, orientation: int, transpose: dict) -> LoadedImage:
    """Full-precision decode of a 16-bit colour PNG through OpenCV, orientation applied."""
    import cv2
    from PIL import Image

    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None or data.dtype != np.uint16 or data.ndim != 3:
        raise ImageReadError(f"{path}: cannot decode 16-bit PNG")
    code = cv2.COLOR_BGRA2RGBA if data.shape[2] == 4 else cv2.COLOR_BGR2RGB
    data = cv2.cvtColor(data, code)
    ops = {
        Image.Transpose.FLIP_LEFT_RIGHT: lambda a: a[:, ::-1],
        Image.Transpose.ROTATE_180: lambda a: a[::-1, ::-1],
        Image.Transpose.FLIP_TOP_BOTTOM: lambda a: a[::-1],
        Image.Transpose.TRANSPOSE: lambda a: a.transpose(1, 0, 2),
        Image.Transpose.ROTATE_270: lambda a: np.rot90(a, -1),
        Image.Transpose.TRANSVERSE: lambda a: np.rot90(a, 2).transpose(1, 0, 2),
        Image.Transpose.ROTATE_90: lambda a: np.rot90(a, 1),
    }
    if orientation != 1:
        data = ops[transpose[orientation]](data)
    values = data.astype(np.float32) / 65535.0
    alpha = None
    if values.shape[2] == 4:
        alpha = np.ascontiguousarray(values[..., 3])
        values = values[..., :3] * alpha[..., None]
    mode = "RGBA;16" if alpha is not None else "RGB;16"
    return LoadedImage(path, np.ascontiguousarray(values, dtype=np.float32), alpha, orientation, mode)


def _convert(path: Path | None, im, orientation: int) -> LoadedImage:
    mode = im.mode
    alpha = None
    if mode == "P":
        im = im.convert("RGBA") if "transparency" in im.info else im.convert("RGB")
    elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
        im = im.convert("RGB")
    elif mode == "1":
        im = im.convert("L")
    elif mode == "LA" or mode == "PA":
        im = im.convert("RGBA")
    array = np.asarray(im)
    if array.ndim == 2:
        gray = _pixels_to_float(array, im.mode)
        rgb = np.repeat(gray[..., None], 3, axis=2)
    elif array.shape[2] == 4:
        data = _pixels_to_float(array, im.mode)
        alpha = data[..., 3].copy()
        rgb = data[..., :3] * alpha[..., None]
    elif array.shape[2] == 3:
        rgb = _pixels_to_float(array, im.mode)
    elif array.shape[2] == 2:
        data = _pixels_to_float(array, im.mode)
        alpha = data[..., 1].copy()
        rgb = np.repeat((data[..., 0] * alpha)[..., None], 3, axis=2)
    else:
        raise ImageReadError(f"{path}: unsupported channel count {array.shape[2]}")
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.size == 0:
        raise ImageReadError(f"{path}: image has zero size")
    return LoadedImage(path, rgb, alpha, orientation, mode)


def as_rgb_float(image: "np.ndarray | str | Path | LoadedImage") -> np.ndarray:
    """Accept a path, a LoadedImage or an array (uint8/uint16/float, gray/RGB/RGBA) -> (H, W, 3) float32."""
    if isinstance(image, LoadedImage):
        return image.rgb
    if isinstance(image, (str, Path)):
        return read_image(image).rgb
    array = np.asarray(image)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4) or array.shape[0] == 0 or array.shape[1] == 0:
        raise ImageReadError(f"array image must be (H, W), (H, W, 3) or (H, W, 4), got {array.shape}")
    data = _pixels_to_float(array, "array")
    if data.shape[2] == 1:
        data = np.repeat(data, 3, axis=2)
    elif data.shape[2] == 4:
        data = data[..., :3] * data[..., 3:4]
    return np.ascontiguousarray(data, dtype=np.float32)
