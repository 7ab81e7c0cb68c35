"""Bundle adjustment with per-image intrinsics and Manhattan line terms: analytic Jacobians, exact
recovery on synthetic data, gauge-invariant covariances, principal points pinned by lines."""

from __future__ import annotations

import numpy as np

from calib.bundle import (
    BundleProblem,
    _apply_step,
    _kernels,
    _line_terms,
    _normal_equations,
    _point_args,
    _point_terms,
    _Schur,
    so3_exp,
    solve,
)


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


def _numeric_point_jacobians(p, eps=1e-6):
    """(K, 2, 9) camera and (K, 2, 3) point Jacobians of the whitened residuals by forward differences."""
    r, _ = _point_terms(p)
    n = p.n_cams
    Jc = np.zeros((len(r), 2, 9))
    Jp = np.zeros((len(r), 2, 3))
    for k in range(9):
        q = p.copy()
        d = np.zeros((n, 9))
        d[:, k] = eps
        _apply_step(q, d, None, np.zeros_like(p.points))
        Jc[:, :, k] = (_point_terms(q)[0] - r) / eps
    for k in range(3):
        q = p.copy()
        dp = np.zeros_like(p.points)
        dp[:, k] = eps
        _apply_step(q, np.zeros((n, 9)), None, dp)
        Jp[:, :, k] = (_point_terms(q)[0] - r) / eps
    return r, Jc, Jp


def test_normal_equation_blocks_match_finite_difference_jacobians():
    truth, data = _scene(n_pts=120)
    p = _problem(truth, data, np.random.default_rng(1))
    p.sigma_point = 0.7
    r, Jc, Jp = _numeric_point_jacobians(p)
    w = 1.0 / (1.0 + (np.linalg.norm(r, axis=1) / p.robust_scale) ** 2)
    Hcam, gcam, Hpp, gp, Hcp = _kernels().point_normal_equations(*_point_args(p), p.sigma_point, p.robust_scale)
    for i in range(p.n_cams):
        s = p.obs_cam == i
        ref = np.einsum("k,kua,kub->ab", w[s], Jc[s], Jc[s])
        assert np.allclose(Hcam[i], ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
        refg = np.einsum("k,kua,ku->a", w[s], Jc[s], r[s])
        assert np.allclose(gcam[i], refg, rtol=1e-4, atol=1e-4 * np.abs(refg).max())
    refp = np.zeros_like(Hpp)
    np.add.at(refp, p.obs_pt, np.einsum("k,kua,kub->kab", w, Jp, Jp))
    assert np.allclose(Hpp, refp, rtol=1e-4, atol=1e-4 * np.abs(refp).max())
    refgp = np.zeros_like(gp)
    np.add.at(refgp, p.obs_pt, np.einsum("k,kua,ku->ka", w, Jp, r))
    assert np.allclose(gp, refgp, rtol=1e-4, atol=1e-4 * np.abs(refgp).max())
    refcp = np.einsum("k,kua,kub->kab", w, Jc, Jp)
    assert np.allclose(Hcp, refcp, rtol=1e-4, atol=1e-4 * np.abs(refcp).max())


def test_schur_reduction_equals_dense_elimination_of_the_points():
    truth, data = _scene(n_pts=60, lines=False)
    p = _problem(truth, data, np.random.default_rng(5))
    Hcc, gc, Hcp_obs, Hpp, gp, nM = _normal_equations(p)
    Hpp_inv = np.linalg.inv(Hpp + 1e-3 * np.eye(3))
    sc = _Schur(p, Hcc, Hcp_obs, Hpp_inv)
    N, M = p.n_cams, len(p.points)
    Hcp = np.zeros((9 * N, 3 * M))  # dense camera-point block
    for k, (i, j) in enumerate(zip(p.obs_cam, p.obs_pt)):
        Hcp[9 * i : 9 * i + 9, 3 * j : 3 * j + 3] += Hcp_obs[k]
    Binv = np.zeros((3 * M, 3 * M))
    for j in range(M):
        Binv[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = Hpp_inv[j]
    assert np.allclose(sc.S, Hcc - Hcp @ Binv @ Hcp.T, rtol=1e-9, atol=1e-9 * np.abs(Hcc).max())
    assert np.allclose(sc.reduced_gradient(gc, gp), gc - Hcp @ Binv @ gp.reshape(-1), rtol=1e-9,
                       atol=1e-9 * np.abs(gc).max())
    dcam = np.random.default_rng(6).normal(size=(N, 9))
    ref = -(Binv @ (gp.reshape(-1) + Hcp.T @ dcam.reshape(-1))).reshape(M, 3)
    assert np.allclose(sc.point_step(gp, dcam), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_line_jacobians_match_finite_differences():
    truth, data = _scene()
    p = _problem(truth, data, np.random.default_rng(1))
    rl, Jlc, Jlm = _line_terms(p, True)
    eps = 1e-6
    n = p.n_cams
    for k in range(9):
        q = p.copy()
        d = np.zeros((n, 9))
        d[:, k] = eps
        _apply_step(q, d, None, np.zeros_like(p.points))
        numl = (_line_terms(q, False) - rl) / eps
        assert np.allclose(numl, Jlc[:, k], atol=1e-3 * max(1e-9, np.abs(Jlc[:, k]).max()))
    for k in range(3):
        q = p.copy()
        dM = np.zeros(3)
        dM[k] = eps
        _apply_step(q, np.zeros((n, 9)), dM, np.zeros_like(p.points))
        assert np.allclose((_line_terms(q, False) - rl) / eps, Jlm[:, k], atol=1e-3 * np.abs(Jlm[:, k]).max())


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


def test_block_inverse_matches_lapack_and_falls_back_to_the_pseudo_inverse():
    from calib.bundle import _inv3

    A = np.random.default_rng(7).normal(size=(50, 3, 3))
    H = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3)
    H[3] = np.diag([2.0, 0.0, 0.0])  # singular: pseudo-inverse
    ref = np.linalg.inv(np.delete(H, 3, axis=0))
    out = _inv3(H)
    assert np.allclose(np.delete(out, 3, axis=0), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert np.allclose(out[3], np.diag([0.5, 0.0, 0.0]))
