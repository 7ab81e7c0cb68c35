"""`bench_identifiability DATASET... | --suite default` - how well the feature tracks alone determine
the poses, at the true cameras (recon.identifiability): first-order standard deviations of the
relative rotations with the intrinsics held, the focal lengths free, and the focal lengths and
principal points free.

The same protocol as bench_pose_error (views, zoom, seeds, `--max-side`) and the same front end as
the reconstruction (SIFT + RootSIFT, 8000 features, ratio 0.8, every pair matched, each pair
verified by a fundamental matrix: no intrinsics involved), triangulated with the true cameras. A
bound of several degrees where a target asks for 1-2 deg says that no choice between models on
these tracks reaches it with that freedom: the intrinsics must come from a cue.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipelines._common import cli_entry
from pipelines.bench_common import (
    BenchContext,
    add_protocol_arguments,
    parse_protocol_args,
    run_all,
    run_suite,
    write_results,
)
from recon.identifiability import FREEDOMS

logger = logging.getLogger("pipelines.bench_identifiability")

ROW = "bound"
#: the floor (px) of the residual sigma: the bounds use the residual RMS at the true cameras, which
#: on real data includes the ground truth's own error (so errs on the safe side)
SIGMA_PX = 0.05


def measure_bound(ctx: BenchContext, row: str, rec: dict[str, Any]) -> str:
    """Fill one run's record with the bounds of every freedom (recon.identifiability)."""
    from calib.image_io import as_rgb_float
    from recon.features import extract_features, match_features
    from recon.identifiability import centre_bias, pose_bounds, problem_at_cameras
    from recon.pointmaps import StereoOptions
    from recon.pose_reliability import principal_point_offset_px
    from recon.self_calibration import fundamental_tracks

    views = ctx.zds.views
    front = StereoOptions()
    feats = [extract_features(as_rgb_float(v.path), front.max_features) for v in views]
    n = len(views)
    raw = {(a, b): match_features(feats[a], feats[b], ratio=front.ratio) for a in range(n) for b in range(a + 1, n)}
    tracks = fundamental_tracks(feats, raw, range(n))
    problem, kept = problem_at_cameras(tracks, feats, [v.intrinsics for v in views], [v.cam_to_world for v in views],
                                       sigma_px=SIGMA_PX)
    seen = np.bincount(problem.obs_cam, minlength=n)
    bounds = pose_bounds(problem, [k for k in range(n) if seen[k] > 0])
    names = [v.name for v in views]
    centres = np.array([[(v.intrinsics.width - 1) / 2.0, (v.intrinsics.height - 1) / 2.0] for v in views])
    bias = centre_bias(problem, centres, views=[k for k in range(n) if seen[k] > 0])
    rec["centre_bias_deg"] = max(bias.values(), default=float("nan"))
    rec["true_principal_point_offset_px"] = {v.name: principal_point_offset_px(v.intrinsics) for v in views}
    rec.update({"registered": int((seen > 0).sum()), "ok": True, "tracks": kept,
                "tracks_3plus": int(sum(1 for k in np.bincount(problem.obs_pt) if k >= 3)),
                "observations_per_view": {names[k]: int(seen[k]) for k in range(n)},
                "bounds": {label: b.to_json(names) for label, b in bounds.items()}})
    return ", ".join(f"{label}: {b.max_rotation_sd_deg:.2f} deg" for label, b in bounds.items())


def _number(x: float | None) -> float:
    """A bound as read back from JSON, where inf (undetermined) is written as null."""
    return float("inf") if x is None else float(x)


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per setting (or dataset): the median and worst run of each freedom's largest rotation sd."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault(r.get("setting", r["dataset"]), []).append(r)
    out = []
    for label, rs in groups.items():
        good = [r for r in rs if r.get("ok")]
        row: dict[str, Any] = {"setting": label, "runs": len(rs), "failed": len(rs) - len(good),
                               "n_views": rs[0]["n_views"],
                               "views_with_tracks_min": min((r["registered"] for r in good), default=0)}
        for freedom in FREEDOMS:
            v = np.array([_number(r["bounds"][freedom]["max_rotation_sd_deg"]) for r in good])
            row[freedom] = ({"median_deg": float(np.median(v)), "worst_deg": float(np.max(v))} if v.size
                            else {"median_deg": float("nan"), "worst_deg": float("nan")})
        bias = np.array([_number(r["centre_bias_deg"]) for r in good])
        row["centre_bias"] = ({"median_deg": float(np.median(bias)), "worst_deg": float(np.max(bias))} if bias.size
                              else {"median_deg": float("nan"), "worst_deg": float("nan")})
        row["median_principal_point_sd_px"] = float(np.median(
            [max(map(_number, r["bounds"]["focal and principal point free"]["principal_point_sd_px"].values()))
             for r in good])) \
            if good else float("nan")
        out.append(row)
    return out


#: the pose suite's rows put beside the bounds by --compare
COMPARED_ROWS = ("ours-gt", "ours-calib", "pycolmap")


def measured_medians(pose_records: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """{setting: {row: median over the runs with a model of the max relative-rotation error (deg)}}
    from a bench_pose_error suite's records."""
    out: dict[str, dict[str, list[float]]] = {}
    for r in pose_records:
        if r.get("row") in COMPARED_ROWS and "max_rel_rot_deg" in r:
            out.setdefault(r.get("setting", r["dataset"]), {}).setdefault(r["row"], []).append(r["max_rel_rot_deg"])
    return {s: {row: float(np.median(v)) for row, v in rows.items()} for s, rows in out.items()}


def markdown_table(rows: list[dict[str, Any]], title: str,
                   measured: dict[str, dict[str, float]] | None = None) -> str:
    freedoms = list(FREEDOMS)

    def f(x: float | None) -> str:
        if x is None or np.isnan(x):
            return "-"
        return "inf" if np.isinf(x) else (f"{x:.2f}" if x < 100 else f"{x:.0f}")

    extra = list(COMPARED_ROWS) if measured else []
    lines = [title, "", "First-order sd of the relative rotations at the true cameras, largest pair of a run (deg), "
             "and the first-order bias of a self-calibration that holds every principal point at the image "
             "centre (focal lengths free): median / worst run (inf: not determined by the tracks; -: no run)" + ("; beside them the pose suite's measured max relative-rotation error, median "
                                     "over the runs with a model (deg)" if measured else "") + ".", "",
             "| setting | runs | views with tracks (worst run) | " + " | ".join(freedoms)
             + " | principal point sd, median (px) | bias of centred principal points, focal free |"
             + "".join(f" {row}, measured |" for row in extra),
             "|---|---|---|" + "---|" * (len(freedoms) + 2 + len(extra))]
    for r in rows:
        cells = [f"{f(r[k]['median_deg'])} / {f(r[k]['worst_deg'])}" for k in freedoms]
        got = (measured or {}).get(r["setting"], {})
        lines.append(f"| {r['setting']} | {r['runs'] - r['failed']}/{r['runs']} | "
                     f"{r['views_with_tracks_min']}/{r['n_views']} | " + " | ".join(cells)
                     + f" | {f(r['median_principal_point_sd_px'])} | "
                     + f"{f(r['centre_bias']['median_deg'])} / {f(r['centre_bias']['worst_deg'])} |"
                     + "".join(f" {f(got.get(row))} |" for row in extra))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_identifiability", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="*", help="dataset names (pipelines.datasets); none with --suite")
    p.add_argument("--suite", choices=("default", "quick"), default=None, help="the pose suite's settings")
    p.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    p.add_argument("--compare", type=Path, default=None,
                   help="a bench_pose_error --json of the same settings: its measured errors beside the bounds")
    p.add_argument("--from-json", type=Path, default=None,
                   help="re-make the table from this command's earlier --json instead of running")
    add_protocol_arguments(p)
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    from pipelines._common import UserError

    args = parse_protocol_args(build_parser(), argv)
    if args.from_json:
        import json

        doc = json.loads(args.from_json.read_text())
        records, suite = doc["runs"], (doc.get("protocol") or {}).get("suite")
        title = "### Identifiability at the true cameras" + (f", suite {suite}" if suite else "")
    elif args.suite:
        settings, records = run_suite(args, [ROW], measure_bound, logger, prefix="bench_bound_")
        title = f"### Identifiability at the true cameras, suite {args.suite} ({len(settings)} settings)"
    else:
        if not args.datasets:
            raise UserError("give one or more datasets, or --suite default|quick")
        seeds, records = run_all(args, [ROW], measure_bound, logger, prefix="bench_bound_")
        title = (f"### Identifiability at the true cameras, zoom {args.zoom}, views {args.views or 'all'}"
                 + (f" step {args.step}" if args.step != 1 else "") + f", seeds {','.join(map(str, seeds))}, "
                 f"images <= {args.max_side} px")
    summary = summarise(records)
    measured = None
    if args.compare:
        import json

        measured = measured_medians(json.loads(args.compare.read_text())["runs"])
    text = markdown_table(summary, title, measured)
    print(text)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text + "\n")
    if not args.from_json:
        write_results(args, summary, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
