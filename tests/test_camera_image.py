"""calib.camera_image: encode against the reference formulas, decode exactness (float, 8-bit,
letterbox, outliers, saturation), the reference pixel convention, and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.camera import Intrinsics
from calib.camera_image import (
    DEFAULT_RANGES,
    AngleRanges,
    FitReport,
    decode,
    encode,
    from_unit,
    map_to_angles,
    quantize_uint8,
    to_unit,
)


def make_camera(hfov_deg: float, width: int, height: int, aspect: float = 1.0, dcx: float = 0.0, dcy: float = 0.0):
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(fx, fx * aspect, (width - 1) / 2 + dcx, (height - 1) / 2 + dcy, width, height)


# 20° .. 100° HFoV, off-centre principal points, non-square images, fx != fy.
CASES = {
    "fov20_offcentre": make_camera(20, 320, 240, 1.0, 25.0, -15.0),
    "fov45_fy_ne_fx": make_camera(45, 300, 200, 1.08, -30.5, 12.25),
    "fov70_portrait": make_camera(70, 180, 320, 0.93, 8.0, 30.0),
    "fov100_wide": make_camera(100, 320, 200, 1.0, -20.0, 10.0),
    "fov100_tall_saturating": make_camera(100, 200, 320, 0.9, 10.0, 0.0),
}


def reference_map(K_colmap: np.ndarray, width: int, height: int) -> np.ndarray:
    """Direct transcription of the reference formulas: rays at u + 0.5 with a +0.5-convention K."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    rays = pix @ np.linalg.inv(K_colmap).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    theta = np.arctan2(rays[:, 0], rays[:, 2]) / np.pi
    phi = np.arccos(rays[:, 1]) / np.pi
    t = np.clip(2 * ((theta - (-0.31)) / (0.31 - (-0.31)) - 0.5), -1, 1)
    p = np.clip(2 * ((phi - 0.21) / (0.79 - 0.21) - 0.5), -1, 1)
    return np.stack([t, p], axis=-1).reshape(height, width, 2)


def reference_fit(unit_map: np.ndarray) -> tuple[float, float, float, float]:
    """The reference's fit without RANSAC (its threshold keeps ~all pixels): total least squares of the
    integer column/row index against tan θ resp. cot φ / cos θ, on a [0, 1] map. -> (fx, fy, cx, cy)."""
    theta = (unit_map[..., 0] * 0.62 - 0.31) * np.pi
    phi = (unit_map[..., 1] * 0.58 + 0.21) * np.pi
    h, w = theta.shape
    v, u = np.mgrid[0:h, 0:w]
    out = []
    for x, idx in ((np.tan(theta), u), (1 / np.tan(phi) / np.cos(theta), v)):
        data = np.stack([x.ravel(), idx.ravel().astype(np.float64)], axis=1)
        mean = data.mean(axis=0)
        direction = np.linalg.svd(data - mean, full_matrices=False)[2][0]
        f = direction[1] / direction[0]
        out.append((f, mean[1] - f * mean[0]))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def assert_exact(est: Intrinsics, gt: Intrinsics) -> None:
    assert (est.width, est.height) == (gt.width, gt.height)
    assert est.fx == pytest.approx(gt.fx, rel=1e-4)
    assert est.fy == pytest.approx(gt.fy, rel=1e-4)
    assert abs(est.cx - gt.cx) < 0.01
    assert abs(est.cy - gt.cy) < 0.01


def assert_quantised(est: Intrinsics, gt: Intrinsics) -> None:
    assert est.fx == pytest.approx(gt.fx, rel=5e-3)
    assert est.fy == pytest.approx(gt.fy, rel=5e-3)
    assert abs(est.cx - gt.cx) < 0.5
    assert abs(est.cy - gt.cy) < 0.5


def add_outliers(camera_image: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = camera_image.copy()
    h, w = out.shape[:2]
    idx = rng.choice(h * w, size=int(fraction * h * w), replace=False)
    flat = out.reshape(-1, out.shape[2])
    flat[idx, :2] = rng.uniform(-1, 1, size=(idx.size, 2))
    return out


# --- encode ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_encode_equals_reference_map_of_shifted_K(name):
    cam = CASES[name]
    K_colmap = cam.K.copy()
    K_colmap[0, 2] += 0.5
    K_colmap[1, 2] += 0.5
    ours = encode(cam)
    assert ours.dtype == np.float32 and ours.shape == (cam.height, cam.width, 3)
    np.testing.assert_allclose(ours[..., :2], reference_map(K_colmap, cam.width, cam.height), atol=2e-6)
    assert np.all(ours[..., 2] == 0)


def test_encode_axis_values_and_gray_channel():
    cam = Intrinsics(100.0, 100.0, 2.0, 1.0, 5, 3)
    rgb = np.zeros((3, 5, 3), np.float32)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1.0, 0.5, 0.25
    out = encode(cam, rgb)
    # On the optical axis θ = 0 -> 0 and φ = π/2 -> (0.5 - 0.21) / 0.58 * 2 - 1 = 0.
    assert out[1, 2, 0] == pytest.approx(0.0, abs=1e-7)
    assert out[1, 2, 1] == pytest.approx(0.0, abs=1e-7)
    gray = 0.299 * 1.0 + 0.587 * 0.5 + 0.114 * 0.25
    np.testing.assert_allclose(out[..., 2], 2 * gray - 1, atol=1e-6)
    # uint8 input goes through the project's converter (255 -> 1.0)
    np.testing.assert_allclose(encode(cam, np.full((3, 5, 3), 255, np.uint8))[..., 2], 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="5x3"):
        encode(cam, np.zeros((4, 5, 3), np.float32))


def test_unit_helpers():
    values = np.array([[[-1.0, 0.0, 1.0]]], np.float32)
    np.testing.assert_allclose(to_unit(values), [[[0.0, 0.5, 1.0]]])
    np.testing.assert_allclose(from_unit(to_unit(values)), values)
    q = quantize_uint8(values)
    assert q.dtype == np.uint8 and q.tolist() == [[[0, 128, 255]]]
    np.testing.assert_allclose(from_unit(q), [[[-1.0, 2 * 128 / 255 - 1, 1.0]]], atol=1e-7)


def test_map_to_angles_inverts_encode():
    cam = CASES["fov45_fy_ne_fx"]
    theta, phi = map_to_angles(encode(cam))
    rays = cam.pixel_rays()
    np.testing.assert_allclose(np.tan(theta), rays[..., 0] / rays[..., 2], atol=1e-6)
    np.testing.assert_allclose(1 / (np.tan(phi) * np.cos(theta)), rays[..., 1], atol=1e-6)


# --- decode ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_decode_roundtrip_float_and_uint8(name):
    cam = CASES[name]
    camera_image = encode(cam)
    est, report = decode(camera_image)
    assert_exact(est, cam)
    assert report.inlier_ratio_x > 0.999 and report.inlier_ratio_y > 0.999
    assert report.rms_residual_x_px < 0.01 and report.rms_residual_y_px < 0.01
    assert report.confidence > (0.95 if report.n_rejected_saturated == 0 else 0.8)  # saturation lowers it
    # 8-bit quantisation as the diffusion pipeline emits it, passed as uint8 and as [-1, 1] floats
    q = quantize_uint8(camera_image)
    est_q, report_q = decode(q)
    assert_quantised(est_q, cam)
    assert decode(from_unit(q))[0] == est_q
    assert 0.5 < report_q.confidence < 1.0


def test_saturated_pixels_are_rejected_not_fitted():
    cam = CASES["fov100_tall_saturating"]
    rays = cam.pixel_rays()
    r_y = rays[..., 1] / np.linalg.norm(rays, axis=-1)
    beyond = np.abs(r_y) > math.cos(0.21 * math.pi)  # |r_y| > 0.79: φ outside the representable range
    assert beyond.mean() > 0.05
    est, report = decode(encode(cam))
    assert report.n_rejected_saturated >= beyond.sum()
    assert report.n_used + report.n_rejected_saturated == cam.width * cam.height
    assert_exact(est, cam)
    # with saturation detection switched off, the clipped band is only caught by the robust fit
    est_loose, _ = decode(encode(cam), saturation_eps=-1.0)
    assert est_loose.fy == pytest.approx(cam.fy, rel=1e-3)


@pytest.mark.parametrize("name", ["fov20_offcentre", "fov70_portrait", "fov100_tall_saturating"])
def test_decode_with_ten_percent_outliers(name):
    cam = CASES[name]
    noisy = add_outliers(encode(cam), 0.10, seed=1)
    est, report = decode(noisy)
    assert_exact(est, cam)
    assert 0.85 < report.inlier_ratio_x < 0.92 and 0.85 < report.inlier_ratio_y < 0.92
    est_q, _ = decode(quantize_uint8(noisy))
    assert_quantised(est_q, cam)


def test_letterbox_padding_bands():
    content = make_camera(60, 320, 180, 1.0, 12.0, -7.0)  # 16:9 image letterboxed into 320 x 320
    top, bottom = 70, 70
    padded = np.full((320, 320, 3), -1.0, np.float32)  # the model outputs -1 in the bands
    padded[top : 320 - bottom] = encode(content)
    band_pixels = 320 * (top + bottom)

    est, report = decode(padded, padding=(0, 0, top, bottom))
    assert_exact(est, content)  # frame of the unpadded image, no pad offset
    assert report.n_rejected_padded == band_pixels and report.n_rejected_saturated == 0

    mask = np.zeros((320, 320), bool)
    mask[top : 320 - bottom] = True
    in_padded_frame = content.padded(top=top, bottom=bottom)
    est_mask, report_mask = decode(padded, mask)
    assert_exact(est_mask, in_padded_frame)
    assert report_mask.n_rejected_padded == band_pixels

    est_plain, report_plain = decode(padded)  # bands are clipped values, rejected as saturated
    assert_exact(est_plain, in_padded_frame)
    assert report_plain.n_rejected_saturated == band_pixels

    est_q, _ = decode(quantize_uint8(add_outliers(padded, 0.1, seed=2)), padding=(0, 0, top, bottom))
    assert_quantised(est_q, content)

    # pillar-box (left/right) bands with outliers inside the image
    side = np.full((180, 400, 3), -1.0, np.float32)
    side[:, 30:350] = add_outliers(encode(content), 0.1, seed=3)
    est_side, _ = decode(side, padding=(30, 50, 0, 0))
    assert_exact(est_side, content)


def test_reference_pixel_convention_matches_reference_fit():
    # The reference's own example: a +0.5-convention K with c_x = 160 (project: 159.5)
    K_colmap = np.array([[250.0, 0.0, 160.0], [0.0, 260.0, 120.0], [0.0, 0.0, 1.0]])
    ref_unit = (reference_map(K_colmap, 320, 240) + 1) / 2
    fx_r, fy_r, cx_r, cy_r = reference_fit(ref_unit)
    assert (cx_r, cy_r) == pytest.approx((159.5, 119.5), abs=1e-6)  # its -0.5 px bias
    assert (fx_r, fy_r) == pytest.approx((250.0, 260.0), rel=1e-6)

    cam = Intrinsics.from_colmap("PINHOLE", [250.0, 260.0, 160.0, 120.0], 320, 240)
    signed = 2 * ref_unit - 1
    unbiased, _ = decode(signed)
    assert_exact(unbiased, cam)
    biased, _ = decode(signed, reference_pixel_convention=True)
    assert biased.fx == pytest.approx(unbiased.fx) and biased.fy == pytest.approx(unbiased.fy)
    assert biased.cx == pytest.approx(unbiased.cx - 0.5) and biased.cy == pytest.approx(unbiased.cy - 0.5)
    _, params = biased.to_colmap_params()
    assert params == pytest.approx([fx_r, fy_r, cx_r, cy_r], abs=1e-3)  # the numbers the reference prints


def test_custom_ranges_roundtrip():
    ranges = AngleRanges(theta_min=-0.59, theta_max=0.59, phi_min=0.0, phi_max=1.0)
    cam = make_camera(120, 240, 160, 1.0, 5.0, 5.0)  # beyond the default ranges' 111.6°
    est, report = decode(encode(cam, ranges=ranges), ranges=ranges)
    assert_exact(est, cam)
    assert report.n_rejected_saturated == 0
    _, report_default = decode(encode(cam))
    assert report_default.n_rejected_saturated > 0


def test_deterministic_and_report_json():
    noisy = add_outliers(encode(CASES["fov45_fy_ne_fx"]), 0.1, seed=4)
    q = quantize_uint8(noisy)
    a, ra = decode(q, seed=7)
    b, rb = decode(q, seed=7)
    assert a == b and ra == rb
    c, _ = decode(q, seed=8)
    assert c.fx == pytest.approx(a.fx, rel=2e-3)
    data = ra.to_json()
    assert isinstance(ra, FitReport) and set(data) >= {
        "inlier_ratio_x",
        "inlier_ratio_y",
        "rms_residual_x_px",
        "median_residual_y_px",
        "n_used",
        "n_rejected_saturated",
        "n_rejected_padded",
        "confidence",
    }
    assert 0.0 <= data["confidence"] <= 1.0


def test_confidence_drops_on_a_bad_map():
    cam = CASES["fov45_fy_ne_fx"]
    good = decode(encode(cam))[1].confidence
    bad_map = add_outliers(encode(cam), 0.6, seed=5)
    bad = decode(bad_map)[1].confidence
    assert good > 0.95 and bad < 0.5


def test_decode_errors():
    cam = CASES["fov45_fy_ne_fx"]
    with pytest.raises(ValueError, match="usable pixels"):
        decode(np.full((50, 60, 3), -1.0, np.float32))
    mask = np.zeros((cam.height, cam.width), bool)
    mask[:3, :3] = True
    with pytest.raises(ValueError, match="usable pixels"):
        decode(encode(cam), mask)
    with pytest.raises(ValueError, match="valid_mask"):
        decode(encode(cam), np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="padding"):
        decode(encode(cam), padding=(200, 200, 0, 0))
    with pytest.raises(ValueError, match="shape"):
        decode(np.zeros((10, 10)))
    flat = np.zeros((40, 40, 3), np.float32)  # constant map: no line through it
    with pytest.raises(ValueError):
        decode(flat)


def test_default_ranges_are_the_reference_constants():
    assert DEFAULT_RANGES == AngleRanges(-0.31, 0.31, 0.21, 0.79)
