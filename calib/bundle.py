"""Bundle adjustment with one pinhole camera per image, optionally tied to a Manhattan frame.

Unknowns: per camera the pose (cam_from_world rotation R_i, translation t_i), the focal f_i
(square pixels) and the principal point c_i (OpenCV pixels); the 3D points X_j (world frame,
arbitrary scale); optionally the rotation R_M whose columns are the scene's three orthogonal
directions in the world frame.

Residuals (pixels, divided by their sigma):
- reprojection of point j in image i: f_i (R_i X_j + t_i)_xy / z + c_i - uv_ij;
- for a line segment of image i assigned to Manhattan axis k: the distance of its end point to the
  line through its midpoint and the vanishing point v = K_i R_i R_M e_k. These tie each camera's
  principal point and focal to the scene's orthogonal directions; with narrow fields of view they
  are what separates a principal-point shift from a rotation.

Solver: Levenberg-Marquardt on the reduced camera system (Schur complement of the 3x3 point
blocks), analytic Jacobians, Cauchy IRLS weights; the point terms and the reduction run in numba
kernels (calib.bundle_kernels). The gauge is fixed by holding camera
`reference` (pose) constant; the remaining scale freedom is absorbed by the damping and does not
affect intrinsics. `covariance=True` returns the marginal covariance of each camera's
(log f, cx, cy) from the inverse of the undamped reduced system.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

CAM_DOF = 9  # rotation (3), translation (3), log focal (1), principal point (2)


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([w]x) for (..., 3) rotation vectors."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-10
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0, np.sin(safe) / safe)
    B = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + A * K + B * (K @ K)


@dataclass
class BundleProblem:
    """State of a bundle adjustment; arrays are modified in place by `solve`.

    R: (N, 3, 3) cam_from_world rotations; t: (N, 3); f: (N,) pixels; c: (N, 2) pixels (OpenCV).
    points: (M, 3) world; obs_cam, obs_pt: (K,) indices; obs_uv: (K, 2) pixels.
    Lines (optional): R_M (3, 3) world_from_manhattan; seg (L, 4) x1 y1 x2 y2 pixels; seg_cam (L,);
    seg_axis (L,) in {0, 1, 2}.
    refine_f / refine_c: (N,) bool per camera; fixed_pose: (N,) bool (at least one should be True).
    """

    R: np.ndarray
    t: np.ndarray
    f: np.ndarray
    c: np.ndarray
    points: np.ndarray
    obs_cam: np.ndarray
    obs_pt: np.ndarray
    obs_uv: np.ndarray
    refine_f: np.ndarray
    refine_c: np.ndarray
    fixed_pose: np.ndarray
    R_M: np.ndarray | None = None
    seg: np.ndarray | None = None
    seg_cam: np.ndarray | None = None
    seg_axis: np.ndarray | None = None
    refine_manhattan: bool = True
    sigma_point: float = 1.0
    sigma_line: float | np.ndarray = 1.0  # scalar or (L,) per segment
    robust_scale: float = 2.0  # Cauchy scale in units of sigma
    pp_prior_sigma: np.ndarray | None = None  # (N,) pixels; weak prior towards pp_prior
    pp_prior: np.ndarray | None = None  # (N, 2)

    @property
    def n_cams(self) -> int:
        return len(self.f)

    @property
    def has_lines(self) -> bool:
        return self.R_M is not None and self.seg is not None and len(self.seg) > 0

    def copy(self) -> "BundleProblem":
        kw = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            kw[name] = value.copy() if isinstance(value, np.ndarray) else value
        return BundleProblem(**kw)


@dataclass
class BundleReport:
    """Outcome of `solve`: costs (robust, whitened), iterations, per-camera reprojection RMS (px)
    over inlier observations, the line RMS (px), and optionally covariances of (log f, cx, cy)."""

    initial_cost: float
    final_cost: float
    iterations: int
    rms_point: float
    rms_line: float
    rms_per_camera: np.ndarray
    n_obs_per_camera: np.ndarray
    n_lines_per_camera: np.ndarray
    intrinsics_cov: np.ndarray | None = None  # (N, 3, 3) over (log f, cx, cy); inf where fixed
    notes: list[str] = field(default_factory=list)


# --- residuals and Jacobians ---------------------------------------------------------------------
def _kernels():
    """The numba kernels (calib.bundle_kernels), imported on first use: numba is slow to import."""
    from calib import bundle_kernels

    return bundle_kernels


def load_kernels() -> None:
    """Import numba and the kernels now (before forking worker processes, which then share them)."""
    _kernels()


def warm_up() -> float:
    """Compile (or load from numba's on-disk cache) every kernel on a tiny two-view problem;
    returns the seconds it took (~3 s the first time on a machine, then well under 1 s). For
    install scripts."""
    import time

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, 4], [1, 1, 6], (20, 3))
    R = np.stack([np.eye(3), so3_exp(np.array([0.0, 0.1, 0.0]))])
    t = np.array([[0.0, 0, 0], [-0.5, 0, 0]])
    cams = np.repeat([0, 1], 20)
    ids = np.tile(np.arange(20), 2)
    Xc = np.einsum("kij,kj->ki", R[cams], pts[ids]) + t[cams]
    uv = 500.0 * Xc[:, :2] / Xc[:, 2:] + 320.0
    p = BundleProblem(R, t, np.full(2, 500.0), np.full((2, 2), 320.0), pts + 0.01, cams, ids, uv,
                      refine_f=np.ones(2, bool), refine_c=np.zeros(2, bool), fixed_pose=np.array([True, False]))
    solve(p, max_iterations=2)
    return time.perf_counter() - t0


def _point_args(p: BundleProblem) -> tuple:
    """The problem's point arrays as the kernels take them (contiguous float64 / int64)."""
    c = np.ascontiguousarray
    return (c(p.R, dtype=np.float64), c(p.t, dtype=np.float64), c(p.f, dtype=np.float64), c(p.c, dtype=np.float64),
            c(p.points, dtype=np.float64), c(p.obs_cam, dtype=np.int64), c(p.obs_pt, dtype=np.int64),
            c(p.obs_uv, dtype=np.float64))


def _point_terms(p: BundleProblem) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) whitened reprojection residuals and (K,) depths in the camera frames."""
    return _kernels().point_residuals(*_point_args(p), float(p.sigma_point))


def _line_terms(p: BundleProblem, with_jac: bool):
    seg = p.seg
    cam = p.seg_cam
    m = 0.5 * (seg[:, 0:2] + seg[:, 2:4])
    p1 = np.column_stack([seg[:, 0:2], np.ones(len(seg))])
    mt = np.column_stack([m, np.ones(len(seg))])
    n = np.cross(p1, mt)
    a = p.R_M[:, p.seg_axis].T  # (L, 3) world axis
    Ri = p.R[cam]
    d = np.einsum("lij,lj->li", Ri, a)
    f = p.f[cam]
    cx, cy = p.c[cam, 0], p.c[cam, 1]
    v = np.column_stack([f * d[:, 0] + cx * d[:, 2], f * d[:, 1] + cy * d[:, 2], d[:, 2]])
    w = v[:, 0:2] - v[:, 2:3] * m
    D = np.maximum(np.linalg.norm(w, axis=1), 1e-12)
    num = np.einsum("li,li->l", v, n)
    sl = np.broadcast_to(np.asarray(p.sigma_line, dtype=np.float64), (len(seg),))
    r = num / D / sl
    if not with_jac:
        return r
    dD_dv = np.column_stack([w[:, 0], w[:, 1], -(w * m).sum(axis=1)]) / D[:, None]
    dr_dv = n / D[:, None] - (num / D**2)[:, None] * dD_dv  # (L, 3)
    Kmat = np.zeros((len(seg), 3, 3))
    Kmat[:, 0, 0] = f
    Kmat[:, 1, 1] = f
    Kmat[:, 0, 2] = cx
    Kmat[:, 1, 2] = cy
    Kmat[:, 2, 2] = 1.0
    dr_dd = np.einsum("li,lij->lj", dr_dv, Kmat)
    Jc = np.zeros((len(seg), CAM_DOF))
    Jc[:, 0:3] = np.einsum("lj,ljk->lk", dr_dd, -skew(d))
    Jc[:, 6] = dr_dv[:, 0] * f * d[:, 0] + dr_dv[:, 1] * f * d[:, 1]
    Jc[:, 7] = dr_dv[:, 0] * d[:, 2]
    Jc[:, 8] = dr_dv[:, 1] * d[:, 2]
    Jm = np.einsum("lj,ljk->lk", dr_dd, Ri @ (-skew(a)))
    return r, Jc / sl[:, None], Jm / sl[:, None]


def _grouping(index: np.ndarray, n: int):
    """(n, K) CSR matrix that sums K rows into n groups by `index` (a fast np.add.at)."""
    from scipy.sparse import csr_matrix

    K = len(index)
    return csr_matrix((np.ones(K), (index, np.arange(K))), shape=(n, K))


def _sum_groups(A, values: np.ndarray) -> np.ndarray:
    """Rows of `values` (K, ...) summed by the grouping matrix A (n, K) -> (n, ...)."""
    flat = values.reshape(len(values), -1)
    return np.asarray(A @ flat).reshape((A.shape[0],) + values.shape[1:])


@dataclass
class _Layout:
    """The observation structure of a problem, fixed during a solve and built once: each
    observation's camera and point (contiguous int64, as the kernels take them), the observations
    of each point (CSR: pt_ptr, pt_obs) and the grouping matrix of the line segments by camera."""

    obs_cam: np.ndarray
    obs_pt: np.ndarray
    pt_ptr: np.ndarray
    pt_obs: np.ndarray
    seg_by_cam: object | None

    @classmethod
    def of(cls, p: BundleProblem) -> _Layout:
        obs_cam = np.ascontiguousarray(p.obs_cam, dtype=np.int64)
        obs_pt = np.ascontiguousarray(p.obs_pt, dtype=np.int64)
        pt_obs = np.argsort(obs_pt, kind="stable")
        pt_ptr = np.zeros(len(p.points) + 1, dtype=np.int64)
        np.cumsum(np.bincount(obs_pt, minlength=len(p.points)), out=pt_ptr[1:])
        seg_by_cam = _grouping(p.seg_cam, p.n_cams) if p.has_lines else None
        return cls(obs_cam, obs_pt, pt_ptr, pt_obs, seg_by_cam)


def _inv3(H: np.ndarray) -> np.ndarray:
    """Inverse of a stack of 3x3 blocks; singular blocks (a point seen only with ~zero weight)
    get a pseudo-inverse instead of an exception."""
    out, singular = _kernels().inverse_3x3(np.ascontiguousarray(H, dtype=np.float64))
    if singular.any():
        out[singular] = np.linalg.pinv(H[singular], hermitian=True)
    return out


def _cauchy_weights(r_norm: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + (r_norm / scale) ** 2)


def _cauchy_cost(r_norm: np.ndarray, scale: float) -> float:
    return float(0.5 * scale**2 * np.sum(np.log1p((r_norm / scale) ** 2)))


def total_cost(p: BundleProblem) -> float:
    r, z = _point_terms(p)
    cost = _cauchy_cost(np.linalg.norm(r, axis=1), p.robust_scale)
    cost += 1e6 * float(np.sum(z <= 0))  # points behind a camera are not allowed
    if p.has_lines:
        cost += _cauchy_cost(np.abs(_line_terms(p, False)), p.robust_scale)
    if p.pp_prior_sigma is not None:
        cost += 0.5 * float(np.sum(((p.c - p.pp_prior) / p.pp_prior_sigma[:, None]) ** 2))
    return cost


# --- the solver --------------------------------------------------------------------------------
def _free_camera_mask(p: BundleProblem) -> np.ndarray:
    mask = np.ones((p.n_cams, CAM_DOF), dtype=bool)
    mask[p.fixed_pose, 0:6] = False
    mask[~p.refine_f, 6] = False
    mask[~p.refine_c, 7:9] = False
    return mask


def _normal_equations(p: BundleProblem, layout: _Layout | None = None):
    """Whitened, IRLS-weighted normal equations: camera block (dense), camera-point blocks,
    point blocks, gradients."""
    N = p.n_cams
    lay = layout or _Layout.of(p)
    nM = 3 if (p.has_lines and p.refine_manhattan) else 0
    nc = N * CAM_DOF + nM
    args = _point_args(p)
    Hcam, gcam, Hpp, gp, Hcp_obs = _kernels().point_normal_equations(*args, float(p.sigma_point),
                                                                     float(p.robust_scale))
    Hcc = np.zeros((nc, nc))
    gc = np.zeros(nc)
    if p.has_lines:
        rl, Jlc, Jlm = _line_terms(p, True)
        wl = _cauchy_weights(np.abs(rl), p.robust_scale)
        Hcam += _sum_groups(lay.seg_by_cam, np.einsum("l,li,lj->lij", wl, Jlc, Jlc))
        gcam += _sum_groups(lay.seg_by_cam, (wl * rl)[:, None] * Jlc)
        if nM:
            Hmm = np.einsum("l,li,lj->ij", wl, Jlm, Jlm)
            Hcm = _sum_groups(lay.seg_by_cam, np.einsum("l,li,lj->lij", wl, Jlc, Jlm))
            Hcc[N * CAM_DOF :, N * CAM_DOF :] = Hmm
            Hcc[: N * CAM_DOF, N * CAM_DOF :] = Hcm.reshape(N * CAM_DOF, 3)
            Hcc[N * CAM_DOF :, : N * CAM_DOF] = Hcm.reshape(N * CAM_DOF, 3).T
            gc[N * CAM_DOF :] = np.einsum("l,l,li->i", wl, rl, Jlm)
    if p.pp_prior_sigma is not None:
        s2 = p.pp_prior_sigma**2
        Hcam[:, 7, 7] += 1.0 / s2
        Hcam[:, 8, 8] += 1.0 / s2
        gcam[:, 7:9] += (p.c - p.pp_prior) / s2[:, None]
    for i in range(N):
        Hcc[i * CAM_DOF : (i + 1) * CAM_DOF, i * CAM_DOF : (i + 1) * CAM_DOF] = Hcam[i]
    gc[: N * CAM_DOF] = gcam.reshape(-1)
    return Hcc, gc, Hcp_obs, Hpp, gp, nM


class _Schur:
    """Reduced camera system S = Hcc - Hcp Hpp^-1 Hpc and the products the solver needs, from the
    per-observation (camera, point) blocks (numba kernels over each point's observations)."""

    def __init__(self, p: BundleProblem, Hcc: np.ndarray, Hcp_obs: np.ndarray, Hpp_inv: np.ndarray,
                 layout: _Layout | None = None):
        self.p, self.Hcp_obs, self.Hpp_inv = p, Hcp_obs, np.ascontiguousarray(Hpp_inv)
        self.layout = lay = layout or _Layout.of(p)
        self.Y_obs, sub = _kernels().schur_products(Hcp_obs, self.Hpp_inv, lay.obs_cam, lay.obs_pt, lay.pt_ptr,
                                                    lay.pt_obs, p.n_cams)
        S = Hcc.copy()
        S[: sub.shape[0], : sub.shape[1]] -= sub
        self.S = S

    def reduced_gradient(self, gc: np.ndarray, gp: np.ndarray) -> np.ndarray:
        """gc - Hcp Hpp^-1 gp."""
        N = self.p.n_cams
        out = gc.copy()
        out[: N * CAM_DOF] -= _kernels().reduced_camera_gradient(self.Y_obs, gp, self.layout.obs_cam,
                                                                 self.layout.obs_pt, N).reshape(-1)
        return out

    def point_step(self, gp: np.ndarray, dcam: np.ndarray) -> np.ndarray:
        """dX_j = -Hpp_j^-1 (gp_j + Hpc_j dc)."""
        return _kernels().point_steps(self.Hcp_obs, self.Hpp_inv, gp, np.ascontiguousarray(dcam),
                                      self.layout.obs_cam, self.layout.obs_pt)


def _schur(p: BundleProblem, Hcc, Hcp_obs, Hpp_inv, layout: _Layout | None = None):
    """(S, _Schur) - kept for the covariance."""
    sc = _Schur(p, Hcc, Hcp_obs, Hpp_inv, layout)
    return sc.S, sc


def _apply_step(p: BundleProblem, dcam: np.ndarray, dM: np.ndarray | None, dpts: np.ndarray) -> None:
    p.R[:] = so3_exp(dcam[:, 0:3]) @ p.R
    p.t += dcam[:, 3:6]
    p.f *= np.exp(dcam[:, 6])
    p.c += dcam[:, 7:9]
    p.points += dpts
    if dM is not None and p.R_M is not None:
        p.R_M[:] = so3_exp(dM) @ p.R_M


def solve(p: BundleProblem, max_iterations: int = 50, tol: float = 1e-7, covariance: bool = False) -> BundleReport:
    """Levenberg-Marquardt; modifies `p` in place and returns a report."""
    N = p.n_cams
    free = _free_camera_mask(p)
    cost = total_cost(p)
    initial = cost
    lam = 1e-3
    it = 0
    layout = _Layout.of(p)
    for it in range(1, max_iterations + 1):
        Hcc, gc, Hcp_obs, Hpp, gp, nM = _normal_equations(p, layout)
        free_full = np.concatenate([free.reshape(-1), np.ones(nM, dtype=bool)])
        improved = False
        schur = None
        lam_pts = None
        for attempt in range(10):
            # the Schur complement is rebuilt only when the point damping is far from the current
            # lambda (every other rejection); camera damping always follows lambda
            if schur is None or lam > 60 * lam_pts:
                lam_pts = lam
                Hpp_d = Hpp + lam * (np.einsum("kii->ki", Hpp)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3))
                schur = _Schur(p, Hcc, Hcp_obs, _inv3(Hpp_d), layout)
                gred = schur.reduced_gradient(gc, gp)
            Sf = schur.S[np.ix_(free_full, free_full)]
            diag = np.diag(Sf).copy()
            Sf = Sf + lam * np.diag(np.maximum(diag, 1e-9)) + 1e-12 * np.eye(len(diag))
            try:
                dx_free = -np.linalg.solve(Sf, gred[free_full])
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dx = np.zeros(len(free_full))
            dx[free_full] = dx_free
            dcam = dx[: N * CAM_DOF].reshape(N, CAM_DOF)
            dM = dx[N * CAM_DOF :] if nM else None
            dpts = schur.point_step(gp, dcam)
            trial = p.copy()
            _apply_step(trial, dcam, dM, dpts)
            new_cost = total_cost(trial)
            if np.isfinite(new_cost) and new_cost < cost:
                rel = (cost - new_cost) / max(cost, 1e-12)
                _copy_state(p, trial)
                cost = new_cost
                lam = max(lam / 3, 1e-9)
                improved = True
                break
            lam *= 8
        if not improved or rel < tol:
            break
    report = _report(p, initial, cost, it)
    if covariance:
        report.intrinsics_cov = intrinsics_covariance(p, layout)
    return report


def _copy_state(dst: BundleProblem, src: BundleProblem) -> None:
    dst.R[:] = src.R
    dst.t[:] = src.t
    dst.f[:] = src.f
    dst.c[:] = src.c
    dst.points[:] = src.points
    if dst.R_M is not None:
        dst.R_M[:] = src.R_M


def reduced_information(p: BundleProblem, layout: _Layout | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(S, free): the undamped reduced camera system (Gauss-Newton information of the whitened,
    IRLS-weighted residuals with the points eliminated) over EVERY camera parameter (CAM_DOF per
    camera, then the Manhattan rotation's 3 when refined), and the mask of the free ones."""
    free = _free_camera_mask(p)
    layout = layout or _Layout.of(p)
    Hcc, gc, Hcp_obs, Hpp, gp, nM = _normal_equations(p, layout)
    Hpp_inv = _inv3(Hpp + 1e-9 * np.eye(3))
    S, _ = _schur(p, Hcc, Hcp_obs, Hpp_inv, layout)
    return S, np.concatenate([free.reshape(-1), np.ones(nM, dtype=bool)])


def scaled_eigh(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(d, evals, evecs, keep): the eigen-decomposition of the Jacobi-scaled S / (d d^T), d the
    square roots of S's diagonal, and the mask of the eigenvalues kept by a pseudo-inverse (above
    1e-10 of the largest). The scaling makes parameters of very different units (radians, pixels,
    log focal) and the scale gauge (one null direction) tractable. LinAlgError from eigh passes."""
    d = np.sqrt(np.clip(np.diag(S), 1e-150, 1e150))
    evals, evecs = np.linalg.eigh(S / np.outer(d, d))
    keep = evals > 1e-10 * max(float(evals.max()), 1e-300)
    return d, evals, evecs, keep


def parameter_covariance(p: BundleProblem, layout: _Layout | None = None, unidentified_as_inf: bool = False
                         ) -> np.ndarray:
    """Covariance of every camera parameter (per camera, CAM_DOF in the order rotation (the left
    increment w of R <- exp(w) R), translation, log f, cx, cy; then the Manhattan rotation's 3 when
    refined), from the undamped reduced system (points eliminated) with the residual variance
    estimated from the robust inliers, never below the stated sigmas; inf for fixed entries, all inf
    for a degenerate problem. The gauge left by the fixed pose (the scale) is removed by a
    pseudo-inverse, which leaves gauge-invariant quantities (rotations, intrinsics) exact.
    `unidentified_as_inf`: a null direction of the system other than the scale gauge (the data do
    not determine some combination of parameters) makes every parameter it involves inf instead of
    being projected out (which would understate their variance)."""
    S, free_full = reduced_information(p, layout)
    full = np.full((len(free_full), len(free_full)), np.inf)
    Sf = S[np.ix_(free_full, free_full)]
    if not np.all(np.isfinite(Sf)) or np.max(np.abs(np.diag(Sf)), initial=0.0) > 1e60:
        # a degenerate reconstruction (points at a camera centre, overflowing Jacobians): no covariance
        return full
    try:
        d, evals, evecs, keep = scaled_eigh(Sf)
    except np.linalg.LinAlgError:
        return full
    cov_f = (evecs[:, keep] / evals[keep]) @ evecs[:, keep].T / np.outer(d, d)
    unidentified = unidentified_parameters(p, free_full, d, evecs[:, ~keep]) if unidentified_as_inf else None
    r, _ = _point_terms(p)
    rn = np.linalg.norm(r, axis=1)
    inl = rn < 3 * p.robust_scale
    dof = max(1, 2 * int(inl.sum()) - int(free_full.sum()) - 3 * len(p.points))
    s2 = float(np.sum(rn[inl] ** 2) / dof) if inl.any() else 1.0
    s2 = max(s2, 1.0)  # never claim more precision than the stated sigmas (decisions rely on it)
    idx = np.flatnonzero(free_full)
    full[np.ix_(idx, idx)] = cov_f * s2
    if unidentified is not None and unidentified.any():
        bad = idx[unidentified]
        full[bad, :] = np.inf
        full[:, bad] = np.inf
    return full


def unidentified_parameters(p: BundleProblem, free_full: np.ndarray, d: np.ndarray, null: np.ndarray,
                            tol: float = 1e-3) -> np.ndarray:
    """Free parameters (in the order of the free ones) that a null direction of the Jacobi-scaled
    reduced system other than the scale gauge involves. The scale gauge (the world scaled about the
    fixed observed camera's centre C, the points with it) moves each translation along t_i + R_i C; in the
    scaled coordinates that direction is d * v."""
    if null.shape[1] == 0:
        return np.zeros(len(d), dtype=bool)
    fixed = np.flatnonzero(p.fixed_pose & np.isin(np.arange(p.n_cams), p.obs_cam))  # an observed anchor
    centre = -p.R[fixed[0]].T @ p.t[fixed[0]] if fixed.size else np.zeros(3)
    gauge = np.zeros(len(free_full))
    for i in range(p.n_cams):
        gauge[i * CAM_DOF + 3:i * CAM_DOF + 6] = p.t[i] + p.R[i] @ centre
    g = gauge[free_full] * d
    norm = np.linalg.norm(g)
    if norm > 0:
        g /= norm
        null = null - np.outer(g, g @ null)  # the null space less its scale-gauge component
    u, sv, _ = np.linalg.svd(null, full_matrices=False)
    extra = u[:, sv > 0.5]  # directions left after removing the gauge
    return (np.abs(extra) > tol).any(axis=1) if extra.size else np.zeros(len(d), dtype=bool)


def intrinsics_covariance(p: BundleProblem, layout: _Layout | None = None) -> np.ndarray:
    """(N, 3, 3) covariance of (log f, cx, cy) per camera (pixels for c), the intrinsics' blocks of
    `parameter_covariance`; inf for fixed entries."""
    N = p.n_cams
    free = _free_camera_mask(p)
    full = parameter_covariance(p, layout)
    out = np.full((N, 3, 3), np.inf)
    if not np.isfinite(full).any():
        return out
    for i in range(N):
        sl = slice(i * CAM_DOF + 6, i * CAM_DOF + 9)
        block = full[sl, sl].copy()
        # a free parameter with no variance left is a numerical artefact, not certainty
        diag = np.diag(block)
        bad = ~(np.isfinite(diag) & (diag > 0)) & free[i, 6:9]
        block[bad, :] = np.inf
        block[:, bad] = np.inf
        out[i] = block
    return out


def _report(p: BundleProblem, initial: float, final: float, iterations: int) -> BundleReport:
    r, _ = _point_terms(p)
    rn = np.linalg.norm(r, axis=1) * p.sigma_point
    inl = rn < 3 * p.robust_scale * p.sigma_point
    N = p.n_cams
    rms = np.full(N, np.nan)
    nobs = np.bincount(p.obs_cam, minlength=N)
    for i in range(N):
        sel = (p.obs_cam == i) & inl
        if sel.any():
            rms[i] = math.sqrt(float(np.mean(rn[sel] ** 2)))
    rms_point = math.sqrt(float(np.mean(rn[inl] ** 2))) if inl.any() else float("nan")
    rms_line = float("nan")
    nlines = np.zeros(N, dtype=int)
    if p.has_lines:
        sl = np.broadcast_to(np.asarray(p.sigma_line, dtype=np.float64), (len(p.seg),))
        rl = np.abs(_line_terms(p, False)) * sl
        li = rl < 3 * p.robust_scale * sl
        rms_line = math.sqrt(float(np.mean(rl[li] ** 2))) if li.any() else float("nan")
        nlines = np.bincount(p.seg_cam[li], minlength=N)
    return BundleReport(initial, final, iterations, rms_point, rms_line, rms, nobs, nlines)


def point_residuals_px(p: BundleProblem) -> np.ndarray:
    """(K,) reprojection error norms in pixels (inf for points behind the camera)."""
    r, z = _point_terms(p)
    out = np.linalg.norm(r, axis=1) * p.sigma_point
    out[z <= 0] = np.inf
    return out


def line_residuals_px(p: BundleProblem) -> np.ndarray:
    """(L,) end-point distances in pixels."""
    if not p.has_lines:
        return np.zeros(0)
    return np.abs(_line_terms(p, False)) * np.broadcast_to(np.asarray(p.sigma_line, dtype=np.float64), (len(p.seg),))
