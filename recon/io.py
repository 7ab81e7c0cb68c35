"""Writers for reconstruction outputs: coloured binary PLY point clouds, GLB scenes, cameras.json,
per-view depth maps.

- PLY: binary little-endian, vertex properties x, y, z (float32), optional nx, ny, nz (float32),
  red, green, blue (uchar) - the layout MeshLab, Open3D and CloudCompare read with colours.
- GLB: glTF 2.0 binary via trimesh. glTF is y-up with cameras looking along -z (OpenGL axes);
  our world frame uses OpenCV axes, so the scene is written with the axis flip diag(1, -1, -1)
  applied (what DUSt3R's demo does); cameras are drawn as small line frusta.
- cameras.json: the team format {"pose_convention", "units", "images": {name: {"intrinsics",
  "source", "cam_to_world"}}, "skipped": {name: reason}}; poses camera-to-world 4x4, OpenCV axes.
- depth: `<stem>.npy` float32 z-depth (0 = invalid) and `<stem>.png`, a colour visualisation
  (near = bright), both at the working resolution of the scene.

All writers go through a temporary file + rename, so an interrupted write leaves no torn file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from calib.camera import Intrinsics

POSE_CONVENTION = "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)"
#: OpenCV camera/world axes -> glTF / OpenGL axes (y up, z towards the viewer).
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@contextlib.contextmanager
def _atomic_path(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary readable files
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _colors_u8(colors: np.ndarray | None, n: int) -> np.ndarray:
    if colors is None:
        return np.full((n, 3), 200, np.uint8)
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise ValueError(f"colors must be ({n}, 3), got {c.shape}")
    if c.dtype != np.uint8:
        c = np.clip(np.round(c.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return c


def write_ply(
    path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None
) -> Path:
    """Binary little-endian PLY of an (N, 3) point cloud; colors (N, 3) uint8 or float in [0, 1]
    become red/green/blue uchar vertex properties; optional (N, 3) normals nx/ny/nz."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = pts.shape[0]
    cols = _colors_u8(colors, n)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        if nrm.shape[0] != n:
            raise ValueError("normals must have one row per point")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(n, dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if normals is not None:
        data["nx"], data["ny"], data["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    data["red"], data["green"], data["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    props = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by dmcalib-recon",
              f"element vertex {n}"]
    header += [f"property {props[t]} {name}" for name, t in fields]
    header.append("end_header")
    with _atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(data.tobytes())
    return path


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY vertex element written by `write_ply` (or any PLY with
    float/uchar vertex properties) -> {"points", "colors" (uint8, if present), "normals" (if present)}."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    n = 0
    fields = []
    types = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4"}
    in_vertex = False
    for line in lines:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts and parts[0] == "element":
            in_vertex = False
        elif in_vertex and parts[0] == "property":
            fields.append((parts[2], types[parts[1]]))
    data = np.frombuffer(raw, dtype=fields, count=n, offset=end)
    out = {"points": np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float32)}
    names = {f for f, _ in fields}
    if {"red", "green", "blue"} <= names:
        out["colors"] = np.stack([data["red"], data["green"], data["blue"]], 1).astype(np.uint8)
    if {"nx", "ny", "nz"} <= names:
        out["normals"] = np.stack([data["nx"], data["ny"], data["nz"]], 1).astype(np.float32)
    return out


def camera_frustum_lines(c2w: np.ndarray, intr: Intrinsics, size: float) -> np.ndarray:
    """(16, 2, 3) line segments of a camera frustum (apex + image rectangle at depth `size`),
    world frame."""
    w, h = intr.width, intr.height
    corners = intr.unproject(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]), size)
    T = np.asarray(c2w)
    cw = corners @ T[:3, :3].T + T[:3, 3]
    apex = T[:3, 3]
    segs = [(apex, c) for c in cw] + [(cw[k], cw[(k + 1) % 4]) for k in range(4)]
    # a short "up" tick marks the top edge
    top_mid = 0.5 * (cw[0] + cw[1])
    up = -T[:3, 1] * 0.15 * size
    segs.append((top_mid, top_mid + up))
    return np.array(segs)


def write_glb(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    cameras: Sequence[tuple[np.ndarray, Intrinsics]] | None = None,
    camera_size: float | None = None,
) -> Path:
    """GLB scene: the coloured point cloud and optional camera frusta, converted to glTF axes."""
    import trimesh

    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = _colors_u8(colors, len(pts))
    flip = OPENCV_TO_OPENGL[:3, :3]
    scene = trimesh.Scene()
    if len(pts):
        rgba = np.concatenate([cols, np.full((len(pts), 1), 255, np.uint8)], 1)
        scene.add_geometry(trimesh.PointCloud(pts @ flip.T, colors=rgba), geom_name="points")
    if cameras:
        centres = np.array([np.asarray(T)[:3, 3] for T, _ in cameras])
        if camera_size is None:
            spread = np.linalg.norm(centres - centres.mean(0), axis=1).max() if len(centres) > 1 else 0.0
            camera_size = 0.1 * spread if spread > 0 else 0.1
        for k, (T, intr) in enumerate(cameras):
            segs = camera_frustum_lines(T, intr, camera_size) @ flip.T
            path3d = trimesh.load_path(segs)
            scene.add_geometry(path3d, geom_name=f"camera_{k}")
    with _atomic_path(path) as tmp:
        data = scene.export(file_type="glb")
        Path(tmp).write_bytes(data)
    return path


def cameras_json(
    names: Sequence[str],
    intrinsics: Sequence[Intrinsics],
    cam_to_world: Sequence[np.ndarray],
    sources: Sequence[str] | None = None,
    metric: bool = False,
    skipped: Mapping[str, str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The cameras.json document (team format; intrinsics at each image's own resolution)."""
    images = {}
    for k, name in enumerate(names):
        entry: dict[str, Any] = {"intrinsics": intrinsics[k].to_dict()}
        if sources is not None:
            entry["source"] = sources[k]
        entry["cam_to_world"] = np.asarray(cam_to_world[k], dtype=np.float64).tolist()
        images[name] = entry
    doc: dict[str, Any] = {
        "pose_convention": POSE_CONVENTION,
        "units": "metres" if metric else "arbitrary",
        "images": images,
        "skipped": dict(skipped or {}),
    }
    if extra:
        doc.update(extra)
    return doc


def read_cameras_json(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Intrinsics]]:
    """-> ({name: camera-to-world 4x4}, {name: Intrinsics}) from a cameras.json (ours or gt/)."""
    import json

    doc = json.loads(Path(path).read_text())
    poses, cams = {}, {}
    for name, entry in doc["images"].items():
        poses[name] = np.asarray(entry["cam_to_world"], dtype=np.float64)
        cams[name] = Intrinsics.from_dict(entry["intrinsics"])
    return poses, cams


def depth_to_color(depth: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) uint8 RGB visualisation (inverse depth, turbo-like colormap,
    robust 2-98 % range; invalid pixels black)."""
    import cv2

    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    out = np.zeros(d.shape + (3,), np.uint8)
    if not ok.any():
        return out
    inv = np.zeros_like(d)
    inv[ok] = 1.0 / d[ok]
    lo, hi = np.percentile(inv[ok], [2, 98])
    x = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap(np.round(x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out = bgr[..., ::-1].copy()
    out[~ok] = 0
    return out


def write_depth(out_dir: str | Path, stem: str, depth: np.ndarray) -> tuple[Path, Path]:
    """`<stem>.npy` (float32 z-depth, 0 = invalid) and `<stem>.png` (visualisation)."""
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    d[d < 0] = 0.0
    npy = out_dir / f"{stem}.npy"
    png = out_dir / f"{stem}.png"
    with _atomic_path(npy) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, d)
    with _atomic_path(png) as tmp:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(depth_to_color(d), cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"could not encode {png}")
        Path(tmp).write_bytes(buf.tobytes())
    return npy, png


def to_jsonable(obj: Any) -> Any:
    """Convert numpy types, dataclasses with to_json(), Paths and containers for json.dump."""
    if hasattr(obj, "to_json") and callable(obj.to_json):
        return to_jsonable(obj.to_json())
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON atomically (temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(to_jsonable(data), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path
