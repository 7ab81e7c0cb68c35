"""`bench_depth DATASET... --source DIR|dmcalib|recon [--json FILE]`: the paper's depth metrics
(AbsRel, SqRel, RMSE, RMSE-log, δ1–δ3, SILog; `depth.metrics`) of a depth source against ground truth.

DATASET: a name of `pipelines.datasets` (kitti: LiDAR ground truth projected into image_2;
icl_nuim / slambook: their depth PNGs) or a scene folder with gt/cameras.json + gt/depth/<stem>.npy.
Sources:
  DIR      a folder of depth maps named by image stem (.npy/.npz metres, 16-bit PNG/TIFF with
           --depth-scale, .pfm, as depth.io reads them);
  dmcalib  the DM-Calib depth model (`depth.dmdepth.DMDepth`, --weights/--base), run with the
           dataset's ground-truth intrinsics and its domain (kitti outdoor, else indoor; --domain);
  recon    the depth maps `run_sparse_recon` writes (OUT/depth/<stem>.npy, alignment resolution)
           for the dataset's views laid out as a scene folder (ground-truth intrinsics given unless
           --recon-calibrate). They are metric only when the reconstruction knows its scale
           (cameras.json units "metres"); otherwise only the scale-aligned row is reported.
Predictions of another size are resized to the ground truth with nearest neighbour (as the
reference evaluation). Rows: metric (as predicted) and scale (median scaling per image); metrics
are per-image means, pixels the total evaluated. Depth range: kitti 1e-3..80 m, icl_nuim/slambook
1e-3..10 m (--max-depth overrides); no crop. A markdown table goes to stdout, `--json` writes the rows.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pipelines._common import UserError, cli_entry, setup_logging, write_json
from pipelines.depth_bench import (  # noqa: F401 - the benchmark functions, re-exported
    MIN_DEPTH,
    ROW_KEYS,
    Prediction,
    bench,
    evaluate,
    ground_truth,
    markdown,
    predict_dmcalib,
    predict_from_dir,
    predict_recon,
    resize_nearest,
    run_recon,
)

logger = logging.getLogger("pipelines.bench_depth")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_depth", description="Depth metrics (AbsRel, SqRel, RMSE, RMSE-log, "
                                "δ1–δ3, SILog; metric and median-scaled) of a depth source against ground truth.")
    p.add_argument("datasets", nargs="+", help="dataset names (kitti, icl_nuim, slambook) or scene folders")
    p.add_argument("--source", required=True, help="DIR (depth maps named by image stem), dmcalib or recon")
    p.add_argument("--json", type=Path, default=None, help="write the rows as a JSON list here")
    p.add_argument("--views", type=int, default=None, help="only the first N views of each dataset")
    p.add_argument("--max-depth", type=float, default=None,
                   help="ground-truth depth cap in metres (default: kitti 80, icl_nuim/slambook 10, else none)")
    p.add_argument("--depth-scale", type=float, default=None, help="DIR: integer depth images' units per metre")
    g = p.add_argument_group("dmcalib")
    g.add_argument("--weights", type=Path, default=None, help="DM-Calib weights folder (default $DMCALIB_WEIGHTS)")
    g.add_argument("--base", type=Path, default=None, help="Stable Diffusion 2.1 folder (default $DMCALIB_BASE)")
    g.add_argument("--device", default="cpu")
    g.add_argument("--dtype", default=None)
    g.add_argument("--domain", choices=("indoor", "outdoor", "object"), default=None,
                   help="default: outdoor for kitti, indoor otherwise")
    g.add_argument("--processing-res", type=int, default=768)
    g.add_argument("--allow-pickled-decoder", action="store_true")
    g = p.add_argument_group("recon")
    g.add_argument("--recon-calibrate", action="store_true",
                   help="let run_sparse_recon calibrate (default: it gets the ground-truth intrinsics)")
    g.add_argument("--max-side", type=int, default=1024, help="run_sparse_recon --max-side (default 1024)")
    g.add_argument("--work", type=Path, default=None, help="keep the recon scenes and outputs in this folder")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet)
    if args.source not in ("dmcalib", "recon") and not Path(args.source).is_dir():
        raise UserError(f"--source {args.source}: not a folder of depth maps, 'dmcalib' or 'recon'")
    rows, notes = bench(args)
    if args.json:
        write_json(args.json, rows)
    sys.stdout.write(markdown(rows, notes))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
