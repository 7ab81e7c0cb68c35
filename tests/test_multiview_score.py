"""The multi-view calibration's consistency score on synthetic cameras: exact costs, and the
`min_views` restriction that keeps two-view tracks (only an epipolar test) out of the
principal-point check."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.multiview.selection import consistency_score


def _scene(n_true=60, n_false=40, seed=0):
    """Three cameras looking at points 5-8 units away; `n_true` tracks seen (exactly) by all three,
    `n_false` two-view tracks between cameras 0 and 1 whose second observation is a random pixel."""
    rng = np.random.default_rng(seed)
    f = np.array([500.0, 550.0, 600.0])
    c = np.array([[320.0, 240.0]] * 3)
    R = Rotation.from_rotvec([[0.0, a, 0.0] for a in (-0.1, 0.0, 0.1)]).as_matrix()
    centres = np.array([[-1.0, 0, 0], [0, 0, 0], [1.0, 0, 0]])
    t = -np.einsum("kij,kj->ki", R, centres)
    X = np.column_stack([rng.uniform(-2, 2, n_true), rng.uniform(-1.5, 1.5, n_true), rng.uniform(5, 8, n_true)])

    def project(k, P):
        Xc = P @ R[k].T + t[k]
        return Xc[:, :2] / Xc[:, 2:] * f[k] + c[k]

    obs_track, obs_img, uv = [], [], []
    for k in range(3):
        obs_track += list(range(n_true))
        obs_img += [k] * n_true
        uv.append(project(k, X))
    Y = np.column_stack([rng.uniform(-2, 2, n_false), rng.uniform(-1.5, 1.5, n_false), rng.uniform(5, 8, n_false)])
    ids = list(range(n_true, n_true + n_false))
    obs_track += ids + ids
    obs_img += [0] * n_false + [1] * n_false
    uv += [project(0, Y), rng.uniform([0, 0], [640, 480], (n_false, 2))]
    tracks = SimpleNamespace(obs_track=np.array(obs_track), obs_img=np.array(obs_img), n_tracks=n_true + n_false)
    prep = SimpleNamespace(tracks=tracks, vanishing={})
    rec = SimpleNamespace(registered=np.ones(3, dtype=bool), uv=np.concatenate(uv), f=f, c=c, R=R, t=t)
    return prep, rec, n_true, n_false


def _two_view_cost(rec, n_true, n_false, tau=2.0):
    """Truncated cost of the false two-view tracks, by hand: each triangulated from its two rays
    (least squares on the normalised DLT rows, as the score does) and reprojected."""
    from calib.geometry import triangulate_observations

    total = 0.0
    for j in range(n_false):
        rows = [3 * n_true + j, 3 * n_true + n_false + j]
        xs, Ps = [], []
        for r, k in zip(rows, (0, 1)):
            xs.append((rec.uv[r] - rec.c[k]) / rec.f[k])
            Ps.append(np.concatenate([rec.R[k], rec.t[k][:, None]], axis=1))
        Xw = triangulate_observations([np.array(xs)], [np.array(Ps)])[0]
        for r, k in zip(rows, (0, 1)):
            Xc = rec.R[k] @ Xw + rec.t[k]
            err = np.inf if Xc[2] <= 0 else np.linalg.norm(Xc[:2] / Xc[2] * rec.f[k] + rec.c[k] - rec.uv[r])
            total += min(err, tau) ** 2
    return total


def test_exact_tracks_cost_nothing_and_two_view_tracks_are_left_out_at_three_views():
    prep, rec, n_true, n_false = _scene()
    with_pairs = consistency_score(prep, rec, None, lines=False)
    three_view = consistency_score(prep, rec, None, lines=False, min_views=3)
    assert three_view == pytest.approx(0.0, abs=1e-12)
    assert with_pairs == pytest.approx(_two_view_cost(rec, n_true, n_false), rel=1e-9)
    assert with_pairs > 1.0  # random second observations: most are off their epipolar line


def test_a_track_short_of_min_views_registered_is_unexplained():
    prep, rec, n_true, n_false = _scene()
    rec.registered = np.array([True, True, False])
    # the three-view tracks now have two registered views: at min_views=3 each observation of them
    # (all three, the unregistered view's too) costs tau^2; the two-view tracks are not data
    assert consistency_score(prep, rec, None, lines=False, min_views=3) == pytest.approx(3 * n_true * 4.0)
    # at the default, the exact pairs of the true tracks cost nothing; only the third view's are unexplained
    expected = n_true * 4.0 + _two_view_cost(rec, n_true, n_false)
    assert consistency_score(prep, rec, None, lines=False) == pytest.approx(expected, rel=1e-9)
