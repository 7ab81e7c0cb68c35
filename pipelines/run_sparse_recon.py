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
The reconstruction itself is the library call `recon.pipeline.reconstruct`; this module parses the
arguments, calls it, and writes the files (`recon.export`) and the report (`pipelines.report`).
Everything is written to a temporary folder first and renamed at the end, so an interrupted run
leaves no partial output. Exit status: 0 on success, 2 when no reconstruction is possible.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any, Sequence

from calib import auto as calib_auto
from calib import registry as calib_registry
from pipelines._common import UserError, atomic_output_dir, cli_entry, setup_logging, write_json
from pipelines.report import report_markdown
from recon import generators
from recon.pipeline import (  # noqa: F401 - the library names this command module exposed before
    MESH_METHODS,
    InputView,
    ReconOptions,
    ReconResult,
    Reconstruction,
    reconstruct,
    reconstruct_dir,
)

logger = logging.getLogger("pipelines.run_sparse_recon")

CALIB_METHODS = calib_auto.METHODS


def write_outputs(out: Path, result: Reconstruction, opts: ReconOptions, scene_dir: Path | None,
                  ignored: Sequence[str] = ()) -> dict[str, Any]:
    """Write every output file into the folder `out` (already created); returns the report."""
    from pipelines import report as report_mod
    from recon.export import write_reconstruction

    written = write_reconstruction(out, result, mesh=opts.mesh, seed=opts.seed)
    rep = report_mod.build_report(result, opts, scene_dir, num_points=written["num_points"], mesh=written["mesh"],
                                  ignored=ignored, extra_timings=written["timings"])
    report_mod.write_report(out, rep, result, scene_dir)
    return rep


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
                   help="calibration for images without given intrinsics (default auto: given > EXIF > "
                        "DM-Calib with weights > multi-view > vanishing points > prior). " + calib_registry.help_text())
    p.add_argument("--pointmaps", choices=generators.names(), default="stereo",
                   help="pairwise pointmap generator (default stereo). " + generators.help_text())
    p.add_argument("--depth-dir", type=Path, default=None,
                   help="per-image metric depth <stem>.npy for --pointmaps depth")
    p.add_argument("--depth", dest="depth_source", default=None, metavar="SOURCE",
                   help="--pointmaps depth from a learned model: 'dmcalib' (needs --weights, --base)")
    p.add_argument("--depth-domain", choices=("indoor", "outdoor", "object"), default="outdoor",
                   help="depth range of --depth dmcalib: indoor 50 m, outdoor 150 m, object 10 m (default outdoor)")
    p.add_argument("--weights", "--dmcalib-weights", dest="dmcalib_weights", type=Path, default=None,
                   help="DM-Calib checkpoint folder (calibration in the auto chain; depth with --depth dmcalib)")
    p.add_argument("--base", dest="dmcalib_base", type=Path, default=None,
                   help="local Stable Diffusion 2.1 folder that DM-Calib needs")
    p.add_argument("--dust3r-weights", type=Path, default=None,
                   help="DUSt3R checkpoint (.pth or .safetensors) for --pointmaps dust3r")
    p.add_argument("--dtype", choices=("float32", "float16", "bfloat16"), default="float32",
                   help="precision of the learned models on CUDA (default float32)")
    p.add_argument("--graph", default="auto", help="scene graph: auto, complete, swin-K, oneref-R, ...")
    p.add_argument("--mesh", choices=MESH_METHODS, default="bini", help="mesh method (default bini)")
    p.add_argument("--max-side", type=int, default=1024,
                   help="working resolution for features and dense stereo, long side in px (default 1024)")
    p.add_argument("--align-side", type=int, default=512,
                   help="resolution of the pointmaps for the alignment and of the depth maps (default 512)")
    p.add_argument("--optimize-focal", action="store_true",
                   help="let alignment and refinement change the focal lengths (no fixed intrinsic cue)")
    p.add_argument("--no-refine", action="store_true", help="skip the bundle-adjustment refinement")
    p.add_argument("--no-self-calibration", action="store_true",
                   help="do not compare the reconstruction with a self-calibrated one (pycolmap incremental SfM, "
                        "per-image focal lengths) that replaces the intrinsic cue when it explains the verified "
                        "tracks clearly better")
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
    if args.depth_source not in (None, "dmcalib"):  # --depth DIR: depth files, as --depth-dir
        args.depth_dir, args.depth_source = Path(args.depth_source), None
    return ReconOptions(
        calib_method=args.calib_method, intrinsics_file=args.intrinsics, pointmaps=args.pointmaps,
        depth_dir=args.depth_dir, graph=args.graph, mesh=args.mesh, max_side=args.max_side,
        align_side=min(args.align_side, args.max_side), optimize_focal=args.optimize_focal,
        refine=not args.no_refine, align_iters=args.align_iters, device=args.device,
        torch_threads=args.threads or None, progress=not args.quiet, seed=args.seed,
        dust3r_weights=args.dust3r_weights, dmcalib_weights=args.dmcalib_weights, dmcalib_base=args.dmcalib_base,
        depth_source=args.depth_source, depth_domain=args.depth_domain, dtype=args.dtype,
        self_calibration=not args.no_self_calibration,
    )


def run(scene_dir: Path, out: Path, opts: ReconOptions, overwrite: bool = False, depth_model: Any = None
        ) -> dict[str, Any]:
    """The whole command as a function: returns the report dict. depth_model: a loaded depth model
    for `--depth dmcalib` (shared by the scenes of a batch)."""
    t_start = time.perf_counter()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output directory exists; pass --overwrite to replace it")
    result, ignored = reconstruct_dir(scene_dir, opts, depth_model)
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
        if rep.get("poses"):
            line += f"; poses {rep['poses']['status']}"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
