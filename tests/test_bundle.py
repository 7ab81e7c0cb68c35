"""Bundle adjustment with per-image intrinsics and Manhattan line terms: analytic Jacobians, exact
recovery on synthetic data, gauge-invariant covariances, principal points pinned by lines."""

from __future__ import annotations

import numpy as np

from calib.bundle import BundleProblem, _apply_step, _line_terms, _point_terms, so3_exp, solve


def _scene(seed=0, n_cams=4, n_pts=400, lines=True, noise=0.0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-2, -2, 8], [2, 2, 12], (n_pts, 3))
    R = np.array([so3_exp(rng.normal(0, 0.1, 3)) for _ in range(n_cams)])
    C = np.array([[i - 1.5, 0.1 * i, 0.0] for i in range(n_cams)])
    t = -np.einsum("kij,kj->ki", R, C)
    f = np.array([1000.0, 1500.0, 2000.0, 1200.0])[:n_cams]
    c = np.array([[640, 480], [600, 500], [700, 450], [300, 800.0]])[:n_cams]
    obs_cam, obs_pt, uv = [], [], []
    for i in range(n_cams):
        Xc = pts @ R[i].T + t[i]
        u = f[i] * Xc[:, :2] / Xc[:, 2:] + c[i]
        ok = (u[:, 0] > 0) & (u[:, 0] < 1280) & (u[:, 1] > 0) & (u[:, 1] < 960)
        obs_cam += [i] * int(ok.sum())
        obs_pt += list(np.flatnonzero(ok))
        uv.append(u[ok])
    uv = np.vstack(uv) + rng.normal(0, noise, (len(obs_cam), 2))
    R_M = so3_exp(np.array([0.1, 0.2, 0.3]))
    seg, seg_cam, seg_axis = [], [], []
    if lines:
        for i in range(n_cams):
            for k in range(3):
                v = np.diag([f[i], f[i], 1.0]) @ R[i] @ R_M[:, k]
                v[0] += c[i, 0] * v[2]
                v[1] += c[i, 1] * v[2]
                for _ in range(30):
                    m = rng.uniform([100, 100], [1100, 800])
                    d = v[:2] - v[2] * m
                    d /= np.linalg.norm(d)
                    length = rng.uniform(30, 200)
                    seg.append(np.r_[m - d * length / 2, m + d * length / 2] + rng.normal(0, noise, 4))
                    seg_cam.append(i)
                    seg_axis.append(k)
    truth = dict(R=R, t=t, f=f, c=c, points=pts, R_M=R_M)
    data = dict(obs_cam=np.array(obs_cam), obs_pt=np.array(obs_pt), obs_uv=uv,
                seg=np.array(seg) if lines else None, seg_cam=np.array(seg_cam) if lines else None,
                seg_axis=np.array(seg_axis) if lines else None)
    return truth, data


def _problem(truth, data, rng, perturb=True, refine_c=True):
    n = len(truth["f"])
    s = 1.0 if perturb else 0.0
    return BundleProblem(
        R=so3_exp(rng.normal(0, 0.01 * s, (n, 3))) @ truth["R"],
        t=truth["t"] + rng.normal(0, 0.05 * s, (n, 3)),
        f=truth["f"] * (1 + rng.normal(0, 0.05 * s, n)),
        c=truth["c"] + rng.normal(0, 30 * s, (n, 2)),
        points=truth["points"] + rng.normal(0, 0.05 * s, truth["points"].shape),
        refine_f=np.ones(n, bool), refine_c=np.full(n, refine_c), fixed_pose=np.arange(n) == 0,
        R_M=None if data["seg"] is None else so3_exp(rng.normal(0, 0.01 * s, 3)) @ truth["R_M"],
        **data,
    )


def test_analytic_jacobians_match_finite_differences():
    truth, data = _scene()
    p = _problem(truth, data, np.random.default_rng(1))
    r, _, Jc, Jp = _point_terms(p, True)
    rl, Jlc, Jlm = _line_terms(p, True)
    eps = 1e-6
    n = p.n_cams
    for k in range(9):
        q = p.copy()
        d = np.zeros((n, 9))
        d[:, k] = eps
        _apply_step(q, d, None, np.zeros_like(p.points))
        num = (_point_terms(q, False)[0] - r) / eps
        assert np.allclose(num, Jc[:, :, k], rtol=1e-3, atol=1e-3 * np.abs(Jc[:, :, k]).max())
        numl = (_line_terms(q, False) - rl) / eps
        assert np.allclose(numl, Jlc[:, k], atol=1e-3 * max(1e-9, np.abs(Jlc[:, k]).max()))
    for k in range(3):
        q = p.copy()
        dM = np.zeros(3)
        dM[k] = eps
        _apply_step(q, np.zeros((n, 9)), dM, np.zeros_like(p.points))
        assert np.allclose((_line_terms(q, False) - rl) / eps, Jlm[:, k], atol=1e-3 * np.abs(Jlm[:, k]).max())
        q = p.copy()
        dp = np.zeros_like(p.points)
        dp[:, k] = eps
        _apply_step(q, np.zeros((n, 9)), None, dp)
        assert np.allclose((_point_terms(q, False)[0] - r) / eps, Jp[:, :, k], atol=1e-3 * np.abs(Jp[:, :, k]).max())


def test_noise_free_data_recover_every_camera_exactly():
    truth, data = _scene(lines=True, noise=0.0)
    p = _problem(truth, data, np.random.default_rng(2))
    report = solve(p, max_iterations=100, tol=1e-12)
    assert report.final_cost < 1e-6 * report.initial_cost
    assert np.allclose(p.f, truth["f"], rtol=1e-5)
    assert np.allclose(p.c, truth["c"], atol=0.05)


def test_lines_pin_principal_points_that_points_leave_loose():
    truth, data = _scene(lines=True, noise=0.5)
    with_lines = _problem(truth, data, np.random.default_rng(3))
    rep_l = solve(with_lines, covariance=True)
    data_nl = dict(data, seg=None, seg_cam=None, seg_axis=None)
    without = _problem(truth, data_nl, np.random.default_rng(3))
    rep_p = solve(without, covariance=True)
    sig_l = np.sqrt(rep_l.intrinsics_cov[:, 1, 1])
    sig_p = np.sqrt(rep_p.intrinsics_cov[:, 1, 1])
    assert np.all(np.isfinite(sig_l)) and np.all(sig_l < sig_p)
    assert np.all(np.abs(with_lines.c - truth["c"]) < 4 * sig_l[:, None] + 1.0)
    assert np.allclose(with_lines.f, truth["f"], rtol=0.02)


def test_fixed_intrinsics_stay_fixed_and_report_infinite_sigma():
    truth, data = _scene(lines=False, noise=0.3)
    p = _problem(truth, data, np.random.default_rng(4), refine_c=False)
    p.c[:] = truth["c"]
    c_before = p.c.copy()
    p.refine_f[1] = False
    f1 = p.f[1]
    rep = solve(p, covariance=True)
    assert np.array_equal(p.c, c_before) and p.f[1] == f1
    assert np.isinf(rep.intrinsics_cov[1, 0, 0]) and np.isinf(rep.intrinsics_cov[0, 1, 1])
    assert np.isfinite(rep.intrinsics_cov[2, 0, 0]) and rep.rms_point < 0.6
