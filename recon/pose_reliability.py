"""How far a reconstruction's poses can be trusted, from what the pipeline itself checked.

Three statuses, from the checks the refinement ran (nothing here looks at ground truth):

- "uncertain": something the data cannot settle moves the poses. A view's intrinsics are only the
  field-of-view prior (refined by the tracks alone, which often leave its focal length open); or
  one of the two comparisons found the tracks fitting two models equally well whose poses differ
  by more than `AMBIGUOUS_POSES_DEG` (the model selection with focal lengths freed, or the
  self-calibrated reconstruction) - the largest such disagreement is the scale of what the data
  leave open (either model may be right: over the default pose suite the error exceeds it in 50 of
  the 79 runs that report one);
  or an estimated principal point lies so far off the image centre that its viewing direction
  differs from the centre's by more than `AMBIGUOUS_POSES_DEG` (atan(offset / f)): the rotation
  of that camera rests on an estimate that few views constrain well, and a wrong one turns the
  camera by up to that angle (photos straight from a camera have it near the centre). Or freeing
  a principal point the poses hold moves the poses by more than `AMBIGUOUS_POSES_DEG`
  (`recon.principal_point_check`: one view's focal length and principal point freed at a time, a
  likelihood-ratio test at the model selection's level), whether the tracks reject the held value
  (a crop the cue did not see) or fit both equally well (the tracks do not determine that
  principal point, and the poses rest on the held value: the same tie as in the two comparisons).
  Or the final bundle adjustment could not run (too few tracks consistent with the initial
  poses): the poses are the initialisation's, which the tracks did not confirm.
- "unchecked": the cue was held, and no independent self-calibrated reconstruction could be built
  to compare it with (the self-calibrating SfM did not register every view, e.g. two views or wide
  baselines; the comparison was switched off; or every view's intrinsics were given).
- "checked": the cue (or the self-calibrated intrinsics that replaced it) was compared with an
  independent self-calibrated reconstruction on the same tracks, and neither comparison left an
  ambiguity, and no held principal point, freed, moves the poses by more than
  `AMBIGUOUS_POSES_DEG`. The reasons name the views whose held principal points were tested on
  the tracks, and those left untested (two views never determine one), which the comparison does
  not test either (the self-calibrated model holds them at the centre too).

The statuses rank the error, they do not bound it: over the default pose suite (docs/
pose_ambiguity.md, both zoom protocols) the median max relative-rotation error is 7.4 deg for
"uncertain", 3.2 deg for "unchecked" and 0.38 deg for "checked" runs (30 runs, all centred crops,
13 % of them more than 1 deg off, the worst 1.35 deg). Before the tied principal-point tests
counted, 38 runs were checked, the worst 11.4 deg (a random-point crop whose principal point,
freed, moved the poses by 6.4 deg at no cost in fit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from calib.camera import Intrinsics
from calib.registry import base_source, is_given_source
from recon.metrics import AMBIGUOUS_POSES_DEG

#: the status names, from the most to the least trusted
STATUSES = ("checked", "unchecked", "uncertain")


@dataclass
class PoseReliability:
    """status: one of STATUSES; reasons: why (one line each, for the report); guessed_views: views
    whose intrinsics are the field-of-view prior; disagreement_deg: the largest relative-rotation
    gap (deg) between two models the tracks fit equally well, the scale of the pose uncertainty the
    data leave (not a bound: either model may be right; None when no comparison left an ambiguity)."""

    status: str
    reasons: list[str] = field(default_factory=list)
    guessed_views: list[str] = field(default_factory=list)
    disagreement_deg: float | None = None
    #: how far the poses rest on the held principal points (recon.identifiability
    #: .PrincipalPointSensitivity.to_json: deg_per_px, view, principal_points_determined), or None
    principal_point_sensitivity: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status, "reasons": list(self.reasons), "guessed_views": list(self.guessed_views),
                "disagreement_deg": self.disagreement_deg,
                "principal_point_sensitivity": self.principal_point_sensitivity}

    def summary(self) -> str:
        """One line: the status and its reasons."""
        return f"poses {self.status}" + (f": {'; '.join(self.reasons)}" if self.reasons else "")


def principal_point_offset_px(cam: Intrinsics) -> float:
    """Distance (px) of the principal point from the image centre."""
    return float(np.hypot(cam.cx - (cam.width - 1) / 2.0, cam.cy - (cam.height - 1) / 2.0))


def principal_point_angle_deg(cam: Intrinsics) -> float:
    """Angle (deg) between the viewing directions of the principal point and of the image centre."""
    return float(np.degrees(np.arctan2(principal_point_offset_px(cam), 0.5 * (cam.fx + cam.fy))))


#: principal point within this distance (px) of the image centre counts as held at the centre
CENTRE_TOLERANCE_PX = 0.5


def centred_views(sources: Mapping[str, str], intrinsics: Mapping[str, Intrinsics] | None) -> list[str]:
    """The views whose intrinsics were not given and whose principal point is the image centre
    (within CENTRE_TOLERANCE_PX): the comparison with the self-calibrated reconstruction, which
    keeps every principal point at the centre too, cannot test them. Empty without intrinsics."""
    return [n for n, cam in _estimated(sources, intrinsics).items() if principal_point_offset_px(cam) <= CENTRE_TOLERANCE_PX]


def _estimated(sources: Mapping[str, str], intrinsics: Mapping[str, Intrinsics] | None) -> dict[str, Intrinsics]:
    """The intrinsics of the views whose intrinsics were not given (their principal points are the
    pipeline's, and its checks may question them)."""
    return {n: cam for n, cam in (intrinsics or {}).items() if not is_given_source(sources.get(n, ""))}


def assess_pose_reliability(sources: Mapping[str, str], selection: Mapping[str, Any] | None,
                            self_calibration: Mapping[str, Any] | None, self_calibration_enabled: bool = True,
                            intrinsics: Mapping[str, Intrinsics] | None = None,
                            refinement_failure: str | None = None,
                            principal_points: Mapping[str, Any] | None = None) -> PoseReliability:
    """The status of a reconstruction's poses.

    sources: {view name: intrinsics source} of the reconstructed views ("multiview",
    "prior+refined", "given (ground truth)", ...); selection: the refinement's model-selection
    record (its "pose_disagreement", as `recon.model_selection` writes it) or None;
    self_calibration: the self-calibrated comparison's JSON (`SelfCalibrationCheck.to_json`) or
    None when it did not run; self_calibration_enabled: False when the options switched it off;
    intrinsics: {view name: the intrinsics the poses were computed with} (their principal points);
    refinement_failure: why the final bundle adjustment did not run, when it was asked for and failed
    (`RefineResult.message`), else None; principal_points: the held principal points tested on the
    final model's tracks (`recon.principal_point_check.PrincipalPointCheck.to_json`) or None.
    """
    reasons: list[str] = []
    if refinement_failure:
        reasons.append(f"the final bundle adjustment did not run ({refinement_failure}): the poses are the "
                       "initialisation's, not refined on the tracks")
    gaps: list[float] = []
    guessed = [n for n, s in sources.items() if base_source(s) == "prior"]
    if guessed:
        reasons.append(f"the intrinsics of {', '.join(guessed)} are the field-of-view prior (a guess the tracks "
                       "alone refine)")
    sc = dict(self_calibration or {})
    decision = sc.get("decision")
    # the model selection questioned the cue; when the comparison replaced the cue, its poses are gone
    spd = ((selection or {}).get("pose_disagreement") or {}) if decision != "replaced" else {}
    if spd.get("ambiguous"):
        gaps.append(float(spd["max_rel_rot_deg"]))
        reasons.append(f"the tracks fit the freed focal lengths as well as the cue, with poses up to "
                       f"{spd['max_rel_rot_deg']:.2f} deg apart")
    cpd = sc.get("pose_disagreement") or {}
    if cpd.get("ambiguous"):
        gaps.append(float(cpd["max_rel_rot_deg"]))
        reasons.append(f"the tracks fit the self-calibrated reconstruction as well as the cue's, with poses up to "
                       f"{cpd['max_rel_rot_deg']:.2f} deg apart")
    off_centre = {n: principal_point_angle_deg(cam) for n, cam in _estimated(sources, intrinsics).items()}
    off_centre = {n: a for n, a in off_centre.items() if a > AMBIGUOUS_POSES_DEG}
    if off_centre:
        reasons.append("the poses rest on principal points estimated off the image centre ("
                       + ", ".join(f"{n}: {a:.1f} deg" for n, a in off_centre.items())
                       + " of viewing direction), which turn those cameras by up to that angle if wrong")
    moving = [t for t in (principal_points or {}).get("tests", [])
              if float(t.get("pose_gap_deg", 0.0)) > AMBIGUOUS_POSES_DEG]
    disputed = [t for t in moving if t.get("rejected")]
    if disputed:
        gaps.extend(float(t["pose_gap_deg"]) for t in disputed)
        reasons.append("the tracks reject the principal points the poses hold ("
                       + ", ".join(f"{t['view']}: freed, it moves {t['shift_px']:.0f} px and the poses by "
                                   f"{t['pose_gap_deg']:.1f} deg" for t in disputed)
                       + "), as a crop the cue did not see would")
    tied = [t for t in moving if not t.get("rejected")]
    if tied:
        gaps.extend(float(t["pose_gap_deg"]) for t in tied)
        reasons.append("the tracks fit a freed principal point as well as the held one, with poses more than "
                       f"{AMBIGUOUS_POSES_DEG:g} deg apart ("
                       + ", ".join(f"{t['view']}: it moves {t['shift_px']:.0f} px and the poses by "
                                   f"{t['pose_gap_deg']:.1f} deg" for t in tied)
                       + "): the tracks do not determine it, and the poses rest on the held value")
    gap = max(gaps) if gaps else None
    if reasons:
        return PoseReliability("uncertain", reasons, guessed, gap)
    if decision in ("kept", "replaced"):
        what = "kept" if decision == "kept" else "replaced by the self-calibrated intrinsics"
        reasons = [f"the cue was compared with a self-calibrated reconstruction on the same tracks and {what}"]
        tested = {t["view"] for t in (principal_points or {}).get("tests", [])}
        if tested:
            reasons.append(f"the held principal points of {', '.join(sorted(tested))} were tested on the tracks: none, "
                           f"freed, moves the poses by more than {AMBIGUOUS_POSES_DEG:g} deg")
        centred = [n for n in centred_views(sources, intrinsics) if n not in tested]
        if centred:
            which = "every view" if len(centred) == len(intrinsics or {}) else ", ".join(centred)
            reasons.append(f"the poses rest on principal points at the image centre ({which}), which the comparison "
                           "does not test: the self-calibrated reconstruction holds them there too, so a cropped "
                           "image's principal point would go unnoticed")
        return PoseReliability("checked", reasons)
    if decision is not None:
        why = sc.get("reason") or "it did not run"
    elif not self_calibration_enabled:
        why = "the comparison with a self-calibrated reconstruction is off"
    elif sources and all(is_given_source(s) for s in sources.values()):
        why = "every view's intrinsics were given (held, not compared)"
    else:
        why = "no self-calibrated reconstruction was compared"
    return PoseReliability("unchecked", [why])
