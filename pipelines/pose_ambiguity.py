"""Does the pose disagreement predict the pose error? (`python -m pipelines.pose_ambiguity SUITE.json`)

Two stages compare the cue's model (intrinsics held) with a self-calibrated one on the same
tracks and report how far their relative rotations are apart (`pose_disagreement`):
- "comparison": `recon.self_calibration`, against pycolmap's self-calibrating SfM (runs only where
  pycolmap registers the views);
- "selection": `recon.model_selection`'s joint test, against every cue focal length freed from the
  cue's solution (any number of views).
Where the test separates neither model the tracks support both, so the disagreement is the
uncertainty the data leave in the poses, and the pipeline warns above `AMBIGUOUS_POSES_DEG`
("poses uncertain"). This script reads the ours-calib rows of `bench_pose_error --json` files (any
suite) and sets each run's disagreement against its actual max relative-rotation error, per stage
and outcome of the test: a table by disagreement band, a scatter plot per stage (PNG) and the
samples (JSON). It also tables the error by the run's pose status (`recon.pose_reliability`:
checked / unchecked / uncertain), per zoom protocol.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.camera import Intrinsics
from recon.metrics import AMBIGUOUS_POSES_DEG
from recon.pose_reliability import STATUSES, assess_pose_reliability

#: what each stage compares the cue's model with (the markdown's headings and the plots' titles)
STAGE_TITLES = {"comparison": "against pycolmap's self-calibrating SfM (recon.self_calibration)",
                "selection": "against every focal length freed (recon.model_selection's joint test)"}

#: disagreement bands of the table (deg)
BANDS = (0.0, 0.5, 1.0, 2.0, 5.0, float("inf"))
#: error (deg) above which a run counts as wrong in the table
WRONG_DEG = 1.0


@dataclass
class DisagreementSample:
    run: str
    disagreement_deg: float
    error_deg: float  # max relative-rotation error of the output, over the registered views
    statistic: float
    threshold: float
    decision: str  # comparison: kept / replaced; selection: kept / freed
    ambiguous: bool
    all_registered: bool
    stage: str = "comparison"  # or "selection"

    @property
    def group(self) -> str:
        if self.decision in ("replaced", "freed"):
            return "replaced" if self.stage == "comparison" else "cue rejected"
        return "tie" if abs(self.statistic) <= self.threshold else "cue clearly better"


def samples_from_runs(runs: Sequence[dict[str, Any]], stage: str = "comparison") -> list[DisagreementSample]:
    """One sample per ours-calib run whose `stage` adjusted both models."""
    out = []
    for r in runs:
        if r.get("row") != "ours-calib" or r.get("max_rel_rot_deg") is None:
            continue
        if stage == "comparison":
            test = r.get("self_calibration") or {}
            pd = test.get("pose_disagreement")
            decision = test.get("decision", "")
        else:
            pd = r.get("selection_pose_disagreement")
            tests = r.get("selection_tests") or []
            test = tests[0] if tests else {}
            decision = "freed" if test.get("accepted") else "kept"
        if not pd or not np.isfinite(pd.get("max_rel_rot_deg", float("nan"))) or "statistic" not in test:
            continue
        name = f"{r.get('setting', r.get('dataset'))} seed {r.get('seed')}"
        out.append(DisagreementSample(name, float(pd["max_rel_rot_deg"]), float(r["max_rel_rot_deg"]),
                                      float(test["statistic"]), float(test["chi2_threshold"]), decision,
                                      bool(pd.get("ambiguous")), r.get("registered") == r.get("n_views"), stage))
    return out


def band_table(samples: Sequence[DisagreementSample]) -> list[dict[str, Any]]:
    """Per group and disagreement band: runs, median and worst error, share above WRONG_DEG."""
    rows = []
    for group in ("tie", "cue clearly better", "replaced", "cue rejected"):
        sel = [s for s in samples if s.group == group]
        for lo, hi in zip(BANDS[:-1], BANDS[1:]):
            e = np.array([s.error_deg for s in sel if lo <= s.disagreement_deg < hi])
            rows.append({"group": group, "from_deg": lo, "to_deg": hi if np.isfinite(hi) else None, "runs": int(len(e)),
                         "median_error_deg": float(np.median(e)) if len(e) else None,
                         "worst_error_deg": float(e.max()) if len(e) else None,
                         "share_wrong": float(np.mean(e > WRONG_DEG)) if len(e) else None})
    return rows


def flag_summary(samples: Sequence[DisagreementSample]) -> dict[str, Any]:
    """How well the warning separates: among flagged runs the share wrong; among the test's ties
    that are wrong, the share flagged."""
    flagged = [s for s in samples if s.ambiguous]
    wrong_ties = [s for s in samples if s.group == "tie" and s.error_deg > WRONG_DEG]
    return {"flagged": len(flagged), "flagged_wrong": sum(s.error_deg > WRONG_DEG for s in flagged),
            "ties": sum(s.group == "tie" for s in samples), "ties_wrong": len(wrong_ties),
            "ties_wrong_flagged": sum(s.ambiguous for s in wrong_ties),
            "ambiguous_above_deg": AMBIGUOUS_POSES_DEG, "wrong_above_deg": WRONG_DEG}


def markdown(samples: Sequence[DisagreementSample]) -> str:
    s = flag_summary(samples)
    lines = [f"{len(samples)} runs whose test adjusted both models. Flagged ambiguous (tie and "
             f"disagreement > {AMBIGUOUS_POSES_DEG:g} deg): {s['flagged']}, of which {s['flagged_wrong']} are more "
             f"than {WRONG_DEG:g} deg off. Ties more than {WRONG_DEG:g} deg off: {s['ties_wrong']} of {s['ties']}, "
             f"{s['ties_wrong_flagged']} of them flagged.", "",
             "| test outcome | disagreement (deg) | runs | median error (deg) | worst (deg) | error > 1 deg |",
             "|---|---|---|---|---|---|"]
    for r in band_table(samples):
        if not r["runs"]:
            continue
        hi = "" if r["to_deg"] is None else f"{r['to_deg']:g}"
        lines.append(f"| {r['group']} | {r['from_deg']:g}-{hi} | {r['runs']} | {r['median_error_deg']:.2f} | "
                     f"{r['worst_error_deg']:.2f} | {100 * r['share_wrong']:.0f} % |")
    return "\n".join(lines) + "\n"


def run_status(r: dict[str, Any]) -> str:
    """A run's pose status: as recorded, else assessed from the fields the record keeps (the same
    inputs `recon.pipeline.reconstruct` gives `assess_pose_reliability`)."""
    rel = r.get("pose_reliability")
    if rel:
        return rel["status"]
    return assess_pose_reliability(r.get("sources") or {}, {"pose_disagreement": r.get("selection_pose_disagreement")},
                                   r.get("self_calibration"), True,
                                   {n: Intrinsics.from_dict(k) for n, k in (r.get("intrinsics") or {}).items()},
                                   principal_points=r.get("principal_point_check")).status


def status_table(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per pose status and zoom protocol (and all protocols): runs, median / 90th-percentile / worst
    max relative-rotation error, share above WRONG_DEG and above 2 x WRONG_DEG (ours-calib rows
    with a model)."""
    rows = []
    done = [(run_status(r), str(r.get("zoom")), r["max_rel_rot_deg"]) for r in runs
            if r.get("row") == "ours-calib" and r.get("max_rel_rot_deg") is not None]
    zooms = sorted({z for _, z, _ in done})
    for status in STATUSES:
        for zoom in [*zooms, "all"]:
            e = np.array([err for st, z, err in done if st == status and zoom in ("all", z)])
            rows.append({"status": status, "zoom": zoom, "runs": int(len(e)),
                         "median_error_deg": float(np.median(e)) if len(e) else None,
                         "p90_error_deg": float(np.percentile(e, 90)) if len(e) else None,
                         "worst_error_deg": float(e.max()) if len(e) else None,
                         "share_above_1": float(np.mean(e > WRONG_DEG)) if len(e) else None,
                         "share_above_2": float(np.mean(e > 2 * WRONG_DEG)) if len(e) else None})
    return rows


def status_markdown(runs: Sequence[dict[str, Any]]) -> str:
    lines = ["| pose status | zoom | runs | median error (deg) | 90th pct (deg) | worst (deg) | > 1 deg | > 2 deg |",
             "|---|---|---|---|---|---|---|---|"]
    for r in status_table(runs):
        if r["runs"]:
            lines.append(f"| {r['status']} | {r['zoom']} | {r['runs']} | {r['median_error_deg']:.2f} | "
                         f"{r['p90_error_deg']:.2f} | {r['worst_error_deg']:.2f} | {100 * r['share_above_1']:.0f} % | "
                         f"{100 * r['share_above_2']:.0f} % |")
    return "\n".join(lines) + "\n"


def plot(samples: Sequence[DisagreementSample], path: Path, stage: str = "comparison") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    styles = {"tie": ("tab:blue", "o"), "cue clearly better": ("tab:grey", "s"), "replaced": ("tab:orange", "^"),
              "cue rejected": ("tab:orange", "^")}
    for group, (color, marker) in styles.items():
        sel = [s for s in samples if s.group == group]
        if sel:
            ax.scatter([max(s.disagreement_deg, 0.01) for s in sel], [max(s.error_deg, 0.01) for s in sel],
                       c=color, marker=marker, s=22, alpha=0.8, label=f"{group} ({len(sel)})")
    lim = [0.01, 200.0]
    ax.plot(lim, lim, color="k", lw=0.8, ls=":", label="error = disagreement")
    ax.axvline(AMBIGUOUS_POSES_DEG, color="tab:red", lw=0.8, ls="--", label="ambiguous above (ties)")
    ax.set(xscale="log", yscale="log", xlim=lim, ylim=lim, xlabel="pose disagreement, cue vs self-calibrated (deg)",
           ylabel="actual max rel-rot error of ours (deg)")
    ax.set_title(STAGE_TITLES[stage], fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, which="major", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pose_ambiguity", description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", type=Path, help="bench_pose_error --json files")
    ap.add_argument("--out", type=Path, default=None,
                    help="write OUT.md, OUT.json, OUT.png (comparison) and OUT_selection.png")
    args = ap.parse_args(argv)
    runs = [r for p in args.json for r in json.loads(p.read_text()).get("runs", [])]
    stages = {stage: samples_from_runs(runs, stage) for stage in STAGE_TITLES}
    text = "".join(f"#### {STAGE_TITLES[st]}\n\n{markdown(s)}\n" for st, s in stages.items() if s)
    text += f"#### Error by pose status (recon.pose_reliability)\n\n{status_markdown(runs)}\n"
    print(text)
    if args.out is not None:
        out = args.out
        out.with_suffix(".md").write_text("### Pose disagreement against the pose error\n\n" + text)
        out.with_suffix(".json").write_text(json.dumps(
            {**{st: {"summary": flag_summary(s), "bands": band_table(s),
                     "samples": [asdict(x) | {"group": x.group} for x in s]} for st, s in stages.items()},
             "status": status_table(runs)}, indent=1))
        plot(stages["comparison"], out.with_suffix(".png"), "comparison")
        plot(stages["selection"], out.with_name(out.name + "_selection.png"), "selection")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
