"""The entry point of the multi-view self-calibration, `calibrate_multiview`: prepare the set, try
each start, keep the hypothesis that explains the data best (see the `calib.multiview` docstring)."""

from __future__ import annotations

import time
from functools import partial
from typing import Any, Sequence

import numpy as np

from calib.bundle import load_kernels
from calib.camera import Intrinsics
from calib.multiview.initialise import initial_hypotheses
from calib.multiview.options import MultiViewOptions
from calib.multiview.prepare import prepare
from calib.multiview.result import MultiViewResult, assemble_result, empty_result
from calib.multiview.selection import Hypothesis, check_principal_points_by_points, run_hypothesis
from calib.parallel import run_forked


def calibrate_multiview(
    images: Sequence[Any],
    options: MultiViewOptions | None = None,
    known: dict[int, Intrinsics] | None = None,
    initial: dict[int, Intrinsics] | None = None,
) -> MultiViewResult:
    """Per-image intrinsics of an overlapping image set (see the module docstring).

    images: paths, LoadedImages or arrays. known: {index: Intrinsics (input pixels)} held fixed;
    they anchor the others. initial: {index: Intrinsics} extra starting guess (tried as its own
    hypothesis). Works from two views; with fewer, every image is unconstrained.
    """
    opt = options or MultiViewOptions()
    t_start = time.perf_counter()
    n = len(images)
    known = dict(known or {})
    if n < 2:
        reasons = {k: "multi-view calibration needs at least two overlapping images" for k in range(n)}
        return empty_result(n, reasons)
    prep = prepare(images, opt, known)
    if not prep.pairs:
        return empty_result(n, dict(prep.unconstrained))
    hyps = initial_hypotheses(prep, opt)
    if initial:
        f = hyps[0][1].copy()
        c = prep.c0.copy()
        for k, cam in initial.items():
            kc = cam.resized_to(*prep.work[k])
            f[k], c[k] = 0.5 * (kc.fx + kc.fy), (kc.cx, kc.cy)
        hyps.append(("initial", f, c, np.ones(n, dtype=bool)))
    t_init = time.perf_counter()
    load_kernels()  # numba imported once here, not in every forked process
    # the hypotheses are independent (each seeds its own generator): one per core
    runs = run_forked([partial(_run_detached, prep, name, f, c, has_f, opt) for name, f, c, has_f in hyps])
    results: list[Hypothesis] = [hyp for hyp, _ in runs if hyp is not None]
    for hyp in results:  # the shared inputs were left out of the results that travelled back
        hyp.rec.feats, hyp.rec.tracks = prep.feats, prep.tracks
    last_reasons = runs[-1][1] if runs else dict(prep.unconstrained)
    if not results:
        return empty_result(n, last_reasons)
    best = min(results, key=lambda h: h.score)
    if opt.estimate_principal_point is None and opt.pp_points_check and best.pp_free.any():
        best = check_principal_points_by_points(prep, best, hyps, opt)
    t_end = time.perf_counter()
    timings = dict(prep.timings, init=t_init - t_start - sum(prep.timings.values()), reconstruct_refine=t_end - t_init)
    return assemble_result(prep, best, known, results, timings, t_end - t_start, opt)


def _run_detached(prep, name: str, f: np.ndarray, c: np.ndarray, has_f: np.ndarray, opt: MultiViewOptions):
    """`run_hypothesis`, its reconstruction returned without the image set's features and tracks
    (the caller has them; they need not be copied back from a forked process)."""
    hyp, reasons = run_hypothesis(prep, name, f, c, has_f, opt, dict(prep.unconstrained))
    if hyp is not None:
        hyp.rec.feats, hyp.rec.tracks = None, None
    return hyp, reasons
