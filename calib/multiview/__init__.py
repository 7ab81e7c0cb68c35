"""Multi-view self-calibration: every image of an overlapping set gets its own focal length (zoom)
and, where the data demand it, its own principal point (cropped photos).

Pipeline (at a working resolution, long side <= `max_side`; results scaled back exactly):
1. SIFT features (RootSIFT) and mutual ratio-test matches for every pair; fundamental matrices by
   MAGSAC++; pairs a homography explains (planar scene, pure rotation) give no focal.
2. Starting intrinsics, two hypotheses: (a) Bougnoux's closed-form focal pair per fundamental
   matrix with centred principal points, a robust consensus per image (weighted median of
   log f) refined by the Mendonça-Cipolla cost over the view graph; (b) `calib.selfcal`: focal
   lengths *and* principal points from the fundamental matrices together with each image's
   orthogonal vanishing points (needed when crops move the principal point far from the centre,
   where (a) is badly biased). When (a) and (b) agree, only one is reconstructed.
3. Per hypothesis: incremental reconstruction (relative pose of the best pair, EPnP for the
   others, multi-view triangulation) with bundle adjustment of one camera per image
   (`calib.bundle`; principal points free under a weak prior during this stage).
4. Where the scene is man-made, the images' line segments are tied to three orthogonal world
   directions shared by all views and the bundle adjustment frees every principal point. The set
   keeps its estimated principal points only when at least one image rejects the centre (Wald
   test on the covariance) by more than `pp_min_offset` of the image, and each image keeps it
   only if it is bounded (sigma < `pp_max_sigma`); otherwise all stay at the centre. Deciding
   for the set avoids the common-mode bias a partial reset causes. The final focal lengths
   come from the point reprojections with those principal points held. The winning start's
   estimated principal points must then also explain the tracks alone better than the same start
   with every principal point at the centre (a model comparison that catches line terms which
   slide all principal points and focal lengths together); otherwise the centred model is used.
   That comparison counts the tracks seen in three or more images: a two-view track tests only
   its pair's epipolar geometry, which false matches on repeated structure also fit.
5. The hypothesis that explains the data best (truncated reprojection + line error over the same
   tracks and segments) wins.

Images that share too few verified matches, are blank, only appear in homography pairs, cannot be
registered, or whose focal stays unconstrained (sigma > `max_focal_sigma`) are reported in
`unconstrained` with the reason; their intrinsics are None.

Modules (in the order of the data flow): `options` (MultiViewOptions), `prepare` (features, pairs,
vanishing points, tracks), `tracks`, `initialise` (starting intrinsics), `reconstruction`
(incremental SfM state), `manhattan` (line terms), `refine` (final bundle adjustment and the
principal-point decision), `selection` (hypotheses and model selection), `result`
(MultiViewResult), `entry` (calibrate_multiview). Import from `calib.multiview`.
"""

from calib.multiview.entry import calibrate_multiview
from calib.multiview.options import MultiViewOptions
from calib.multiview.result import MultiViewResult

__all__ = ["MultiViewOptions", "MultiViewResult", "calibrate_multiview"]
