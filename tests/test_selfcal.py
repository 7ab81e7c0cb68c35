"""Joint epipolar + Manhattan initialisation: recovers off-centre principal points and different
focal lengths of four synthetic views from exact F and vanishing points."""

from __future__ import annotations

import numpy as np

from calib.bundle import so3_exp
from calib.selfcal import ViewLines, _signed_permutation_residual, initial_intrinsics


def _K(f, cx, cy):
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def test_signed_permutation_residual():
    P = np.array([[0, -1, 0], [0, 0, 1], [1, 0, 0.0]])
    assert np.allclose(_signed_permutation_residual(P), 0)
    D = so3_exp(np.array([0.0, 0.0, 0.05])) @ P
    r = _signed_permutation_residual(D)
    assert 0.03 < np.linalg.norm(r) < 0.1


def test_recovers_cropped_cameras():
    rng = np.random.default_rng(0)
    sizes = [(1600, 1067)] * 4
    Ks = [_K(2800, 1136, 984), _K(1470, 780, 513), _K(2745, 450, 474), _K(3450, 72, 1256)]
    R_M = so3_exp(np.array([0.05, 0.7, 0.02]))  # world_from_manhattan
    Rs = [so3_exp(np.array([0.02, -0.3 + 0.2 * i, 0.01])) for i in range(4)]
    Cs = [np.array([2.0 * i, 0.1 * i, 0.0]) for i in range(4)]
    pairs = []
    for i in range(4):
        for j in range(i + 1, 4):
            R = Rs[j] @ Rs[i].T
            t = Rs[j] @ (Cs[i] - Cs[j])
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            pairs.append((i, j, np.linalg.inv(Ks[j]).T @ tx @ R @ np.linalg.inv(Ks[i]), 300))
    lines = {}
    for i in range(4):
        labels = rng.permutation(3)  # each image labels its axes its own way
        lines[i] = ViewLines({int(labels[a]): Ks[i] @ Rs[i] @ R_M[:, a] for a in range(3)})
    f_start = np.array([1920.0] * 4)
    res = initial_intrinsics(sizes, pairs, lines, f_start, n_random_starts=8)
    for i in range(4):
        assert abs(res.f[i] / Ks[i][0, 0] - 1) < 0.01
        assert np.all(np.abs(res.c[i] - Ks[i][:2, 2]) < 0.01 * 1600)
