"""The work of `run_batch`: what a scene folder and a complete output are, the task bodies that
run inside the workers (a scene reconstruction, a calibration chunk, the learned-calibrator
actor), and the batch summary (batch.json / batch.md). The command itself is `pipelines.run_batch`.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import (
    UserError,
    write_json,
)
from pipelines.batch import BatchRun, EngineOptions, ModelActorPool, Task, TaskResult, one_line

logger = logging.getLogger("pipelines.run_batch")

JOBS = ("recon", "calibrate")
COLMAP_FILES = ("cameras.bin", "images.bin", "points3D.bin")
#: run_sparse_recon options the batch sets itself
RESERVED_RECON_OPTIONS = ("-o", "--out", "--overwrite")


# ------------------------------------------------------------------------------------------
# scenes and completeness
# ------------------------------------------------------------------------------------------
def _has_images(folder: Path) -> bool:
    from calib.image_io import is_image_file

    folder = folder / "images" if (folder / "images").is_dir() else folder
    return any(p.is_file() and not p.name.startswith(".") and is_image_file(p) for p in folder.iterdir())


def find_scenes(root: Path) -> tuple[list[Path], list[str]]:
    """Scene folders under ROOT (sorted; images directly or in images/) and the names of the other
    sub-folders (no images)."""
    if not root.is_dir():
        raise UserError(f"{root}: not a folder")
    scenes, other = [], []
    for sub in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        (scenes if _has_images(sub) else other).append(sub)
    if not scenes:
        hint = " (it holds images itself: run `run_sparse_recon` on it)" if _has_images(root) else ""
        raise UserError(f"{root}: no scene folders (sub-folders with images){hint}")
    return scenes, [p.name for p in other]


def _json_object(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def output_complete(out_dir: Path) -> bool:
    """A finished run_sparse_recon output: cameras.json and report.json parse as JSON objects and
    colmap/ holds non-empty cameras.bin, images.bin, points3D.bin."""
    if _json_object(out_dir / "cameras.json") is None or _json_object(out_dir / "report.json") is None:
        return False
    return all((out_dir / "colmap" / f).is_file() and (out_dir / "colmap" / f).stat().st_size > 0
               for f in COLMAP_FILES)


def scene_summary(report: dict[str, Any]) -> dict[str, Any]:
    """The batch-summary fields of one scene's report.json."""
    images = report.get("images", {})
    gt = report.get("ground_truth") or {}
    poses = gt.get("poses") or {}
    dist = gt.get("relative_distance") or {}
    out = {
        "num_images": report.get("num_images"),
        "registered": report.get("num_reconstructed", len(images)),
        "intrinsics_sources": dict(Counter(v.get("intrinsics_source", "?") for v in images.values())),
        "skipped": len(report.get("skipped", {})),
        "poses": (report.get("poses") or {}).get("status"),  # recon.pose_reliability
        "recon_seconds": (report.get("timings") or {}).get("total_s"),
    }
    if poses:
        out["gt"] = {k: poses.get(k) for k in ("max_rel_rot_deg", "mean_rel_rot_deg", "max_centre_err_pct",
                                               "mean_centre_err_pct")}
        if dist:
            out["gt"]["median_rel_dist_err"] = dist.get("median_rel_dist_err")
    return out


# ------------------------------------------------------------------------------------------
# tasks (run inside the workers)
# ------------------------------------------------------------------------------------------
def recon_scene(scene_dir: str, out_dir: str, job_args: list[str], overwrite: bool,
                depth_target: Any = None) -> dict[str, Any]:
    """`run_sparse_recon SCENE -o OUT JOB_ARGS` in this process -> the scene's summary fields.
    depth_target: the shared depth-model actor (or in-process host) for `--depth dmcalib`."""
    from pipelines.run_sparse_recon import build_parser, options_from_args, run

    args = build_parser().parse_args([scene_dir, *job_args])
    opts = options_from_args(args)
    opts.progress = False
    model = None if depth_target is None else DepthModelClient(depth_target)
    report = run(Path(scene_dir), Path(out_dir), opts, overwrite=overwrite, depth_model=model)
    return scene_summary(report)


class LearnedDepth:
    """Body of a long-lived depth-model actor for `--job recon -- --pointmaps depth --depth dmcalib`:
    DM-Calib's depth model, loaded once per actor (one per GPU), estimating each scene's views as
    one batch. Items are (RGB image, Intrinsics); returns their depth maps (metres)."""

    def __init__(self, weights: Any, base: Any, dtype: str | None = None, device: str = "cpu"):
        from depth.api import load_dmdepth

        self.model = load_dmdepth(weights, base, device, dtype)

    @classmethod
    def from_pretrained(cls, **kwargs: Any) -> "LearnedDepth":
        return cls(**kwargs)

    def __call__(self, items: list[tuple[Any, Any]], domain: str = "outdoor") -> list[Any]:
        results = self.model.estimate_batch([im for im, _ in items], [cam for _, cam in items], domain=domain)
        return [r.depth for r in results]


class DepthModelClient:
    """What a reconstruction task sees of the shared depth model: `estimate_batch` (the interface
    `recon.pipeline.estimate_depths` uses), sent to the actor (or the in-process host)."""

    def __init__(self, target: Any):
        self.target = target

    def estimate_batch(self, images: list[Any], intrinsics: list[Any], domain: str = "outdoor") -> list[Any]:
        from depth.result import DepthResult

        items, kwargs = list(zip(images, intrinsics)), {"domain": domain}
        if hasattr(self.target, "run") and hasattr(self.target.run, "remote"):
            import ray

            depths = ray.get(self.target.run.remote("__call__", items, kwargs))
        else:
            depths = self.target.run("__call__", items, kwargs)
        return [DepthResult(np.asarray(d, np.float32), np.asarray(d) > 0, "dmcalib:shared model", cam)
                for d, cam in zip(depths, intrinsics)]


def learned_depth_pool(job_args: list[str], engine: EngineOptions, factory: str = "pipelines.batch_jobs:LearnedDepth"
                       ) -> ModelActorPool | None:
    """One depth-model actor per GPU (CPU actors without) when the recon job asks for
    `--pointmaps depth --depth dmcalib`; None otherwise."""
    from pipelines.run_sparse_recon import build_parser

    args = build_parser().parse_args(["-", *job_args])
    if args.pointmaps != "depth" or args.depth_source != "dmcalib":
        return None
    return ModelActorPool(factory, {"weights": args.dmcalib_weights, "base": args.dmcalib_base,
                                    "dtype": args.dtype}, options=engine, batch_size=64)


def _calibrate_call(paths: list[Path], job_args: list[str]):
    """calib.calibrate with the `calibrate` command's options."""
    from pipelines.calibrate import build_parser, calibrate_from_args

    return calibrate_from_args(paths, build_parser().parse_args([*map(str, paths), *job_args]))


def _entry(result) -> dict[str, Any]:
    return dict(result.intrinsics.to_dict(), source=result.source, confidence=round(float(result.confidence), 4))


def _readable(paths: list[str]) -> tuple[list[Path], dict[str, str]]:
    from calib.image_io import ImageReadError, open_image_file

    readable, skipped = [], {}
    for p in map(Path, paths):
        try:
            with open_image_file(p):
                pass
            readable.append(p)
        except ImageReadError as exc:
            skipped[p.name] = f"unreadable: {exc}"
    return readable, skipped


def _calibrated_chunk(paths: list[str], out_file: str, entries_of) -> dict[str, Any]:
    """{"inputs", "images": {name: intrinsics + source + confidence}, "skipped": {name: reason}} of
    one chunk, `entries_of(readable paths)` giving one entry per readable image; also written
    atomically to `out_file` (for --resume)."""
    readable, skipped = _readable(paths)
    entries = entries_of(readable) if readable else []
    doc = {"inputs": [Path(p).name for p in paths], "images": {p.name: e for p, e in zip(readable, entries)},
           "skipped": skipped}
    write_json(out_file, doc)
    return doc


def calibrate_chunk(paths: list[str], job_args: list[str], out_file: str) -> dict[str, Any]:
    """Calibrate one chunk of images in this process (see `_calibrated_chunk`)."""
    return _calibrated_chunk(paths, out_file, lambda readable: [_entry(r) for r in _calibrate_call(readable, job_args)])


class LearnedCalibrator:
    """Body of a long-lived model actor for `--job calibrate -- --method dmcalib ...`: the DM-Calib
    model is loaded once per actor (one per GPU) and kept between batches of image paths."""

    def __init__(self, job_args: list[str], device: str = "cpu"):
        from pipelines.calibrate import build_parser

        self.job_args, self.device = list(job_args), device
        self.args = build_parser().parse_args(["-", *job_args])
        self.args.device = device

    @classmethod
    def from_pretrained(cls, job_args: list[str], device: str = "cpu") -> "LearnedCalibrator":
        return cls(job_args, device)

    def __call__(self, paths: list[Path]) -> list[dict[str, Any]]:
        """One intrinsics entry per image (DM-Calib batches the images of the call)."""
        from pipelines.calibrate import calibrate_from_args

        return [_entry(r) for r in calibrate_from_args(list(paths), self.args)]


def uses_learned_model(job_args: list[str]) -> bool:
    """Whether the calibrate job runs the learned calibrator (then on model actors)."""
    from pipelines.calibrate import build_parser

    args = build_parser().parse_args(["-", *job_args])
    return args.method == "dmcalib"


def run_learned_calibration(tasks: list[Task], job_args: list[str], engine: EngineOptions, on_result
                            ) -> BatchRun:
    """The calibrate chunks through ModelActorPool (one DM-Calib actor per GPU, CPU actors without),
    each chunk's images batched; a failing chunk is recorded and the others go on."""
    t0 = time.perf_counter()
    results: list[TaskResult] = []
    with ModelActorPool("pipelines.batch_jobs:LearnedCalibrator", {"job_args": list(job_args)}, method="__call__",
                        batch_size=8, options=engine) as pool:
        startup = time.perf_counter() - t0
        for task in tasks:
            paths, _, out_file = task.args
            ts = time.perf_counter()
            try:
                doc = _calibrated_chunk(paths, out_file, pool.map)
                res = TaskResult(task.key, True, doc, seconds=time.perf_counter() - ts)
            except Exception as exc:  # noqa: BLE001 - recorded per chunk, the batch goes on
                res = TaskResult(task.key, False, error=one_line(exc), seconds=time.perf_counter() - ts)
            results.append(res)
            on_result(res)
        slots = pool.num_actors
    return BatchRun(results, "serial" if engine.serial else "ray", slots, startup, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------
# summary
# ------------------------------------------------------------------------------------------
def _fmt(x: Any, nd: int = 3) -> str:
    return "-" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def batch_markdown(doc: dict[str, Any]) -> str:
    """batch.md: one row per task."""
    eng = doc["engine"]
    t = doc["totals"]
    status = (f"{t['done']} done, {t['failed']} failed, {t['resumed']} already complete (--resume), "
              f"{t['pending']} pending; engine {eng.get('engine', '-')}, {eng.get('slots', '-')} slots, "
              f"Ray start-up {_fmt(eng.get('startup_s'), 1)} s, wall {_fmt(doc.get('wall_s'), 1)} s.")
    lines = [f"# Batch `{doc['job']}`: {doc['root']}", "", status, ""]
    if doc["job"] == "recon":
        lines += [("| scene | status | registered | poses | intrinsics sources | max rel-rot (deg) | max centre err (%) "
                   "| median rel. dist. err | time (s) | error |"), "|---|---|---|---|---|---|---|---|---|---|"]
        for r in doc["tasks"]:
            gt = r.get("gt") or {}
            src = ", ".join(f"{k} x{v}" for k, v in (r.get("intrinsics_sources") or {}).items()) or "-"
            reg = f"{r['registered']}/{r['num_images']}" if r.get("registered") is not None else "-"
            lines.append(f"| {r['name']} | {r['status']} | {reg} | {r.get('poses') or '-'} | {src} | "
                         f"{_fmt(gt.get('max_rel_rot_deg'))} | "
                         f"{_fmt(gt.get('max_centre_err_pct'), 2)} | {_fmt(gt.get('median_rel_dist_err'), 4)} | "
                         f"{_fmt(r.get('seconds'), 1)} | {r.get('error') or ''} |")
    else:
        lines += ["| chunk | status | images | calibrated | sources | skipped | time (s) | error |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in doc["tasks"]:
            src = ", ".join(f"{k} x{v}" for k, v in (r.get("intrinsics_sources") or {}).items()) or "-"
            lines.append(f"| {r['name']} | {r['status']} | {r.get('num_images', '-')} | {r.get('registered', '-')} | "
                         f"{src} | {r.get('skipped', '-')} | {_fmt(r.get('seconds'), 1)} | {r.get('error') or ''} |")
    return "\n".join(lines) + "\n"


class Summary:
    """batch.json / batch.md in OUT, rewritten (atomically) whenever a task finishes."""

    def __init__(self, out: Path, root: Path, job: str, names: list[str], job_args: list[str],
                 engine: EngineOptions, ignored: list[str]):
        self.out = out
        self.doc: dict[str, Any] = {
            "root": str(root), "out": str(out), "job": job, "job_args": job_args, "ignored_folders": ignored,
            "engine": {"options": engine.to_json()}, "wall_s": None,
            "tasks": [{"name": n, "status": "pending"} for n in names],
        }
        self._index = {n: k for k, n in enumerate(names)}
        self._t0 = time.perf_counter()

    def set(self, name: str, **fields: Any) -> None:
        self.doc["tasks"][self._index[name]].update(fields)

    def record(self, res: TaskResult) -> None:
        fields: dict[str, Any] = {"status": "done" if res.ok else "failed", "seconds": res.seconds,
                                  "host": res.host, "pid": res.pid, "error": res.error or None}
        if res.ok and isinstance(res.value, dict):
            fields.update(res.value)
        self.set(res.key, **fields)
        self.write()

    def finish(self, run: BatchRun) -> None:
        self.doc["engine"].update(engine=run.engine, slots=run.slots, startup_s=run.startup_s)
        self.write()

    def write(self) -> None:
        status = Counter(t["status"] for t in self.doc["tasks"])
        self.doc["totals"] = {"tasks": len(self.doc["tasks"]), "done": status["done"], "failed": status["failed"],
                              "resumed": status["complete"], "pending": status["pending"]}
        self.doc["wall_s"] = time.perf_counter() - self._t0
        write_json(self.out / "batch.json", self.doc)
        tmp = self.out / ".batch.md.tmp"
        tmp.write_text(batch_markdown(self.doc))
        tmp.replace(self.out / "batch.md")


def chunk_summary(doc: dict[str, Any]) -> dict[str, Any]:
    return {"num_images": len(doc.get("inputs", [])), "registered": len(doc.get("images", {})),
            "intrinsics_sources": dict(Counter(v.get("source", "?") for v in doc.get("images", {}).values())),
            "skipped": len(doc.get("skipped", {}))}
