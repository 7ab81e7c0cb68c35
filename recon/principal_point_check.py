"""Do the final poses rest on principal points the tracks would move?

The reconstruction holds each view's principal point where the cue put it (the image centre for
most cues, an estimate for a cropped photo). Neither the model selection nor the self-calibrated
comparison tests a held principal point: the peer holds it at the centre too. A crop the cue did
not see (a random-point zoom, a photo cropped off-centre) then turns that camera unnoticed.

This check tests each held principal point on the final model's own tracks: the final bundle
adjustment is run again from its solution with one view's focal length and principal point freed
(df 3; the guessed views, free in every model, stay free), and the drop of the robust cost is a
likelihood-ratio statistic like the model selection's (`recon.model_selection._test`), at the
same level, Bonferroni-corrected over the views tested. It reports, per view, the statistic, the
principal-point shift the tracks ask for and how far the poses move (the relative-rotation gap
between the two fits). Nothing here changes a pose: the freed model is an alternative the data
support, and the gap says how much the poses depend on that view's principal point.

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
    #: the freed fit: the view's intrinsics and every view's pose (cam-to-world), features' resolution
    freed_intrinsics: Intrinsics | None = None
    freed_cam_to_world: dict[int, np.ndarray] = field(default_factory=dict)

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
                                            float(b.fx / a.fx - 1.0), float(gap), b,
                                            {k: larger.cam_to_world[k] for k in model_views}))
        logger.info("principal point of view %d: statistic %.1f vs %.1f, shift %.1f px, poses %.2f deg apart",
                    v, t.statistic, t.threshold, out.tests[-1].shift_px, gap)
    return out
