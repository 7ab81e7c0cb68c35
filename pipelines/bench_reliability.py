"""Reliability of the reported calibration confidence: each image's confidence against its actual
focal error e_f, over the runs of the benchmarks (`bench_calibration --reliability JSON...`).

Samples come from
- bench_pose_error JSON (`--json`): the ours-calib rows, per image the cue's confidence
  (`cue_confidence`, as `calibrate` reported it) and its e_f (`cue_errors`), plus the
  reconstruction's own verdict on the cue (`selection_decisions`: kept / refined);
- bench_calibration JSON: the "auto" rows (the `calibrate` chain), `info.confidence` and `errors`.
An image counts once per run. The check of issue 10: among images reported at confidence >= 0.7,
the share with e_f <= 0.05 must be >= 95 %.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

#: the claim a confidence must support: confidence >= CONFIDENT means e_f <= GOOD_EF in >= 95 % of cases
CONFIDENT = 0.7
GOOD_EF = 0.05
BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001)


@dataclass
class Sample:
    confidence: float
    e_f: float
    source: str  # the JSON file's benchmark and run
    image: str
    decision: str = ""

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class ReliabilityReport:
    samples: list[Sample]
    bins: list[dict[str, Any]] = field(default_factory=list)

    def confident(self) -> dict[str, Any]:
        sel = [s for s in self.samples if s.confidence >= CONFIDENT]
        good = sum(1 for s in sel if s.e_f <= GOOD_EF)
        return {"n": len(sel), "good": good, "share": good / len(sel) if sel else float("nan"),
                "share_lower_95": wilson_lower_bound(good, len(sel)),
                "coverage": len(sel) / len(self.samples) if self.samples else float("nan"),
                "target_share": 0.95, "met": bool(sel) and good / len(sel) >= 0.95,
                "worst_e_f": max((s.e_f for s in sel), default=float("nan"))}

    def to_json(self) -> dict[str, Any]:
        return {"confident_threshold": CONFIDENT, "good_e_f": GOOD_EF, "confident": self.confident(),
                "bins": self.bins, "samples": [s.to_json() for s in self.samples]}

    def markdown(self) -> str:
        c = self.confident()
        lines = ["| confidence | images | e_f median | e_f max | share e_f <= 0.05 |", "|---|---|---|---|---|"]
        for b in self.bins:
            if b["n"]:
                lines.append(f"| {b['lo']:.1f}-{min(b['hi'], 1.0):.1f} | {b['n']} | {b['e_f_median']:.3f} | "
                             f"{b['e_f_max']:.3f} | {100 * b['share_good']:.0f} % |")
        lines += ["", (f"Confidence >= {CONFIDENT}: {c['good']} of {c['n']} images have e_f <= {GOOD_EF} "
                       f"({100 * c['share']:.1f} %, 95 % lower bound {100 * c['share_lower_95']:.1f} %; target >= 95 %: "
                       f"{'met' if c['met'] else 'NOT met'}); worst e_f {c['worst_e_f']:.3f}. "
                       f"{len(self.samples)} images in all, {100 * c['coverage']:.1f} % of them at confidence >= "
                       f"{CONFIDENT}.")]
        return "\n".join(lines)


def wilson_lower_bound(successes: int, n: int, confidence: float = 0.95) -> float:
    """Lower end of the Wilson score interval (scipy.stats.binomtest, two-sided) of a binomial
    share; NaN for n = 0. With few confident images a share of 100 % bounds the true share only loosely."""
    if n <= 0:
        return float("nan")
    from scipy.stats import binomtest

    return float(binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson").low)


def samples_from(path: Path) -> list[Sample]:
    """Every (confidence, e_f) of one benchmark JSON (bench_pose_error or bench_calibration)."""
    doc = json.loads(Path(path).read_text())
    out: list[Sample] = []
    for r in doc.get("runs", []):  # bench_pose_error
        if r.get("row") != "ours-calib" or not r.get("cue_errors"):
            continue
        tag = f"{path.name}: {r.get('setting', r['dataset'])} seed {r['seed']}"
        for name, e in r["cue_errors"].items():
            conf = r.get("cue_confidence", {}).get(name)
            if conf is not None and e.get("e_f") is not None:
                out.append(Sample(float(conf), float(e["e_f"]), tag, name,
                                  (r.get("selection_decisions") or {}).get(name, "")))
    for r in doc.get("rows", []):  # bench_calibration
        if r.get("method") != "auto":
            continue
        confs = (r.get("info") or {}).get("confidence") or []
        tag = f"{path.name}: {r.get('setting', r['dataset'] + ' ' + r.get('variant', ''))} seed {r.get('seed', '')}"
        for name, conf, e in zip(r["images"], confs, r["errors"]):
            if e is not None and conf is not None:
                out.append(Sample(float(conf), float(e["e_f"]), tag, name))
    return out


def reliability_report(paths: Sequence[Path], png: Path | None = None) -> ReliabilityReport:
    """Samples of every file, binned by confidence; the figure (scatter + per-bin share) to `png`."""
    samples = [s for p in paths for s in samples_from(Path(p))]
    if not samples:
        from pipelines._common import UserError

        raise UserError(f"no (confidence, e_f) samples in {', '.join(map(str, paths))} (need ours-calib rows of "
                        "bench_pose_error --json or auto rows of bench_calibration --json)")
    conf = np.array([s.confidence for s in samples])
    ef = np.array([s.e_f for s in samples])
    bins = []
    for lo, hi in pairwise(BINS):
        sel = (conf >= lo) & (conf < hi)
        bins.append({"lo": lo, "hi": hi, "n": int(sel.sum()),
                     "e_f_median": float(np.median(ef[sel])) if sel.any() else float("nan"),
                     "e_f_max": float(ef[sel].max()) if sel.any() else float("nan"),
                     "share_good": float((ef[sel] <= GOOD_EF).mean()) if sel.any() else float("nan")})
    rep = ReliabilityReport(samples, bins)
    if png is not None:
        _plot(rep, Path(png))
    return rep


def _plot(rep: ReliabilityReport, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conf = np.array([s.confidence for s in rep.samples])
    ef = np.array([s.e_f for s in rep.samples])
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.scatter(conf, np.maximum(ef, 1e-4), s=10, alpha=0.6)
    a.axhline(GOOD_EF, color="g", ls="--", lw=1, label=f"e_f = {GOOD_EF}")
    a.axvline(CONFIDENT, color="r", ls=":", lw=1, label=f"confidence = {CONFIDENT}")
    a.set_yscale("log")
    a.set_xlabel("reported confidence")
    a.set_ylabel("actual focal error e_f")
    a.set_title(f"{len(rep.samples)} images")
    a.legend(fontsize=8)
    mids = [0.5 * (x["lo"] + min(x["hi"], 1.0)) for x in rep.bins if x["n"]]
    share = [x["share_good"] for x in rep.bins if x["n"]]
    b.bar(mids, share, width=0.08)
    b.axhline(0.95, color="r", ls=":", lw=1, label="95 %")
    b.set_ylim(0, 1.05)
    b.set_xlabel("reported confidence (bins of 0.1)")
    b.set_ylabel(f"share of images with e_f <= {GOOD_EF}")
    b.legend(fontsize=8)
    c = rep.confident()
    fig.suptitle(f"confidence >= {CONFIDENT}: {100 * c['share']:.0f} % of {c['n']} images have e_f <= {GOOD_EF}")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(png)
