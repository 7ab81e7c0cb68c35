"""Speed of the weight-free calibration chain (`calib.calibrate(method="auto")`) per image, on both
cores against one process in the same run, with the results compared (they must be identical).

Scenes: the bundled sample scene (8 views, 320x240 = 0.08 MP) and, when ../shared/datasets is
present, Herz-Jesu-P8 and castle-P19 (8 views each) downscaled to 640 px (0.27 MP) and Herz-Jesu-P8
at 1600 px. Targets (issue 14): <= 1 s per image below 0.3 MP, <= 2.7 s per image at 1600 px.
The baseline is the same code in one process (CALIB_WORKERS=1); runs alternate, the best of
`--repeat` is reported, and the vanishing-point memo is cleared before every run.

Usage: python benchmarks/bench_calibration_speed.py [--repeat 2] [--scenes sample,herzjesu-640,...]
       [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT))

SCENES = {  # name -> (dataset or None for the sample scene, views, long side)
    "sample": (None, 8, None),
    "herzjesu-640": ("herzjesu", 8, 640),
    "castle-640": ("castle", 8, 640),
    "herzjesu-1600": ("herzjesu", 8, 1600),
}


def scene_images(name: str, work: Path) -> list[Path] | None:
    """The scene's image paths (downscaled copies under `work`); None when its dataset is absent."""
    dataset, views, side = SCENES[name]
    if dataset is None:
        return sorted((PROJECT / "data_samples" / "toy_room" / "images").glob("*.png"))
    from pipelines.bench_common import make_bench_scene
    from pipelines.datasets import load_dataset

    try:
        ds = load_dataset(dataset)
    except (FileNotFoundError, OSError, ValueError) as exc:
        logging.warning("skipping %s: %s", name, exc)
        return None
    scene_dir, _ = make_bench_scene(ds, list(range(views)), work / name, "none", 1.0, 1.0, 0, side)
    return sorted((scene_dir / "images").iterdir())


def timed_calibration(paths: list[Path], workers: int) -> tuple[float, np.ndarray]:
    import calib
    from calib import vanishing

    os.environ["CALIB_WORKERS"] = str(workers)
    vanishing._RESULT_CACHE.clear()  # every run does all the work
    t0 = time.perf_counter()
    results = calib.calibrate(paths, method="auto")
    seconds = time.perf_counter() - t0
    K = np.array([[r.intrinsics.fx, r.intrinsics.fy, r.intrinsics.cx, r.intrinsics.cy] for r in results])
    return seconds, K


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", default=",".join(SCENES), help=f"comma list of {', '.join(SCENES)}")
    p.add_argument("--repeat", type=int, default=2, help="alternating runs per setting (best reported)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    cpus = len(os.sched_getaffinity(0))
    rows = []
    print(f"calibration speed, auto chain; cpus={cpus}, load={os.getloadavg()[0]:.1f}")
    print("| scene | images | MP | 1 process s/image | both cores s/image | speed-up | max |ΔK| px |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
            if name not in SCENES:
                p.error(f"unknown scene {name!r}")
            paths = scene_images(name, Path(tmp))
            if not paths:
                continue
            from calib.image_io import read_image

            h, w = read_image(paths[0]).rgb.shape[:2]
            best = {1: np.inf, cpus: np.inf}
            Ks = {}
            for _ in range(max(1, args.repeat)):
                for workers in (1, cpus):
                    seconds, Ks[workers] = timed_calibration(paths, workers)
                    best[workers] = min(best[workers], seconds)
            n = len(paths)
            diff = float(np.max(np.abs(Ks[1] - Ks[cpus])))
            row = {"scene": name, "images": n, "megapixels": w * h / 1e6, "serial_s_per_image": best[1] / n,
                   "parallel_s_per_image": best[cpus] / n, "speedup": best[1] / best[cpus], "max_abs_diff_px": diff}
            rows.append(row)
            print(f"| {name} | {n} | {w * h / 1e6:.2f} | {row['serial_s_per_image']:.2f} | "
                  f"{row['parallel_s_per_image']:.2f} | {row['speedup']:.2f}x | {diff:.3g} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"cpus": cpus, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
