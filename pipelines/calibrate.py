"""`calibrate IMAGES_OR_DIR... [--method ...] [-o intrinsics.json]` - per-image intrinsics.

Prints a table (image, fx, fy, cx, cy, HFoV, source, confidence), with each image's notes below it (why
that source and confidence), and writes JSON mapping each
image's file name to its intrinsics object plus "source" and "confidence" - the format
`run_sparse_recon` reads as SCENE_DIR/intrinsics.json or --intrinsics FILE.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pipelines._common import UserError, cli_entry, setup_logging

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calibrate", description=__doc__.split("\n")[0])
    p.add_argument("inputs", nargs="+", type=Path, help="image files and/or folders of images")
    from calib import registry
    from calib.auto import METHODS

    p.add_argument(
        "--method",
        default="auto",
        choices=METHODS,
        help="auto: given file > EXIF > DM-Calib (with weights) > multi-view > vanishing points > prior; "
             + registry.help_text(),
    )
    p.add_argument("-o", "--output", type=Path, help="write intrinsics JSON here")
    p.add_argument("--intrinsics", type=Path, help="known intrinsics (intrinsics.json format); they win in auto")
    p.add_argument("--weights", "--dmcalib-weights", dest="dmcalib_weights", type=Path, default=None,
                   help="folder with the released DM-Calib checkpoints (default: $DMCALIB_WEIGHTS)")
    p.add_argument("--base", dest="dmcalib_base", type=Path, default=None,
                   help="local Stable Diffusion 2.1 folder for DM-Calib (default: $DMCALIB_BASE)")
    p.add_argument("--device", default="cpu", help="torch device of the learned calibrator (cpu, cuda)")
    p.add_argument("--steps", type=int, default=20, help="DM-Calib denoising steps")
    p.add_argument("--ensemble", type=int, default=3, help="DM-Calib ensemble size")
    p.add_argument("--dtype", choices=("float32", "float16", "bfloat16"), default="float32",
                   help="DM-Calib precision on CUDA (default float32)")
    p.add_argument("--attention-slicing", action="store_true", help="DM-Calib: sliced attention (less GPU memory)")
    p.add_argument("--vae-tiling", action="store_true", help="DM-Calib: tiled VAE decoding (less GPU memory)")
    p.add_argument("--pattern-size", default="9x6", help="chessboard inner corners COLSxROWS (method pattern)")
    p.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard", help="pattern type (method pattern)")
    p.add_argument("--charuco-squares", default="7x5", help="ChArUco squares COLSxROWS (--board charuco)")
    p.add_argument("--charuco-dict", default="DICT_5X5_100", help="ArUco dictionary of the ChArUco board")
    p.add_argument("--charuco-marker-ratio", type=float, default=0.75, help="marker side / square side")
    p.add_argument("--prior-hfov", type=float, default=60.0, help="field-of-view prior across the long side (deg)")
    p.add_argument("--max-side", type=int, default=1600, help="working resolution of the estimators (long side, px)")
    p.add_argument("--json", action="store_true", help="print the full results (with candidates) as JSON")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def collect_images(inputs: list[Path]) -> list[Path]:
    from calib.image_io import is_image_file, list_images

    images: list[Path] = []
    for path in inputs:
        if path.is_dir():
            found = list_images(path)
            if not found:
                logger.warning("%s: no images in this folder", path)
            images.extend(found)
        elif path.is_file():
            if is_image_file(path):
                images.append(path)
            else:
                logger.warning("%s: not an image file; skipped", path)
        else:
            raise UserError(f"{path}: no such file or folder")
    return images


def format_table(results) -> str:
    rows = ["| image | fx | fy | cx | cy | HFoV (deg) | source | confidence |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        c = r.intrinsics
        rows.append(
            f"| {r.image} | {c.fx:.2f} | {c.fy:.2f} | {c.cx:.2f} | {c.cy:.2f} | {c.hfov_deg:.2f} | "
            f"{r.source}{' (guess)' if r.is_guess else ''} | {r.confidence:.2f} |"
        )
    noted = [r for r in results if r.notes]
    if noted:  # why each source and confidence (e.g. whether a multi-view focal was corroborated)
        rows += ["", "notes:"] + [f"- {r.image}: {'; '.join(r.notes)}" for r in noted]
    return "\n".join(rows)


def _grid(text: str, option: str) -> tuple[int, int]:
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UserError(f"{option} must look like 9x6, got {text!r}") from None
    if cols < 2 or rows < 2:
        raise UserError(f"{option} needs at least 2x2, got {text!r}")
    return cols, rows


def calibrate_from_args(images: list[Path], args: argparse.Namespace):
    """`calib.calibrate` with the options of this command's parser (also used by `run_batch`)."""
    from calib.auto import calibrate

    cols, rows = _grid(args.pattern_size, "--pattern-size")
    charuco = None
    if args.board == "charuco":
        from calib.pattern import CharucoSpec

        if not 0.0 < args.charuco_marker_ratio < 1.0:
            raise UserError("--charuco-marker-ratio must be in (0, 1)")
        charuco = CharucoSpec(_grid(args.charuco_squares, "--charuco-squares"), 1.0, args.charuco_marker_ratio,
                              args.charuco_dict)
    return calibrate(
        images,
        method=args.method,
        intrinsics_file=args.intrinsics,
        dmcalib_weights=args.dmcalib_weights,
        max_side=args.max_side,
        pattern_size=(cols, rows),
        charuco=charuco,
        prior_hfov_deg=args.prior_hfov,
        **({} if args.dmcalib_weights is None and args.method != "dmcalib" else
           {"dmcalib_base": args.dmcalib_base, "device": args.device, "steps": args.steps, "ensemble": args.ensemble,
            "dtype": args.dtype, "attention_slicing": args.attention_slicing, "vae_tiling": args.vae_tiling}),
    )


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet)
    from calib.auto import write_intrinsics_file
    from calib.image_io import ImageReadError, open_image_file

    images = []
    for path in collect_images(args.inputs):
        try:
            with open_image_file(path):
                pass
            images.append(path)
        except ImageReadError as exc:
            logger.warning("%s; skipped", exc)
    if not images:
        raise UserError("no readable images given")
    names = [p.name for p in images]
    if len(set(names)) != len(names):
        raise UserError("two inputs share a file name; intrinsics.json is keyed by file name")
    results = calibrate_from_args(images, args)
    if args.json:
        import json

        from pipelines._common import to_jsonable

        print(json.dumps(to_jsonable([r.to_json() for r in results]), indent=2))
    else:
        print(format_table(results))
    if args.output:
        write_intrinsics_file(args.output, results)
        if not args.quiet:
            print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
