"""Depth maps given by the user: reading (.npy / .npz in metres, 16-bit PNG or TIFF with a
scale, float TIFF, .pfm), validation against the image, and KITTI LiDAR -> sparse depth.

Depth is z-depth along the optical axis in metres, float32, with 0 marking invalid pixels;
readers also return the (H, W) bool mask of valid pixels. NaN, inf, zero and negative values
are invalid. Integer images hold `value / depth_scale` metres: `depth_scale` = units per metre,
default 1000 (millimetres, as Kinect/Open3D/ICL-NUIM); KITTI depth PNGs use 256, TUM 5000.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

#: Integer depth images: units per metre (value / scale = metres).
DEFAULT_DEPTH_SCALE = 1000.0
DEPTH_EXTENSIONS = (".npy", ".npz", ".png", ".tif", ".tiff", ".pfm")


class DepthReadError(ValueError):
    """A depth file cannot be used; the message names the file and the problem."""


def read_depth(
    path: str | Path,
    depth_scale: float | None = None,
    expected_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Read a depth map -> (depth (H, W) float32 metres with 0 = invalid, valid (H, W) bool).

    depth_scale: units per metre for integer data (default DEFAULT_DEPTH_SCALE); float data is
        taken as metres, divided by depth_scale only when one is given explicitly.
    expected_size: (width, height) of the image the depth belongs to; a different size is an
        error (resample the depth map to the image first).
    Raises DepthReadError for missing/unreadable files, unsupported formats, 8-bit or colour
    images, wrong sizes and maps without any valid pixel.
    """
    path = Path(path)
    if not path.is_file():
        raise DepthReadError(f"{path}: depth file does not exist")
    if path.stat().st_size == 0:
        raise DepthReadError(f"{path}: depth file is empty")
    suffix = path.suffix.lower()
    if suffix not in DEPTH_EXTENSIONS:
        raise DepthReadError(f"{path}: unsupported depth format {suffix!r}; use one of {', '.join(DEPTH_EXTENSIONS)}")
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        raise DepthReadError(f"{path}: depth scale must be positive, got {depth_scale}")
    try:
        if suffix == ".npy":
            raw = np.load(path, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                key = "depth" if "depth" in z.files else (z.files[0] if z.files else None)
                if key is None:
                    raise DepthReadError(f"{path}: the .npz holds no array")
                raw = z[key]
        elif suffix == ".pfm":
            raw = read_pfm(path)
        else:
            raw = _read_depth_image(path)
    except DepthReadError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise DepthReadError(f"{path}: cannot read depth ({exc})") from None
    raw = np.asarray(raw)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise DepthReadError(f"{path}: a depth map must be a single-channel (H, W) array, got shape {raw.shape}")
    if raw.dtype == bool or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise DepthReadError(f"{path}: unsupported depth data type {raw.dtype}")
    if np.issubdtype(raw.dtype, np.integer):
        scale = DEFAULT_DEPTH_SCALE if depth_scale is None else float(depth_scale)
        depth = raw.astype(np.float64) / scale
    else:
        depth = raw.astype(np.float64)
        if depth_scale is not None:
            depth = depth / float(depth_scale)
    try:
        return validate_depth(depth, expected_size)
    except ValueError as exc:
        raise DepthReadError(f"{path}: {exc}") from None


def validate_depth(depth: np.ndarray, expected_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) depth in metres -> (float32 depth with invalid pixels set to 0, valid mask).

    NaN, inf, zero and negative values are invalid; a size different from expected_size
    (width, height) and a map with no valid pixel raise ValueError."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty (H, W) array, got shape {d.shape}")
    H, W = d.shape
    if expected_size is not None and (W, H) != tuple(int(v) for v in expected_size):
        raise ValueError(
            f"depth map is {W}x{H} but the image is {expected_size[0]}x{expected_size[1]}; "
            "it must have the image's size (resample it first)"
        )
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    bad = d.size - int(valid.sum())
    if not valid.any():
        raise ValueError("the depth map has no valid pixel (all zero, negative, NaN or inf)")
    if bad:
        logger.info("depth: %d of %d pixels are invalid (zero, negative, NaN or inf)", bad, d.size)
    out = np.where(valid, d, 0.0).astype(np.float32)
    valid &= out > 0  # values below float32's range underflow to 0
    return out, valid


def _read_depth_image(path: Path) -> np.ndarray:
    """Raw values of a single-channel 16/32-bit integer or float image (no rescaling)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            mode = im.mode
            if mode in ("L", "P", "1", "LA"):
                raise DepthReadError(
                    f"{path}: an 8-bit image cannot hold metric depth; use a 16-bit PNG, .npy or .pfm"
                )
            if mode in ("RGB", "RGBA", "CMYK", "YCbCr"):
                raise DepthReadError(f"{path}: a colour image is not a depth map (expected one 16-bit channel)")
            im.load()
            arr = np.asarray(im)
    except UnidentifiedImageError:
        raise DepthReadError(f"{path}: not a readable image") from None
    if mode.startswith("I;16"):
        arr = arr.astype(np.uint16)
    return arr


def read_pfm(path: str | Path) -> np.ndarray:
    """Portable float map -> (H, W) or (H, W, 3) float32, top row first.
    Header: 'Pf' (grey) or 'PF' (colour), 'W H', scale (negative = little-endian); rows bottom-up."""
    path = Path(path)
    with open(path, "rb") as fh:
        kind = fh.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise DepthReadError(f"{path}: not a PFM file (header {kind[:10]!r})")
        dims = fh.readline()
        while dims.strip().startswith(b"#"):
            dims = fh.readline()
        m = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", dims)
        if not m:
            raise DepthReadError(f"{path}: malformed PFM size line {dims[:40]!r}")
        W, H = int(m.group(1)), int(m.group(2))
        try:
            scale = float(fh.readline().strip())
        except ValueError:
            raise DepthReadError(f"{path}: malformed PFM scale line") from None
        channels = 3 if kind == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        count = W * H * channels
        data = np.frombuffer(fh.read(count * 4), dtype=dtype)
    if data.size != count:
        raise DepthReadError(f"{path}: truncated PFM ({data.size} of {count} values)")
    shape = (H, W, 3) if channels == 3 else (H, W)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | Path, array: np.ndarray) -> Path:
    """Write an (H, W) float array as a little-endian greyscale PFM."""
    path = Path(path)
    a = np.asarray(array, dtype="<f4")
    if a.ndim != 2:
        raise ValueError("write_pfm takes an (H, W) array")
    H, W = a.shape
    with open(path, "wb") as fh:
        fh.write(f"Pf\n{W} {H}\n-1.0\n".encode("ascii"))
        fh.write(np.flipud(a).tobytes())
    return path


# --------------------------------------------------------------------------------------------
# KITTI
# --------------------------------------------------------------------------------------------


def read_kitti_calib(calib_txt: str | Path) -> dict[str, np.ndarray]:
    """KITTI object calibration file -> {"P0".."P3": 3x4, "R0_rect": 3x3, "Tr_velo_to_cam": 3x4, ...}."""
    out: dict[str, np.ndarray] = {}
    for line in Path(calib_txt).read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        nums = np.array([float(v) for v in values.split()])
        if nums.size == 12:
            out[key.strip()] = nums.reshape(3, 4)
        elif nums.size == 9:
            out[key.strip()] = nums.reshape(3, 3)
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if key not in out:
            raise DepthReadError(f"{calib_txt}: KITTI calibration lacks {key}")
    return out


def kitti_lidar_points(
    velo_bin: str | Path, calib_txt: str | Path, image_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velodyne scan projected into image_2 -> (uv (N, 2) float64 pixels, OpenCV convention;
    depth (N,) metres; points (N, 3) in the rectified camera-0 frame), for the points with
    z > 0 that land inside the image of shape (H, W).

    X_cam = R0_rect (4x4) @ Tr_velo_to_cam (4x4) @ [x y z 1]; uv = P2 @ X_cam; depth = (P2 @ X_cam)[2].
    """
    calib = read_kitti_calib(calib_txt)
    scan = np.fromfile(str(velo_bin), dtype=np.float32)
    if scan.size % 4:
        raise DepthReadError(f"{velo_bin}: not a KITTI Velodyne scan (float32 x, y, z, reflectance)")
    xyz = scan.reshape(-1, 4)[:, :3].astype(np.float64)
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"]
    Tv = np.eye(4)
    Tv[:3, :4] = calib["Tr_velo_to_cam"]
    X = (R0 @ Tv @ np.c_[xyz, np.ones(len(xyz))].T).T  # (N, 4) rectified camera-0 frame
    proj = (calib["P2"] @ X.T).T
    z = proj[:, 2]
    H, W = image_shape
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj[:, :2] / z[:, None]
    keep = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
    return uv[keep], z[keep], X[keep, :3]


def kitti_lidar_depth(velo_bin: str | Path, calib_txt: str | Path, image_shape: tuple[int, int]) -> np.ndarray:
    """Sparse (H, W) float32 depth of image_2 from the Velodyne scan (metres, 0 = no point);
    each point goes to its nearest pixel, the nearest point wins where several land."""
    uv, z, _ = kitti_lidar_points(velo_bin, calib_txt, image_shape)
    H, W = image_shape
    u = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, H - 1)
    depth = np.full(H * W, np.inf)
    np.minimum.at(depth, v * W + u, z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(H, W).astype(np.float32)
