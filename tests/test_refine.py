"""recon.refine: tracks, triangulation, fixed-intrinsics bundle adjustment, dense-cloud fusion."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from calib.camera import Intrinsics
from recon.features import Features, TwoViewGeometry
from recon.metrics import pose_error_report
from recon.refine import build_tracks, fused_point_cloud, refine_poses, triangulate_tracks
from recon.scene import Scene
from tests.recon_synthetic import look_at


def _synthetic(n_views=4, n_points=400, noise_px=0.2, seed=0):
    """Exact cameras with different intrinsics observing random points; features = projections."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 7], (n_points, 3))
    cams, poses, feats = [], [], []
    for k in range(n_views):
        f = 280.0 + 40 * k
        cam = Intrinsics(f, f * 1.01, 159.5 + 4 * k, 119.5 - 3 * k, 320, 240)
        T = look_at([-0.9 + 0.6 * k, 0.1 * k, 0.2 * k], [0, 0, 5.5])
        Pc = (X - T[:3, 3]) @ T[:3, :3]
        uv = cam.project(Pc) + rng.normal(0, noise_px, (n_points, 2))
        cams.append(cam)
        poses.append(T)
        feats.append(Features(uv, np.zeros((n_points, 128), np.float32), np.ones(n_points, np.float32), (320, 240)))
    geos = {}
    idx = np.arange(n_points)
    for a in range(n_views):
        for b in range(a + 1, n_views):
            m = np.stack([idx, idx], 1)
            m = m[rng.random(n_points) < 0.8]  # each pair sees most points
            geos[(a, b)] = TwoViewGeometry(True, matches=m, num_matches=len(m), num_inliers=len(m))
    return X, cams, poses, feats, geos


def test_build_tracks_merges_pairs_and_drops_conflicts():
    m = lambda *pairs: np.array(pairs, dtype=np.int64)  # noqa: E731
    geos = {
        (0, 1): TwoViewGeometry(True, matches=m((0, 0), (1, 1))),
        (1, 2): TwoViewGeometry(True, matches=m((0, 5), (1, 6))),
        (0, 2): TwoViewGeometry(True, matches=m((1, 7))),  # 0:1-1:1-2:6 and 0:1-2:7 -> view 2 twice
        (2, 3): TwoViewGeometry(False, matches=m((5, 9))),  # unusable pair ignored
    }
    tracks = build_tracks(4, geos)
    as_sets = [set(map(tuple, t.tolist())) for t in tracks]
    assert {(0, 0), (1, 0), (2, 5)} in as_sets
    assert all((3, 9) not in s for s in as_sets)
    assert not any((2, 7) in s for s in as_sets)  # the conflicting track was dropped


def test_triangulation_is_exact_without_noise():
    X, cams, poses, feats, geos = _synthetic(noise_px=0.0)
    tracks = build_tracks(len(cams), geos)
    kept, pts = triangulate_tracks(tracks, feats, cams, poses, max_error_px=1e-3)
    assert len(kept) > 0.95 * len(tracks)
    ids = np.array([t[0, 1] for t in kept])
    assert np.abs(pts - X[ids]).max() < 1e-6


def test_refinement_recovers_poses_with_fixed_intrinsics():
    X, cams, poses, feats, geos = _synthetic(noise_px=0.2)
    rng = np.random.default_rng(1)
    init = []
    for T in poses:
        T = T.copy()
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(1.5), 3)).as_matrix() @ T[:3, :3]
        T[:3, 3] += rng.normal(0, 0.05, 3)
        init.append(T)
    before = pose_error_report(init, poses)
    res = refine_poses(init, cams, feats, geos)
    assert res.ok
    after = pose_error_report(res.cam_to_world, poses)
    assert before.max_rel_rot_deg > 1.0
    assert after.max_rel_rot_deg < 0.05
    assert after.max_centre_err_pct < 0.2
    assert res.final_error_px < 0.35  # ~ noise level (0.2 px per axis)
    assert res.to_json()["intrinsics"].startswith("fixed")
    assert min(res.per_view_observations) > 200


def test_refinement_reports_too_few_tracks():
    X, cams, poses, feats, geos = _synthetic(n_points=5)
    res = refine_poses(poses, cams, feats, geos)
    assert not res.ok and "too few" in res.message


def test_fused_cloud_keeps_consistent_pixels_only():
    cam = Intrinsics.centred(100.0, 64, 48)
    T0 = np.eye(4)
    T1 = look_at([0.3, 0, 0], [0.3, 0, 5])
    d0 = np.full((48, 64), 5.0, np.float32)
    d1 = np.full((48, 64), 5.0, np.float32)
    d1[:, :10] = 3.0  # inconsistent strip in view 1
    scene = Scene(["a", "b"], [T0, T1], [cam, cam], [d0, d1], [np.ones_like(d0)] * 2,
                  [np.ones((48, 64), bool)] * 2)
    imgs = [np.full((48, 64, 3), 0.5, np.float32)] * 2
    pts, cols, src = fused_point_cloud(scene, imgs, rel_tol=0.01)
    assert np.allclose(pts[:, 2], 5.0)  # only the consistent plane survives
    # the 0.3 m baseline shifts the plane by 6 px: 6 columns leave the other view, 10 hit the strip
    assert (src[:, 0] == 0).sum() == 48 * (64 - 16)
    assert (src[:, 0] == 1).sum() == 48 * (64 - 16)
    assert src[src[:, 0] == 1, 2].min() == 10
    assert (cols == 128).all()


def test_incremental_init_registers_every_view():
    from recon.refine import incremental_init

    X, cams, poses, feats, geos = _synthetic(n_views=5, noise_px=0.2)
    # two-view geometry of the pairs, as estimate_two_view would give (unit baseline)
    for (a, b), g in geos.items():
        T = np.linalg.inv(poses[b]) @ poses[a]  # camera a -> camera b
        g.R, g.t = T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3])
        g.median_tri_angle_deg = 5.0
    inc = incremental_init(cams, feats, geos)
    assert inc.registered == [0, 1, 2, 3, 4] and not inc.reasons
    est = [inc.cam_to_world[k] for k in range(5)]
    assert pose_error_report(est, poses).max_rel_rot_deg < 0.2
    res = refine_poses(est, cams, feats, geos)
    assert pose_error_report(res.cam_to_world, poses).max_rel_rot_deg < 0.1  # noise level (0.2 px)


def test_depth_from_pairs_with_known_poses():
    from recon.refine import depth_from_pairs
    from recon.scene import PairPrediction

    cam = Intrinsics.centred(100.0, 32, 24)
    Ti, Tj = np.eye(4), look_at([2.0, 0, 0], [2.0, 0, 10])
    rays = cam.pixel_rays()
    Xi = (rays * 4.0).astype(np.float32)  # a plane at z = 4 in the world (metres)
    Xj_cam = rays * 4.0
    T_j_to_i = np.linalg.inv(Ti) @ Tj
    Xj_in_i = Xj_cam @ T_j_to_i[:3, :3].T + T_j_to_i[:3, 3]
    s = 0.25  # the pair works at an arbitrary scale (baseline 0.5 instead of 2)
    T_unit = T_j_to_i.copy()
    T_unit[:3, 3] *= s
    ones = np.ones((24, 32), np.float32) * 5
    p = PairPrediction(0, 1, Xi * s, (Xj_in_i * s).astype(np.float32), ones, ones, ones > 0, ones > 0,
                       cam, cam, cam_j_to_cam_i=T_unit)
    depth, conf, mask = depth_from_pairs([p], {0: Ti, 1: Tj}, {0: cam, 1: cam})
    assert np.allclose(depth[0], 4.0, atol=1e-5) and np.allclose(depth[1], 4.0, atol=1e-5)
    assert mask[0].all() and conf[1].max() == 5


def _chain_scene(overlap: bool, seed: int = 0, descriptors: bool = False):
    """Three views of a slanted plane; pair (0, 1) and pair (1, 2) match DISJOINT point sets (no
    track links view 2 to the model), interleaved in view 1 when `overlap`, else on the plane's two ends.
    With `descriptors` every point has its own unit descriptor in every view (matching finds all of
    them), else the descriptors are zero."""
    rng = np.random.default_rng(seed)
    n = 600
    x = rng.uniform(-2, 2, n)
    y = rng.uniform(-1.5, 1.5, n)
    X = np.column_stack([x, y, 5.5 + 0.3 * x])
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    cams, poses, feats = [], [], []
    for k in range(3):
        cam = Intrinsics(300.0 + 20 * k, 300.0 + 20 * k, 159.5, 119.5, 320, 240)
        T = look_at([-1.2 + 1.2 * k, 0.05 * k, 0.0], [0, 0, 5.5])
        uv = cam.project((X - T[:3, 3]) @ T[:3, :3]) + rng.normal(0, 0.2, (n, 2))
        cams.append(cam)
        poses.append(T)
        feats.append(Features(uv, desc if descriptors else np.zeros((n, 128), np.float32), np.ones(n, np.float32),
                              (320, 240)))
    first = rng.random(n) < 0.5 if overlap else x < -0.8
    second = ~first if overlap else x > 0.8  # apart: a 1.6 m gap, ~90 px in view 1
    idx = np.arange(n)
    geos = {}
    for (a, b), sel in (((0, 1), first), ((1, 2), second)):
        T = np.linalg.inv(poses[b]) @ poses[a]
        m = np.stack([idx[sel], idx[sel]], 1)
        geos[(a, b)] = TwoViewGeometry(True, R=T[:3, :3], t=T[:3, 3] / np.linalg.norm(T[:3, 3]), matches=m,
                                       num_matches=len(m), num_inliers=len(m), median_tri_angle_deg=12.0)
    return cams, poses, feats, geos


def test_incremental_init_places_a_chained_view_by_its_pair():
    """No track links the third view to the seed pair's model: it is placed by the relative pose of
    its pair with view 1, the baseline scaled by the depths of the model's points next to the
    pair's points in view 1."""
    from recon.refine import incremental_init

    cams, poses, feats, geos = _chain_scene(overlap=True)
    inc = incremental_init(cams, feats, geos, local_ba=False)
    assert inc.registered == [0, 1, 2]
    (placed,) = {0, 2} - set(inc.seed_pair)  # the seed pair is either chain link
    assert "nearby model points" in inc.placements[placed] and "guess" not in inc.placements[placed]
    err = pose_error_report([inc.cam_to_world[k] for k in range(3)], poses)
    assert err.max_rel_rot_deg < 0.3
    assert err.max_centre_err_pct < 2.0  # the borrowed depths differ by the plane's slope within 16 px


def test_incremental_init_says_when_a_chained_baseline_is_a_guess():
    from recon.refine import incremental_init

    cams, poses, feats, geos = _chain_scene(overlap=False)
    inc = incremental_init(cams, feats, geos, local_ba=False)
    assert inc.registered == [0, 1, 2]
    (placed,) = {0, 2} - set(inc.seed_pair)
    assert "median depths, a guess" in inc.placements[placed]
    assert "placed_by_pair" in inc.to_json()
    assert pose_error_report([inc.cam_to_world[k] for k in range(3)], poses).max_rel_rot_deg < 0.3


def test_incremental_init_does_not_chain_a_view_whose_intrinsics_are_guessed():
    """A guessed focal length makes the pair's relative rotation as wrong as the guess, and with no
    common track nothing else would constrain that view: it stays unregistered, with the reason."""
    from recon.refine import incremental_init

    cams, poses, feats, geos = _chain_scene(overlap=True)
    inc = incremental_init(cams, feats, geos, local_ba=False, guessed=[2])
    assert inc.seed_pair == (0, 1) and inc.registered == [0, 1]
    assert "shares no triangulated track" in inc.reasons[2] and not inc.placements


def test_incremental_init_chains_only_by_a_strong_pair():
    """A pair of fewer than CHAIN_MIN_INLIERS inliers places nothing (no cross-check exists)."""
    from recon import refine

    cams, poses, feats, geos = _chain_scene(overlap=True)
    weak = min(geos, key=lambda k: geos[k].num_inliers)
    g = geos[weak]
    g.matches = g.matches[: refine.CHAIN_MIN_INLIERS - 1]
    g.num_inliers = len(g.matches)
    inc = refine.incremental_init(cams, feats, geos, local_ba=False)
    assert len(inc.registered) == 2 and not inc.placements


def _weakened(geos, keep: int):
    """The chain link that does not seed the model (pair (1, 2): the seed is the stronger pair)
    cut to `keep` of its matches."""
    g = geos[(1, 2)]
    g.matches = g.matches[:keep]
    g.num_inliers = g.num_matches = keep
    return g


def test_a_weak_pair_chains_a_view_when_its_relative_pose_is_reproduced():
    """Below CHAIN_MIN_INLIERS a pair places a view only if re-matching at the looser ratio and
    re-verifying gives the same relative pose (within CHAIN_AGREEMENT_DEG)."""
    from recon import refine

    cams, poses, feats, geos = _chain_scene(overlap=True, descriptors=True)
    _weakened(geos, 60)
    inc = refine.incremental_init(cams, feats, geos, local_ba=False)
    assert inc.seed_pair == (0, 1) and inc.registered == [0, 1, 2]
    assert "60 inliers" in inc.placements[2] and "reproduced from 600 inliers at ratio 0.9" in inc.placements[2]
    assert pose_error_report([inc.cam_to_world[k] for k in range(3)], poses).max_rel_rot_deg < 0.3


def test_a_weak_pair_whose_relative_pose_is_not_reproduced_chains_nothing():
    """A weak pair's relative pose 3 deg off what its re-matched, re-verified matches give (a twin
    motion, a fit to repeated structure) places nothing."""
    from scipy.spatial.transform import Rotation

    from recon import refine

    cams, poses, feats, geos = _chain_scene(overlap=True, descriptors=True)
    g = _weakened(geos, 60)
    g.R = Rotation.from_euler("y", 3.0, degrees=True).as_matrix() @ g.R
    inc = refine.incremental_init(cams, feats, geos, local_ba=False)
    assert inc.registered == [0, 1] and not inc.placements
    assert "shares no triangulated track" in inc.reasons[2]
