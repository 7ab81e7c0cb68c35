"""Per-image-set preparation of the multi-view self-calibration, done once before any hypothesis:
working-resolution grayscale, SIFT features, verified pairs (fundamental matrices, Bougnoux focals),
the reasons for images that cannot take part, vanishing points and the feature tracks."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Sequence

import numpy as np

from calib.camera import Intrinsics
from calib.features import build_indices
from calib.image_io import working_gray
from calib.multiview.options import MultiViewOptions
from calib.multiview.tracks import Tracks
from calib.parallel import run_forked
from calib.twoview import Features, PairGeometry, bougnoux_focals, extract_features, verify_pair


@dataclass
class Prepared:
    """Everything computed once per image set, before any hypothesis."""

    n: int
    grays: list[np.ndarray]
    sizes: list[tuple[int, int]]  # input (W, H)
    work: list[tuple[int, int]]  # working (w, h)
    scale: np.ndarray  # working / input
    c0: np.ndarray  # (n, 2) principal point prior (centre, or the known one), working pixels
    known_mask: np.ndarray
    f_known: np.ndarray
    feats: list[Features]
    pairs: list[PairGeometry]
    connected: np.ndarray
    unconstrained: dict[int, str]
    vanishing: dict[int, Any]
    tracks: Tracks | None = None
    timings: dict[str, float] = field(default_factory=dict)


def _load_and_describe(image: Any, max_side: int, max_features: int, lines: bool, estimate_pp: bool | None
                       ) -> tuple[np.ndarray, int, int, Features, Any]:
    """(working grayscale, input width, input height, SIFT features, vanishing-point result or None)
    of one image; with `lines`, its vanishing points (`estimate_principal_point` = estimate_pp)."""
    from calib.vanishing import VanishingOptions, _calibrate_gray

    gray, width, height = working_gray(image, max_side)
    vr = _calibrate_gray(gray, VanishingOptions(), estimate_pp) if lines else None
    return gray, width, height, extract_features(gray, max_features), vr


def prepare(images: Sequence[Any], opt: MultiViewOptions, known: dict[int, Intrinsics]) -> Prepared:
    from calib.vanishing import VanishingOptions, remember_result

    t0 = time.perf_counter()
    n = len(images)
    # vanishing points of every image that may take part (known intrinsics: centre kept); only the
    # connected ones are used below
    lines_wanted = opt.use_lines and opt.estimate_principal_point is not False
    pp_flag = {k: (False if k in known else None) for k in range(n)}
    # decoding, downscaling, SIFT and line segments of each image: independent, so spread over the cores
    loaded = run_forked([partial(_load_and_describe, img, opt.max_side, opt.max_features, lines_wanted, pp_flag[k])
                         for k, img in enumerate(images)])
    grays = [g for g, _, _, _, _ in loaded]
    sizes = [(W, H) for _, W, H, _, _ in loaded]
    feats = [ft for _, _, _, ft, _ in loaded]
    work = [(g.shape[1], g.shape[0]) for g in grays]
    scale = np.array([w / W for (w, _), (W, _) in zip(work, sizes)])
    c0 = np.array([[(w - 1) / 2, (h - 1) / 2] for w, h in work], dtype=np.float64)
    known_mask = np.zeros(n, dtype=bool)
    f_known = np.array([1.2 * max(w, h) for w, h in work], dtype=np.float64)
    for k, cam in known.items():
        kc = cam.resized_to(*work[k])
        known_mask[k] = True
        f_known[k] = 0.5 * (kc.fx + kc.fy)
        c0[k] = (kc.cx, kc.cy)
    unconstrained: dict[int, str] = {}
    t1 = time.perf_counter()
    for k, ft in enumerate(feats):
        if len(ft) < opt.min_features:
            unconstrained[k] = f"only {len(ft)} features (blank or featureless image)"
    indices = build_indices([ft if k not in unconstrained else None for k, ft in enumerate(feats)])
    candidates = [(i, j) for i in range(n) for j in range(i + 1, n) if i not in unconstrained and j not in unconstrained]
    line_results = {k: loaded[k][4] for k in range(n) if lines_wanted and k not in unconstrained}
    for k, vr in line_results.items():
        remember_result(grays[k], VanishingOptions(), pp_flag[k], vr)
    done = run_forked([partial(verify_pair, i, j, feats[i], feats[j], opt.ratio, opt.f_threshold_px,
                               opt.min_pair_inliers, opt.seed, indices[i], indices[j]) for i, j in candidates])
    pairs: list[PairGeometry] = []
    for (i, j), pg in zip(candidates, done):
        if pg is None:
            continue
        pg.focal_i, pg.focal_j = bougnoux_focals(pg.F, tuple(c0[i]), tuple(c0[j]))
        pairs.append(pg)
    t2 = time.perf_counter()
    connected = np.zeros(n, dtype=bool)
    general = np.zeros(n, dtype=bool)  # part of at least one pair that is not a homography
    for pg in pairs:
        connected[pg.i] = connected[pg.j] = True
        if pg.h_ratio <= opt.max_h_ratio:
            general[pg.i] = general[pg.j] = True
    for k in range(n):
        if k in unconstrained:
            continue
        if not connected[k]:
            unconstrained[k] = f"shares fewer than {opt.min_pair_inliers} verified matches with every other image"
        elif not general[k]:
            unconstrained[k] = ("every image pair it is part of is explained by one homography (a planar scene or "
                                "a pure rotation): multi-view self-calibration is degenerate")
    if pairs and float(np.median([pg.h_ratio for pg in pairs])) > opt.max_set_h_ratio:
        share = float(np.median([pg.h_ratio for pg in pairs]))
        for k in range(n):
            if connected[k]:
                unconstrained[k] = (
                    f"the image pairs are explained by homographies (median {100 * share:.0f}% of the matches): "
                    "a planar scene (a calibration board: use the pattern method) or a pure rotation; "
                    "multi-view self-calibration is degenerate")
    pairs = [pg for pg in pairs if pg.i not in unconstrained and pg.j not in unconstrained]
    connected &= np.array([k not in unconstrained for k in range(n)])
    vanishing: dict[int, Any] = {k: vr for k, vr in line_results.items() if connected[k]}
    t3 = time.perf_counter()
    prep = Prepared(n, grays, sizes, work, scale, c0, known_mask, f_known, feats, pairs, connected,
                    unconstrained, vanishing)
    prep.timings = {"features_and_lines": t1 - t0, "matching": t2 - t1, "image_graph": t3 - t2}
    if pairs:
        prep.tracks = Tracks([len(ft) for ft in feats], pairs)
    return prep
