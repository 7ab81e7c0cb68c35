"""Held principal points tested on the tracks, freed where the tracks reject them.

The reconstruction holds each view's principal point where the cue put it (the image centre for
most cues, an estimate for a cropped photo). The model selection tests a principal point only
where it already freed that view's focal length, and the self-calibrated comparison not at all
(the peer holds it at the centre too). A crop the cue did not see (a photo cropped off-centre, a
random-point zoom) would then turn that camera unnoticed.

`check_held_principal_points` tests each held principal point on a model's own tracks: the bundle
adjustment is run again from its solution with one view's focal length and principal point freed
(df 3; the guessed views, free in every model, stay free), and the drop of the robust cost is a
likelihood-ratio statistic like the model selection's (`recon.model_selection._test`), at the
same level, Bonferroni-corrected over the views tested. It reports, per view, the statistic, the
principal-point shift the tracks ask for and how far the poses move (the relative-rotation gap
between the two fits).

`free_rejected_principal_points` frees them by forward selection, the worst first, as the model
selection frees focal lengths; the pipeline (`recon.refinement_stage.refinement`) runs it after
the model selection and the self-calibrated comparison, and the pose status reads each held view's
latest test (`FreedPrincipalPoints.last_tests`; `recon.pose_reliability`: a held principal point
whose freeing moves the poses by more than 1 deg makes them uncertain, whether the tracks reject
it or fit both equally well). Where the selection did not run (the cue replaced by the
self-calibrated intrinsics), the final model is tested once.

Only views whose freed intrinsics the tracks can determine are tested
(`recon.model_selection.intrinsics_identifiable`: two views never determine a principal point).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics
from recon.metrics import pose_disagreement
from recon.model_selection import TEST_LEVEL, ModelTest, _fit, _test, intrinsics_identifiable

logger = logging.getLogger(__name__)


@dataclass
class PrincipalPointTest:
    """One held principal point tested: `test` (the view's focal length and principal point freed
    against the final model), `shift_px` (how far the freed fit moved it, features' resolution),
    `pose_gap_deg` (max relative-rotation gap between the two fits, every view pair)."""

    view: int
    test: ModelTest
    shift_px: float
    focal_change: float
    pose_gap_deg: float
    #: the freed fit's pose of every view with tracks (cam-to-world), and the fit itself
    freed_cam_to_world: dict[int, np.ndarray] = field(default_factory=dict)
    freed_fit: Any = field(default=None, repr=False)  # recon.model_selection._Fit of the freed model

    @property
    def freed_intrinsics(self) -> Intrinsics | None:
        """The view's intrinsics in the freed fit (features' resolution)."""
        return None if self.freed_fit is None else self.freed_fit.intrinsics[self.view]

    def to_json(self, name: str) -> dict[str, Any]:
        return {"view": name, "statistic": self.test.statistic, "chi2_threshold": self.test.threshold,
                "df": self.test.df, "rejected": self.test.accepted, "shift_px": self.shift_px,
                "focal_change": self.focal_change, "pose_gap_deg": self.pose_gap_deg,
                "freed_intrinsics": None if self.freed_intrinsics is None else self.freed_intrinsics.to_dict()}


@dataclass
class PrincipalPointCheck:
    """Every held principal point tested (`tests`), and the views not tested with the reason."""

    tests: list[PrincipalPointTest] = field(default_factory=list)
    untested: dict[int, str] = field(default_factory=dict)

    @property
    def rejected(self) -> list[PrincipalPointTest]:
        """Tests whose view's held principal point the tracks reject."""
        return [t for t in self.tests if t.test.accepted]

    def to_json(self, names: dict[int, str]) -> dict[str, Any]:
        return {"level": TEST_LEVEL, "tests": [t.to_json(names.get(t.view, str(t.view))) for t in self.tests],
                "untested": {names.get(k, str(k)): v for k, v in self.untested.items()}}


def check_held_principal_points(refined: Any, intrinsics: Sequence[Intrinsics], features: Sequence[Any],
                                views: Sequence[int], candidates: Sequence[int], guessed: Sequence[int] = ()
                                ) -> PrincipalPointCheck:
    """Test the held principal points of `candidates` on the final adjustment `refined` (a
    recon.refine.RefineResult: poses, points, surviving tracks). intrinsics: the final intrinsics of
    every view (features' resolution); views: the reconstructed views; guessed: views whose focal
    length and principal point are free in every model (the field-of-view prior)."""
    out = PrincipalPointCheck()
    tracks = list(refined.tracks)
    if len(tracks) < 10:
        out.untested = {int(v): "too few tracks" for v in candidates}
        return out
    guess = sorted(int(v) for v in guessed)
    n_model = len({int(v) for v in views})
    observed = {int(v) for tr in tracks for v in tr[:, 0]}
    todo = []
    for v in (int(v) for v in candidates):
        if v not in observed:
            out.untested[v] = "no surviving track"
        elif not intrinsics_identifiable(n_model, [], guess + [v]):
            out.untested[v] = f"{n_model} views do not determine a principal point"
        else:
            todo.append(v)
    if not todo:
        return out
    cams = list(intrinsics)
    base = _fit("final", tracks, refined, features, cams, guess, True, True, 3 * len(guess))
    if base is None:
        out.untested = {v: "the final model's adjustment diverged" for v in todo}
        return out
    obs_view = np.concatenate([tr[:, 0] for tr in tracks])
    level = 1.0 - (1.0 - TEST_LEVEL) / len(todo)
    model_views = sorted(observed)
    for v in todo:
        larger = _fit(f"focal + principal point free (view {v})", tracks, base, features, base.intrinsics,
                      guess + [v], True, True, base.n_extra + 3, cams)
        if larger is None:
            out.untested[v] = "the adjustment with its principal point free diverged"
            continue
        t = _test(base, larger, [v], 3, obs_view, level)
        a, b = base.intrinsics[v], larger.intrinsics[v]
        gap = pose_disagreement({k: base.cam_to_world[k] for k in model_views},
                                {k: larger.cam_to_world[k] for k in model_views}).max_rel_rot_deg
        out.tests.append(PrincipalPointTest(v, t, float(np.hypot(b.cx - a.cx, b.cy - a.cy)),
                                            float(b.fx / a.fx - 1.0), float(gap),
                                            {k: larger.cam_to_world[k] for k in model_views}, larger))
        logger.info("principal point of view %d: statistic %.1f vs %.1f, shift %.1f px, poses %.2f deg apart",
                    v, t.statistic, t.threshold, out.tests[-1].shift_px, gap)
    return out


@dataclass
class FreedPrincipalPoints:
    """Forward selection of the held principal points the tracks reject: `views` freed in that
    order, `intrinsics` / `cam_to_world` the last freed model (every view, features' resolution),
    `steps` the checks that chose them (the last one found nothing more to free)."""

    views: list[int]
    intrinsics: list[Intrinsics]
    cam_to_world: list[np.ndarray]
    steps: list[PrincipalPointCheck] = field(default_factory=list)

    def last_tests(self) -> PrincipalPointCheck:
        """The held principal points as the selection left them: each view not freed with its
        latest test (a view not rejected in a step is not tested again, so its test is from that
        step). Where nothing was freed this is the one step, a test of the final model itself."""
        latest: dict[int, PrincipalPointTest] = {}
        untested: dict[int, str] = {}
        for step in self.steps:
            latest.update({t.view: t for t in step.tests})
            untested.update(step.untested)
        freed = set(self.views)
        return PrincipalPointCheck([t for v, t in sorted(latest.items()) if v not in freed],
                                   {v: why for v, why in untested.items() if v not in freed and v not in latest})


def free_rejected_principal_points(refined: Any, intrinsics: Sequence[Intrinsics], features: Sequence[Any],
                                   views: Sequence[int], candidates: Sequence[int], guessed: Sequence[int] = ()
                                   ) -> FreedPrincipalPoints:
    """Free, one view at a time, the held principal points the tracks reject: each step tests the
    remaining candidates (`check_held_principal_points`, from the model chosen so far) and frees the
    view whose test passes by the largest margin (its focal length and principal point take the
    freed fit's values, then held); it stops at the first step that rejects none. As in the model
    selection's forward selection of focal lengths, freeing the worst view first keeps the others
    from absorbing its error: a view rejected only through another's wrong principal point is no
    longer rejected once that one is freed. A view not rejected in a step is not tested again."""
    from recon.refine import RefineResult

    cams = list(intrinsics)
    current = RefineResult(list(refined.cam_to_world), refined.points, list(refined.tracks))
    remaining = [int(v) for v in candidates]
    out = FreedPrincipalPoints([], cams, list(current.cam_to_world))
    while remaining:
        step = check_held_principal_points(current, cams, features, views, remaining, guessed)
        out.steps.append(step)
        rejected = step.rejected
        if not rejected:
            break
        best = max(rejected, key=lambda t: t.test.statistic - t.test.threshold)
        fit = best.freed_fit
        cams[best.view] = fit.intrinsics[best.view]
        current = RefineResult(list(fit.cam_to_world), fit.points, list(current.tracks))
        out.views.append(best.view)
        remaining = [t.view for t in rejected if t.view != best.view]
        logger.info("principal point of view %d freed (statistic %.1f vs %.1f): moved %.1f px", best.view,
                    best.test.statistic, best.test.threshold, best.shift_px)
    out.intrinsics, out.cam_to_world = cams, list(current.cam_to_world)
    return out
