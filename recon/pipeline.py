"""The main job as one library call: images -> intrinsics -> pairwise pointmaps -> global alignment
(intrinsics FIXED) -> bundle-adjustment refinement -> a `Reconstruction`.

    from recon.pipeline import ReconOptions, reconstruct
    rec = reconstruct(["a.jpg", "b.jpg", "c.jpg"], options=ReconOptions(mesh="none"))
    rec.cam_to_world["a.jpg"]   # 4x4 camera-to-world, OpenCV camera axes

The stages are plain functions in data-flow order, each with typed inputs and outputs:
`load_views` -> `resolve_intrinsics` -> `working_views` -> `pair_graph` -> `pairwise_pointmaps`
-> `largest_connected_group` -> `global_alignment` (fallback stage: `incremental_registration`)
-> `refinement` (`recon.refinement_stage`: model selection of the intrinsics, the comparison with
a self-calibrated reconstruction, `recon.self_calibration`, and the held principal points' tests;
when the self-calibrated one explains the tracks clearly better, the reconstruction is rebuilt
with its intrinsics) -> `assemble`. Views keep one key, their name, through every stage; the
integer view indices the lower-level recon functions take are positions in the one list of
usable views (`Reconstruction.views`), never re-mapped by another stage.
Outputs (files) are written by `recon.export.write_reconstruction`; the command
`run_sparse_recon` adds the report.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from calib.camera import Intrinsics
from calib.registry import base_source, is_given_source
from recon.inputs import InputView, ReconOptions
from recon.pose_reliability import PoseReliability, assess_pose_reliability
from recon.refinement_stage import (
    Refinement,
    _discredited_with_replaced,
    _named_poses,
    _principal_point_stage,
    _self_calibration_enabled,
    _start_self_calibrated_peer,
    alternative_cameras,
    guessed_views,
    refinement,
)

logger = logging.getLogger(__name__)

#: `--graph auto` with more views than recon.pairs' complete-graph limit (12) and at most this
#: many: every pair is matched and verified, and dense pointmaps are computed for each view's
#: DENSE_PARTNERS_PER_VIEW strongest partners plus a spanning tree (the rest feed the refinement).
MATCH_ALL_MAX_VIEWS = 30
DENSE_PARTNERS_PER_VIEW = 4
MESH_METHODS = ("bini", "poisson", "none")
#: Pairs whose pointmap has fewer valid pixels (on either side) than this are left out of the
#: global alignment when the others still connect the views; their matches still enter the
#: bundle-adjustment refinement. (Sparse fallback pairs of a few dozen matches add little to the
#: dense alignment and can starve its edge fits.)
MIN_ALIGN_PIXELS = 200


class ReconstructionError(ValueError):
    """The input cannot be reconstructed (too few usable views, nothing relates them, bad options)."""


@dataclass
class Reconstruction:
    """Everything a reconstruction produced (in memory).

    views: the usable inputs; positions in this list are the view indices of `pairs`,
    `pointmaps` (features, geometries) and `refine`. recon_idx: positions of the reconstructed
    views, input order; `names`, `cam_to_world` (refined when the refinement ran) and the `scene`
    (alignment resolution) follow that order. skipped: {name: reason} of every input left out.
    pose_reliability: checked / unchecked / uncertain, with the reasons (recon.pose_reliability).
    """

    views: list[InputView]
    recon_idx: list[int]
    cam_to_world: list[np.ndarray]
    scene: Any  # recon.scene.Scene
    pointmaps: Any  # recon.pointmaps.PointmapSet
    refine: Any  # recon.refine.RefineResult | None
    skipped: dict[str, str]
    pairs: list[tuple[int, int]]
    timings: dict[str, float] = field(default_factory=dict)
    align_images: list[np.ndarray] = field(default_factory=list)  # per reconstructed view
    info: dict[str, Any] = field(default_factory=dict)
    # how far the poses can be trusted, from the pipeline's own checks (recon.pose_reliability)
    pose_reliability: PoseReliability | None = None

    @property
    def names(self) -> list[str]:
        return [self.views[k].name for k in self.recon_idx]

    @property
    def poses(self) -> dict[str, np.ndarray]:
        """{name: 4x4 camera-to-world} of the reconstructed views."""
        return dict(zip(self.names, self.cam_to_world))

    @property
    def intrinsics(self) -> dict[str, Intrinsics]:
        """{name: Intrinsics at the image's own resolution} of the reconstructed views."""
        return {self.views[k].name: self.views[k].intrinsics for k in self.recon_idx}

    @property
    def sources(self) -> dict[str, str]:
        """{name: where its intrinsics came from} ("multiview", "exif", "prior+refined", ...)."""
        return {self.views[k].name: self.views[k].source for k in self.recon_idx}

    def pair_status(self) -> list[dict[str, Any]]:
        """Every verified or attempted pair: names, matches, inliers, used / matched / dropped."""
        from recon.export import pair_table

        return pair_table(self)

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused, confidence- and consistency-filtered world points (N, 3) and colours (N, 3) uint8."""
        from recon.refine import fused_point_cloud

        pts, cols, _ = fused_point_cloud(self.scene, self.align_images)
        return pts, cols

    def mesh(self, method: str = "bini", **options: Any):
        """A trimesh.Trimesh fused from the per-view depth maps (`recon.mesh.build_scene_mesh`)."""
        from recon.mesh import build_scene_mesh

        return build_scene_mesh(self.scene, self.align_images, method=method, **options)

    def to_json(self) -> dict[str, Any]:
        return {
            "images": {n: {"intrinsics": self.views[k].intrinsics.to_dict(), "source": self.views[k].source,
                           "confidence": self.views[k].confidence, "cam_to_world": np.asarray(T).tolist()}
                       for n, k, T in zip(self.names, self.recon_idx, self.cam_to_world)},
            "pose_convention": "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)",
            "units": "metres" if self.scene.metric else "arbitrary",
            "skipped": dict(self.skipped),
            "pairs": self.pair_status(),
            "refinement": self.refine.to_json() if self.refine is not None else None,
            "poses": self.pose_reliability.to_json() if self.pose_reliability is not None else None,
            "timings": dict(self.timings),
        }


#: the name the command modules used before the library entry point existed
ReconResult = Reconstruction


# ------------------------------------------------------------------------------------------
# stage 1: views and their intrinsics
# ------------------------------------------------------------------------------------------
def collect_images(scene_dir: Path) -> tuple[list[Path], list[str]]:
    """Image files of SCENE_DIR (or SCENE_DIR/images) and the names of ignored other files."""
    from calib.image_io import is_image_file

    if not scene_dir.exists():
        raise ReconstructionError(f"{scene_dir}: scene folder does not exist")
    if not scene_dir.is_dir():
        raise ReconstructionError(f"{scene_dir}: not a folder (give the folder that holds the images)")
    folder = scene_dir / "images" if (scene_dir / "images").is_dir() else scene_dir
    images, ignored = [], []
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.is_dir():
            continue
        if p.name in ("intrinsics.json",) and folder == scene_dir:
            continue
        (images if is_image_file(p) else ignored).append(p)
    return images, [p.name for p in ignored]


def _as_named_images(images: Any) -> list[tuple[str, Any]]:
    """[(name, path-or-array)] from paths, (name, array) pairs, a {name: array} mapping or
    unnamed arrays (named image_000.png, ...)."""
    if isinstance(images, Mapping):
        return [(str(k), v) for k, v in images.items()]
    out = []
    for k, item in enumerate(images):
        if isinstance(item, (str, Path)):
            out.append((Path(item).name, Path(item)))
        elif isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
            out.append(item)
        else:
            out.append((f"image_{k:03d}.png", item))
    return out


def load_views(images: Any, skipped: dict[str, str]) -> list[InputView]:
    """Read every image (paths, (name, array) pairs, {name: array} or arrays); unreadable ones
    and exact duplicates go to `skipped` with the reason."""
    from calib.image_io import ImageReadError, as_rgb_float, read_image

    views: list[InputView] = []
    seen: dict[str, str] = {}
    for name, item in _as_named_images(images):
        path = item if isinstance(item, Path) else None
        try:
            if path is not None:
                img = read_image(path)
                rgb, u8 = img.rgb, img.uint8()
            else:
                rgb = as_rgb_float(item)
                u8 = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
        except ImageReadError as exc:
            skipped[name] = f"unreadable: {exc}"
            logger.warning("skipping %s", exc)
            continue
        digest = hashlib.sha1(u8.tobytes() + str(rgb.shape).encode()).hexdigest()
        if digest in seen:
            skipped[name] = f"duplicate of {seen[digest]} (identical pixels)"
            logger.warning("skipping %s: duplicate of %s", name, seen[digest])
            continue
        seen[digest] = name
        views.append(InputView(name, path, rgb))
    return views


def load_intrinsics_file(path: Path) -> dict[str, dict[str, Any]]:
    """{image name: {"intrinsics": Intrinsics, "source": str, "confidence": float}} from an
    intrinsics.json (the `calibrate` output) or a cameras.json."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ReconstructionError(f"{path}: intrinsics file does not exist") from None
    except json.JSONDecodeError as exc:
        raise ReconstructionError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(doc, dict) and "images" in doc and isinstance(doc["images"], dict):
        doc = {k: v.get("intrinsics", v) | {"source": v.get("source", "given")} for k, v in doc["images"].items()}
    if not isinstance(doc, dict):
        raise ReconstructionError(f"{path}: expected an object {{image name: intrinsics}}")
    out = {}
    for name, entry in doc.items():
        try:
            cam = Intrinsics.from_dict(entry)
        except (ValueError, TypeError, KeyError) as exc:
            raise ReconstructionError(f"{path}: entry {name!r}: {exc}") from None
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


def _given_entries(intrinsics: Mapping[str, Any] | None) -> dict[str, dict[str, Any]]:
    """{name: {"intrinsics", "source", "confidence"}} from a {name: Intrinsics | entry} mapping."""
    out = {}
    for name, value in (intrinsics or {}).items():
        if isinstance(value, Intrinsics):
            out[name] = {"intrinsics": value, "source": "given", "confidence": 1.0}
        elif hasattr(value, "intrinsics"):  # a calib.CalibrationResult keeps its source and confidence
            out[name] = {"intrinsics": value.intrinsics, "source": str(getattr(value, "source", "given")),
                         "confidence": float(getattr(value, "confidence", 1.0))}
        else:
            out[name] = dict(value)
    return out


def _calibration_options(opts: ReconOptions) -> dict[str, Any]:
    """Keyword options of `calib.calibrate` that the reconstruction options carry."""
    if opts.dmcalib_weights is None:
        return {}
    return {"dmcalib_weights": opts.dmcalib_weights, "dmcalib_base": opts.dmcalib_base,
            "device": opts.device, "dtype": opts.dtype}


def _calibration_input(view: InputView) -> Any:
    """What `calib.calibrate` gets for a view: its file (EXIF is read from it), or the pixels
    under the view's name (so that given intrinsics anchor it by name)."""
    from calib.image_io import LoadedImage

    if view.path is not None:
        return view.path
    return LoadedImage(Path(view.name), view.rgb, None, 1, "RGB")


def resolve_intrinsics(views: list[InputView], given: Mapping[str, Any] | None, opts: ReconOptions,
                       skipped: dict[str, str], given_file: Path | None = None) -> list[InputView]:
    """Fill each view's intrinsics from `given` ({name or stem: Intrinsics or an intrinsics-file
    entry}), else from `calib.calibrate(method=opts.calib_method)` (the given ones anchor the
    multi-view estimate). Views that cannot get any are skipped; returns the others."""
    known = _given_entries(given)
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
            raise ReconstructionError(f"{given_file or 'intrinsics'}: {v.name}: {exc}") from None
        v.source, v.confidence = entry["source"], entry["confidence"]
    if todo:
        anchors = {v.name: v.intrinsics for v in views if v.intrinsics is not None}
        try:
            import calib

            extra = _calibration_options(opts)
            if anchors:
                all_res = calib.calibrate([_calibration_input(v) for v in views], method=opts.calib_method,
                                          known=anchors, **extra)
                by_name = {v.name: r for v, r in zip(views, all_res)}
                results = [by_name[v.name] for v in todo]
            else:
                results = calib.calibrate([_calibration_input(v) for v in todo], method=opts.calib_method, **extra)
        except (ImportError, ModuleNotFoundError) as exc:
            raise ReconstructionError(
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
            v.candidates = dict(getattr(res, "candidates", None) or {})
            v.notes = [str(n) for n in (getattr(res, "notes", None) or [])]
    return [v for v in views if v.intrinsics is not None]


def attach_depths(views: list[InputView], depth_dir: Path) -> None:
    """Attach `<stem>.npy` metric depth maps (or any format depth.io reads) from depth_dir."""
    for v in views:
        stem = Path(v.name).stem
        cands = [depth_dir / f"{stem}{ext}" for ext in (".npy", ".pfm", ".png", ".exr")]
        path = next((c for c in cands if c.exists()), None)
        if path is None:
            raise ReconstructionError(f"{depth_dir}: no depth map for {v.name} (expected {stem}.npy)")
        if path.suffix == ".npy":
            d = np.load(path, allow_pickle=False).astype(np.float32)
        else:
            from depth.io import read_depth

            d = np.asarray(read_depth(path), np.float32)
        if d.ndim != 2:
            raise ReconstructionError(f"{path}: depth must be a 2-D array, got shape {d.shape}")
        h, w = v.rgb.shape[:2]
        if abs(d.shape[1] / d.shape[0] - w / h) > 0.01 * w / h:
            raise ReconstructionError(f"{path}: depth map {d.shape[1]}x{d.shape[0]} does not match image {w}x{h}")
        v.depth = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def estimate_depths(views: list[InputView], opts: ReconOptions, model: Any = None) -> None:
    """Attach metric depth from a learned source (`opts.depth_source`, e.g. "dmcalib") to every
    view, using the view's (already resolved) intrinsics. `model`: an already loaded depth model
    (a `depth.dmdepth.DMDepth` or anything with its `estimate_batch(images, intrinsics, domain=)`),
    e.g. one shared by many scenes; else `depth.estimate` loads (and caches) it."""
    if model is not None:
        results = model.estimate_batch([v.rgb for v in views], [v.intrinsics for v in views],
                                       domain=opts.depth_domain)
    else:
        import depth

        results = [depth.estimate(v.rgb, v.intrinsics, source=opts.depth_source, weights=opts.dmcalib_weights,
                                  base=opts.dmcalib_base, device=opts.device, dtype=opts.dtype,
                                  domain=opts.depth_domain) for v in views]
    for v, res in zip(views, results):
        d = np.asarray(res.depth, np.float32)
        v.depth = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


# ------------------------------------------------------------------------------------------
# stage 2: pair graph and pointmaps
# ------------------------------------------------------------------------------------------
def working_views(views: Sequence[InputView], opts: ReconOptions) -> list[Any]:
    """recon.pointmaps.ViewInput per view at the working resolution (long side <= max_side)."""
    from recon.pointmaps import prepare_view

    return [prepare_view(v.name, v.rgb, v.intrinsics, opts.max_side, depth=v.depth) for v in views]


def pair_graph(n_views: int, opts: ReconOptions) -> tuple[list[tuple[int, int]], int | None]:
    """Ordered pairs to relate and the number of dense partners per view (None: every pair).
    With `graph="auto"` and 13-30 views (unordered photo sets: file order says nothing about
    overlap) every pair is matched, and only each view's strongest partners get dense pointmaps."""
    from recon.pairs import AUTO_COMPLETE_MAX_VIEWS, make_pairs

    try:
        if opts.graph == "auto" and AUTO_COMPLETE_MAX_VIEWS < n_views <= MATCH_ALL_MAX_VIEWS:
            return make_pairs(n_views, graph="complete", symmetrize=True), DENSE_PARTNERS_PER_VIEW
        return make_pairs(n_views, graph=opts.graph, symmetrize=True), None
    except ValueError as exc:
        raise ReconstructionError(f"--graph {opts.graph}: {exc}") from None


def pairwise_pointmaps(work: Sequence[Any], pairs: Sequence[tuple[int, int]], opts: ReconOptions,
                       max_pairs_per_view: int | None = None):
    """PointmapSet from the registered generator `opts.pointmaps` (recon.generators)."""
    from recon import generators
    from recon.pointmaps import StereoOptions

    try:
        gen = generators.get(opts.pointmaps)
    except ValueError as exc:
        raise ReconstructionError(str(exc)) from None
    kwargs: dict[str, Any] = {}
    if gen.weights_option:
        weights = getattr(opts, gen.weights_option)
        if weights is None:
            flag = "--" + gen.weights_option.replace("_", "-")
            raise ReconstructionError(f"--pointmaps {gen.name} needs its checkpoint: give {flag} FILE"
                                      + (f" ({gen.weights_hint})" if gen.weights_hint else ""))
        kwargs.update(weights=weights, device=opts.device, dtype=opts.dtype)
    try:
        func = gen.load()
    except (ImportError, AttributeError) as exc:
        raise ReconstructionError(f"--pointmaps {gen.name} is not available in this installation ({exc})") from None
    kwargs.update(gen.fixed_kwargs)
    return func(work, pairs, align_side=opts.align_side, options=StereoOptions(), progress=opts.progress,
                max_pairs_per_view=max_pairs_per_view, **kwargs)


def _components(n: int, edges: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected groups of views 0..n-1 under `edges`, each sorted, largest first (ties: lowest view)."""
    from scipy.cluster.hierarchy import DisjointSet

    sets = DisjointSet(range(n))
    for a, b in edges:
        sets.merge(a, b)
    return sorted((sorted(g) for g in sets.subsets()), key=lambda g: (-len(g), g[0]))


def largest_connected_group(views: Sequence[InputView], pm, skipped: dict[str, str]) -> set[int]:
    """Views of the largest group linked by pointmap pairs; the others go to `skipped` with the
    reasons of their dropped pairs. ReconstructionError when no pair could be related."""
    names = [v.name for v in views]
    ok_edges = sorted({(min(p.i, p.j), max(p.i, p.j)) for p in pm.pairs})
    if not ok_edges:
        reasons = "; ".join(f"{names[int(k.split('_')[0])]}-{names[int(k.split('_')[1])]}: {r}"
                            for k, r in pm.dropped.items())
        raise ReconstructionError(f"no reconstruction possible: no image pair could be related ({reasons})")
    main = set(_components(len(views), ok_edges)[0])
    for k in range(len(views)):
        if k in main:
            continue
        mine = {key: r for key, r in pm.dropped.items() if k in map(int, key.split("_"))}
        why = "; ".join(f"with {names[[int(x) for x in key.split('_') if int(x) != k][0]]}: {r}"
                        for key, r in mine.items())
        skipped[names[k]] = ("not connected to the largest group of overlapping views"
                             + (f" ({why})" if why else ""))
    return main


def _pairs_for_alignment(pairs: list, views: set[int]) -> list:
    strong = [p for p in pairs if min(int(p.valid_i.sum()), int(p.valid_j.sum())) >= MIN_ALIGN_PIXELS]
    if len(strong) == len(pairs):
        return pairs
    comps = _components(max(views) + 1, [(p.i, p.j) for p in strong])
    if any(views <= set(c) for c in comps):
        logger.info("%d weak pair prediction(s) left out of the alignment (kept for the refinement)",
                    len(pairs) - len(strong))
        return strong
    return pairs


# ------------------------------------------------------------------------------------------
# stage 3: global alignment and its fallback
# ------------------------------------------------------------------------------------------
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


def _align_iters(opts: ReconOptions) -> int:
    if opts.align_iters is not None:
        return int(opts.align_iters)
    return 10 if opts.refine else 60


def _align(pairs, cams, names, opts: ReconOptions, optimize_focal: bool):
    from recon.align import global_align

    with _torch_threads(opts.torch_threads):
        return global_align(pairs, cams, names, optimize_focal=optimize_focal, device=opts.device,
                            seed=opts.seed, max_iters=_align_iters(opts))


def global_alignment(pairs, cams, names, opts: ReconOptions):
    """recon.align.global_align; with `optimize_focal`, retried with the initial focal lengths when
    it fails (the refinement still frees them). ValueError when no finite solution comes out."""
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


def incremental_registration(pm, work, group: list[int], align_cams, skipped: dict[str, str], why: str,
                             guessed: Sequence[int] = (), refine_focal: bool = False
                             ) -> tuple[Any, dict[int, Intrinsics]]:
    """Fallback stage when the global alignment fails: a Scene from incremental registration +
    pose-known depth fusion; the bundle adjustment then refines it as usual. Also returns the
    registered `guessed` views' intrinsics as the registration's local adjustments left them
    (working resolution): the poses were found with those values, so the final adjustment starts
    from them, not from the prior."""
    from recon.refine import depth_from_pairs, incremental_init
    from recon.scene import Scene

    inc = incremental_init([w.intrinsics for w in work], pm.features, pm.geometries, group, guessed=guessed,
                           refine_focal=refine_focal)
    if len(inc.registered) < 2:
        raise ReconstructionError(f"no reconstruction possible: global alignment failed ({why}) and incremental "
                                  f"registration found no initial pair")
    for k in group:
        if k not in inc.registered:
            skipped.setdefault(work[k].name, f"not registered: {inc.reasons.get(k, 'no usable 2D-3D matches')}")
    reg = inc.registered
    refined_guesses = {k: inc.intrinsics[k] for k in guessed if k in reg and inc.intrinsics is not None}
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
    scene = Scene(view_names=[work[k].name for k in reg], cam_to_world=[c2w[k] for k in reg],
                  intrinsics=[align_cams[k] for k in reg], depth=[depth[k] for k in reg],
                  conf=[conf[k] for k in reg], masks=[mask[k] for k in reg], metric=metric,
                  skipped={work[k].name: skipped[work[k].name] for k in group if k not in c2w},
                  info={"initialisation": "incremental registration (global alignment failed)",
                        "alignment_error": why, "incremental": inc.to_json()})
    return scene, refined_guesses


def _in_view_order(scene, names: Sequence[str]):
    """The scene's views re-ordered to `names` (the reconstructed views in input order)."""
    from recon.scene import Scene

    order = [scene.view_names.index(n) for n in names]
    return Scene(view_names=list(names), cam_to_world=[np.asarray(scene.cam_to_world[o]) for o in order],
                 intrinsics=[scene.intrinsics[o] for o in order], depth=[scene.depth[o] for o in order],
                 conf=[scene.conf[o] for o in order], masks=[scene.masks[o] for o in order],
                 metric=scene.metric, skipped=dict(scene.skipped), loss=scene.loss, info=scene.info)


# ------------------------------------------------------------------------------------------
# stage 4, the refinement and the checks of the intrinsics, is recon.refinement_stage; the whole job
# ------------------------------------------------------------------------------------------
def reconstruct_views(views: list[InputView], opts: ReconOptions, skipped: dict[str, str] | None = None
                      ) -> Reconstruction:
    """Pointmaps -> global alignment -> refinement on views that carry intrinsics.
    ReconstructionError when no reconstruction is possible (fewer than two views linked by a pair)."""
    import cv2

    from recon.pointmaps import align_intrinsics
    from recon.scene import Scene

    skipped = {} if skipped is None else skipped
    timings: dict[str, float] = {}
    if len(views) < 2:
        names = ", ".join(v.name for v in views) or "none"
        raise ReconstructionError(f"no reconstruction possible: need at least two usable images, got {len(views)} "
                                  f"({names})" + (f"; skipped: {skipped}" if skipped else ""))
    t0 = time.perf_counter()
    work = working_views(views, opts)
    timings["prepare_s"] = time.perf_counter() - t0
    peer = _start_self_calibrated_peer(views, work, opts)
    pairs, max_ppv = pair_graph(len(work), opts)
    t0 = time.perf_counter()
    # the sensitivity after the refinement needs them: loaded beside the pairs' C code, joined
    # before anything forks
    kernels = _bundle_kernels_loading() if opts.refine else None
    try:
        pm = pairwise_pointmaps(work, pairs, opts, max_ppv)
    finally:
        if kernels is not None:
            kernels.join()
    timings["pointmaps_s"] = time.perf_counter() - t0
    group = largest_connected_group(views, pm, skipped)
    align_cams = [align_intrinsics(w.intrinsics, opts.align_side) for w in work]
    align_pairs = _pairs_for_alignment([p for p in pm.pairs if p.i in group and p.j in group], group)
    t0 = time.perf_counter()
    start_intrinsics: dict[int, Intrinsics] = {}
    try:
        scene = global_alignment(align_pairs, align_cams, [w.name for w in work], opts)
    except ValueError as exc:
        if not opts.refine:
            raise ReconstructionError(f"no reconstruction possible: global alignment failed ({exc})") from None
        logger.warning("global alignment failed (%s); initialising the refinement by incremental "
                       "registration instead", exc)
        scene, start_intrinsics = incremental_registration(pm, work, sorted(group), align_cams, skipped, str(exc),
                                                           guessed_views(views, sorted(group), opts),
                                                           opts.optimize_focal)
    timings["align_s"] = time.perf_counter() - t0
    for name, reason in scene.skipped.items():
        skipped.setdefault(name, reason)
    index_of = {v.name: k for k, v in enumerate(views)}
    recon_idx = sorted(index_of[n] for n in scene.view_names)
    scene = _in_view_order(scene, [views[k].name for k in recon_idx])
    aligned = list(scene.cam_to_world)
    ref = refinement(views, work, pm, scene, recon_idx, opts, timings, peer, start_intrinsics)
    if ref.self_calibration is not None and ref.self_calibration.replaced:
        return _rebuilt_with_self_calibration(views, recon_idx, ref, opts, skipped, timings)
    scene_out = Scene(view_names=scene.view_names, cam_to_world=[ref.cam_to_world[k] for k in recon_idx],
                      intrinsics=scene.intrinsics, depth=scene.depth, conf=scene.conf, masks=scene.masks,
                      metric=scene.metric, skipped=dict(skipped), loss=scene.loss, info=scene.info)
    cue = _cue_record(views, recon_idx)
    # full-resolution intrinsics (estimated values flow back where they were optimised)
    for n, k in enumerate(recon_idx):
        if opts.optimize_focal or k in ref.changed:
            h, w = views[k].rgb.shape[:2]
            views[k].intrinsics = scene_out.intrinsics[n].resized_to(w, h)
            views[k].source = f"{views[k].source}+{'optimized' if opts.optimize_focal else 'refined'}"
    align_images = [cv2.resize(views[k].rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
                    for k, cam in zip(recon_idx, scene_out.intrinsics)]
    info = {"aligned_cam_to_world": aligned, "cue_intrinsics": cue}
    pp_check = _principal_point_stage(views, pm, ref, recon_idx, opts, timings)
    if pp_check is not None:
        info["principal_point_check"] = pp_check.to_json({k: views[k].name for k in recon_idx})
        info["principal_point_poses"] = {views[t.view].name: {views[k].name: T for k, T in t.freed_cam_to_world.items()}
                                         for t in pp_check.tests}
    if ref.result is not None and ref.result.joint_models:
        info["selection_poses"] = {label: {views[k].name: T[k] for k in recon_idx}
                                   for label, (_, T) in ref.result.joint_models.items()}
    if ref.self_calibration is not None:
        info["self_calibration"] = ref.self_calibration.to_json({k: views[k].name for k in recon_idx})
        info["self_calibration_poses"] = _named_poses(views, ref.self_calibration)
        alternative = alternative_cameras(views, recon_idx, list(scene_out.cam_to_world), ref.self_calibration)
        if alternative is not None:
            info["alternative_cameras"] = alternative
    return Reconstruction(views, recon_idx, list(scene_out.cam_to_world), scene_out, pm, ref.result, skipped,
                          list(pairs), timings, align_images, info=info)


def _cue_record(views: list[InputView], idx: Sequence[int]) -> dict[str, dict[str, Any]]:
    """{name: the intrinsics each view came in with, their source and confidence} (the report's cue)."""
    return {views[k].name: {"intrinsics": views[k].intrinsics.to_dict(), "source": views[k].source,
                            "confidence": views[k].confidence} for k in idx}



def _rebuilt_with_self_calibration(views: list[InputView], recon_idx: list[int], ref: Refinement, opts: ReconOptions,
                                   skipped: dict[str, str], timings: dict[str, float]) -> Reconstruction:
    """The reconstruction again, from the pairs on, with the self-calibrated intrinsics in place of
    the cue of the views both reconstructions registered (the pairs' verification and dense stereo
    used the cue); the other views keep theirs, held - except those whose multi-view cue falls with
    the replaced ones (`_discredited_with_replaced`), which become guesses. The report keeps the cue,
    the first pass's model selection and the comparison that replaced it."""
    from dataclasses import replace

    from calib.prior import prior_intrinsics

    check = ref.self_calibration
    names = {k: views[k].name for k in recon_idx}
    cue = _cue_record(views, recon_idx)
    first_selection = (ref.result.selection if ref.result is not None else None) or {}
    logger.warning("the self-calibrated reconstruction explains the tracks clearly better than the intrinsic cue "
                   "(statistic %.1f > %.1f): reconstructing again with its intrinsics", check.statistic,
                   check.threshold)
    discredited = _discredited_with_replaced(views, recon_idx, check)
    if discredited:
        logger.warning("%s: the multi-view estimate these views shared with the replaced ones is rejected with "
                       "them; using the field-of-view prior (a guess, refined)",
                       ", ".join(views[k].name for k in discredited))
    for k, cam in check.intrinsics.items():
        h, w = views[k].rgb.shape[:2]
        views[k].intrinsics = cam.resized_to(w, h)
        views[k].source = "self-calibration"
    for k in discredited:
        h, w = views[k].rgb.shape[:2]
        views[k].intrinsics = prior_intrinsics(w, h)
        views[k].source = "prior"
    again = reconstruct_views(views, replace(opts, self_calibration=False, select_intrinsics=False), dict(skipped))
    report = dict(first_selection)
    replaced_names = ", ".join(views[k].name for k in sorted(check.intrinsics))
    report["decisions"] = {**(first_selection.get("decisions") or {}),
                           **{views[k].name: "replaced (self-calibration)" for k in check.intrinsics},
                           **{views[k].name: f"guessed (the multi-view estimate it shared with {replaced_names} was "
                                             "replaced; field-of-view prior, refined)" for k in discredited}}
    report["self_calibration"] = check.to_json(names)
    report["first_pass_decisions"] = first_selection.get("decisions")
    if again.refine is not None:
        again.refine.selection = report
    again.info["cue_intrinsics"] = cue
    again.info["self_calibration"] = check.to_json(names)
    again.info["self_calibration_poses"] = _named_poses(views, check)
    again.timings = {**{f"first_pass_{k}": v for k, v in timings.items()}, **again.timings}
    return again


def reconstruct(images: Any, intrinsics: Mapping[str, Any] | None = None,
                options: ReconOptions | None = None, depth_model: Any = None) -> Reconstruction:
    """The main job as a library call.

    images: image paths, (name, array) pairs, a {name: array} mapping, or (H, W, 3) arrays
    (named image_000.png, ...); arrays are RGB (uint8, uint16 or float in [0, 1]).
    intrinsics: {name: Intrinsics or calib.CalibrationResult} of the images whose cameras are
    known (at any resolution of the same aspect; a CalibrationResult keeps its source); the others are calibrated with `calib.calibrate(method=options.calib_method)`,
    anchored by the known ones. options.intrinsics_file adds entries from an intrinsics.json.
    Returns a Reconstruction (poses camera-to-world, OpenCV axes; per-view intrinsics and their
    source; the pair graph with each pair's status; refinement statistics; how far the poses can
    be trusted, `pose_reliability`; timings).
    depth_model: a loaded depth model for `options.depth_source` (see `estimate_depths`).
    ReconstructionError when fewer than two usable, related views remain.
    """
    from recon.refine import quiet_pycolmap

    opts = options or ReconOptions()
    quiet_pycolmap()
    skipped: dict[str, str] = {}
    t0 = time.perf_counter()
    views = load_views(images, skipped)
    if opts.pointmaps == "depth" and opts.depth_source is None:
        if opts.depth_dir is None:
            raise ReconstructionError("--pointmaps depth needs --depth-dir DIR with <stem>.npy metric depth per "
                                      "image, or --depth dmcalib")
        attach_depths(views, Path(opts.depth_dir))
    t_read = time.perf_counter() - t0
    if len(views) < 2:
        raise ReconstructionError(
            f"no reconstruction possible: need at least two usable images, got {len(views)}"
            + (f" (skipped: {'; '.join(f'{k}: {v}' for k, v in skipped.items())})" if skipped else ""))
    given = dict(intrinsics or {})
    if opts.intrinsics_file is not None:
        entries = load_intrinsics_file(Path(opts.intrinsics_file))
        logger.info("intrinsics from %s (%d entries)", opts.intrinsics_file, len(entries))
        given = {**entries, **given}
    t0 = time.perf_counter()
    views = resolve_intrinsics(views, given, opts, skipped, given_file=opts.intrinsics_file)
    t_calib = time.perf_counter() - t0
    if opts.pointmaps == "depth" and opts.depth_source is not None:
        t0 = time.perf_counter()
        estimate_depths(views, opts, depth_model)
        t_read += time.perf_counter() - t0
    result = reconstruct_views(views, opts, skipped)
    result.timings = {"read_s": t_read, "calibrate_s": t_calib, **result.timings}
    failed = result.refine is not None and not result.refine.ok
    result.pose_reliability = assess_pose_reliability(
        result.sources, (result.refine.selection if result.refine is not None else None),
        result.info.get("self_calibration"), _self_calibration_enabled(opts), result.intrinsics,
        refinement_failure=result.refine.message if failed else None,
        principal_points=result.info.get("principal_point_check"))
    log = logger.warning if result.pose_reliability.status == "uncertain" else logger.info
    log("%s", result.pose_reliability.summary())
    t0 = time.perf_counter()
    sensitivity = _principal_point_sensitivity(result)
    result.timings["principal_point_sensitivity_s"] = time.perf_counter() - t0
    if sensitivity is not None:
        result.pose_reliability.principal_point_sensitivity = sensitivity.to_json()
        logger.info("%s", sensitivity.summary())
    result.info["num_input_images"] = len(views) + len([n for n in skipped if n not in {v.name for v in views}])
    return result


def _bundle_kernels_loading() -> threading.Thread:
    """A started thread that loads calib.bundle's numba kernels (from numba's on-disk cache, about
    0.4 s of Python the first time in a process): the calibration ran them in worker processes,
    and the principal-point sensitivity at the end needs them in this one."""
    from calib.bundle import warm_up

    thread = threading.Thread(target=warm_up, name="bundle-kernels", daemon=True)
    thread.start()
    return thread


def _principal_point_sensitivity(result: Reconstruction):
    """recon.identifiability.assess_principal_point_sensitivity at the final adjustment (None where
    it did not run); a failure here is logged, never fatal."""
    from recon.identifiability import assess_principal_point_sensitivity

    ref = result.refine
    if ref is None or not ref.ok or result.pointmaps is None:
        return None
    feats = result.pointmaps.features
    cams = [v.intrinsics.resized_to(f.width, f.height) for v, f in zip(result.views, feats)]
    names = [v.name for v in result.views]
    guessed = [k for k in result.recon_idx if base_source(result.views[k].source) == "prior"]
    estimated = [k for k in result.recon_idx if not is_given_source(result.views[k].source)]
    try:
        return assess_principal_point_sensitivity(ref, feats, cams, names, guessed, estimated)
    except (ValueError, np.linalg.LinAlgError) as exc:
        logger.info("principal-point sensitivity not computed (%s)", exc)
        return None


def reconstruct_dir(scene_dir: Path, opts: ReconOptions, depth_model: Any = None) -> tuple[Reconstruction, list[str]]:
    """Read SCENE_DIR (images directly or in images/, optional intrinsics.json) and reconstruct
    (no files written). Returns (result, names of ignored non-image files)."""
    scene_dir = Path(scene_dir)
    paths, ignored = collect_images(scene_dir)
    if ignored:
        logger.info("ignoring %d non-image file(s): %s", len(ignored), ", ".join(ignored[:10]))
    if not paths:
        raise ReconstructionError(f"{scene_dir}: no image files found"
                                  + (f" (ignored non-image files: {', '.join(ignored[:5])})" if ignored else ""))
    if opts.intrinsics_file is None and (scene_dir / "intrinsics.json").is_file():
        from dataclasses import replace

        opts = replace(opts, intrinsics_file=scene_dir / "intrinsics.json")
    result = reconstruct(paths, options=opts, depth_model=depth_model)
    result.info["num_input_images"] = len(paths)
    return result, ignored
