"""`export_single_view IMAGE [-o cloud.ply]`: one image -> intrinsics + metric depth -> coloured
point cloud (binary PLY, camera frame: OpenCV axes, metres), optional mesh (normals + BiNI), and
metric distances between pixels.

With the DM-Calib weights (`--weights DIR --base DIR`, or $DMCALIB_WEIGHTS / $DMCALIB_BASE) no other
input is needed: `export_single_view IMAGE --weights DIR --base DIR [--device cuda]`.
Intrinsics: `--intrinsics FILE` (one intrinsics object {fx, fy, cx, cy, width, height}, or an
intrinsics.json mapping with an entry for the image), else DM-Calib (`calib.dmcalib.DMCalib`) when
weights are given, else `calib.calibrate`.
Depth: `--depth FILE` (.npy/.npz metres, 16-bit PNG/TIFF with --depth-scale units per metre,
.pfm), else the DM-Calib depth model (`depth.dmdepth.DMDepth`, `--domain`) when weights are given.
Outputs: OUT (point cloud), OUT's stem + ".json" (summary), with --mesh OUT's stem + "_mesh.ply"
and "_mesh.glb". `--measure u1,v1:u2,v2` (repeatable) prints "<metres> m" per pair on stdout;
pixels are OpenCV pixel coordinates (rounded to the nearest pixel).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import UserError, cli_entry, setup_logging, write_json

logger = logging.getLogger("pipelines.export_single_view")

#: --mesh needs at least this fraction of pixels with depth (sparse LiDAR cannot be meshed).
MIN_MESH_DENSITY = 0.3


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="export_single_view",
        description="One image -> intrinsics + metric depth -> coloured point cloud (PLY), optional mesh, "
        "distances between pixels.",
    )
    ap.add_argument("image", type=Path, help="input image")
    ap.add_argument("-o", "--output", type=Path, default=None,
                    help="point-cloud PLY to write (default: <image stem>_cloud.ply in the current directory)")
    ap.add_argument("--intrinsics", type=Path, default=None,
                    help="JSON with one intrinsics object {fx, fy, cx, cy, width, height} (OpenCV pixels), or an "
                    "intrinsics.json mapping with an entry for the image; default: calib.calibrate")
    ap.add_argument("--depth", type=Path, default=None,
                    help="metric depth map of the image: .npy/.npz (metres), 16-bit .png/.tif "
                    "(see --depth-scale), .pfm")
    ap.add_argument("--depth-scale", type=float, default=None,
                    help="integer depth images: units per metre (default 1000 = millimetres; KITTI 256, TUM 5000)")
    ap.add_argument("--weights", "--depth-weights", dest="weights", type=Path, default=None,
                    help="DM-Calib weights folder (calib/ and depth/ or depth_safe/; default $DMCALIB_WEIGHTS): "
                    "intrinsics and depth come from it unless --intrinsics / --depth are given")
    ap.add_argument("--base", type=Path, default=None,
                    help="local Stable Diffusion 2.1 folder (vae, text_encoder, tokenizer, scheduler; "
                    "default $DMCALIB_BASE)")
    ap.add_argument("--device", default="cpu", help="torch device of the DM-Calib models (default cpu; e.g. cuda)")
    ap.add_argument("--dtype", default=None, help="float32 (default), float16 or bfloat16 (CUDA)")
    ap.add_argument("--domain", choices=("indoor", "outdoor", "object"), default="outdoor",
                    help="DM-Calib depth domain: prompt and metric range (50 / 150 / 10 m; default outdoor)")
    ap.add_argument("--steps", type=int, default=20, help="DM-Calib calibration: DDIM steps (default 20)")
    ap.add_argument("--ensemble", type=int, default=3, help="DM-Calib calibration: ensemble size (default 3)")
    ap.add_argument("--processing-res", type=int, default=768,
                    help="DM-Calib processing resolution, long side in px (default 768, as the models were trained)")
    ap.add_argument("--allow-pickled-decoder", action="store_true",
                    help="read a legacy pickled depth/vae_decoder.pth (weights_only with a class allow-list)")
    ap.add_argument("--mesh", action="store_true",
                    help="also write a mesh (normals from the depth + BiNI with the depth as prior): "
                    "<stem>_mesh.ply and <stem>_mesh.glb; needs dense depth")
    ap.add_argument("--measure", action="append", default=[], metavar="U1,V1:U2,V2",
                    help="print the metric 3D distance between two pixels as '<metres> m' (repeatable)")
    ap.add_argument("--overwrite", action="store_true", help="replace existing output files")
    ap.add_argument("-q", "--quiet", action="store_true", help="only errors on stderr")
    return ap.parse_args(argv)


def parse_measure(text: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """'u1,v1:u2,v2' -> ((u1, v1), (u2, v2))."""
    try:
        a, b = text.split(":")
        p = tuple(float(x) for x in a.split(","))
        q = tuple(float(x) for x in b.split(","))
        if len(p) != 2 or len(q) != 2 or not all(np.isfinite(p + q)):
            raise ValueError
    except ValueError:
        raise UserError(f"--measure {text!r}: expected two pixels as 'u1,v1:u2,v2'") from None
    return (p[0], p[1]), (q[0], q[1])


def measure_distance(depth: np.ndarray, valid: np.ndarray, intrinsics, p, q) -> float:
    """Metric distance between the 3D points of pixels p and q (rounded to the nearest pixel)."""
    H, W = depth.shape
    points = []
    for u, v in (p, q):
        ui, vi = int(round(u)), int(round(v))
        if not (0 <= ui < W and 0 <= vi < H):
            raise UserError(f"pixel ({u:g}, {v:g}) is outside the {W}x{H} image")
        if not valid[vi, ui]:
            raise UserError(f"pixel ({ui}, {vi}) has no valid depth")
        points.append(intrinsics.unproject(np.array([ui, vi], float), float(depth[vi, ui])))
    return float(np.linalg.norm(points[0] - points[1]))


def load_intrinsics(path: Path, image_path: Path, width: int, height: int):
    """An intrinsics object from `path`, checked against (or rescaled to) the image size."""
    from calib.camera import Intrinsics

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: intrinsics file does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: cannot read intrinsics JSON ({exc})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object")
    if "fx" not in data:
        # an intrinsics.json mapping: take the image's entry (or the only one)
        entry = data.get(image_path.name)
        if entry is None and "images" in data and isinstance(data["images"], dict):
            entry = (data["images"].get(image_path.name) or {}).get("intrinsics")
        if entry is None and len(data) == 1:
            entry = next(iter(data.values()))
        if not isinstance(entry, dict):
            raise UserError(f"{path}: no intrinsics object (fx, fy, cx, cy, width, height) for {image_path.name}")
        data = entry
    try:
        cam = Intrinsics.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{path}: {exc}") from None
    if (cam.width, cam.height) != (width, height):
        if abs(cam.width / cam.height - width / height) > 0.01 * width / height:
            raise UserError(
                f"{path}: intrinsics are for {cam.width}x{cam.height} but the image is {width}x{height} "
                "(different aspect ratio)"
            )
        logger.warning("intrinsics for %dx%d rescaled to the %dx%d image", cam.width, cam.height, width, height)
        cam = cam.resized_to(width, height)
    return cam


def weights_folder(args: argparse.Namespace) -> Path | None:
    """--weights, else $DMCALIB_WEIGHTS, else None."""
    import os

    from calib.sd_components import WEIGHTS_ENV

    if args.weights is not None:
        return args.weights
    env = os.environ.get(WEIGHTS_ENV)
    return Path(env) if env else None


def calibrate_dmcalib(image, args: argparse.Namespace, weights: Path) -> tuple[Any, str, float]:
    """Intrinsics of the image from the DM-Calib calibration model."""
    from calib.dmcalib import DMCalib

    model = DMCalib.from_pretrained(weights, base=args.base, device=args.device, dtype=args.dtype,
                                    processing_res=args.processing_res)
    result = model.calibrate(image, steps=args.steps, ensemble=args.ensemble)
    return result.intrinsics, f"dmcalib:{weights}", float(result.confidence)


def calibrate_image(image_path: Path) -> tuple[Any, str, float]:
    try:
        import calib

        result = calib.calibrate([image_path])[0]
    except ImportError as exc:
        raise UserError(f"automatic calibration is not available ({exc}); pass --intrinsics FILE") from None
    return result.intrinsics, str(result.source), float(result.confidence)


def _write_outputs(out: Path, points, colors, summary: dict, mesh) -> dict[str, str]:
    try:
        from recon.io import write_ply
    except ImportError:  # pragma: no cover - recon.io is part of the project
        write_ply = None
    if write_ply is not None:
        write_ply(out, points, colors)
    else:
        import trimesh

        trimesh.PointCloud(points, colors).export(out)
    written = {"point_cloud": str(out)}
    if mesh is not None:
        from recon.mesh import export_mesh

        for fmt, p in export_mesh(mesh, out.with_name(out.stem + "_mesh")).items():
            written[f"mesh_{fmt}"] = str(p)
    summary["outputs"] = written
    write_json(out.with_suffix(".json"), summary)
    return written


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(args.quiet)
    import depth as depth_pkg
    from calib.image_io import read_image

    out = args.output or Path(f"{args.image.stem}_cloud.ply")
    if out.suffix.lower() != ".ply":
        raise UserError(f"{out}: the point cloud is written as PLY; give a .ply output name")
    targets = [out, out.with_suffix(".json")]
    if args.mesh:
        targets += [out.with_name(out.stem + "_mesh.ply"), out.with_name(out.stem + "_mesh.glb")]
    existing = [str(p) for p in targets if p.exists()]
    if existing and not args.overwrite:
        raise FileExistsError(f"{', '.join(existing)}: output exists; pass --overwrite to replace it")
    pairs = [parse_measure(m) for m in args.measure]
    if args.processing_res < 64 or args.processing_res % 64:
        raise UserError(f"--processing-res must be a positive multiple of 64, got {args.processing_res}")

    image = read_image(args.image)
    W, H = image.width, image.height
    weights = weights_folder(args)
    if args.intrinsics is not None:
        cam, cam_source, cam_conf = load_intrinsics(args.intrinsics, args.image, W, H), f"file:{args.intrinsics}", 1.0
    elif weights is not None:
        cam, cam_source, cam_conf = calibrate_dmcalib(image, args, weights)
    else:
        cam, cam_source, cam_conf = calibrate_image(args.image)
    logger.info("intrinsics (%s): %s", cam_source, cam)

    if args.depth is not None:
        result = depth_pkg.estimate(image, cam, depth_file=args.depth, depth_scale=args.depth_scale)
    elif weights is not None:
        from depth.api import load_dmdepth

        model = load_dmdepth(weights, args.base, args.device, args.dtype, args.allow_pickled_decoder,
                             max_side=args.processing_res)
        result = depth_pkg.estimate(image, cam, source="dmcalib", model=model, domain=args.domain)
    else:
        raise UserError(
            "no depth source: pass --depth FILE (a .npy/.png/.pfm depth map of the image) or --weights DIR "
            "(the DM-Calib weights, with --base DIR: Stable Diffusion 2.1)"
        )
    depth, valid = result.depth, result.valid
    logger.info("depth (%s): %.1f %% of the pixels valid", result.source, 100 * valid.mean())

    distances = [measure_distance(depth, valid, cam, p, q) for p, q in pairs]

    mesh = None
    if args.mesh:
        if valid.mean() < MIN_MESH_DENSITY:
            raise UserError(
                f"--mesh needs a dense depth map, but only {100 * valid.mean():.1f} % of the pixels have depth "
                "(sparse LiDAR?); drop --mesh or give dense depth"
            )
        from recon.mesh import view_mesh

        mesh = view_mesh(depth, cam, image.rgb, valid, method="bini")
        logger.info("mesh: %d vertices, %d faces", len(mesh.vertices), len(mesh.faces))

    points = result.points()
    colors = image.rgb[valid]
    summary = {
        "image": str(args.image),
        "frame": "camera frame of the image, OpenCV axes (x right, y down, z forward), metres",
        "intrinsics": {**cam.to_dict(), "source": cam_source, "confidence": cam_conf},
        "depth": result.to_json(),
        "points": int(len(points)),
        "measurements": [
            {"pixel_1": list(p), "pixel_2": list(q), "metres": dist} for (p, q), dist in zip(pairs, distances)
        ],
    }
    if mesh is not None:
        summary["mesh"] = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), "method": "normals+bini"}
    _write_outputs(out, points, colors, summary, mesh)
    logger.info("wrote %s (%d points)", out, len(points))
    for dist in distances:
        print(f"{dist:.4f} m")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
