"""Shared protocol of the reconstruction benchmarks (bench_pose_error, bench_relative_distance).

Both benchmarks choose views the same way, build the same zoomed SCENE_DIR, run the same rows
(methods) and loop over datasets and seeds the same way; only what they measure differs. Each
benchmark supplies `measure(ctx, row, rec)`, which fills one run's record.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from pipelines._common import UserError, write_json

ROWS = {
    "ours-calib": "ours (fixed K from calib)",
    "ours-calib-fixed": "ours (K from calib held, no model selection)",
    "ours-gt": "ours (GT K)",
    "ours-nocue": "ours (optimize focal = no cue)",
    "pycolmap": "pycolmap incremental SfM",
    "pycolmap-gt": "pycolmap (GT K fixed)",
}


@dataclass
class BenchContext:
    """One (dataset, seed) setting: the chosen views, the generated scene and its zoomed dataset."""

    name: str
    seed: int
    indices: list[int]
    view_names: list[str]
    work: Path
    scene_dir: Path
    zds: Any  # pipelines.datasets.Dataset of the zoomed copies (exact K and poses)
    args: argparse.Namespace


def select_views(n: int, count: int | None, first: int | None, seed: int, step: int = 1) -> list[int]:
    """`count` view indices `step` apart (all when None; step 1 = consecutive), starting at `first`
    or seed mod (n - (count - 1) * step)."""
    if count is None or (count >= n and step == 1):
        return list(range(n))
    if count < 1 or step < 1:
        raise UserError("--views and --step must be >= 1")
    span = (count - 1) * step + 1
    if span > n:
        raise UserError(f"--views {count} with --step {step} needs {span} views, the dataset has {n}")
    start = first if first is not None else seed % (n - span + 1)
    if start + span > n:
        raise UserError(f"--first {start} with --views {count} runs past the {n} views")
    return list(range(start, start + span, step))


def make_bench_scene(ds, indices: list[int], work: Path, zoom: str, zmin: float, zmax: float, seed: int,
                     max_side: int | None):
    """Zoomed (or plain, downscaled) copy of the chosen views laid out as a SCENE_DIR, plus a
    separate gt_intrinsics.json. Returns (scene_dir, zoomed Dataset); with zoom "none" the returned
    views keep their gt depth maps (a plain downscale leaves them valid), zoomed ones have none."""
    from pipelines.datasets import write_scene_dir, zoom_dataset

    sub = ds.subset(indices)
    plain = zoom == "none"
    if plain:
        zmin = zmax = 1.0
        zoom = "centre"
    zds = zoom_dataset(sub, work / "src", mode=zoom, zmin=zmin, zmax=zmax, seed=seed, max_side=max_side)
    scene_dir = write_scene_dir(zds, work / "scene", with_gt=True, with_intrinsics=False)
    if plain:
        for v, orig in zip(zds.views, sub.views):
            v.depth_path = orig.depth_path
    write_json(work / "gt_intrinsics.json",
               {v.name: dict(v.intrinsics.to_dict(), source="given (ground truth)", confidence=1.0)
                for v in zds.views})
    return scene_dir, zds


def ours_options(row: str, work: Path, max_side: int, quiet: bool, graph: str = "auto"):
    """ReconOptions of one of our rows: GT K given, the calibrate chain, or the prior with free focals."""
    from pipelines.run_sparse_recon import ReconOptions

    opts = ReconOptions(mesh="none", max_side=max_side, progress=not quiet, graph=graph)
    if row == "ours-gt":
        opts.intrinsics_file = work / "gt_intrinsics.json"
    elif row == "ours-calib-fixed":  # the same cue as ours-calib (reused when that row ran first), held fixed
        opts.select_intrinsics = False
        opts.self_calibration = False
        if (work / CUE_FILE).exists():
            opts.intrinsics_file = work / CUE_FILE
    elif row == "ours-nocue":
        opts.calib_method = "prior"
        opts.optimize_focal = True
    return opts


#: the ours-calib row's calibrate output (per image: intrinsics, source, confidence), reused by ours-calib-fixed
CUE_FILE = "cue_intrinsics.json"


def add_protocol_arguments(p: argparse.ArgumentParser) -> None:
    """The view-selection, zoom, seed and size options both benchmarks share."""
    p.add_argument("--views", type=int, default=None, help="number of consecutive views (default all)")
    p.add_argument("--first", type=int, default=None, help="first view (default: seed mod (n - N + 1))")
    p.add_argument("--step", type=int, default=1, help="views this far apart (1 = consecutive, 2 = every other)")
    p.add_argument("--zoom", choices=("none", "centre", "random"), default="none")
    p.add_argument("--zmin", type=float, default=1.0)
    p.add_argument("--zmax", type=float, default=2.5)
    p.add_argument("--no-peer", action="store_true", help="skip the pycolmap rows")
    p.add_argument("--seeds", default="0", help="comma list of seeds (default 0)")
    p.add_argument("--max-side", type=int, default=1024,
                   help="downscale images to this long side first (default 1024)")
    p.add_argument("--graph", default="auto")
    p.add_argument("--json", type=Path, default=None, help="write all per-run results and the summary here")
    p.add_argument("--work", type=Path, default=None, help="keep the generated scenes in this folder")
    p.add_argument("-q", "--quiet", action="store_true")
    add_engine_arguments(p)


def parse_protocol_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse a benchmark's command line (sys.argv when `argv` is None), set up logging, and note
    whether --seeds / --max-side were given (a suite uses its own values otherwise)."""
    import sys

    from pipelines._common import setup_logging

    argv_list = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv_list)
    setup_logging(quiet=args.quiet)
    args.seeds_given = any(a.startswith("--seeds") for a in argv_list)
    args.max_side_given = any(a.startswith("--max-side") for a in argv_list)
    return args


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """--workers / --address: run the benchmark's runs on Ray (pipelines.batch); serial by default."""
    p.add_argument("--workers", type=int, default=None,
                   help="run the runs in parallel on this many CPUs (Ray started here; default: serial)")
    p.add_argument("--address", default=None, help="run the runs on an existing Ray cluster (auto or ray://HOST:PORT)")


def engine_options(args: argparse.Namespace):
    """pipelines.batch.EngineOptions for --workers N (N > 1) or --address; None = the serial loop."""
    workers, address = getattr(args, "workers", None), getattr(args, "address", None)
    if address is None and workers in (None, 1):
        return None
    if workers is not None and workers < 1:
        raise UserError("--workers must be >= 1")
    from pipelines.batch import EngineOptions

    return EngineOptions(workers=workers, address=address, progress=not getattr(args, "quiet", False))


def parse_seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds must be a comma list of integers, got {text!r}") from None


def parse_rows(names: list[str], no_peer: bool) -> list[str]:
    unknown = [r for r in names if r not in ROWS]
    if unknown:
        raise UserError(f"unknown --methods {unknown}; choose from {', '.join(ROWS)}")
    return [r for r in names if not (no_peer and r.startswith("pycolmap"))]


@contextmanager
def bench_workdir(args: argparse.Namespace, name: str, seed: int, prefix: str, tag: str = "") -> Iterator[Path]:
    """A fresh work folder: under --work (kept; `tag` tells parallel runs of one setting apart) or a
    temporary one (removed afterwards)."""
    keep = getattr(args, "work", None) is not None
    if keep:
        work = Path(args.work) / (f"{name}_{args.zoom}_v{args.views}x{getattr(args, 'step', 1)}_s{seed}"
                                  + (f"_{tag}" if tag else ""))
        if work.exists():
            shutil.rmtree(work)
    else:
        work = Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield work
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)


Measure = Callable[[BenchContext, str, dict], str]


def bench_setting(name: str, seed: int, args: argparse.Namespace, rows: list[str], measure: Measure,
                  logger: logging.Logger, prefix: str = "bench_",
                  require_poses: bool = True, tag: str = "") -> list[dict[str, Any]]:
    """Run every row on one (dataset, seed) setting. `measure(ctx, row, rec)` fills `rec` and returns a
    one-line summary for the log; an exception there is recorded as a failed run, never fatal."""
    from pipelines.datasets import load_dataset

    ds = load_dataset(name)
    if require_poses and not ds.has_poses:
        raise UserError(f"dataset {name} has no ground-truth poses")
    idx = select_views(len(ds.views), args.views, args.first, seed, getattr(args, "step", 1))
    out: list[dict[str, Any]] = []
    with bench_workdir(args, name, seed, prefix, tag) as work:
        scene_dir, zds = make_bench_scene(ds, idx, work, args.zoom, args.zmin, args.zmax, seed, args.max_side)
        ctx = BenchContext(name, seed, idx, [ds.views[k].name for k in idx], work, scene_dir, zds, args)
        for row in rows:
            t0 = time.perf_counter()
            rec: dict[str, Any] = {"dataset": name, "seed": seed, "views": ctx.view_names, "zoom": args.zoom,
                                   "row": row, "method": ROWS.get(row, row), "n_views": len(idx)}
            try:
                line = measure(ctx, row, rec)
            except Exception as exc:  # noqa: BLE001 - one failing run must not end the benchmark
                rec.update({"registered": 0, "ok": False, "message": f"{type(exc).__name__}: {exc}"})
                line = f"failed ({rec['message']})"
            rec["seconds"] = time.perf_counter() - t0
            logger.info("%s seed %d %s: %s", name, seed, ROWS.get(row, row), line)
            out.append(rec)
    return out


def run_all(args: argparse.Namespace, rows: list[str], measure: Measure, logger: logging.Logger,
            prefix: str, require_poses: bool = True) -> tuple[list[int], list[dict[str, Any]]]:
    """Every dataset x seed -> (seeds, all run records). With --workers N (N > 1) / --address each
    (dataset, seed, row) run is one task of pipelines.batch (its own copy of the setting's scene);
    the records come back in the serial order."""
    seeds = parse_seeds(args.seeds)
    engine = engine_options(args)
    if engine is None:
        records: list[dict[str, Any]] = []
        for name in args.datasets:
            for seed in seeds:
                records += bench_setting(name, seed, args, rows, measure, logger, prefix, require_poses)
        return seeds, records
    groups = _run_batched([("", args)], rows, measure, logger, prefix, require_poses, engine)
    return seeds, groups[0]


def _setting_tasks(tag: str, args: argparse.Namespace, rows: list[str], measure: Measure, logger: logging.Logger,
                   prefix: str, require_poses: bool) -> list:
    """One pipelines.batch task per (dataset, seed, row) of one setting; keys start with `tag`."""
    from pipelines.batch import Task

    return [Task(f"{tag}{name}/seed {seed}/{row}", bench_setting,
                 (name, seed, args, [row], measure, logger, prefix, require_poses), {"tag": row})
            for name in args.datasets for seed in parse_seeds(args.seeds) for row in rows]


def _run_batched(settings: list[tuple[str, argparse.Namespace]], rows: list[str], measure: Measure,
                 logger: logging.Logger, prefix: str, require_poses: bool, engine) -> list[list[dict[str, Any]]]:
    """The runs of several settings ((key tag, arguments) each) as ONE batch: one Ray start-up, and
    the cores stay busy across settings. -> each setting's records, in the serial order."""
    from pipelines.batch import run_tasks

    per_setting = [_setting_tasks(tag, sub, rows, measure, logger, prefix, require_poses) for tag, sub in settings]
    tasks = [t for group in per_setting for t in group]
    run = run_tasks(tasks, engine, desc=prefix.strip("_"))
    by_key = {res.key: res for res in run.results}
    out: list[list[dict[str, Any]]] = []
    for group in per_setting:
        records: list[dict[str, Any]] = []
        for t in group:
            res = by_key[t.key]
            if not res.ok:  # a setting that cannot be set up (no such dataset, no poses): fatal, as serially
                raise UserError(f"{res.key}: {res.error}")
            records += res.value
        out.append(records)
    logger.info("%d runs on %d Ray slots in %.1f s (Ray start-up %.1f s)", len(tasks), run.slots, run.wall_s,
                run.startup_s)
    return out


def group_runs(records: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Run records grouped by (dataset, row), in first-seen order (one summary row each)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["dataset"], r["row"]), []).append(r)
    return groups


def write_results(args: argparse.Namespace, summary: list[dict[str, Any]], records: list[dict[str, Any]]) -> None:
    if args.json:
        write_json(args.json, {"protocol": vars(args), "summary": summary, "runs": records})


# --------------------------------------------------------------------------------------------
# suites: one command runs a fixed set of settings (issue 10)
# --------------------------------------------------------------------------------------------
#: scenes of the default suite (every one with gt intrinsics and poses in ../shared/datasets,
#: plus the sample scene)
SUITE_SCENES = ("herzjesu", "castle", "temple", "dino", "lego", "toy_room")
#: (views, step): consecutive and spread subsets
SUITE_SUBSETS = ((2, 1), (3, 1), (3, 3), (5, 1), (5, 2))
SUITE_ZOOMS = ("centre", "random")
SUITES: dict[str, dict[str, Any]] = {
    "default": {"scenes": SUITE_SCENES, "subsets": SUITE_SUBSETS, "zooms": SUITE_ZOOMS, "seeds": "0,1,2,3,4",
                "max_side": 768},
    # CI-affordable: the sample scene (320x240) and Herz-Jesu's 3 spread views at 512 px, one seed
    "quick": {"settings": (("toy_room", 3, 1, "centre"), ("herzjesu", 3, 3, "centre")), "seeds": "0",
              "max_side": 512},
}


@dataclass(frozen=True)
class SuiteSetting:
    """One setting of a suite: dataset, number of views, step between them, zoom protocol."""

    dataset: str
    views: int
    step: int
    zoom: str

    @property
    def label(self) -> str:
        kind = "consecutive" if self.step == 1 else f"every {self.step}"
        return f"{self.dataset} {self.views} views {kind}, {self.zoom}"


def suite_settings(name: str, num_views: Callable[[str], int | None] | None = None) -> list[SuiteSetting]:
    """The settings of suite `name`. num_views(dataset) -> its view count (None = unavailable,
    skipped); spread steps shrink to what the dataset holds, duplicates are dropped."""
    if name not in SUITES:
        raise UserError(f"unknown --suite {name!r}; choose from {', '.join(SUITES)}")
    spec = SUITES[name]
    if "settings" in spec:
        raw = [SuiteSetting(*s) for s in spec["settings"]]
    else:
        raw = [SuiteSetting(d, v, s, z) for d in spec["scenes"] for z in spec["zooms"] for v, s in spec["subsets"]]
    out: list[SuiteSetting] = []
    for st in raw:
        n = num_views(st.dataset) if num_views is not None else None
        if num_views is not None and n is None:
            continue
        step = st.step if n is None else max(1, min(st.step, (n - 1) // max(1, st.views - 1)))
        if n is not None and st.views > n:
            continue
        st = SuiteSetting(st.dataset, st.views, step, st.zoom)
        if st not in out:
            out.append(st)
    return out


def dataset_view_count(name: str) -> int | None:
    """Number of views of a dataset, None when it is not available here."""
    from pipelines.datasets import load_dataset

    try:
        return len(load_dataset(name).views)
    except (FileNotFoundError, ValueError, OSError):
        return None


def run_suite(args: argparse.Namespace, rows: list[str], measure: Measure, logger: logging.Logger,
              prefix: str, require_poses: bool = True) -> tuple[list[SuiteSetting], list[dict[str, Any]]]:
    """Every setting of `args.suite` x its seeds; each record gets its setting's label. With an
    engine (--workers / --address) every run of every setting goes into one batch."""
    spec = SUITES[args.suite]
    settings = suite_settings(args.suite, dataset_view_count)
    subs: list[argparse.Namespace] = []
    for st in settings:
        sub = argparse.Namespace(**vars(args))
        sub.datasets, sub.views, sub.step, sub.zoom, sub.first = [st.dataset], st.views, st.step, st.zoom, None
        sub.seeds = args.seeds if args.seeds_given else spec["seeds"]
        sub.max_side = args.max_side if args.max_side_given else spec["max_side"]
        subs.append(sub)
    engine = engine_options(args)
    if engine is None:
        groups = []
        for st, sub in zip(settings, subs):
            logger.info("suite %s: %s, seeds %s, %d px", args.suite, st.label, sub.seeds, sub.max_side)
            groups.append(run_all(sub, rows, measure, logger, prefix, require_poses)[1])
    else:
        logger.info("suite %s: %d settings in one batch", args.suite, len(settings))
        groups = _run_batched([(st.label + "/", sub) for st, sub in zip(settings, subs)], rows, measure, logger,
                              prefix, require_poses, engine)
    records: list[dict[str, Any]] = []
    for st, sub, recs in zip(settings, subs, groups):
        for r in recs:
            r["setting"] = st.label
            r["max_side"] = sub.max_side
        records += recs
    return settings, records
