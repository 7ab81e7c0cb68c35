"""recon.identifiability: the first-order bounds against Monte Carlo, and a known degeneracy."""

from __future__ import annotations

import numpy as np
import pytest

from calib.bundle import solve
from calib.camera import Intrinsics
from recon.features import Features
from recon.identifiability import FREEDOMS, pose_bound, pose_bounds, problem_at_cameras
from recon.metrics import rotation_angle_deg


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam-to-world, OpenCV axes, y down (world -y up)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = centre
    return T


def _scene(c2w: list[np.ndarray], cam: Intrinsics, n_points: int, noise_px: float, rng, half_size: float = 1.0):
    pts = rng.uniform(-half_size, half_size, (n_points, 3))
    feats = []
    for T in c2w:
        Xc = (pts - T[:3, 3]) @ T[:3, :3]
        uv = cam.project(Xc) + rng.normal(0.0, noise_px, (n_points, 2))
        feats.append(Features(uv.astype(np.float64), np.zeros((n_points, 128), np.float32),
                              np.ones(n_points, np.float32), (cam.width, cam.height)))
    tracks = [np.array([[v, k] for v in range(len(c2w))], np.int64) for k in range(n_points)]
    return tracks, feats


CAM = Intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
ARC = [_look_at(np.array([5.0 * np.sin(a), 0.3 * k, -5.0 * np.cos(a)]), np.zeros(3))
       for k, a in enumerate(np.radians([-20.0, -5.0, 10.0, 25.0]))]


def test_rotation_bound_matches_monte_carlo_spread():
    """The predicted relative-rotation sd equals the spread of the bundle adjustment's estimates
    over noise draws (the estimator is efficient at this noise level), for two freedoms."""
    rng = np.random.default_rng(5)
    sigma = 0.5
    tracks, feats = _scene(ARC, CAM, 150, sigma, rng)
    problem, kept = problem_at_cameras(tracks, feats, [CAM] * 4, ARC, sigma_px=sigma, max_error_px=3.0)
    assert kept == 150
    predicted = {label: pose_bound(problem, label).rotation_sd_deg[(1, 3)] for label in ("intrinsics held", "focal free")}
    errors = {label: [] for label in predicted}
    for _ in range(60):
        tracks, feats = _scene(ARC, CAM, 150, sigma, rng)
        noisy, _ = problem_at_cameras(tracks, feats, [CAM] * 4, ARC, sigma_px=sigma, max_error_px=3.0)
        for label in predicted:
            p = noisy.copy()
            p.refine_f[:], p.refine_c[:] = FREEDOMS[label]
            p.fixed_pose[:] = False
            p.fixed_pose[0] = True
            solve(p, max_iterations=50)
            est = p.R[3] @ p.R[1].T
            true = np.linalg.inv(ARC[3])[:3, :3] @ ARC[1][:3, :3]
            errors[label].append(float(rotation_angle_deg(est @ true.T)))
    for label, sd in predicted.items():
        rms = float(np.sqrt(np.mean(np.square(errors[label]))))
        assert 0.7 < rms / sd < 1.4, (label, rms, sd)
    assert predicted["focal free"] > predicted["intrinsics held"]


def _general_cameras(n: int, rng) -> list[np.ndarray]:
    """n cameras about 5 units from the origin, within a 35 deg cone, each aimed at its own point
    near the origin and rolled by up to 15 deg: a general motion for self-calibration."""
    out = []
    for _ in range(n):
        d = rng.normal(size=3) * [0.35, 0.35, 1.0]
        d = np.array([d[0], d[1], -abs(d[2])])
        T = _look_at(5.0 * d / np.linalg.norm(d), rng.uniform(-0.3, 0.3, 3))
        roll = np.radians(rng.uniform(-15.0, 15.0))
        c, s_ = np.cos(roll), np.sin(roll)
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        out.append(T)
    return out


def _bounds(focal: float, half_size: float, cameras: list[np.ndarray]):
    cam = Intrinsics(fx=focal, fy=focal, cx=320.0, cy=240.0, width=640, height=480)
    rng = np.random.default_rng(0)
    tracks, feats = _scene(cameras, cam, 300, 0.5, rng, half_size)
    problem, _ = problem_at_cameras(tracks, feats, [cam] * len(cameras), cameras, max_error_px=3.0)
    return pose_bounds(problem)


FREE = "focal and principal point free"


def test_free_principal_points_leave_the_rotations_open():
    """Six cameras in general positions: the tracks determine the focal lengths about as well as
    if they were known (the rotations' bound barely moves), but with the principal points free too
    the rotations are left open by degrees: a principal-point shift of d px trades against a
    rotation of about d / f. At a 4000 px focal the principal points' sd in pixels grows with f."""
    cameras = _general_cameras(6, np.random.default_rng(4))
    wide = _bounds(500.0, 1.0, cameras)
    narrow = _bounds(4000.0, 0.13, cameras)
    for b in (wide, narrow):
        assert b["focal free"].max_rotation_sd_deg < 2 * b["intrinsics held"].max_rotation_sd_deg
        assert b[FREE].max_rotation_sd_deg > 10 * b["focal free"].max_rotation_sd_deg
        assert np.isfinite(b[FREE].max_rotation_sd_deg)
    assert max(narrow[FREE].principal_point_sd_px.values()) > 5 * max(wide[FREE].principal_point_sd_px.values())
    assert wide["intrinsics held"].focal_sd == {} and wide["intrinsics held"].principal_point_sd_px == {}
    assert set(wide["focal free"].focal_sd) == set(range(6))
    assert all(0.0 < v < 0.05 for v in wide["focal free"].focal_sd.values())


def test_what_the_views_cannot_determine_is_infinite():
    """Self-calibration counting (known parameters >= 8) is necessary, not sufficient. Two views in
    general position determine their two focal lengths (4 + 4) but not their principal points too
    (2 + 2); two cameras whose optical axes meet do not determine even the focal lengths (the
    Bougnoux formula's singularity), and four cameras aimed at one point leave free principal points
    open although 2 x 4 = 8. The bound says inf there instead of projecting the ambiguity out."""
    general = _bounds(500.0, 1.0, _general_cameras(2, np.random.default_rng(4)))
    assert np.isfinite(general["focal free"].max_rotation_sd_deg)
    assert general[FREE].max_rotation_sd_deg == np.inf
    assert all(v == np.inf for v in general[FREE].principal_point_sd_px.values())
    meeting = _bounds(500.0, 1.0, ARC[:2])
    assert np.isfinite(meeting["intrinsics held"].max_rotation_sd_deg)
    assert meeting["focal free"].max_rotation_sd_deg == np.inf
    arc = _bounds(500.0, 1.0, ARC)
    assert arc[FREE].max_rotation_sd_deg == np.inf
    assert np.isfinite(arc["focal free"].max_rotation_sd_deg)


def test_too_few_consistent_tracks_is_an_error():
    rng = np.random.default_rng(1)
    tracks, feats = _scene(ARC, CAM, 8, 0.5, rng)
    with pytest.raises(ValueError, match="too few tracks"):
        problem_at_cameras(tracks, feats, [CAM] * 4, ARC)


def test_bench_on_a_synthetic_scene(tmp_path, capsys):
    """bench_identifiability end to end (real SIFT tracks on a rendered scene, true cameras): the
    bounds grow with the freedom, and a pose-suite JSON's measured medians go beside them."""
    import json

    from pipelines import bench_identifiability as bid
    from tests.recon_synthetic import write_scene

    scene = write_scene(tmp_path / "syn", n=4, width=320, height=240)
    out = tmp_path / "bound.json"
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"runs": [{"dataset": str(scene), "row": "ours-gt", "max_rel_rot_deg": 0.25},
                                         {"dataset": str(scene), "row": "ours-gt", "max_rel_rot_deg": 0.35}]}))
    assert bid.main([str(scene), "--zoom", "centre", "--zmax", "1.6", "--json", str(out), "--compare", str(pose),
                     "-q"]) == 0
    table = capsys.readouterr().out
    run = json.loads(out.read_text())["runs"][0]
    assert run["ok"] and run["registered"] == 4 and run["tracks"] > 100
    held, focal = (run["bounds"][k]["max_rotation_sd_deg"] for k in ("intrinsics held", "focal free"))
    assert 0.0 < held < 0.5 and held <= focal
    assert f"| {scene} | 1/1 | 4/4 |" in table and table.rstrip().endswith("| 0.30 | - | - |")
    assert 0.0 <= run["centre_bias_deg"] < 1.0


def test_centre_bias_predicts_the_adjustment_with_the_principal_points_at_the_centre():
    """Exact observations of cameras whose principal points are 3-5 px off centre: the bundle
    adjustment with the principal points held at the centre (focal lengths free) turns the
    relative rotations by what `centre_bias` predicts to first order."""
    from recon.identifiability import centre_bias

    rng = np.random.default_rng(7)
    cameras = _general_cameras(5, rng)
    offsets = rng.uniform(-5.0, 5.0, (5, 2))
    cams = [Intrinsics(fx=800.0, fy=800.0, cx=319.5 + dx, cy=239.5 + dy, width=640, height=480) for dx, dy in offsets]
    pts = rng.uniform(-1.0, 1.0, (300, 3))
    feats = []
    for T, cam in zip(cameras, cams):
        uv = cam.project((pts - T[:3, 3]) @ T[:3, :3])
        feats.append(Features(uv, np.zeros((300, 128), np.float32), np.ones(300, np.float32), (640, 480)))
    tracks = [np.array([[v, k] for v in range(5)], np.int64) for k in range(300)]
    problem, _ = problem_at_cameras(tracks, feats, cams, cameras)
    centres = np.tile([319.5, 239.5], (5, 1))
    predicted = centre_bias(problem, centres)
    p = problem.copy()
    p.c[:] = centres
    p.refine_f[:] = True
    p.fixed_pose[:] = False
    p.fixed_pose[0] = True
    solve(p, max_iterations=100, tol=1e-14)
    for (i, j), bias in predicted.items():
        est = p.R[j] @ p.R[i].T
        true = problem.R[j] @ problem.R[i].T
        moved = float(rotation_angle_deg(est @ true.T))
        assert moved == pytest.approx(bias, rel=0.15, abs=0.005), (i, j)
    assert max(predicted.values()) > 0.1  # a few px off centre turns these cameras by tenths of a degree
    with pytest.raises(ValueError):
        centre_bias(problem, centres, "focal and principal point free")


def test_principal_point_sensitivity_is_the_worst_turn_per_pixel():
    """The reported turn per px of one held principal point matches the adjustment re-run with
    that principal point moved by 2 px along x and along y (exact data, intrinsics held): between
    the larger of the two turns and sqrt(2) times it (the spectral norm of a 3x2 response)."""
    from recon.identifiability import principal_point_sensitivity

    rng = np.random.default_rng(11)
    cameras = _general_cameras(4, rng)
    tracks, feats = _scene(cameras, CAM, 250, 0.0, rng)
    problem, _ = problem_at_cameras(tracks, feats, [CAM] * 4, cameras)
    per_px, view = principal_point_sensitivity(problem)
    assert view is not None and 0.0 < per_px < 1.0
    turns = []
    for axis in (0, 1):
        p = problem.copy()
        p.c[view, axis] += 2.0
        p.fixed_pose[:] = False
        p.fixed_pose[0] = True
        solve(p, max_iterations=100, tol=1e-14)
        worst = 0.0
        for i in range(4):
            for j in range(i + 1, 4):
                est, true = p.R[j] @ p.R[i].T, problem.R[j] @ problem.R[i].T
                worst = max(worst, float(rotation_angle_deg(est @ true.T)) / 2.0)
        turns.append(worst)
    assert max(turns) <= 1.1 * per_px <= 1.1 * 1.1 * np.sqrt(2.0) * max(turns)
    # a view whose principal point is free is not a held one; with every view free nothing is held
    free_all, none = principal_point_sensitivity(problem, free_views=range(4))
    assert none is None and np.isnan(free_all)


def test_assess_sensitivity_says_whether_the_tracks_determine_the_principal_points():
    """At a model (no truth needed): three views whose intrinsics were estimated leave their
    principal points undetermined (6 known parameters < 8), six views in general position do
    not; given intrinsics need nothing determined."""
    from types import SimpleNamespace

    from recon.identifiability import assess_principal_point_sensitivity
    from recon.refine import triangulate_tracks

    rng = np.random.default_rng(5)
    cameras = _general_cameras(6, rng)
    tracks, feats = _scene(cameras, CAM, 250, 0.3, rng)
    names = [f"v{k}" for k in range(6)]
    for n, determined in ((3, False), (6, True)):
        kept, points = triangulate_tracks([t[:n] for t in tracks], feats[:n], [CAM] * n, cameras[:n])
        refined = SimpleNamespace(tracks=kept, points=points, cam_to_world=cameras[:n])
        out = assess_principal_point_sensitivity(refined, feats[:n], [CAM] * n, names[:n], estimated_views=range(n))
        assert out is not None and out.determined is determined and 0.0 < out.deg_per_px < 1.0
        assert out.view in names[:n] and "1 px turns the poses" in out.summary()
        given = assess_principal_point_sensitivity(refined, feats[:n], [CAM] * n, names[:n])
        assert given.determined and given.deg_per_px == pytest.approx(out.deg_per_px)
    assert assess_principal_point_sensitivity(SimpleNamespace(tracks=[]), feats, [CAM] * 6, names) is None

