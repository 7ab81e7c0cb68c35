"""The field-of-view prior: the documented formula, centred principal point, bounds."""

from __future__ import annotations

import math

import pytest

from calib.prior import PRIOR_CONFIDENCE, PRIOR_HFOV_LONG_SIDE_DEG, prior_intrinsics


def test_sixty_degrees_across_the_long_side():
    assert PRIOR_HFOV_LONG_SIDE_DEG == 60.0 and PRIOR_CONFIDENCE < 0.1
    landscape = prior_intrinsics(3072, 2048)
    assert landscape.fx == landscape.fy == pytest.approx(1536 / math.tan(math.radians(30)))
    assert landscape.hfov_deg == pytest.approx(60.0)
    portrait = prior_intrinsics(2048, 3072)  # the long side is vertical: same focal
    assert portrait.fx == pytest.approx(landscape.fx) and portrait.vfov_deg == pytest.approx(60.0)
    assert (portrait.cx, portrait.cy) == (1023.5, 1535.5)


def test_custom_field_of_view_and_bounds():
    assert prior_intrinsics(640, 480, 90.0).fx == pytest.approx(320.0)
    with pytest.raises(ValueError, match="field of view"):
        prior_intrinsics(640, 480, 0.0)
