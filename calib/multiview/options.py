"""Settings of the multi-view self-calibration (`MultiViewOptions`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MultiViewOptions:
    """Settings of `calibrate_multiview` (pixel thresholds at the working resolution)."""

    max_side: int = 1600
    max_features: int = 4000
    ratio: float = 0.8
    f_threshold_px: float = 1.0
    min_pair_inliers: int = 40
    min_features: int = 60
    max_h_ratio: float = 0.9  # pairs a homography explains this well give no focal
    max_set_h_ratio: float = 0.85  # ... and a set whose median pair does is planar / a rotation
    reproj_threshold_px: float = 3.0
    min_tri_angle_deg: float = 1.5
    max_ba_points: int = 4000  # final bundle adjustments
    max_sfm_points: int = 2000  # bundle adjustments during the incremental reconstruction
    use_lines: bool = True
    estimate_principal_point: bool | None = None  # None: decide per image (Wald test)
    pp_max_sigma: float = 0.1  # principal point kept only if its sigma < this x long side
    pp_min_views: int = 4  # fewer registered views: principal points stay at the centre (4 is the minimal
    # count for self-calibrating per-image focal lengths and principal points from points alone)
    pp_min_offset: float = 0.02  # ... and only if it lies this far (x long side) from the centre
    pp_test_chi2: float = 13.8  # chi-square(2) at 0.999: the centre is rejected above this
    pp_points_check: bool = True  # estimated principal points must also explain the tracks better
    pp_points_chi2_per_image: float = 13.8  # ... by this many sigma^2 per freed image
    pp_points_min_views: int = 3  # ... on the tracks seen in this many images: a two-view track tests only its
    # pair's epipolar geometry, which false matches on repeated structure along the epipolar lines also fit
    min_line_segments: int = 20  # per image, for the Manhattan terms
    loose_assign_deg: float = 40.0  # first Manhattan assignment: candidate-to-axis angle
    vp_sigma_rad: float = 0.001  # precision floor of one image's vanishing direction (correlated errors)
    selfcal_starts: int = 8
    manhattan_axes: int = 3
    max_focal_sigma: float = 0.15  # images whose focal sigma exceeds this are reported unconstrained
    focal_from_points: bool = True  # final focal lengths from points only, principal points held  # random starts of the epipolar + Manhattan initialisation
    pp_prior_sigma: float = 0.25  # weak Gaussian prior of the principal point at the centre (x long side)
    loose_threshold_factor: float = 8.0  # first triangulation / PnP before any bundle adjustment
    seed: int = 0
