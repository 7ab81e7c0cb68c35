"""calib.camera.Intrinsics: every image transform checked by projecting known 3D points."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from calib.camera import COLMAP_PIXEL_OFFSET, Intrinsics

CAM = Intrinsics(fx=420.0, fy=380.0, cx=151.3, cy=97.8, width=320, height=200)


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    """(N, 3) camera-frame points in front of the camera, spread over the image."""
    rng = np.random.default_rng(7)
    z = rng.uniform(1.0, 10.0, 200)
    uv = rng.uniform([-20, -20], [340, 220], (200, 2))
    return CAM.unproject(uv, z)


def resize_map(uv: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Continuous OpenCV pixel coordinates after resizing by (sx, sy): x' = s (x + 0.5) - 0.5."""
    return np.stack([sx * (uv[:, 0] + 0.5) - 0.5, sy * (uv[:, 1] + 0.5) - 0.5], axis=1)


# --- basics -------------------------------------------------------------------------------
def test_K_and_inverse():
    assert CAM.K == pytest.approx(np.array([[420.0, 0, 151.3], [0, 380.0, 97.8], [0, 0, 1]]))
    np.testing.assert_allclose(CAM.K @ CAM.K_inv, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(CAM.K_inv, np.linalg.inv(CAM.K), atol=1e-15)


def test_project_unproject_inverse(points):
    uv = CAM.project(points)
    np.testing.assert_allclose(CAM.unproject(uv, points[:, 2]), points, atol=1e-9)
    # project is K applied to the point, divided by depth
    homog = (CAM.K @ points.T).T
    np.testing.assert_allclose(uv, homog[:, :2] / homog[:, 2:], atol=1e-9)


def test_pixel_rays():
    rays = CAM.pixel_rays()
    assert rays.shape == (200, 320, 3)
    assert np.all(rays[..., 2] == 1.0)
    v, u = 17, 250
    np.testing.assert_allclose(CAM.project(rays[v, u][None])[0], [u, v], atol=1e-9)


def test_from_K_and_centred():
    assert Intrinsics.from_K(2.0 * CAM.K, 320, 200) == CAM  # homogeneous scale removed
    with pytest.raises(ValueError, match="skew"):
        Intrinsics.from_K(np.array([[100.0, 3.0, 10], [0, 100, 10], [0, 0, 1]]), 20, 20)
    with pytest.raises(ValueError, match="3x3"):
        Intrinsics.from_K(np.eye(4), 20, 20)
    c = Intrinsics.centred(500.0, 640, 480)
    assert (c.fx, c.fy, c.cx, c.cy) == (500.0, 500.0, 319.5, 239.5)


# --- field of view ------------------------------------------------------------------------
def test_fov_analytic():
    c = Intrinsics.centred(400.0, 640, 480)
    assert c.hfov_deg == pytest.approx(math.degrees(2 * math.atan(320 / 400)))
    assert c.vfov_deg == pytest.approx(math.degrees(2 * math.atan(240 / 400)))
    # off-centre principal point: the two half-angles to the image edges -0.5 and W-0.5
    assert CAM.hfov_deg == pytest.approx(math.degrees(math.atan(151.8 / 420) + math.atan((319.5 - 151.3) / 420)))
    assert CAM.vfov_deg == pytest.approx(math.degrees(math.atan(98.3 / 380) + math.atan((199.5 - 97.8) / 380)))
    assert Intrinsics.centred(320.0, 640, 640).hfov_deg == pytest.approx(90.0)


@pytest.mark.parametrize("hfov", [10.0, 60.0, 90.0, 140.0])
def test_from_fov_round_trip(hfov):
    c = Intrinsics.from_fov(hfov, 640, 360)
    assert c.hfov_deg == pytest.approx(hfov, abs=1e-9)
    assert (c.cx, c.cy) == (319.5, 179.5) and c.fx == c.fy
    assert c.vfov_deg == pytest.approx(math.degrees(2 * math.atan(180 / c.fy)))
    assert Intrinsics.from_fov(hfov, 640, 360, aspect=1.1).fy == pytest.approx(1.1 * c.fx)


# --- image transforms ---------------------------------------------------------------------
@pytest.mark.parametrize("sx, sy", [(0.5, 0.5), (0.25, 0.25), (2.0, 2.0), (0.3, 0.7), (1.0, 1.0)])
def test_scaled_matches_resize_map(points, sx, sy):
    new = CAM.scaled(sx, sy)
    expected = resize_map(CAM.project(points), sx, sy)
    np.testing.assert_allclose(new.project(points), expected, atol=1e-9)
    assert (new.width, new.height) == (round(320 * sx), round(200 * sy))


def test_scaled_single_factor():
    assert CAM.scaled(0.5) == CAM.scaled(0.5, 0.5)


@pytest.mark.parametrize("size", [(160, 100), (100, 77), (640, 400), (321, 199)])
def test_resized_to_matches_resize_map(points, size):
    new = CAM.resized_to(*size)
    assert (new.width, new.height) == size
    expected = resize_map(CAM.project(points), size[0] / 320, size[1] / 200)
    np.testing.assert_allclose(new.project(points), expected, atol=1e-9)


@pytest.mark.parametrize("size", [(160, 100), (97, 61), (480, 300)])
def test_resized_to_matches_cv2_resize(size):
    """The centroid of a smooth blob moves as the resized intrinsics say (cv2 uses the same
    half-pixel convention)."""
    w, h = 320, 200
    k = Intrinsics.centred(300.0, w, h)
    point = np.array([[0.21, -0.13, 1.0]])
    u0, v0 = k.project(point)[0]
    yy, xx = np.mgrid[0:h, 0:w]
    blob = np.exp(-((xx - u0) ** 2 + (yy - v0) ** 2) / (2 * 9.0**2)).astype(np.float32)
    resized = cv2.resize(blob, size, interpolation=cv2.INTER_LINEAR if size[0] > w else cv2.INTER_AREA)
    yy2, xx2 = np.mgrid[0 : size[1], 0 : size[0]]
    centroid = np.array([(resized * xx2).sum(), (resized * yy2).sum()]) / resized.sum()
    np.testing.assert_allclose(k.resized_to(*size).project(point)[0], centroid, atol=0.005)


def test_cropped(points):
    new = CAM.cropped(40, 25, 200, 120)
    assert (new.width, new.height) == (200, 120)
    np.testing.assert_allclose(new.project(points), CAM.project(points) - [40, 25], atol=1e-9)
    # a pixel of the original image is the same scene point in the crop
    image = np.zeros((200, 320), np.uint8)
    image[60, 90] = 1
    crop = image[25 : 25 + 120, 40 : 40 + 200]
    v, u = np.argwhere(crop)[0]
    ray = CAM.unproject(np.array([[90.0, 60.0]]))
    np.testing.assert_allclose(new.project(ray)[0], [u, v], atol=1e-9)


def test_padded(points):
    new = CAM.padded(left=10, top=3, right=5, bottom=7)
    assert (new.width, new.height) == (335, 210)
    np.testing.assert_allclose(new.project(points), CAM.project(points) + [10, 3], atol=1e-9)
    assert new.cropped(10, 3, 320, 200) == CAM


def _rot_z(times: int) -> np.ndarray:
    """Camera-frame rotation of a counter-clockwise image rotation by 90 deg: x' = y, y' = -x."""
    step = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    return np.linalg.matrix_power(step, times % 4)


@pytest.mark.parametrize("times", [0, 1, 2, 3, -1, 5])
def test_rotated90_matches_np_rot90(points, times):
    k = Intrinsics(420.0, 380.0, 151.0, 97.0, 320, 200)  # principal point on a pixel
    new = k.rotated90(times)
    image = np.zeros((200, 320), np.uint8)
    image[97, 151] = 2  # the principal point
    image[40, 260] = 1  # another marked pixel
    rotated = np.rot90(image, times)
    assert (new.width, new.height) == (rotated.shape[1], rotated.shape[0])
    v, u = np.argwhere(rotated == 2)[0]
    assert (new.cx, new.cy) == (u, v)
    v, u = np.argwhere(rotated == 1)[0]
    ray = k.unproject(np.array([[260.0, 40.0]]))
    np.testing.assert_allclose(new.project(ray @ _rot_z(times).T)[0], [u, v], atol=1e-9)
    # the rays of every pixel, rotated with the image, are the new camera's rays
    rays = np.rot90(k.pixel_rays(), times) @ _rot_z(times).T
    np.testing.assert_allclose(new.pixel_rays(), rays, atol=1e-12)
    # focal lengths swap for odd turns
    assert (new.fx, new.fy) == ((380.0, 420.0) if times % 2 else (420.0, 380.0))


def test_rotated90_four_times_is_identity():
    assert CAM.rotated90(4) == CAM
    assert CAM.rotated90(1).rotated90(3) == CAM


# --- COLMAP -------------------------------------------------------------------------------
def test_colmap_params_shift():
    model, params = CAM.to_colmap_params()
    assert model == "PINHOLE"
    assert params == pytest.approx([420.0, 380.0, 151.8, 98.3])
    assert COLMAP_PIXEL_OFFSET == 0.5
    assert Intrinsics.from_colmap(model, params, 320, 200) == CAM


def test_from_colmap_models():
    simple = Intrinsics.from_colmap("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], 640, 480)
    assert (simple.fx, simple.fy, simple.cx, simple.cy) == (500.0, 500.0, 319.5, 239.5)
    radial = Intrinsics.from_colmap("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.01], 640, 480)
    assert radial == simple
    opencv = Intrinsics.from_colmap("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.1, 0.01, 0, 0], 640, 480)
    assert (opencv.fx, opencv.fy, opencv.cx, opencv.cy) == (500.0, 510.0, 319.5, 239.5)
    with pytest.raises(ValueError, match="unsupported"):
        Intrinsics.from_colmap("FOV", [500.0, 500.0, 320.0, 240.0, 0.1], 640, 480)


def test_pycolmap_round_trip_and_projection(points):
    pycolmap = pytest.importorskip("pycolmap")
    cam = CAM.to_pycolmap(camera_id=4)
    assert cam.camera_id == 4 and cam.model.name == "PINHOLE"
    assert (cam.width, cam.height) == (320, 200)
    np.testing.assert_allclose(list(cam.params), [420.0, 380.0, 151.8, 98.3])
    assert Intrinsics.from_pycolmap(cam) == CAM
    # pycolmap's own projection puts pixel centres at +0.5
    np.testing.assert_allclose(cam.img_from_cam(points), CAM.project(points) + 0.5, atol=1e-9)
    np.testing.assert_allclose(cam.img_from_cam(points[0]), CAM.project(points[:1])[0] + 0.5, atol=1e-9)
    simple = pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48, params=[50.0, 32.0, 24.0, 0.0])
    assert Intrinsics.from_pycolmap(simple) == Intrinsics.centred(50.0, 64, 48)


# --- JSON ---------------------------------------------------------------------------------
def test_json_round_trip():
    data = CAM.to_dict()
    assert set(data) == {"fx", "fy", "cx", "cy", "width", "height"}
    assert Intrinsics.from_dict(data) == CAM
    text = json.dumps(CAM.to_json())
    assert Intrinsics.from_json(text) == CAM
    assert Intrinsics.from_json(json.loads(text)) == CAM
    assert isinstance(json.loads(text)["width"], int)
    with pytest.raises(ValueError, match="lacks keys"):
        Intrinsics.from_dict({"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0, "width": 2})


# --- validation ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args, match",
    [
        ((-1.0, 100.0, 10.0, 10.0, 20, 20), "positive"),
        ((100.0, 0.0, 10.0, 10.0, 20, 20), "positive"),
        ((float("nan"), 100.0, 10.0, 10.0, 20, 20), "finite"),
        ((100.0, 100.0, float("inf"), 10.0, 20, 20), "finite"),
        ((100.0, 100.0, 10.0, float("nan"), 20, 20), "finite"),
        ((100.0, 100.0, 10.0, 10.0, 0, 20), "size"),
        ((100.0, 100.0, 10.0, 10.0, 20, -3), "size"),
    ],
)
def test_validation_errors(args, match):
    with pytest.raises(ValueError, match=match):
        Intrinsics(*args)


def test_numpy_scalars_become_python_numbers():
    k = Intrinsics(np.float32(100.0), np.float64(100.0), np.float32(9.5), 4.5, np.int64(20), np.int32(10))
    assert type(k.fx) is float and type(k.width) is int
    assert json.loads(json.dumps(k.to_dict())) == k.to_dict()
