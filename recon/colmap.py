"""COLMAP interop through pycolmap: export of our scenes as COLMAP models, and pycolmap's own
incremental SfM as the peer / pseudo ground truth.

Conventions: our poses are camera-to-world 4x4 (OpenCV axes); COLMAP stores `cam_from_world`
(world-to-camera) and puts pixel centres at +0.5, which `Intrinsics.to_pycolmap` handles.
pycolmap is imported inside the functions (it is heavy).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics
from recon.pycolmap_bridge import (
    c2w_from_rigid,
    image_cam_from_world,
    pycolmap_log_level,
    quiet_pycolmap,
    rigid_from_c2w,
)

logger = logging.getLogger(__name__)

CAMERA_MODES = ("per_image", "single", "auto")


def scene_to_reconstruction(
    names: Sequence[str],
    cam_to_world: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    observations: Sequence[Sequence[tuple[int, float, float]]] | None = None,
):
    """A pycolmap.Reconstruction with one PINHOLE camera per image.

    names / cam_to_world / intrinsics: per image (intrinsics in OpenCV pixels at the image's
    resolution). points: (N, 3) world points; colors: (N, 3) uint8; observations: per point a list
    of (image index, u, v) in OpenCV pixels of that image's intrinsics (may be empty lists; a point
    without observations is still written, with an empty track).
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    n = len(names)
    keypoints: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    obs_index: list[list[tuple[int, int]]] = []
    if points is not None and observations is not None:
        for obs in observations:
            entries = []
            for k, u, v in obs:
                keypoints[k].append((u + COLMAP_PIXEL_OFFSET, v + COLMAP_PIXEL_OFFSET))
                entries.append((k, len(keypoints[k]) - 1))
            obs_index.append(entries)
    for k in range(n):
        cam = intrinsics[k].to_pycolmap(camera_id=k + 1)
        rec.add_camera_with_trivial_rig(cam)
        kp = np.asarray(keypoints[k], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=str(names[k]), keypoints=kp, camera_id=k + 1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, rigid_from_c2w(cam_to_world[k]))
    if points is not None and len(points):
        cols = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
        for p in range(len(points)):
            elements = [pycolmap.TrackElement(k + 1, idx) for k, idx in obs_index[p]] if obs_index else []
            rec.add_point3D(np.asarray(points[p], np.float64), pycolmap.Track(elements), cols[p])
    return rec


def write_colmap_model(rec, out_dir: str | Path, text: bool = False) -> Path:
    """Write cameras / images / points3D (binary, or text with `text=True`) into out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(out_dir))
    else:
        rec.write(str(out_dir))
    return out_dir


def read_colmap_model(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Intrinsics]]:
    """Read a COLMAP model folder -> ({name: camera-to-world 4x4}, {name: Intrinsics}) of the
    registered images."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(path))
    return _poses_of(rec)


def _poses_of(rec) -> tuple[dict[str, np.ndarray], dict[str, Intrinsics]]:
    poses, cams = {}, {}
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        poses[image.name] = c2w_from_rigid(image_cam_from_world(image))
        cams[image.name] = Intrinsics.from_pycolmap(rec.camera(image.camera_id))
    return poses, cams


@dataclass
class PycolmapResult:
    """pycolmap incremental SfM outcome. `cam_to_world` / `intrinsics` hold the registered images of
    the largest model (poses camera-to-world, OpenCV axes; intrinsics in OpenCV pixels, distortion
    parameters dropped); `registered` their names; `models` the number of models found."""

    image_names: list[str]
    cam_to_world: dict[str, np.ndarray] = field(default_factory=dict)
    intrinsics: dict[str, Intrinsics] = field(default_factory=dict)
    registered: list[str] = field(default_factory=list)
    num_points: int = 0
    models: int = 0
    mean_reprojection_error: float = float("nan")
    seconds: float = 0.0
    message: str = ""
    reconstruction: Any = None

    @property
    def ok(self) -> bool:
        return len(self.registered) >= 2

    def to_json(self) -> dict[str, Any]:
        return {
            "image_names": self.image_names,
            "registered": self.registered,
            "models": self.models,
            "num_points": self.num_points,
            "mean_reprojection_error": self.mean_reprojection_error,
            "seconds": self.seconds,
            "message": self.message,
            "cam_to_world": {k: v.tolist() for k, v in self.cam_to_world.items()},
            "intrinsics": {k: v.to_dict() for k, v in self.intrinsics.items()},
        }


def run_pycolmap_sfm(
    image_paths: Sequence[str | Path],
    camera_mode: str = "per_image",
    known_intrinsics: Sequence[Intrinsics | None] | None = None,
    work_dir: str | Path | None = None,
    max_image_size: int = 1600,
    max_num_features: int = 8192,
    num_threads: int = 1,
    seed: int = 0,
    mapping_threads: int | None = None,
) -> PycolmapResult:
    """pycolmap feature extraction + exhaustive matching + incremental mapping on the given images.

    camera_mode: "per_image" (one camera per image; the benchmark setting), "single" or "auto".
    known_intrinsics: per image an Intrinsics (at the image's full resolution) or None; given ones
    are written as PINHOLE cameras with a prior focal length and held FIXED during mapping
    (focal, principal point and extra parameters are not refined), so pycolmap uses them exactly.
    num_threads: extraction and matching (-1: all cores); mapping_threads: the incremental
    mapping, default the same. One thread (the default) makes the result repeat exactly: with
    several, pycolmap's matching verifies each pair with whichever thread's random generator is
    free, so the verified matches, and with them the model, change from run to run (castle-P19,
    5 centred views at 768 px: one run in three registered 3 views instead of 5), and the threaded
    extraction moves the camera-to-world entries by up to 5e-4 as well. -1 is faster and not
    repeatable.
    Images whose names collide are linked into a temporary folder under unique names.
    """
    import pycolmap

    quiet_pycolmap()
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got {camera_mode!r}")
    paths = [Path(p) for p in image_paths]
    if known_intrinsics is not None and len(known_intrinsics) != len(paths):
        raise ValueError("known_intrinsics must have one entry (or None) per image")
    t0 = time.perf_counter()
    own_tmp = work_dir is None
    work = Path(tempfile.mkdtemp(prefix="pycolmap_")) if own_tmp else Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    names = [p.name for p in paths]
    try:
        image_dir = work / "images"
        image_dir.mkdir(exist_ok=True)
        link_names = []
        for k, p in enumerate(paths):
            name = p.name if names.count(p.name) == 1 else f"{k:04d}_{p.name}"
            link = image_dir / name
            if link.is_symlink() or link.exists():
                link.unlink()
            os.symlink(p.resolve(), link)
            link_names.append(name)
        db_path = work / "database.db"
        if db_path.exists():
            db_path.unlink()
        mode = {"per_image": pycolmap.CameraMode.PER_IMAGE, "single": pycolmap.CameraMode.SINGLE,
                "auto": pycolmap.CameraMode.AUTO}[camera_mode]
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = int(max_image_size)
        extraction.num_threads = int(num_threads)
        extraction.sift.max_num_features = int(max_num_features)
        reader = pycolmap.ImageReaderOptions()
        fixed = known_intrinsics is not None and all(k is not None for k in known_intrinsics)
        if fixed:
            reader.camera_model = "PINHOLE"
        pycolmap.extract_features(db_path, image_dir, image_names=link_names, camera_mode=mode,
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
        if known_intrinsics is not None:
            _write_known_cameras(db_path, link_names, known_intrinsics)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = int(num_threads)
        pycolmap.match_exhaustive(db_path, matching_options=matching, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = int(num_threads if mapping_threads is None else mapping_threads)
        opts.random_seed = int(seed)
        if fixed:
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            opts.mapper.abs_pose_refine_focal_length = False
            opts.mapper.abs_pose_refine_extra_params = False
        out_dir = work / "sparse"
        out_dir.mkdir(exist_ok=True)
        with pycolmap_log_level(3):  # "no model" is reported below, not as a glog line on stderr
            models = pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=opts)
        result = PycolmapResult(names, models=len(models), seconds=time.perf_counter() - t0)
        if not models:
            result.message = "pycolmap found no model"
            return result
        best = max(models.values(), key=lambda r: r.num_reg_images())
        poses, cams = _poses_of(best)
        back = dict(zip(link_names, names))
        result.cam_to_world = {back[k]: v for k, v in poses.items()}
        result.intrinsics = {back[k]: v for k, v in cams.items()}
        result.registered = [n for n, ln in zip(names, link_names) if ln in poses]
        result.num_points = int(best.num_points3D())
        result.mean_reprojection_error = float(best.compute_mean_reprojection_error())
        result.reconstruction = best
        result.seconds = time.perf_counter() - t0
        return result
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)


def _write_known_cameras(db_path: Path, link_names: list[str], known: Sequence[Intrinsics | None]) -> None:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        by_name = {img.name: img for img in db.read_all_images()}
        for name, intr in zip(link_names, known):
            if intr is None or name not in by_name:
                continue
            cam = db.read_camera(by_name[name].camera_id)
            if (cam.width, cam.height) != (intr.width, intr.height):
                intr = intr.resized_to(cam.width, cam.height)
            new = intr.to_pycolmap(camera_id=cam.camera_id)
            new.has_prior_focal_length = True
            db.update_camera(new)
    finally:
        db.close()
