"""`run_sparse_recon SCENE_DIR [-o OUT]` - the main job: calibrate -> pairwise pointmaps -> global
alignment (intrinsics fixed) -> bundle-adjustment refinement (intrinsics fixed) -> outputs.

SCENE_DIR holds images (directly or in `images/`), optionally `intrinsics.json` (known cameras,
the `calibrate` output format) and `gt/` (ground truth: `gt/cameras.json`, `gt/depth/<stem>.npy`)
used only for the report. OUT (default `./out/<scene name>`) receives:
  cameras.json   per reconstructed image: intrinsics (at the image's own resolution), their
                 source, camera-to-world pose (OpenCV axes); skipped images with the reason
  colmap/        COLMAP binary model (cameras.bin, images.bin, points3D.bin; PINHOLE cameras)
  points.ply     coloured, confidence- and multi-view-consistency-filtered point cloud
  depth/         per view `<stem>.npy` (float32 z-depth at the alignment resolution) + `<stem>.png`
  mesh.ply, mesh.glb   (``--mesh bini|poisson``; when the mesh module is available)
  scene.glb      point cloud + camera frusta (glTF axes)
  report.md, report.json, cameras.png   (errors against gt/ when present)
Resolutions: features, matching and dense stereo run at the working resolution (`--max-side`,
default 1024 px long side); the pointmaps handed to the global alignment and the output depth
maps are at the alignment resolution (`--align-side`, default 512 px).
Everything is written to a temporary folder first and renamed at the end, so an interrupted run
leaves no partial output. Exit status: 0 on success, 2 when no reconstruction is possible.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics
from pipelines._common import UserError, atomic_output_dir, cli_entry, setup_logging, write_json
from pipelines.report import report_markdown

logger = logging.getLogger("pipelines.run_sparse_recon")

CALIB_METHODS = ("auto", "exif", "multiview", "vanishing", "prior")
#: `--graph auto` with more views than recon.pairs' complete-graph limit (12) and at most this
#: many: every pair is matched and verified, and dense pointmaps are computed for each view's
#: DENSE_PARTNERS_PER_VIEW strongest partners plus a spanning tree (the rest feed the refinement).
MATCH_ALL_MAX_VIEWS = 30
DENSE_PARTNERS_PER_VIEW = 4
POINTMAP_METHODS = ("stereo", "depth", "dust3r")
MESH_METHODS = ("bini", "poisson", "none")


@dataclass
class ReconOptions:
    """Settings of one reconstruction (the command-line options)."""

    calib_method: str = "auto"
    intrinsics_file: Path | None = None
    pointmaps: str = "stereo"
    depth_dir: Path | None = None
    graph: str = "auto"
    mesh: str = "bini"
    max_side: int = 1024
    align_side: int = 512
    optimize_focal: bool = False
    refine: bool = True
    align_iters: int | None = None  # None: 10 with refinement (it only initialises the BA), else 60
    device: str = "cpu"
    torch_threads: int | None = 1  # intra-op threads of the alignment; None = torch's default
    progress: bool = True
    seed: int = 0

    def to_json(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}


@dataclass
class InputView:
    """A readable input image with its intrinsics at full resolution."""

    name: str
    path: Path
    rgb: np.ndarray
    intrinsics: Intrinsics | None = None
    source: str = ""
    confidence: float = float("nan")
    depth: np.ndarray | None = None


@dataclass
class ReconResult:
    """Everything a reconstruction produced (in memory)."""

    views: list[InputView]  # usable inputs, index = view index of pairs / features
    recon_idx: list[int]  # indices (into views) of the reconstructed views, input order
    cam_to_world: list[np.ndarray]  # per reconstructed view (refined when refinement ran)
    scene: Any  # recon.scene.Scene at the alignment resolution, poses = cam_to_world
    pointmaps: Any  # recon.pointmaps.PointmapSet
    refine: Any  # recon.refine.RefineResult | None
    skipped: dict[str, str]
    pairs: list[tuple[int, int]]
    timings: dict[str, float] = field(default_factory=dict)
    align_images: list[np.ndarray] = field(default_factory=list)  # per reconstructed view
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [self.views[k].name for k in self.recon_idx]


# ------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------
def collect_images(scene_dir: Path) -> tuple[list[Path], list[str]]:
    """Image files of SCENE_DIR (or SCENE_DIR/images) and the names of ignored other files."""
    from calib.image_io import is_image_file

    if not scene_dir.exists():
        raise UserError(f"{scene_dir}: scene folder does not exist")
    if not scene_dir.is_dir():
        raise UserError(f"{scene_dir}: not a folder (give the folder that holds the images)")
    folder = scene_dir / "images" if (scene_dir / "images").is_dir() else scene_dir
    images, ignored = [], []
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.is_dir():
            continue
        if p.name in ("intrinsics.json",) and folder == scene_dir:
            continue
        (images if is_image_file(p) else ignored).append(p)
    return images, [p.name for p in ignored]


def read_views(paths: Sequence[Path], skipped: dict[str, str]) -> list[InputView]:
    """Read every image; unreadable ones and exact duplicates go to `skipped` with the reason."""
    from calib.image_io import ImageReadError, read_image

    views: list[InputView] = []
    seen: dict[str, str] = {}
    for p in paths:
        try:
            img = read_image(p)
        except ImageReadError as exc:
            skipped[p.name] = f"unreadable: {exc}"
            logger.warning("skipping %s", exc)
            continue
        digest = hashlib.sha1(img.uint8().tobytes() + str(img.rgb.shape).encode()).hexdigest()
        if digest in seen:
            skipped[p.name] = f"duplicate of {seen[digest]} (identical pixels)"
            logger.warning("skipping %s: duplicate of %s", p.name, seen[digest])
            continue
        seen[digest] = p.name
        views.append(InputView(p.name, p, img.rgb))
    return views


def load_intrinsics_file(path: Path) -> dict[str, dict[str, Any]]:
    """{image name: {"intrinsics": Intrinsics, "source": str, "confidence": float}}."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: intrinsics file does not exist") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(doc, dict) and "images" in doc and isinstance(doc["images"], dict):
        doc = {k: v.get("intrinsics", v) | {"source": v.get("source", "given")} for k, v in doc["images"].items()}
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected an object {{image name: intrinsics}}")
    out = {}
    for name, entry in doc.items():
        try:
            cam = Intrinsics.from_dict(entry)
        except (ValueError, TypeError, KeyError) as exc:
            raise UserError(f"{path}: entry {name!r}: {exc}") from None
        out[name] = {"intrinsics": cam, "source": str(entry.get("source", "given")),
                     "confidence": float(entry.get("confidence", 1.0))}
    return out


def _fit_to_image(cam: Intrinsics, width: int, height: int, name: str) -> Intrinsics:
    if (cam.width, cam.height) == (width, height):
        return cam
    if abs(cam.width / cam.height - width / height) < 0.01 * width / height:
        logger.info("%s: intrinsics given for %dx%d, image is %dx%d; rescaled", name, cam.width, cam.height,
                    width, height)
        return cam.resized_to(width, height)
    raise ValueError(f"intrinsics are for a {cam.width}x{cam.height} image but the image is {width}x{height}")


def resolve_intrinsics(views: list[InputView], scene_dir: Path | None, opts: ReconOptions,
                       skipped: dict[str, str]) -> list[InputView]:
    """Fill each view's intrinsics from the intrinsics file (given, or SCENE_DIR/intrinsics.json),
    else from `calib.calibrate(method=opts.calib_method)`. Views that cannot get any are skipped."""
    known: dict[str, dict[str, Any]] = {}
    file = opts.intrinsics_file
    if file is None and scene_dir is not None and (scene_dir / "intrinsics.json").is_file():
        file = scene_dir / "intrinsics.json"
    if file is not None:
        known = load_intrinsics_file(Path(file))
        logger.info("intrinsics from %s (%d entries)", file, len(known))
    todo = []
    for v in views:
        h, w = v.rgb.shape[:2]
        entry = known.get(v.name) or known.get(Path(v.name).stem)
        if entry is None:
            todo.append(v)
            continue
        try:
            v.intrinsics = _fit_to_image(entry["intrinsics"], w, h, v.name)
        except ValueError as exc:
            raise UserError(f"{file}: {v.name}: {exc}") from None
        v.source, v.confidence = entry["source"], entry["confidence"]
    if todo:
        # calibrate every image; those with given intrinsics anchor the multi-view estimate
        anchors = {v.name: v.intrinsics for v in views if v.intrinsics is not None}
        try:
            from calib import calibrate

            if anchors:
                all_res = calibrate([v.path for v in views], method=opts.calib_method, known=anchors)
                by_name = {v.name: r for v, r in zip(views, all_res)}
                results = [by_name[v.name] for v in todo]
            else:
                results = calibrate([v.path for v in todo], method=opts.calib_method)
        except (ImportError, ModuleNotFoundError) as exc:
            raise UserError(
                f"no intrinsics for {len(todo)} image(s) and the calibration module is not available ({exc}); "
                "give them in intrinsics.json (see `calibrate`)") from None
        logger.info("calibrated %d image(s) with method %s: %s", len(todo), opts.calib_method,
                    ", ".join(f"{v.name}={getattr(r, 'source', '?')}" for v, r in zip(todo, results)))
        for v, res in zip(todo, results):
            cam = getattr(res, "intrinsics", None)
            if cam is None:
                skipped[v.name] = f"calibration failed ({getattr(res, 'source', 'no estimate')})"
                continue
            h, w = v.rgb.shape[:2]
            try:
                v.intrinsics = _fit_to_image(cam, w, h, v.name)
            except ValueError as exc:
                skipped[v.name] = f"calibration returned unusable intrinsics: {exc}"
                continue
            v.source = str(getattr(res, "source", opts.calib_method))
            v.confidence = float(getattr(res, "confidence", float("nan")))
    return [v for v in views if v.intrinsics is not None]


def load_depths(views: list[InputView], depth_dir: Path) -> None:
    """Attach `<stem>.npy` metric depth maps (or any format depth.io reads) from depth_dir."""
    for v in views:
        stem = Path(v.name).stem
        cands = [depth_dir / f"{stem}{ext}" for ext in (".npy", ".pfm", ".png", ".exr")]
        path = next((c for c in cands if c.exists()), None)
        if path is None:
            raise UserError(f"{depth_dir}: no depth map for {v.name} (expected {stem}.npy)")
        if path.suffix == ".npy":
            d = np.load(path, allow_pickle=False).astype(np.float32)
        else:
            try:
                from depth.io import read_depth  # type: ignore[attr-defined]
            except ImportError:
                raise UserError(f"{path}: only .npy depth maps are supported here") from None
            d = np.asarray(read_depth(path), np.float32)
        if d.ndim != 2:
            raise UserError(f"{path}: depth must be a 2-D array, got shape {d.shape}")
        h, w = v.rgb.shape[:2]
        if abs(d.shape[1] / d.shape[0] - w / h) > 0.01 * w / h:
            raise UserError(f"{path}: depth map {d.shape[1]}x{d.shape[0]} does not match image {w}x{h}")
        v.depth = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


# ------------------------------------------------------------------------------------------
# reconstruction
# ------------------------------------------------------------------------------------------
def _components(n: int, edges: Sequence[tuple[int, int]]) -> list[list[int]]:
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for k in range(n):
        groups.setdefault(find(k), []).append(k)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def reconstruct(views: list[InputView], opts: ReconOptions, skipped: dict[str, str] | None = None) -> ReconResult:
    """Run pointmaps -> global alignment -> refinement on views that carry intrinsics.
    Raises UserError when no reconstruction is possible (fewer than two views linked by a pair)."""
    import cv2

    from recon.pairs import AUTO_COMPLETE_MAX_VIEWS, make_pairs
    from recon.pointmaps import StereoOptions, align_intrinsics, compute_pointmaps, prepare_view
    from recon.refine import depth_scale_corrections, refine_poses

    skipped = {} if skipped is None else skipped
    timings: dict[str, float] = {}
    if opts.pointmaps not in POINTMAP_METHODS:
        raise UserError(f"unknown --pointmaps {opts.pointmaps!r}; choose {', '.join(POINTMAP_METHODS)}")
    if opts.pointmaps == "dust3r":
        raise UserError("--pointmaps dust3r is not available yet (it comes with the DUSt3R issue); "
                        "use --pointmaps stereo (default) or depth")
    if len(views) < 2:
        names = ", ".join(v.name for v in views) or "none"
        raise UserError(f"no reconstruction possible: need at least two usable images, got {len(views)} ({names})"
                        + (f"; skipped: {skipped}" if skipped else ""))
    t0 = time.perf_counter()
    work = [prepare_view(v.name, v.rgb, v.intrinsics, opts.max_side, depth=v.depth) for v in views]
    timings["prepare_s"] = time.perf_counter() - t0
    max_ppv = None
    try:
        if opts.graph == "auto" and AUTO_COMPLETE_MAX_VIEWS < len(work) <= MATCH_ALL_MAX_VIEWS:
            # unordered photo sets: file order says nothing about overlap, so match every pair
            # (sparse, cheap) and densify each view's strongest verified partners only
            pairs = make_pairs(len(work), graph="complete", symmetrize=True)
            max_ppv = DENSE_PARTNERS_PER_VIEW
        else:
            pairs = make_pairs(len(work), graph=opts.graph, symmetrize=True)
    except ValueError as exc:
        raise UserError(f"--graph {opts.graph}: {exc}") from None
    t0 = time.perf_counter()
    pm = compute_pointmaps(work, pairs, method=opts.pointmaps, align_side=opts.align_side,
                           options=StereoOptions(), progress=opts.progress, max_pairs_per_view=max_ppv)
    timings["pointmaps_s"] = time.perf_counter() - t0
    ok_edges = sorted({(min(p.i, p.j), max(p.i, p.j)) for p in pm.pairs})
    if not ok_edges:
        reasons = "; ".join(f"{views[int(k.split('_')[0])].name}-{views[int(k.split('_')[1])].name}: {r}"
                            for k, r in pm.dropped.items())
        raise UserError(f"no reconstruction possible: no image pair could be related ({reasons})")
    comps = _components(len(work), ok_edges)
    main_comp = set(comps[0])
    for k in range(len(work)):
        if k in main_comp:
            continue
        mine = {key: r for key, r in pm.dropped.items() if k in map(int, key.split("_"))}
        why = "; ".join(f"with {views[[int(x) for x in key.split('_') if int(x) != k][0]].name}: {r}"
                        for key, r in mine.items())
        skipped[views[k].name] = ("not connected to the largest group of overlapping views"
                                  + (f" ({why})" if why else ""))
    align_cams = [align_intrinsics(w.intrinsics, opts.align_side) for w in work]
    align_pairs = _pairs_for_alignment([p for p in pm.pairs if p.i in main_comp and p.j in main_comp], main_comp)
    t0 = time.perf_counter()
    try:
        scene = _align_with_fallbacks(align_pairs, align_cams, [w.name for w in work], opts)
    except ValueError as exc:
        if not opts.refine:
            raise UserError(f"no reconstruction possible: global alignment failed ({exc})") from None
        logger.warning("global alignment failed (%s); initialising the refinement by incremental "
                       "registration instead", exc)
        scene = _incremental_scene(pm, work, sorted(main_comp), align_cams, skipped, str(exc),
                                   _guessed_views(views, sorted(main_comp), opts), opts.optimize_focal)
    timings["align_s"] = time.perf_counter() - t0
    for name, reason in scene.skipped.items():
        skipped.setdefault(name, reason)
    name_to_idx = {w.name: k for k, w in enumerate(work)}
    recon_idx = sorted(name_to_idx[n] for n in scene.view_names)
    order = [scene.view_names.index(work[k].name) for k in recon_idx]
    aligned = {k: np.asarray(scene.cam_to_world[o]) for k, o in zip(recon_idx, order)}
    scene_intr = {k: scene.intrinsics[o] for k, o in zip(recon_idx, order)}
    # focal estimates from the alignment (optimize_focal) flow back to the working resolution
    feat_cams = [w.intrinsics for w in work]
    if opts.optimize_focal:
        for k in recon_idx:
            feat_cams[k] = scene_intr[k].resized_to(work[k].intrinsics.width, work[k].intrinsics.height)
    refine_res = None
    final = dict(aligned)
    # a field-of-view prior is a guess, not a cue: those views' focal length (one, square pixels)
    # and principal point are refined; the others stay fixed
    guessed = _guessed_views(views, recon_idx, opts)
    if guessed:
        logger.info("intrinsics of %s are a prior guess: refined in the bundle adjustment",
                    ", ".join(views[k].name for k in guessed))
    changed: set[int] = set()
    if opts.refine and len(recon_idx) >= 2:
        t0 = time.perf_counter()
        init = [aligned.get(k, np.eye(4)) for k in range(len(work))]
        refine_res = refine_poses(init, feat_cams, pm.features, pm.geometries, views=recon_idx,
                                  refine_focal=opts.optimize_focal, free_intrinsics_views=guessed)
        timings["refine_s"] = time.perf_counter() - t0
        if refine_res.ok:
            for k in recon_idx:
                final[k] = refine_res.cam_to_world[k]
            if refine_res.intrinsics is not None:
                for k in (recon_idx if opts.optimize_focal else guessed):
                    feat_cams[k] = refine_res.intrinsics[k]
                    changed.add(k)
                    scene_intr[k] = feat_cams[k].resized_to(scene_intr[k].width, scene_intr[k].height)
            scales = depth_scale_corrections(
                [scene.depth[o] for o in order], [scene_intr[k] for k in recon_idx],
                _subset_result(refine_res, recon_idx), [pm.features[k] for k in recon_idx],
                [feat_cams[k] for k in recon_idx])
            for o, s in zip(order, scales):
                scene.depth[o] = (scene.depth[o] * s).astype(np.float32)
        else:
            logger.warning("pose refinement skipped: %s", refine_res.message)
    # scene in input order with the final poses
    from recon.scene import Scene

    scene_out = Scene(
        view_names=[work[k].name for k in recon_idx],
        cam_to_world=[final[k] for k in recon_idx],
        intrinsics=[scene_intr[k] for k in recon_idx],
        depth=[scene.depth[o] for o in order],
        conf=[scene.conf[o] for o in order],
        masks=[scene.masks[o] for o in order],
        metric=scene.metric,
        skipped={n: r for n, r in skipped.items()},
        loss=scene.loss,
        info=scene.info,
    )
    # full-resolution intrinsics (estimated values flow back where they were optimised)
    for k in recon_idx:
        if opts.optimize_focal or k in changed:
            h, w = views[k].rgb.shape[:2]
            views[k].intrinsics = scene_intr[k].resized_to(w, h)
            views[k].source = f"{views[k].source}+{'optimized' if opts.optimize_focal else 'refined'}"
    align_images = []
    for k, o in zip(recon_idx, order):
        cam = scene_out.intrinsics[recon_idx.index(k)]
        align_images.append(cv2.resize(views[k].rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA))
    return ReconResult(views, recon_idx, [final[k] for k in recon_idx], scene_out, pm, refine_res, skipped,
                       list(pairs), timings, align_images,
                       info={"aligned_cam_to_world": [aligned[k] for k in recon_idx]})


#: Pairs whose pointmap has fewer valid pixels (on either side) than this are left out of the
#: global alignment when the others still connect the views; their matches still enter the
#: bundle-adjustment refinement. (Sparse fallback pairs of a few dozen matches add little to the
#: dense alignment and can starve its edge fits.)
MIN_ALIGN_PIXELS = 200


def _pairs_for_alignment(pairs: list, views: set[int]) -> list:
    strong = [p for p in pairs if min(int(p.valid_i.sum()), int(p.valid_j.sum())) >= MIN_ALIGN_PIXELS]
    if len(strong) == len(pairs):
        return pairs
    comps = _components(max(views) + 1, [(p.i, p.j) for p in strong])
    if any(views <= set(c) for c in comps):
        logger.info("%d weak pair prediction(s) left out of the alignment (kept for the refinement)",
                    (len(pairs) - len(strong)) // 1)
        return strong
    return pairs


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """Run torch with `n` intra-op threads (restored afterwards). One thread is the default: on a
    busy 2-core machine torch's thread pool made the alignment 10-15x slower (3 s -> 42 s)."""
    if not n:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _align_with_fallbacks(pairs, cams, names, opts: ReconOptions):
    """global_align; with --optimize-focal, retried with the initial focal lengths when it fails
    (the refinement still frees them). ValueError when no finite solution comes out."""
    try:
        scene = _align(pairs, cams, names, opts, opts.optimize_focal)
    except ValueError as exc:
        if not (opts.optimize_focal and opts.refine):
            raise
        logger.warning("global alignment with free focal lengths failed (%s); aligning with the initial "
                       "focal lengths, the refinement still optimises them", exc)
        scene = _align(pairs, cams, names, opts, False)
        scene.info["optimize_focal_fallback"] = str(exc)
    bad = [n for n, T in zip(scene.view_names, scene.cam_to_world) if not np.isfinite(np.asarray(T)).all()]
    if bad:
        raise ValueError(f"the alignment diverged (non-finite poses for {', '.join(bad)})")
    return scene


def _guessed_views(views: list[InputView], idx: Sequence[int], opts: ReconOptions) -> list[int]:
    """Views whose intrinsics are only the field-of-view prior: their focal length and principal
    point are refined, anchored by the calibrated views - unless nothing anchors them (every view
    a guess) or --optimize-focal frees all focal lengths anyway."""
    guess = [k for k in idx if views[k].source.split("+")[0] == "prior"]
    if opts.optimize_focal or len(guess) == len(idx):
        return []
    return guess


def _incremental_scene(pm, work, views: list[int], align_cams, skipped: dict[str, str], why: str,
                       guessed: Sequence[int] = (), refine_focal: bool = False):
    """Scene from incremental registration + pose-known depth fusion (the fallback when the
    global alignment fails); the bundle adjustment then refines it as usual."""
    from recon.refine import depth_from_pairs, incremental_init
    from recon.scene import Scene

    inc = incremental_init([w.intrinsics for w in work], pm.features, pm.geometries, views, guessed=guessed,
                           refine_focal=refine_focal)
    if len(inc.registered) < 2:
        raise UserError(f"no reconstruction possible: global alignment failed ({why}) and incremental "
                        f"registration found no initial pair")
    for k in views:
        if k not in inc.registered:
            skipped.setdefault(work[k].name, f"not registered: {inc.reasons.get(k, 'no usable 2D-3D matches')}")
    reg = inc.registered
    c2w = {k: inc.cam_to_world[k] for k in reg}
    pairs = [p for p in pm.pairs if p.i in c2w and p.j in c2w]
    metric = bool(pairs) and all(p.metric for p in pairs)
    if metric:  # restore metres from the metric pairs' baselines
        ratios = [np.linalg.norm(p.cam_j_to_cam_i[:3, 3]) / np.linalg.norm(c2w[p.j][:3, 3] - c2w[p.i][:3, 3])
                  for p in pairs if p.cam_j_to_cam_i is not None]
        f = float(np.median(ratios)) if ratios else 1.0
        for k in c2w:
            c2w[k] = c2w[k].copy()
            c2w[k][:3, 3] *= f
    depth, conf, mask = depth_from_pairs(pairs, c2w, {k: align_cams[k] for k in reg})
    return Scene(view_names=[work[k].name for k in reg], cam_to_world=[c2w[k] for k in reg],
                 intrinsics=[align_cams[k] for k in reg], depth=[depth[k] for k in reg],
                 conf=[conf[k] for k in reg], masks=[mask[k] for k in reg], metric=metric,
                 skipped={work[k].name: skipped[work[k].name] for k in views if k not in c2w},
                 info={"initialisation": "incremental registration (global alignment failed)",
                       "alignment_error": why, "incremental": inc.to_json()})


def _align(pairs, cams, names, opts: ReconOptions, optimize_focal: bool):
    from recon.align import global_align

    with _torch_threads(opts.torch_threads):
        return global_align(pairs, cams, names, optimize_focal=optimize_focal, device=opts.device,
                            seed=opts.seed, max_iters=_align_iters(opts))


def _align_iters(opts: ReconOptions) -> int:
    if opts.align_iters is not None:
        return int(opts.align_iters)
    return 10 if opts.refine else 60


def _subset_result(res, idx: list[int]):
    """RefineResult restricted/re-indexed to the views `idx` (for per-view helpers)."""
    from recon.refine import RefineResult

    remap = {k: n for n, k in enumerate(idx)}
    tracks = []
    for tr in res.tracks:
        t = np.array([[remap[int(v)], int(kp)] for v, kp in tr if int(v) in remap], dtype=np.int64)
        tracks.append(t)
    return RefineResult([res.cam_to_world[k] for k in idx], res.points, tracks)


# ------------------------------------------------------------------------------------------
# outputs
# ------------------------------------------------------------------------------------------
def write_outputs(out: Path, result: ReconResult, opts: ReconOptions, scene_dir: Path | None,
                  ignored: Sequence[str] = ()) -> dict[str, Any]:
    """Write every output file into the folder `out` (already created); returns the report."""
    from pipelines import report as report_mod
    from recon.colmap import scene_to_reconstruction, write_colmap_model
    from recon.io import cameras_json, write_depth, write_glb, write_ply
    from recon.refine import fused_point_cloud

    t0 = time.perf_counter()
    scene = result.scene
    names = result.names
    full_cams = [result.views[k].intrinsics for k in result.recon_idx]
    sources = [result.views[k].source for k in result.recon_idx]
    write_json(out / "cameras.json", cameras_json(
        names, full_cams, result.cam_to_world, sources, scene.metric, result.skipped,
        extra={"intrinsics_resolution": "each image's own (full) resolution, OpenCV pixels"}))
    # dense cloud
    pts, cols, src = fused_point_cloud(scene, result.align_images)
    write_ply(out / "points.ply", pts, cols)
    # COLMAP model: refined sparse tracks (full observations) + a subsample of the dense cloud
    # (each point observed at its source pixel)
    obs_pts, obs_cols, obs_list = [], [], []
    if result.refine is not None and result.refine.ok:
        feats = result.pointmaps.features
        remap = {k: n for n, k in enumerate(result.recon_idx)}
        for tr, X in zip(result.refine.tracks, result.refine.points):
            ob = []
            col = []
            for v, kp in tr:
                v = int(v)
                if v not in remap:
                    continue
                wk = feats[v].size
                full = result.views[v].rgb.shape
                sx, sy = full[1] / wk[0], full[0] / wk[1]
                u, w = feats[v].keypoints[int(kp)]
                uf, vf = (u + 0.5) * sx - 0.5, (w + 0.5) * sy - 0.5
                ob.append((remap[v], float(uf), float(vf)))
                rgb = result.views[v].rgb
                col.append(rgb[int(np.clip(round(vf), 0, full[0] - 1)), int(np.clip(round(uf), 0, full[1] - 1))])
            if len(ob) >= 2:
                obs_pts.append(X)
                obs_cols.append(np.clip(np.round(np.mean(col, 0) * 255), 0, 255).astype(np.uint8))
                obs_list.append(ob)
    n_dense = min(len(pts), 30_000)
    if n_dense:
        sel = np.random.default_rng(opts.seed).choice(len(pts), n_dense, replace=False)
        for s in sel:
            k, v, u = (int(x) for x in src[s])
            cam = scene.intrinsics[k]
            full = full_cams[k]
            sx, sy = full.width / cam.width, full.height / cam.height
            obs_pts.append(pts[s])
            obs_cols.append(cols[s])
            obs_list.append([(k, (u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5)])
    rec = scene_to_reconstruction(names, result.cam_to_world, full_cams,
                                  np.array(obs_pts).reshape(-1, 3), np.array(obs_cols).reshape(-1, 3), obs_list)
    write_colmap_model(rec, out / "colmap")
    # per-view depth
    for name, d in zip(names, scene.depth):
        write_depth(out / "depth", Path(name).stem, d)
    # scene.glb with cameras
    cams = [(T, c) for T, c in zip(result.cam_to_world, scene.intrinsics)]
    sub = np.random.default_rng(0).choice(len(pts), min(len(pts), 300_000), replace=False) if len(pts) else []
    write_glb(out / "scene.glb", pts[sub] if len(pts) else pts, cols[sub] if len(pts) else cols, cams)
    timings_out = {"write_points_colmap_s": time.perf_counter() - t0}
    # mesh
    mesh_info = _write_mesh(out, result, opts)
    # report
    rep = report_mod.build_report(result, opts, scene_dir, num_points=len(pts), mesh=mesh_info, ignored=ignored,
                                  extra_timings=timings_out)
    report_mod.write_report(out, rep, result, scene_dir)
    return rep


def _write_mesh(out: Path, result: ReconResult, opts: ReconOptions) -> dict[str, Any]:
    if opts.mesh == "none":
        return {"method": "none"}
    try:
        from recon import mesh as mesh_mod  # noqa: F401
        build, export = mesh_mod.build_scene_mesh, mesh_mod.export_mesh
    except (ImportError, AttributeError) as exc:
        logger.warning("mesh step skipped: the mesh module is not available yet (%s)", exc)
        return {"method": opts.mesh, "written": False, "message": f"mesh module not available ({exc})"}
    t0 = time.perf_counter()
    try:
        mesh = build(result.scene, result.align_images, method=opts.mesh)
        if mesh is None:
            return {"method": opts.mesh, "written": False, "message": "no mesh produced"}
        export(mesh, out)
    except Exception as exc:  # noqa: BLE001 - a failed mesh must not lose the reconstruction
        logger.warning("mesh step failed: %s: %s", type(exc).__name__, exc)
        return {"method": opts.mesh, "written": False, "message": f"{type(exc).__name__}: {exc}"}
    return {"method": opts.mesh, "written": True, "vertices": int(len(mesh.vertices)),
            "faces": int(len(mesh.faces)), "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="run_sparse_recon",
        description="Sparse-view reconstruction: per-image intrinsics (fixed) -> pairwise pointmaps -> "
                    "global alignment -> bundle-adjustment refinement -> cameras, COLMAP model, coloured "
                    "point cloud, depth maps, mesh and a report.",
    )
    p.add_argument("scene_dir", type=Path, help="folder with the images (directly or in images/)")
    p.add_argument("-o", "--out", type=Path, default=None, help="output folder (default ./out/<scene name>)")
    p.add_argument("--intrinsics", type=Path, default=None,
                   help="intrinsics.json (default SCENE_DIR/intrinsics.json when present)")
    p.add_argument("--calib-method", choices=CALIB_METHODS, default="auto",
                   help="calibration for images without given intrinsics (default auto)")
    p.add_argument("--pointmaps", choices=POINTMAP_METHODS, default="stereo",
                   help="pairwise pointmap generator (default stereo; depth needs --depth-dir)")
    p.add_argument("--depth-dir", type=Path, default=None,
                   help="per-image metric depth <stem>.npy for --pointmaps depth")
    p.add_argument("--graph", default="auto", help="scene graph: auto, complete, swin-K, oneref-R, ...")
    p.add_argument("--mesh", choices=MESH_METHODS, default="bini", help="mesh method (default bini)")
    p.add_argument("--max-side", type=int, default=1024,
                   help="working resolution for features and dense stereo, long side in px (default 1024)")
    p.add_argument("--align-side", type=int, default=512,
                   help="resolution of the pointmaps for the alignment and of the depth maps (default 512)")
    p.add_argument("--optimize-focal", action="store_true",
                   help="let alignment and refinement change the focal lengths (no fixed intrinsic cue)")
    p.add_argument("--no-refine", action="store_true", help="skip the bundle-adjustment refinement")
    p.add_argument("--align-iters", type=int, default=None,
                   help="Levenberg-Marquardt iterations of the global alignment (default 10 when the "
                        "refinement runs, since it only initialises it; 60 with --no-refine)")
    p.add_argument("--device", default="cpu", help="torch device for the alignment (default cpu)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the alignment (default 1; 0 = torch's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    return p


def options_from_args(args: argparse.Namespace) -> ReconOptions:
    if args.max_side < 64 or args.align_side < 32:
        raise UserError("--max-side must be >= 64 and --align-side >= 32")
    return ReconOptions(
        calib_method=args.calib_method, intrinsics_file=args.intrinsics, pointmaps=args.pointmaps,
        depth_dir=args.depth_dir, graph=args.graph, mesh=args.mesh, max_side=args.max_side,
        align_side=min(args.align_side, args.max_side), optimize_focal=args.optimize_focal,
        refine=not args.no_refine, align_iters=args.align_iters, device=args.device,
        torch_threads=args.threads or None, progress=not args.quiet, seed=args.seed,
    )


def reconstruct_dir(scene_dir: Path, opts: ReconOptions) -> tuple[ReconResult, list[str]]:
    """Read SCENE_DIR, resolve intrinsics and reconstruct (no files written).
    Returns (result, names of ignored non-image files)."""
    from recon.refine import quiet_pycolmap

    quiet_pycolmap()
    scene_dir = Path(scene_dir)
    paths, ignored = collect_images(scene_dir)
    if ignored:
        logger.info("ignoring %d non-image file(s): %s", len(ignored), ", ".join(ignored[:10]))
    if not paths:
        raise UserError(f"{scene_dir}: no image files found"
                        + (f" (ignored non-image files: {', '.join(ignored[:5])})" if ignored else ""))
    skipped: dict[str, str] = {}
    t0 = time.perf_counter()
    views = read_views(paths, skipped)
    if opts.pointmaps == "depth":
        if opts.depth_dir is None:
            raise UserError("--pointmaps depth needs --depth-dir DIR with <stem>.npy metric depth per image")
        load_depths(views, opts.depth_dir)
    t_read = time.perf_counter() - t0
    if len(views) < 2:
        raise UserError(f"no reconstruction possible: need at least two usable images, got {len(views)}"
                        + (f" (skipped: {'; '.join(f'{k}: {v}' for k, v in skipped.items())})" if skipped else ""))
    t0 = time.perf_counter()
    views = resolve_intrinsics(views, scene_dir, opts, skipped)
    t_calib = time.perf_counter() - t0
    result = reconstruct(views, opts, skipped)
    result.timings = {"read_s": t_read, "calibrate_s": t_calib, **result.timings}
    result.info["num_input_images"] = len(paths)
    return result, ignored


def run(scene_dir: Path, out: Path, opts: ReconOptions, overwrite: bool = False) -> dict[str, Any]:
    """The whole command as a function: returns the report dict."""
    t_start = time.perf_counter()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output directory exists; pass --overwrite to replace it")
    result, ignored = reconstruct_dir(scene_dir, opts)
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        rep = write_outputs(tmp, result, opts, Path(scene_dir), ignored)
        result.timings["total_s"] = time.perf_counter() - t_start
        rep["timings"]["total_s"] = result.timings["total_s"]
        write_json(tmp / "report.json", rep)
        (tmp / "report.md").write_text(report_markdown(rep))
    logger.info("wrote %s (%d of %d images reconstructed) in %.1f s", out, len(result.recon_idx),
                result.info["num_input_images"], result.timings["total_s"])
    return rep


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet, verbose=args.verbose)
    opts = options_from_args(args)
    scene_dir = args.scene_dir
    name = scene_dir.resolve().name if scene_dir.exists() else scene_dir.name
    out = args.out if args.out is not None else Path("out") / name
    rep = run(scene_dir, out, opts, overwrite=args.overwrite)
    if not args.quiet:
        gt = rep.get("ground_truth", {})
        line = f"reconstructed {rep['num_reconstructed']} of {rep['num_images']} images -> {out}"
        if gt.get("poses"):
            pe = gt["poses"]
            line += (f"; vs gt: max rel. rotation {pe['max_rel_rot_deg']:.3f} deg, "
                     f"max centre error {pe['max_centre_err_pct']:.2f} % of extent")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
