"""The calibration benchmark as library functions: the protocol of `bench_calibration` (datasets,
zoom variants, methods, the pycolmap peer, e_f / e_b errors per image), its markdown tables and the
suites over every scene; the command is `pipelines.bench_calibration`."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import UserError

logger = logging.getLogger("pipelines.bench_calibration")

DATASETS = ("herzjesu", "temple", "dino", "kitti", "icl_nuim", "lego", "chessboard", "sceaux")
#: scene sets whose views overlap: multi-view methods and the zoom protocol apply
MULTIVIEW_SETS = ("herzjesu", "castle", "temple", "dino", "lego", "icl_nuim", "slambook", "toy_room")
METHODS = ("exif", "multiview", "vanishing", "pattern", "prior", "auto", "pycolmap")
VARIANTS = ("original", "centre", "random")
QUICK = {"datasets": ("herzjesu", "chessboard", "sceaux"), "views": 4, "zoom_views": 4, "max_side": 1200}


def methods_for(dataset: str, variant: str) -> list[str]:
    """The methods that make sense for a dataset (pattern only on the board set, multi-view only on
    overlapping sets, EXIF only where files carry it)."""
    out = ["vanishing", "prior", "auto"]
    if dataset in MULTIVIEW_SETS:
        out = ["multiview", "pycolmap"] + out
    if dataset == "chessboard":
        out = ["pattern"] + out
    if dataset == "sceaux" and variant == "original":
        out = ["exif"] + out
    return out


def _errors(estimates: list[Any], gts: list[Any]) -> list[dict[str, float] | None]:
    from calib.metrics import intrinsics_errors

    out = []
    for est, gt in zip(estimates, gts):
        if est is None:
            out.append(None)
            continue
        if (est.width, est.height) != (gt.width, gt.height):
            est = est.resized_to(gt.width, gt.height)
        out.append(intrinsics_errors(est, gt).to_json())
    return out


def run_method(method: str, paths: list[Path], max_side: int) -> tuple[list[Any], dict[str, Any]]:
    """Per-image estimates (Intrinsics or None) and extra info for one method on one image set."""
    from calib import calibrate

    info: dict[str, Any] = {}
    if method == "pycolmap":
        from recon.colmap import run_pycolmap_sfm

        res = run_pycolmap_sfm(paths, camera_mode="per_image", max_image_size=max_side)
        info = {"registered": len(res.registered), "models": res.models, "message": res.message}
        return [res.intrinsics.get(p.name) for p in paths], info
    if method == "multiview":
        from calib.multiview import MultiViewOptions, calibrate_multiview

        res = calibrate_multiview(paths, MultiViewOptions(max_side=max_side))
        info = {
            "unconstrained": {paths[k].name: v for k, v in res.unconstrained.items()},
            "principal_point_estimated": res.principal_point_estimated,
            "confidence": res.confidence,
            "stats": res.stats,
        }
        return list(res.intrinsics), info
    if method == "vanishing":
        from calib.vanishing import calibrate_vanishing

        res = [calibrate_vanishing(p, max_side=max_side) for p in paths]
        info = {"confidence": [r.confidence for r in res], "n_orthogonal": [r.n_orthogonal for r in res],
                "principal_point_estimated": [r.principal_point_estimated for r in res]}
        return [r.intrinsics for r in res], info
    results = calibrate(paths, method=method, max_side=max_side, vanishing_candidates=(method == "auto"))
    info = {"sources": [r.source for r in results], "confidence": [r.confidence for r in results]}
    wanted = {"auto": None, "exif": "exif", "vanishing": "vanishing", "pattern": "pattern", "prior": "prior"}[method]
    # a single method's fallback to the prior is not an answer of that method
    return [r.intrinsics if wanted is None or r.source == wanted else None for r in results], info


def _summary(errors: list[dict[str, float] | None]) -> dict[str, Any]:
    vals = [e for e in errors if e is not None]
    out: dict[str, Any] = {"answered": len(vals), "n": len(errors)}
    for key in ("e_f", "e_b"):
        if vals:
            x = np.array([e[key] for e in vals])
            out[key] = {"mean": float(x.mean()), "median": float(np.median(x)), "max": float(x.max())}
    return out


def _variant_dataset(base, name: str, variant: str, views: int | None, zoom_views: int, max_side: int, seed: int,
                     work: Path):
    """The images of one (dataset, variant): the first views, or their zoomed copies under `work`."""
    from pipelines.datasets import zoom_dataset

    if variant == "original":
        count = len(base.views) if views is None or name not in MULTIVIEW_SETS else min(views, len(base.views))
        return base.subset(list(range(count)))
    idx = list(range(min(zoom_views, len(base.views))))
    return zoom_dataset(base, work / f"{name}-{variant}", mode=variant, seed=seed, views=idx, max_side=max_side)


def _method_row(name: str, variant: str, method: str, ds, max_side: int) -> dict[str, Any]:
    """Run one method on one image set -> its result row."""
    paths = [Path(v.path) for v in ds.views]
    gts = [v.intrinsics for v in ds.views]
    logger.info("%s / %s / %s (%d images)", name, variant, method, len(paths))
    t0 = time.perf_counter()
    try:
        estimates, info = run_method(method, paths, max_side)
    except Exception as exc:  # noqa: BLE001 - one failing method must not stop the benchmark
        logger.warning("%s / %s / %s failed: %s", name, variant, method, exc)
        estimates, info = [None] * len(paths), {"error": str(exc)}
    seconds = time.perf_counter() - t0
    errors = _errors(estimates, gts)
    return {
        "dataset": name,
        "variant": variant,
        "method": method,
        "images": [p.name for p in paths],
        "estimates": [None if e is None else e.to_dict() for e in estimates],
        "ground_truth": [g.to_dict() for g in gts],
        "errors": errors,
        "summary": _summary(errors),
        "seconds_per_image": seconds / max(1, len(paths)),
        "info": info,
        "zoom": ds.info.get("zoom"),
    }


def _setting_row(name: str, variant: str, method: str, views: int | None, zoom_views: int, max_side: int,
                 seed: int, work: Path) -> dict[str, Any]:
    """One (dataset, variant, method) run on its own (a parallel task; its own zoomed copies in `work`)."""
    from pipelines.datasets import load_dataset

    ds = _variant_dataset(load_dataset(name), name, variant, views, zoom_views, max_side, seed, work)
    return _method_row(name, variant, method, ds, max_side)


def benchmark(
    datasets: list[str],
    variants: list[str],
    methods: list[str] | None,
    views: int | None,
    zoom_views: int,
    max_side: int,
    seed: int,
    work: Path,
    engine: Any = None,
) -> list[dict[str, Any]]:
    """Every (dataset, variant, method) row; serially, or as pipelines.batch tasks with
    `engine` (EngineOptions), the rows in the serial order."""
    from pipelines.datasets import load_dataset

    rows, settings = [], []
    for name in datasets:
        try:
            base = load_dataset(name)
        except FileNotFoundError as exc:
            logger.warning("%s: skipped (%s)", name, exc)
            continue
        for variant in variants:
            if variant != "original" and name not in MULTIVIEW_SETS:
                continue
            chosen = [m for m in methods_for(name, variant) if methods is None or m in methods]
            if engine is not None:
                settings += [(name, variant, m) for m in chosen]
                continue
            ds = _variant_dataset(base, name, variant, views, zoom_views, max_side, seed, work)
            rows += [_method_row(name, variant, m, ds, max_side) for m in chosen]
    if engine is None:
        return rows
    from pipelines.batch import Task, run_tasks

    tasks = [Task(f"{n}/{v}/{m}", _setting_row, (n, v, m, views, zoom_views, max_side, seed, work / f"{n}-{v}-{m}"))
             for n, v, m in settings]
    run = run_tasks(tasks, engine, desc="bench_calibration")
    for res in run.results:
        if not res.ok:
            raise UserError(f"{res.key}: {res.error}")
    return [res.value for res in run.results]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| dataset | variant | method | answered | e_f mean | e_f median | e_f max | e_b mean | e_b median | e_b max | s/image |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["summary"]
        label = "pycolmap (peer)" if r["method"] == "pycolmap" else r["method"]
        if s["answered"] == 0:
            cells = ["–"] * 6
        else:
            cells = [f"{s[k][m]:.3f}" for k in ("e_f", "e_b") for m in ("mean", "median", "max")]
        lines.append(
            f"| {r['dataset']} | {r['variant']} | {label} | {s['answered']}/{s['n']} | " + " | ".join(cells)
            + f" | {r['seconds_per_image']:.1f} |"
        )
    return "\n".join(lines)


SUITE_METHODS = ("auto", "pycolmap")


def suite_benchmark(suite: str, methods: list[str] | None, seeds: list[int] | None, max_side: int | None,
                    work: Path, no_peer: bool = False) -> list[dict[str, Any]]:
    """The `--suite` settings (pipelines.bench_common.SUITES: scene x zoom x view subset) x seeds, with
    the `calibrate` chain ("auto", the cue the reconstruction uses) and the peer; one row per run."""
    from pipelines.bench_common import SUITES, dataset_view_count, select_views, suite_settings
    from pipelines.datasets import load_dataset, zoom_dataset

    spec = SUITES[suite]
    seeds = seeds if seeds is not None else [int(x) for x in spec["seeds"].split(",")]
    side = max_side or spec["max_side"]
    wanted = [m for m in (methods or SUITE_METHODS) if not (no_peer and m == "pycolmap")]
    rows = []
    for st in suite_settings(suite, dataset_view_count):
        base = load_dataset(st.dataset)
        for seed in seeds:
            idx = select_views(len(base.views), st.views, None, seed, st.step)
            ds = zoom_dataset(base, work / f"{st.dataset}-{st.zoom}-{st.views}x{st.step}-s{seed}", mode=st.zoom,
                              seed=seed, views=idx, max_side=side)
            paths = [Path(v.path) for v in ds.views]
            gts = [v.intrinsics for v in ds.views]
            for method in wanted:
                logger.info("suite %s: %s seed %d / %s", suite, st.label, seed, method)
                t0 = time.perf_counter()
                try:
                    estimates, info = run_method(method, paths, side)
                except Exception as exc:  # noqa: BLE001 - one failing run must not stop the suite
                    logger.warning("%s seed %d / %s failed: %s", st.label, seed, method, exc)
                    estimates, info = [None] * len(paths), {"error": str(exc)}
                errors = _errors(estimates, gts)
                rows.append({"dataset": st.dataset, "setting": st.label, "variant": st.zoom, "seed": seed,
                             "method": method, "images": [p.name for p in paths],
                             "estimates": [None if e is None else e.to_dict() for e in estimates],
                             "ground_truth": [g.to_dict() for g in gts], "errors": errors,
                             "summary": _summary(errors),
                             "seconds_per_image": (time.perf_counter() - t0) / max(1, len(paths)), "info": info})
    return rows


def suite_markdown(rows: list[dict[str, Any]], title: str) -> str:
    """Per (scene, method) over every setting, seed and image: worst and median e_f / e_b."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["method"]), []).append(r)
    lines = [f"### {title}", "", ("| scene | method | runs | images answered | e_f worst | e_f median | e_b worst "
                                  "| e_b median | worst run | s/image |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for (ds, m), rs in groups.items():
        errs = [(e, r) for r in rs for e in r["errors"] if e is not None]
        n = sum(len(r["errors"]) for r in rs)
        label = "pycolmap (peer)" if m == "pycolmap" else m
        if not errs:
            lines.append(f"| {ds} | {label} | {len(rs)} | 0/{n} | – | – | – | – | – | – |")
            continue
        ef = np.array([e["e_f"] for e, _ in errs])
        eb = np.array([e["e_b"] for e, _ in errs])
        worst = errs[int(ef.argmax())][1]
        lines.append(f"| {ds} | {label} | {len(rs)} | {len(errs)}/{n} | {ef.max():.3f} | {np.median(ef):.3f} | "
                     f"{eb.max():.3f} | {np.median(eb):.3f} | {worst['setting']} seed {worst['seed']} | "
                     f"{np.mean([r['seconds_per_image'] for r in rs]):.1f} |")
    return "\n".join(lines)
