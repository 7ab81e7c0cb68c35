"""The field-of-view prior: the documented last resort of the calibration chain, always a guess.

Choice: square pixels, principal point at the image centre ((W-1)/2, (H-1)/2 in OpenCV pixels)
and a horizontal field of view of 60 degrees across the long image side, i.e.
f = 0.5 * max(W, H) / tan(30 deg) = 0.866 * max(W, H).

Why 60 degrees: it is the middle of what photos are taken with - a phone's main camera (~26 mm
equivalent, 69 deg across the long side of a 4:3 sensor), a 35 mm lens on full frame (54 deg),
a compact camera's wide end - and it is the focal base DUSt3R-style reconstruction assumes, so an
image that nothing else can calibrate is at least treated like the networks' training data. The
typical error is 20-40 % in focal length; `PRIOR_CONFIDENCE` says so.
"""

from __future__ import annotations

import math

from calib.camera import Intrinsics

#: Field of view across the long image side, degrees.
PRIOR_HFOV_LONG_SIDE_DEG = 60.0
#: Confidence attached to the prior (it is a guess, not a measurement).
PRIOR_CONFIDENCE = 0.05


def prior_intrinsics(width: int, height: int, hfov_long_side_deg: float = PRIOR_HFOV_LONG_SIDE_DEG) -> Intrinsics:
    """The documented guess for a `width` x `height` image (see the module docstring)."""
    if not 1.0 <= hfov_long_side_deg <= 179.0:
        raise ValueError(f"prior field of view must be in [1, 179] degrees, got {hfov_long_side_deg}")
    focal = 0.5 * max(width, height) / math.tan(math.radians(hfov_long_side_deg) / 2)
    return Intrinsics.centred(focal, width, height)
