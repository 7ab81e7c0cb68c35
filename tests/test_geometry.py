"""calib.geometry: linear triangulation against exact synthetic cameras and OpenCV's two-view DLT;
look-at poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.geometry import look_at, triangulate_linear, triangulate_observations


def _cameras(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 4) world-to-camera [R | t] of cameras about 5 m in front of the points' cloud."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        R = Rotation.from_rotvec(rng.normal(0, 0.15, 3)).as_matrix()
        centre = np.array([-1.0 + 0.7 * k, rng.normal(0, 0.2), -5.0])
        out.append(np.hstack([R, (-R @ centre)[:, None]]))
    return np.array(out)


def _project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    Xc = X @ P[:, :3].T + P[:, 3]
    return Xc[:, :2] / Xc[:, 2:3]


def test_exact_points_from_three_and_four_views():
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, -1], [1, 1, 1], (50, 3))
    cams = _cameras(4)
    for L in (2, 3, 4):
        xn = np.stack([_project(cams[k], X) for k in range(L)], axis=1)  # (50, L, 2)
        P = np.broadcast_to(cams[:L], (50, L, 3, 4))
        Xh = triangulate_linear(xn, P)
        assert Xh.shape == (50, 4)
        assert np.allclose(np.linalg.norm(Xh, axis=1), 1.0)
        assert np.abs(Xh[:, :3] / Xh[:, 3:] - X).max() < 1e-10


def test_noisy_two_view_points_match_opencv():
    import cv2

    rng = np.random.default_rng(2)
    X = rng.uniform([-1, -1, -1], [1, 1, 1], (30, 3))
    P1, P2 = _cameras(2, seed=3)
    x1 = _project(P1, X) + rng.normal(0, 2e-3, (30, 2))
    x2 = _project(P2, X) + rng.normal(0, 2e-3, (30, 2))
    Xh = triangulate_linear(np.stack([x1, x2], 1), np.broadcast_to(np.stack([P1, P2]), (30, 2, 3, 4)))
    ref = cv2.triangulatePoints(P1, P2, x1.T, x2.T)
    assert np.abs(Xh[:, :3] / Xh[:, 3:] - (ref[:3] / ref[3]).T).max() < 1e-8
    assert np.abs(Xh[:, :3] / Xh[:, 3:] - X).max() > 1e-4  # the noise did move the points


def test_mixed_lengths_single_observations_and_points_at_infinity():
    cams = _cameras(3)
    X = np.array([[0.2, -0.1, 0.3], [0.5, 0.4, -0.2]])
    xn = [np.stack([_project(cams[k], X[0:1])[0] for k in range(3)]),
          np.stack([_project(cams[k], X[1:2])[0] for k in (0, 2)]),
          _project(cams[1], X[0:1])]  # one observation: not triangulated
    out = triangulate_observations(xn, [cams, cams[[0, 2]], cams[1:2]])
    assert out.shape == (3, 3)
    assert np.abs(out[:2] - X).max() < 1e-10
    assert np.isnan(out[2]).all()
    # parallel rays (two cameras that differ by a translation, the same normalised point): w = 0, at infinity
    P_par = np.stack([np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([np.eye(3), np.array([[1.0], [0], [0]])])])
    inf = triangulate_observations([np.array([[0.1, 0.2], [0.1, 0.2]])], [P_par])
    assert np.isnan(inf).all()


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(T, L, 2\)"):
        triangulate_linear(np.zeros((3, 2)), np.zeros((3, 2, 3, 4)))
    with pytest.raises(ValueError, match=r"\(T, L, 3, 4\)"):
        triangulate_linear(np.zeros((3, 2, 2)), np.zeros((3, 3, 3, 4)))
    assert triangulate_linear(np.zeros((0, 2, 2)), np.zeros((0, 2, 3, 4))).shape == (0, 4)


@pytest.mark.parametrize("up", [(0.0, -1.0, 0.0), (0.0, 0.0, 1.0)])
def test_look_at_points_the_optical_axis_at_the_target(up):
    centre, target = np.array([0.4, -0.3, 1.0]), np.array([1.5, 2.0, 0.2])
    T = look_at(centre, target, up=up)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(T[:3, 3], centre) and np.allclose(T[3], [0, 0, 0, 1])
    d = (target - centre) / np.linalg.norm(target - centre)
    assert np.allclose(R[:, 2], d, atol=1e-12)  # the camera looks at the target
    assert abs(R[:, 0] @ np.asarray(up)) < 1e-12  # image rows are horizontal
    assert R[:, 1] @ np.asarray(up) < 0  # image "up" (-y) leans towards the world's up
    # roll turns the camera about its optical axis: same axis, x rotated by the roll angle
    Tr = look_at(centre, target, up=up, roll=0.3)
    assert np.allclose(Tr[:3, 2], R[:, 2], atol=1e-12) and np.allclose(Tr[:3, 3], centre)
    assert np.isclose(Tr[:3, 0] @ R[:, 0], np.cos(0.3)) and np.isclose(Tr[:3, 0] @ R[:, 1], np.sin(0.3))


def test_camera_matrices_one_and_stacked():
    from calib.geometry import camera_matrices

    K = camera_matrices(500.0, np.array([319.5, 239.5]))
    np.testing.assert_array_equal(K, [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1.0]])
    f = np.array([[100.0, 200.0], [300.0, 400.0]])
    c = np.arange(8, dtype=float).reshape(2, 2, 2)
    Ks = camera_matrices(f, c)
    assert Ks.shape == (2, 2, 3, 3)
    np.testing.assert_array_equal(Ks[1, 0], camera_matrices(300.0, c[1, 0]))
