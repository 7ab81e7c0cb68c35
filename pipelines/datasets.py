"""Loaders for the real datasets beside the project (`../shared/datasets`) and the sample scene,
plus the zoom protocol of the benchmarks.

Every loader returns a `Dataset` of `View`s with intrinsics in the project's OpenCV pixel
convention (pixel centres at integer coordinates) and camera-to-world poses with OpenCV camera
axes (x right, y down, z forward). Each dataset's own convention is converted here, as its
README.txt states it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from calib.camera import Intrinsics

PROJECT_ROOT = Path(__file__).resolve().parents[1]
POSE_CONVENTION = "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)"


def shared_datasets_root() -> Path | None:
    """`$DMCALIB_DATASETS`, else ../shared/datasets beside the project; None when absent."""
    env = os.environ.get("DMCALIB_DATASETS")
    candidates = [Path(env)] if env else []
    candidates.append(PROJECT_ROOT.parent / "shared" / "datasets")
    for path in candidates:
        if path.is_dir():
            return path
    return None


@dataclass
class View:
    """One image with its ground-truth camera. `cam_to_world` is None where the set has no poses."""

    name: str
    path: Path
    intrinsics: Intrinsics
    cam_to_world: np.ndarray | None = None
    depth_path: Path | None = None  # metric z-depth (.npy metres or dataset-specific), if any

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "path": str(self.path),
            "intrinsics": self.intrinsics.to_dict(),
            "cam_to_world": None if self.cam_to_world is None else np.asarray(self.cam_to_world).tolist(),
        }


@dataclass
class Dataset:
    """A set of views of one scene (or, for KITTI/chessboard, unrelated views sharing a camera)."""

    name: str
    views: list[View]
    metric: bool = False
    has_poses: bool = True
    info: dict = field(default_factory=dict)

    @property
    def scene_extent(self) -> float:
        """Largest distance between two ground-truth camera centres (the error normaliser)."""
        centres = [v.cam_to_world[:3, 3] for v in self.views if v.cam_to_world is not None]
        if len(centres) < 2:
            return float("nan")
        c = np.asarray(centres)
        return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1)))

    def subset(self, indices: list[int]) -> "Dataset":
        return replace(self, views=[self.views[i] for i in indices])

    def to_json(self) -> dict:
        return {"name": self.name, "metric": self.metric, "views": [v.to_json() for v in self.views]}


def _require(root: Path | None, *parts: str) -> Path:
    if root is None:
        raise FileNotFoundError("the shared datasets folder (../shared/datasets) is absent")
    path = root.joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"{path}: dataset folder not found")
    return path


def _pose(R_c2w: np.ndarray, centre: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_c2w
    T[:3, 3] = centre
    return T


# --- individual datasets ---------------------------------------------------------------------
def _load_strecha(folder: str, name: str, root: Path | None) -> Dataset:
    """A Strecha et al. 2008 scene: per image a *.camera file with K, R (camera-to-world) and the
    centre C (metres), then width and height (the dataset's README.txt)."""
    base = _require(root or shared_datasets_root(), folder)
    views = []
    for cam_file in sorted((base / "gt_dense_cameras").glob("*.camera")):
        rows = [list(map(float, line.split())) for line in cam_file.read_text().splitlines() if line.strip()]
        K = np.array(rows[0:3])
        R = np.array(rows[4:7])
        C = np.array(rows[7])
        width, height = int(rows[8][0]), int(rows[8][1])
        image = base / "images" / cam_file.name[: -len(".camera")]
        views.append(View(image.name, image, Intrinsics.from_K(K, width, height), _pose(R, C)))
    return Dataset(name, views, metric=True)


def load_herzjesu(root: Path | None = None) -> Dataset:
    """Strecha Herz-Jesu-P8 (8 views, 3072x2048)."""
    return _load_strecha("strecha_herzjesu_p8", "herzjesu", root)


def load_castle(root: Path | None = None) -> Dataset:
    """Strecha castle-P19 (19 views of a courtyard, 3072x2048, one K for all views)."""
    return _load_strecha("strecha_castle_p19", "castle", root)


def _load_middlebury(scene: str, root: Path | None) -> Dataset:
    folder_name = {"temple": "templeSparseRing", "dino": "dinoSparseRing"}[scene]
    base = _require(root or shared_datasets_root(), "middlebury_sparse_ring", folder_name)
    par = next(base.glob("*_par.txt"))
    lines = par.read_text().split("\n")
    views = []
    for line in lines[1:]:
        parts = line.split()
        if len(parts) != 22:
            continue
        values = np.array(list(map(float, parts[1:])))
        K = values[:9].reshape(3, 3)
        R_wc = values[9:18].reshape(3, 3)
        t_wc = values[18:21]
        image = base / parts[0]
        from PIL import Image

        with Image.open(image) as im:
            width, height = im.size
        T_wc = _pose(R_wc, t_wc)
        views.append(View(image.name, image, Intrinsics.from_K(K, width, height), np.linalg.inv(T_wc)))
    return Dataset(scene, views, metric=True)


def load_temple(root: Path | None = None) -> Dataset:
    return _load_middlebury("temple", root)


def load_dino(root: Path | None = None) -> Dataset:
    return _load_middlebury("dino", root)


def load_lego(root: Path | None = None) -> Dataset:
    """NeRF lego: OpenGL camera-to-world (x right, y up, looking along -z); pixel centres at +0.5."""
    base = _require(root or shared_datasets_root(), "nerf_lego_subset")
    meta = json.loads((base / "transforms_train.json").read_text())
    views = []
    for frame in meta["frames"]:
        image = base / (frame["file_path"].lstrip("./") + ".png")
        if not image.exists():
            continue
        width = height = 800
        f = 0.5 * width / math.tan(0.5 * meta["camera_angle_x"])
        c2w = np.array(frame["transform_matrix"], dtype=np.float64)
        c2w[:3, 1:3] *= -1  # OpenGL -> OpenCV camera axes
        cam = Intrinsics(f, f, width / 2 - 0.5, height / 2 - 0.5, width, height)
        views.append(View(image.name, image, cam, c2w))
    views.sort(key=lambda v: int(v.path.stem.split("_")[1]))
    return Dataset("lego", views, metric=False)


def load_kitti(root: Path | None = None) -> Dataset:
    """KITTI object frames: K = P2[:, :3]; no poses (three unrelated frames); LiDAR depth elsewhere."""
    base = _require(root or shared_datasets_root(), "kitti_object_3frames")
    views = []
    for calib_file in sorted((base / "calib").glob("*.txt")):
        entries = {}
        for line in calib_file.read_text().splitlines():
            if ":" in line:
                key, value = line.split(":", 1)
                entries[key.strip()] = np.array(list(map(float, value.split())))
        P2 = entries["P2"].reshape(3, 4)
        image = base / "image_2" / f"{calib_file.stem}.png"
        from PIL import Image

        with Image.open(image) as im:
            width, height = im.size
        views.append(View(image.name, image, Intrinsics.from_K(P2[:, :3], width, height)))
    return Dataset("kitti", views, metric=True, has_poses=False)


def load_icl_nuim(root: Path | None = None) -> Dataset:
    """ICL-NUIM frames from Open3D's test data: trajectory.log is camera-to-world, OpenCV axes."""
    base = _require(root or shared_datasets_root(), "icl_nuim_rgbd", "open3d_testdata_5frames")
    meta = json.loads((base / "camera_primesense.json").read_text())
    K = np.array(meta["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # stored column-major
    cam = Intrinsics.from_K(K, meta["width"], meta["height"])
    lines = [line for line in (base / "trajectory.log").read_text().splitlines() if line.strip()]
    poses = [np.array([list(map(float, lines[5 * k + r].split())) for r in range(1, 5)]) for k in range(len(lines) // 5)]
    images = sorted((base / "color").glob("*.jpg"))
    views = [
        View(p.name, p, cam, poses[k], base / "depth" / f"{p.stem}.png") for k, p in enumerate(images[: len(poses)])
    ]
    return Dataset("icl_nuim", views, metric=True, info={"depth_scale": 1e-3})


def load_slambook(root: Path | None = None) -> Dataset:
    """slambook2 ICL-NUIM frames. Their K has fy < 0 (a y-flipped world); we mirror the world by
    F = diag(1, -1, 1) so that fy > 0 and poses stay proper rotations: c2w' = F c2w F."""
    from scipy.spatial.transform import Rotation

    base = _require(root or shared_datasets_root(), "icl_nuim_rgbd", "slambook2_ch12_5frames")
    cam = Intrinsics(481.2, 480.0, 319.5, 239.5, 640, 480)
    F = np.diag([1.0, -1.0, 1.0, 1.0])
    views = []
    for k, line in enumerate((base / "pose.txt").read_text().split("\n")):
        values = line.split()
        if len(values) != 7:
            continue
        t = np.array(list(map(float, values[:3])))
        R = Rotation.from_quat(list(map(float, values[3:]))).as_matrix()
        c2w = F @ _pose(R, t) @ F
        image = base / "color" / f"{k + 1}.png"
        views.append(View(image.name, image, cam, c2w, base / "depth" / f"{k + 1}.png"))
    return Dataset("slambook", views, metric=True, info={"depth_scale": 1 / 5000})


#: Widely quoted OpenCV-tutorial calibration of the chessboard set (OpenCV pixel convention).
CHESSBOARD_PUBLISHED = Intrinsics(534.0709, 534.1191, 341.5341, 232.9457, 640, 480)


def load_chessboard(root: Path | None = None) -> Dataset:
    base = _require(root or shared_datasets_root(), "opencv_chessboard_left")
    views = [View(p.name, p, CHESSBOARD_PUBLISHED) for p in sorted(base.glob("left*.jpg"))]
    return Dataset("chessboard", views, metric=False, has_poses=False, info={"pattern": (9, 6)})


def load_sceaux(root: Path | None = None) -> Dataset:
    """Sceaux castle: calibrated K.txt with c at the exact image centre W/2 (continuous) -> (W-1)/2."""
    base = _require(root or shared_datasets_root(), "exif_samples", "sceaux_castle", "images")
    K = np.loadtxt(base / "K.txt")
    views = []
    for p in sorted(base.glob("*.JPG")):
        cam = Intrinsics.from_K(K, 2832, 2128)
        views.append(View(p.name, p, Intrinsics(cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5, 2832, 2128)))
    return Dataset("sceaux", views, metric=False, has_poses=False)


def load_scene_dir(path: str | Path, name: str | None = None) -> Dataset:
    """A scene folder in the project's layout: images/ + gt/cameras.json (+ gt/depth/<stem>.npy)."""
    path = Path(path)
    gt = json.loads((path / "gt" / "cameras.json").read_text())
    views = []
    for file_name, entry in gt["images"].items():
        image = path / "images" / file_name
        depth = path / "gt" / "depth" / f"{Path(file_name).stem}.npy"
        views.append(
            View(
                file_name,
                image,
                Intrinsics.from_dict(entry["intrinsics"]),
                np.array(entry["cam_to_world"], dtype=np.float64),
                depth if depth.exists() else None,
            )
        )
    views.sort(key=lambda v: v.name)
    return Dataset(name or path.name, views, metric=gt.get("units") == "metres")


def load_toy_room(root: Path | None = None) -> Dataset:
    return load_scene_dir(PROJECT_ROOT / "data_samples" / "toy_room", "toy_room")


LOADERS: dict[str, Callable[..., Dataset]] = {
    "castle": load_castle,
    "herzjesu": load_herzjesu,
    "temple": load_temple,
    "dino": load_dino,
    "lego": load_lego,
    "kitti": load_kitti,
    "icl_nuim": load_icl_nuim,
    "slambook": load_slambook,
    "chessboard": load_chessboard,
    "sceaux": load_sceaux,
    "toy_room": load_toy_room,
}


def load_dataset(name: str) -> Dataset:
    """Load a dataset by name (see LOADERS) or from a scene folder path with gt/cameras.json."""
    key = name.lower().replace("-", "_")
    if key in LOADERS:
        return LOADERS[key]()
    path = Path(name)
    if (path / "gt" / "cameras.json").exists():
        return load_scene_dir(path)
    raise ValueError(f"unknown dataset {name!r}; known: {', '.join(LOADERS)} or a folder with gt/cameras.json")


# --- zoom protocol ---------------------------------------------------------------------------
def zoom_window(cam: Intrinsics, zoom: float, left: float, top: float) -> tuple[np.ndarray, Intrinsics]:
    """Affine map (2x3, source pixel -> zoomed pixel) and the exact new intrinsics for the window of
    size (W/zoom, H/zoom) whose top-left corner is at continuous coordinates (left, top), resized back
    to W x H. In continuous coordinates (x + 0.5) the map is x' + 0.5 = zoom * (x + 0.5 - left)."""
    A = np.array([[zoom, 0.0, zoom * (0.5 - left) - 0.5], [0.0, zoom, zoom * (0.5 - top) - 0.5]])
    new = Intrinsics(
        cam.fx * zoom,
        cam.fy * zoom,
        zoom * (cam.cx + 0.5 - left) - 0.5,
        zoom * (cam.cy + 0.5 - top) - 0.5,
        cam.width,
        cam.height,
    )
    return A, new


def zoom_dataset(
    ds: Dataset,
    out_dir: str | Path,
    mode: str = "centre",
    zmin: float = 1.0,
    zmax: float = 2.5,
    seed: int = 0,
    views: list[int] | None = None,
    max_side: int | None = None,
) -> Dataset:
    """The zoom protocol: each view independently zoomed by z ~ U[zmin, zmax] with a window of size
    1/z about the image centre (mode "centre", optical zoom) or about a uniformly random point that
    keeps the window inside the image (mode "random", cropped photos), resized back to the original
    size (after an optional downscale to `max_side`), with the exact K update. Images are written as
    PNG into out_dir; poses are unchanged."""
    import cv2

    from calib.image_io import read_image, to_uint8

    if mode not in ("centre", "center", "random"):
        raise ValueError(f"zoom mode must be 'centre' or 'random', got {mode!r}")
    rng = np.random.default_rng(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    chosen = list(range(len(ds.views))) if views is None else list(views)
    new_views = []
    zooms = {}
    for k in chosen:
        view = ds.views[k]
        rgb = read_image(view.path).rgb
        cam = view.intrinsics
        if max_side and max(cam.width, cam.height) > max_side:
            s = max_side / max(cam.width, cam.height)
            w, h = round(cam.width * s), round(cam.height * s)
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            cam = cam.resized_to(w, h)
        z = float(rng.uniform(zmin, zmax))
        win_w, win_h = cam.width / z, cam.height / z
        if mode == "random":
            left = float(rng.uniform(0, cam.width - win_w))
            top = float(rng.uniform(0, cam.height - win_h))
        else:
            left, top = (cam.width - win_w) / 2, (cam.height - win_h) / 2
        A, new_cam = zoom_window(cam, z, left, top)
        zoomed = cv2.warpAffine(rgb, A, (cam.width, cam.height), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        out_path = out_dir / f"{Path(view.name).stem}.png"
        cv2.imwrite(str(out_path), cv2.cvtColor(to_uint8(np.clip(zoomed, 0, 1)), cv2.COLOR_RGB2BGR))
        zooms[out_path.name] = {"zoom": z, "left": left, "top": top}
        new_views.append(View(out_path.name, out_path, new_cam, view.cam_to_world))
    info = dict(ds.info, zoom={"mode": mode, "zmin": zmin, "zmax": zmax, "seed": seed, "views": zooms})
    return Dataset(f"{ds.name}-zoom-{mode}", new_views, ds.metric, ds.has_poses, info)


def write_scene_dir(ds: Dataset, out_dir: str | Path, with_gt: bool = True, with_intrinsics: bool = False) -> Path:
    """Lay a dataset out as a SCENE_DIR for run_sparse_recon: images/ (symlinks to the files),
    gt/cameras.json when poses are known, and intrinsics.json (the true K, source "given") on request."""
    from pipelines._common import write_json

    out_dir = Path(out_dir)
    images = out_dir / "images"
    images.mkdir(parents=True, exist_ok=True)
    for view in ds.views:
        link = images / view.name
        if link.exists() or link.is_symlink():
            link.unlink()
        link.symlink_to(Path(view.path).resolve())
    if with_gt and ds.has_poses:
        write_json(
            out_dir / "gt" / "cameras.json",
            {
                "pose_convention": POSE_CONVENTION,
                "units": "metres" if ds.metric else "arbitrary",
                "images": {
                    v.name: {"intrinsics": v.intrinsics.to_dict(), "cam_to_world": v.cam_to_world}
                    for v in ds.views
                },
            },
        )
    if with_intrinsics:
        write_json(
            out_dir / "intrinsics.json",
            {v.name: dict(v.intrinsics.to_dict(), source="given", confidence=1.0) for v in ds.views},
        )
    return out_dir
