"""`train_dmcalib DATA... --base DIR --out DIR` - fine-tune the DM-Calib calibration UNet.

DATA: a folder with images + intrinsics.json, a COLMAP model (folder with cameras/images .bin or
.txt, or with sparse/0), a shared dataset name (herzjesu, kitti, icl_nuim, ...) or a scene folder
with gt/cameras.json. Each step draws one DATA set with equal probability. The checkpoint lands in
OUT/calib/unet (the released layout: `calibrate --method dmcalib --weights OUT` reads it); running
the same command again on an OUT that holds train_state.pt resumes it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pipelines._common import UserError, cli_entry, setup_logging, write_json

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    from calib.train import TrainConfig

    d = TrainConfig()
    p = argparse.ArgumentParser(prog="train_dmcalib", description=__doc__.split("\n")[0])
    p.add_argument("data", nargs="+", help="training sets (folders, COLMAP models or dataset names)")
    p.add_argument("--base", type=Path, default=None, help="local Stable Diffusion 2.1 folder (else $DMCALIB_BASE)")
    p.add_argument("--out", type=Path, required=True, help="output folder (checkpoint in OUT/calib/unet)")
    p.add_argument("--init", type=Path, default=None,
                   help="DM-Calib weights folder to continue from (default: the base's unet/, conv_in widened to 8)")
    p.add_argument("--steps", type=int, default=d.steps, help="total optimiser steps")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="AdamW learning rate")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--resolution", type=int, default=d.resolution, help="square training resolution (px, multiple of 8)")
    p.add_argument("--max-scale", type=float, default=d.max_scale, help="largest random zoom of the scale+crop augmentation")
    p.add_argument("--scale-prob", type=float, default=d.scale_prob, help="probability of the scale+crop augmentation")
    p.add_argument("--letterbox-prob", type=float, default=d.letterbox_prob, help="probability of an extra letterbox band")
    p.add_argument("--noise-iterations", type=int, default=d.noise_iterations, help="multi-resolution noise levels")
    p.add_argument("--noise-discount", type=float, default=d.noise_discount, help="weight ratio between noise levels")
    p.add_argument("--save-every", type=int, default=d.save_every, help="checkpoint every N steps (and at the end)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default=d.device, help="cpu, cuda, cuda:1, ...")
    p.add_argument("--gradient-checkpointing", action="store_true", help="trade compute for UNet activation memory")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the UNet (CUDA); weights stay float32")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an existing OUT that holds no training state")
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def load_training_set(spec: str):
    """One DATA argument -> calib.train.TrainDataset."""
    from calib.train import (
        TrainDataset,
        TrainSample,
        dataset_from_colmap,
        dataset_from_folder,
    )

    path = Path(spec)
    if path.is_dir() and (path / "intrinsics.json").is_file():
        return dataset_from_folder(path)
    if path.is_dir() and any((path / sub / name).exists() for sub in ("", "sparse/0", "sparse")
                             for name in ("cameras.bin", "cameras.txt")):
        return dataset_from_colmap(path)
    from pipelines.datasets import load_dataset

    try:
        ds = load_dataset(spec)
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(f"{spec}: not a training set ({exc}); give a folder with intrinsics.json, a COLMAP model "
                        "or a dataset name") from None
    return TrainDataset(ds.name, [TrainSample(v.path, v.intrinsics) for v in ds.views])


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    from calib.train import STATE_FILE, TrainConfig, train

    if args.out.exists() and any(args.out.iterdir()) and not (args.out / STATE_FILE).is_file() and not args.overwrite:
        raise UserError(f"{args.out}: exists and holds no {STATE_FILE} to resume; pass --overwrite or another --out")
    if args.resolution % 8 or args.resolution <= 0:
        raise UserError(f"--resolution {args.resolution}: must be a positive multiple of 8")
    datasets = [load_training_set(spec) for spec in args.data]
    for ds in datasets:
        logger.info("training set %s: %d image(s)", ds.name, len(ds))
    config = TrainConfig(
        base=args.base, out=args.out, init=args.init, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        weight_decay=args.weight_decay, resolution=args.resolution, max_scale=args.max_scale,
        scale_prob=args.scale_prob, letterbox_prob=args.letterbox_prob, noise_iterations=args.noise_iterations,
        noise_discount=args.noise_discount, save_every=args.save_every, seed=args.seed, device=args.device,
        gradient_checkpointing=args.gradient_checkpointing, bf16_autocast=args.bf16,
    )
    summary = train(datasets, config, progress=not args.quiet)
    write_json(args.out / "train_summary.json", {"config": config.to_json(), "summary": summary.to_json(),
                                                 "datasets": {d.name: len(d) for d in datasets}})
    if not args.quiet:
        print(f"checkpoint: {summary.checkpoint} (step {summary.steps_done})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
