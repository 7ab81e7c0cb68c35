"""numba kernels for the point part of calib.bundle: reprojection residuals, the IRLS-weighted
normal-equation blocks with their analytic Jacobians, and the Schur reduction over the 3x3 point
blocks. One plain loop over observations (or over points) each; the per-observation 2x9 / 2x3
Jacobians live in registers instead of (K, 2, 9) temporaries.

Imported lazily by calib.bundle (numba takes ~0.5 s to import); compiled once per machine and
cached on disk (`cache=True`, see `calib.bundle.warm_up`). Serial: the calibration already runs
one process per core. Conventions as calib.bundle: cam_from_world R, t; f in pixels; c in
OpenCV pixels; camera parameters ordered (rotation 3, translation 3, log f, cx, cy); residuals
whitened by sigma; Cauchy weights w = 1 / (1 + (|r| / scale)^2).
"""

from __future__ import annotations

import numpy as np
from numba import njit

CAM_DOF = 9


@njit(cache=True)
def point_residuals(R, t, f, c, points, obs_cam, obs_pt, obs_uv, sigma):
    """(K, 2) whitened reprojection residuals and (K,) depths."""
    K = obs_cam.size
    r = np.empty((K, 2))
    z = np.empty(K)
    for k in range(K):
        i = obs_cam[k]
        j = obs_pt[k]
        X0, X1, X2 = points[j, 0], points[j, 1], points[j, 2]
        x = R[i, 0, 0] * X0 + R[i, 0, 1] * X1 + R[i, 0, 2] * X2 + t[i, 0]
        y = R[i, 1, 0] * X0 + R[i, 1, 1] * X1 + R[i, 1, 2] * X2 + t[i, 1]
        zz = R[i, 2, 0] * X0 + R[i, 2, 1] * X1 + R[i, 2, 2] * X2 + t[i, 2]
        z[k] = zz
        r[k, 0] = (f[i] * (x / zz) + c[i, 0] - obs_uv[k, 0]) / sigma
        r[k, 1] = (f[i] * (y / zz) + c[i, 1] - obs_uv[k, 1]) / sigma
    return r, z


@njit(cache=True)
def point_normal_equations(R, t, f, c, points, obs_cam, obs_pt, obs_uv, sigma, scale):
    """IRLS-weighted Gauss-Newton blocks of the reprojection terms.

    Returns Hcam (N, 9, 9) and gcam (N, 9) per camera, Hpp (M, 3, 3) and gp (M, 3) per point,
    and Hcp (K, 9, 3) = w Jc^T Jp per observation."""
    N = f.size
    M = points.shape[0]
    K = obs_cam.size
    Hcam = np.zeros((N, CAM_DOF, CAM_DOF))
    gcam = np.zeros((N, CAM_DOF))
    Hpp = np.zeros((M, 3, 3))
    gp = np.zeros((M, 3))
    Hcp = np.empty((K, CAM_DOF, 3))
    Jc = np.zeros((2, CAM_DOF))
    Jp = np.zeros((2, 3))
    D = np.zeros((2, 3))
    for k in range(K):
        i = obs_cam[k]
        j = obs_pt[k]
        X0, X1, X2 = points[j, 0], points[j, 1], points[j, 2]
        a0 = R[i, 0, 0] * X0 + R[i, 0, 1] * X1 + R[i, 0, 2] * X2  # R X
        a1 = R[i, 1, 0] * X0 + R[i, 1, 1] * X1 + R[i, 1, 2] * X2
        a2 = R[i, 2, 0] * X0 + R[i, 2, 1] * X1 + R[i, 2, 2] * X2
        x, y, z = a0 + t[i, 0], a1 + t[i, 1], a2 + t[i, 2]
        fi = f[i]
        xn, yn = x / z, y / z
        r0 = (fi * xn + c[i, 0] - obs_uv[k, 0]) / sigma
        r1 = (fi * yn + c[i, 1] - obs_uv[k, 1]) / sigma
        q = (r0 * r0 + r1 * r1) / (scale * scale)
        w = 1.0 / (1.0 + q)
        # d proj / d Xc, whitened
        D[0, 0] = fi / z / sigma
        D[0, 1] = 0.0
        D[0, 2] = -fi * xn / z / sigma
        D[1, 0] = 0.0
        D[1, 1] = fi / z / sigma
        D[1, 2] = -fi * yn / z / sigma
        for u in range(2):
            # rotation (left perturbation): d(Xc)/d(w) = -[RX]x
            Jc[u, 0] = D[u, 1] * (-a2) + D[u, 2] * a1
            Jc[u, 1] = D[u, 0] * a2 + D[u, 2] * (-a0)
            Jc[u, 2] = D[u, 0] * (-a1) + D[u, 1] * a0
            Jc[u, 3] = D[u, 0]
            Jc[u, 4] = D[u, 1]
            Jc[u, 5] = D[u, 2]
            for v in range(3):
                Jp[u, v] = D[u, 0] * R[i, 0, v] + D[u, 1] * R[i, 1, v] + D[u, 2] * R[i, 2, v]
        Jc[0, 6] = fi * xn / sigma
        Jc[1, 6] = fi * yn / sigma
        Jc[0, 7] = 1.0 / sigma
        Jc[1, 7] = 0.0
        Jc[0, 8] = 0.0
        Jc[1, 8] = 1.0 / sigma
        for a in range(CAM_DOF):
            wa0 = w * Jc[0, a]
            wa1 = w * Jc[1, a]
            gcam[i, a] += wa0 * r0 + wa1 * r1
            for b in range(CAM_DOF):
                Hcam[i, a, b] += wa0 * Jc[0, b] + wa1 * Jc[1, b]
            for b in range(3):
                Hcp[k, a, b] = wa0 * Jp[0, b] + wa1 * Jp[1, b]
        for a in range(3):
            wa0 = w * Jp[0, a]
            wa1 = w * Jp[1, a]
            gp[j, a] += wa0 * r0 + wa1 * r1
            for b in range(3):
                Hpp[j, a, b] += wa0 * Jp[0, b] + wa1 * Jp[1, b]
    return Hcam, gcam, Hpp, gp, Hcp


@njit(cache=True)
def schur_products(Hcp, Hpp_inv, obs_cam, obs_pt, pt_ptr, pt_obs, n_cams):
    """Y (K, 9, 3) = Hcp Hpp^-1 per observation and the (9N, 9N) sum over points of
    Hcp_a Hpp^-1 Hcp_b^T over every ordered pair (a, b) of the point's observations - the part
    the Schur complement subtracts from the camera block. pt_ptr / pt_obs: the observations of
    each point (CSR)."""
    K = obs_cam.size
    Y = np.empty((K, CAM_DOF, 3))
    for k in range(K):
        j = obs_pt[k]
        for a in range(CAM_DOF):
            for b in range(3):
                Y[k, a, b] = Hcp[k, a, 0] * Hpp_inv[j, 0, b] + Hcp[k, a, 1] * Hpp_inv[j, 1, b] \
                    + Hcp[k, a, 2] * Hpp_inv[j, 2, b]
    S = np.zeros((n_cams * CAM_DOF, n_cams * CAM_DOF))
    M = pt_ptr.size - 1
    for j in range(M):
        for s in range(pt_ptr[j], pt_ptr[j + 1]):
            ka = pt_obs[s]
            oa = obs_cam[ka] * CAM_DOF
            for u in range(s, pt_ptr[j + 1]):  # (a, b) and (b, a) give transposed blocks
                kb = pt_obs[u]
                ob = obs_cam[kb] * CAM_DOF
                for a in range(CAM_DOF):
                    y0, y1, y2 = Y[ka, a, 0], Y[ka, a, 1], Y[ka, a, 2]
                    for b in range(CAM_DOF):
                        v = y0 * Hcp[kb, b, 0] + y1 * Hcp[kb, b, 1] + y2 * Hcp[kb, b, 2]
                        S[oa + a, ob + b] += v
                        if u != s:
                            S[ob + b, oa + a] += v
    return Y, S


@njit(cache=True)
def reduced_camera_gradient(Y, gp, obs_cam, obs_pt, n_cams):
    """(N, 9): sum over each camera's observations of Y_k gp_(point of k)."""
    out = np.zeros((n_cams, CAM_DOF))
    for k in range(obs_cam.size):
        i = obs_cam[k]
        j = obs_pt[k]
        for a in range(CAM_DOF):
            out[i, a] += Y[k, a, 0] * gp[j, 0] + Y[k, a, 1] * gp[j, 1] + Y[k, a, 2] * gp[j, 2]
    return out


@njit(cache=True)
def point_steps(Hcp, Hpp_inv, gp, dcam, obs_cam, obs_pt):
    """(M, 3) point updates dX_j = -Hpp_j^-1 (gp_j + sum_k Hcp_k^T dc_(camera of k))."""
    M = gp.shape[0]
    rhs = gp.copy()
    for k in range(obs_cam.size):
        i = obs_cam[k]
        j = obs_pt[k]
        for b in range(3):
            acc = 0.0
            for a in range(CAM_DOF):
                acc += Hcp[k, a, b] * dcam[i, a]
            rhs[j, b] += acc
    out = np.empty((M, 3))
    for j in range(M):
        for a in range(3):
            out[j, a] = -(Hpp_inv[j, a, 0] * rhs[j, 0] + Hpp_inv[j, a, 1] * rhs[j, 1] + Hpp_inv[j, a, 2] * rhs[j, 2])
    return out


@njit(cache=True)
def inverse_3x3(H):
    """(M, 3, 3) inverses by the adjugate and (M,) flags of the blocks that have none (zero or
    non-finite determinant; their rows are left at zero)."""
    M = H.shape[0]
    out = np.zeros((M, 3, 3))
    singular = np.zeros(M, dtype=np.bool_)
    for j in range(M):
        a, b, c = H[j, 0, 0], H[j, 0, 1], H[j, 0, 2]
        d, e, f = H[j, 1, 0], H[j, 1, 1], H[j, 1, 2]
        g, h, i = H[j, 2, 0], H[j, 2, 1], H[j, 2, 2]
        A = e * i - f * h
        B = f * g - d * i
        C = d * h - e * g
        det = a * A + b * B + c * C
        if det == 0.0 or not np.isfinite(det):
            singular[j] = True
            continue
        s = 1.0 / det
        out[j, 0, 0] = A * s
        out[j, 0, 1] = (c * h - b * i) * s
        out[j, 0, 2] = (b * f - c * e) * s
        out[j, 1, 0] = B * s
        out[j, 1, 1] = (a * i - c * g) * s
        out[j, 1, 2] = (c * d - a * f) * s
        out[j, 2, 0] = C * s
        out[j, 2, 1] = (b * g - a * h) * s
        out[j, 2, 2] = (a * e - b * d) * s
    return out, singular
