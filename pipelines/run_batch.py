"""`run_batch ROOT -o OUT [--job recon|calibrate] [--workers N] [--address ADDR] [--resume] [-- OPTIONS]`
- many scenes (or a large photo collection) at once, on Ray (pipelines.batch).

--job recon (default): every folder under ROOT laid out as a `run_sparse_recon` scene (images
directly or in images/) is one task: `run_sparse_recon SCENE -o OUT/<scene> OPTIONS`, written
atomically as by the single command. A scene that fails (bad input, no reconstruction) is recorded
with its error and the batch goes on; a worker process that dies is retried (`--retries`).
--job calibrate: the images of ROOT (directly or in images/) are cut into chunks of `--chunk`
images, each chunk one `calib.calibrate` task (OPTIONS are `calibrate`'s: --method, --max-side, ...;
multi-view self-calibration sees one chunk at a time); the merged result is OUT/intrinsics.json
(the `calibrate` format), each chunk's is kept in OUT/chunks/ for --resume.
--resume skips the work already complete: a scene whose OUT/<scene> holds cameras.json and
report.json (both parseable JSON objects) and colmap/{cameras,images,points3D}.bin; a chunk whose
OUT/chunks/chunk_NNNN.json lists exactly the chunk's images. Stale temporary folders of dead runs
in OUT are removed first.
Summary: OUT/batch.json and OUT/batch.md (per scene: registered views, intrinsics sources, errors
against gt/ when present, time, the error of a failed one), rewritten as tasks finish.
Exit status: 0 when every task succeeded, 1 when some failed (see the summary), 2 on bad usage.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path
from typing import Any

from pipelines._common import (
    UserError,
    clean_stale_partials,
    cli_entry,
    setup_logging,
    write_json,
)
from pipelines.batch import EngineOptions, Task, TaskResult, run_tasks
from pipelines.batch_jobs import (  # noqa: F401 - the task bodies and summary, re-exported
    COLMAP_FILES,
    JOBS,
    RESERVED_RECON_OPTIONS,
    LearnedCalibrator,
    Summary,
    _json_object,
    batch_markdown,
    calibrate_chunk,
    chunk_summary,
    find_scenes,
    learned_depth_pool,
    output_complete,
    recon_scene,
    run_learned_calibration,
    scene_summary,
    uses_learned_model,
)

logger = logging.getLogger("pipelines.run_batch")

# ------------------------------------------------------------------------------------------
# jobs
# ------------------------------------------------------------------------------------------
def plan_recon(root: Path, out: Path, job_args: list[str], resume: bool, overwrite: bool
               ) -> tuple[list[Task], dict[str, dict[str, Any]], list[str], list[str]]:
    """(tasks to run, {scene: summary} of complete outputs skipped by --resume, all scene names,
    ignored folder names)."""
    bad = [a for a in job_args if a.split("=")[0] in RESERVED_RECON_OPTIONS]
    if bad:
        raise UserError(f"options after -- must not set {', '.join(bad)} (run_batch writes OUT/<scene> itself)")
    from pipelines.run_sparse_recon import build_parser

    try:  # check the options once here, not once per scene in the workers
        build_parser().parse_args([str(root), *job_args])
    except SystemExit:
        raise UserError(f"bad run_sparse_recon options after --: {' '.join(job_args)}") from None
    scenes, ignored = find_scenes(root)
    tasks, complete = [], {}
    for scene in scenes:
        dst = out / scene.name
        if dst.exists():
            if resume and output_complete(dst):
                complete[scene.name] = scene_summary(_json_object(dst / "report.json") or {})
                continue
            if not (resume or overwrite):
                raise UserError(f"{dst}: output exists; pass --resume to skip complete scenes or --overwrite")
        tasks.append(Task(scene.name, recon_scene, (str(scene), str(dst), list(job_args), True)))
    return tasks, complete, [s.name for s in scenes], ignored


def plan_calibrate(root: Path, out: Path, job_args: list[str], chunk: int, resume: bool
                   ) -> tuple[list[Task], dict[str, dict[str, Any]], list[str]]:
    """(chunk tasks to run, {chunk: result} already complete, all chunk names)."""
    from calib.image_io import ImageReadError, list_images

    try:
        images = list_images(root)
    except ImageReadError as exc:
        raise UserError(str(exc)) from None
    if not images:
        raise UserError(f"{root}: no image files found")
    names = [p.name for p in images]
    if len(set(names)) != len(names):
        raise UserError(f"{root}: two images share a file name")
    from pipelines.calibrate import build_parser

    try:
        build_parser().parse_args([str(images[0]), *job_args])
    except SystemExit:
        raise UserError(f"bad calibrate options after --: {' '.join(job_args)}") from None
    tasks, complete, chunk_names = [], {}, []
    for k in range(0, len(images), chunk):
        part = images[k:k + chunk]
        name = f"chunk_{k // chunk:04d}"
        chunk_names.append(name)
        file = out / "chunks" / f"{name}.json"
        done = _json_object(file) if resume else None
        if done is not None and done.get("inputs") == [p.name for p in part]:
            complete[name] = done
            continue
        tasks.append(Task(name, calibrate_chunk, ([str(p) for p in part], list(job_args), str(file))))
    return tasks, complete, chunk_names


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="run_batch", description=__doc__.split("\n")[0].strip("`"),
                                epilog="Options after -- go to each job (run_sparse_recon's or calibrate's).")
    p.add_argument("root", type=Path, help="folder of scene folders (--job recon) or of images (--job calibrate)")
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    p.add_argument("--job", choices=JOBS, default="recon")
    p.add_argument("--workers", type=int, default=None,
                   help="CPUs of the Ray instance started here (default: all; 1 = serial, no Ray); "
                        "with --address the most tasks at once")
    p.add_argument("--address", default=None,
                   help="join an existing Ray cluster: auto or ray://HOST:PORT (default: start Ray here)")
    p.add_argument("--resume", action="store_true", help="skip scenes / chunks whose output is complete")
    p.add_argument("--overwrite", action="store_true", help="replace existing scene outputs")
    p.add_argument("--retries", type=int, default=2, help="re-runs of a task whose worker process died (default 2)")
    p.add_argument("--chunk", type=int, default=64, help="images per task with --job calibrate (default 64)")
    p.add_argument("--object-store-mb", type=int, default=384, help="Ray object store of the local instance (MiB)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging, worker logs on this terminal")
    return p


def share_depth_model(tasks: list[Task], pool) -> None:
    """Give every scene task one of the pool's depth-model targets (round robin)."""
    targets = pool.targets()
    for k, task in enumerate(tasks):
        task.kwargs["depth_target"] = targets[k % len(targets)]


def split_job_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """argv before and after the first `--`."""
    if "--" in argv:
        k = argv.index("--")
        return argv[:k], argv[k + 1:]
    return argv, []


@cli_entry
def main(argv: list[str] | None = None) -> int:
    own, job_args = split_job_args(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(own)
    setup_logging(quiet=args.quiet, verbose=args.verbose)
    if args.workers is not None and args.workers < 1:
        raise UserError("--workers must be >= 1")
    if args.chunk < 1:
        raise UserError("--chunk must be >= 1")
    root, out = args.root.resolve(), args.out.resolve()
    engine = EngineOptions(workers=args.workers, address=args.address, object_store_mb=args.object_store_mb,
                           max_retries=args.retries, progress=not args.quiet, log_to_driver=args.verbose)
    if args.job == "recon":
        tasks, complete, names, ignored = plan_recon(root, out, job_args, args.resume, args.overwrite)
        summarise = scene_summary
    else:
        tasks, complete, names = plan_calibrate(root, out, job_args, args.chunk, args.resume)
        ignored, summarise = [], chunk_summary
    out.mkdir(parents=True, exist_ok=True)
    for stale in clean_stale_partials(out):
        logger.info("removed the stale partial output %s", stale.name)
    summary = Summary(out, root, args.job, names, job_args, engine, ignored)
    for name, doc in complete.items():
        summary.set(name, status="complete", **(summarise(doc) if args.job == "calibrate" else doc))
    summary.write()
    if complete:
        logger.info("--resume: %d of %d already complete", len(complete), len(names))

    def on_result(res: TaskResult) -> None:
        if res.ok and args.job == "calibrate":
            res = TaskResult(res.key, True, chunk_summary(res.value), res.error, res.seconds, res.host, res.pid)
        summary.record(res)

    if args.job == "calibrate" and tasks and uses_learned_model(job_args):
        run = run_learned_calibration(tasks, job_args, engine, on_result)
    else:
        depth_pool = learned_depth_pool(job_args, engine) if args.job == "recon" and tasks else None
        with depth_pool or contextlib.nullcontext():
            if depth_pool is not None:
                share_depth_model(tasks, depth_pool)
            run = run_tasks(tasks, engine, desc=args.job, on_result=on_result)
    summary.finish(run)
    if args.job == "calibrate":
        _merge_intrinsics(out, names)
    failed = run.failed
    for r in failed:
        logger.warning("%s failed: %s", r.key, r.error)
    if not args.quiet:
        t = summary.doc["totals"]
        print(f"{t['done']} done, {t['failed']} failed, {t['resumed']} already complete -> {out / 'batch.md'}")
    return 1 if failed else 0


def _merge_intrinsics(out: Path, chunk_names: list[str]) -> None:
    merged: dict[str, Any] = {}
    for name in chunk_names:
        doc = _json_object(out / "chunks" / f"{name}.json")
        if doc is not None:
            merged.update(doc.get("images", {}))
    write_json(out / "intrinsics.json", merged)
    logger.info("wrote %s (%d images)", out / "intrinsics.json", len(merged))


if __name__ == "__main__":
    raise SystemExit(main())
