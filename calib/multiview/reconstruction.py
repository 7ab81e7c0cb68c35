"""Incremental reconstruction of the multi-view self-calibration: the cameras-and-points state
(`Reconstruction`: triangulation, bundle-adjustment problems, outlier filtering), the initial pair,
PnP registration of the other views and the incremental loop from one start."""

from __future__ import annotations

import math

import numpy as np

from calib.bundle import BundleProblem, solve
from calib.geometry import camera_matrices, triangulate_linear
from calib.multiview.options import MultiViewOptions
from calib.multiview.prepare import Prepared
from calib.multiview.tracks import Tracks
from calib.twoview import Features, PairGeometry


class Reconstruction:
    def __init__(self, feats: list[Features], tracks: Tracks, f: np.ndarray, c: np.ndarray, opt: MultiViewOptions):
        n = len(feats)
        self.feats = feats
        self.tracks = tracks
        self.opt = opt
        self.f = f.astype(np.float64).copy()
        self.c = c.astype(np.float64).copy()
        self.c0 = c.astype(np.float64).copy()
        self.R = np.tile(np.eye(3), (n, 1, 1))
        self.t = np.zeros((n, 3))
        self.registered = np.zeros(n, dtype=bool)
        self.points = np.full((tracks.n_tracks, 3), np.nan)
        self.active = np.ones(len(tracks.obs_track), dtype=bool)
        self.uv = np.zeros((len(tracks.obs_track), 2))
        for k in range(len(tracks.obs_track)):
            self.uv[k] = feats[tracks.obs_img[k]].keypoints[tracks.obs_kp[k]]

    # triangulation of tracks seen by >= 2 registered images
    def triangulate(self, only_new: bool = True, threshold: float | None = None) -> int:
        thr = self.opt.reproj_threshold_px if threshold is None else threshold
        tr = self.tracks
        sel = self.registered[tr.obs_img] & self.active
        if only_new:
            sel &= np.isnan(self.points[tr.obs_track, 0])
        if not sel.any():
            return 0
        tid = tr.obs_track[sel]
        counts = np.bincount(tid, minlength=tr.n_tracks)
        cand = np.flatnonzero(counts >= 2)
        if len(cand) == 0:
            return 0
        obs_idx = np.flatnonzero(sel & np.isin(tr.obs_track, cand))
        order = np.argsort(tr.obs_track[obs_idx], kind="stable")
        obs_idx = obs_idx[order]
        t_of = tr.obs_track[obs_idx]
        # normalised rays
        cams = tr.obs_img[obs_idx]
        uv = self.uv[obs_idx]
        xn = np.column_stack([(uv[:, 0] - self.c[cams, 0]) / self.f[cams], (uv[:, 1] - self.c[cams, 1]) / self.f[cams]])
        P = np.concatenate([self.R[cams], self.t[cams][:, :, None]], axis=2)  # (k, 3, 4)
        uniq, start, cnt = np.unique(t_of, return_index=True, return_counts=True)
        added = 0
        for length in np.unique(cnt):
            grp = np.flatnonzero(cnt == length)
            idx = start[grp][:, None] + np.arange(length)[None, :]
            Xh = triangulate_linear(xn[idx], P[idx])
            ok = np.abs(Xh[:, 3]) > 1e-12
            X = Xh[:, :3] / np.where(ok, Xh[:, 3], 1.0)[:, None]
            # checks: depth, reprojection, triangulation angle
            Xc = np.einsum("tlij,tj->tli", self.R[cams[idx]], X) + self.t[cams[idx]]
            z = Xc[..., 2]
            proj = Xc[..., :2] / np.where(z > 1e-12, z, 1e-12)[..., None]
            proj = proj * self.f[cams[idx]][..., None] + self.c[cams[idx]]
            err = np.linalg.norm(proj - uv[idx], axis=2)
            centres = -np.einsum("tlji,tlj->tli", self.R[cams[idx]], self.t[cams[idx]])
            rays = X[:, None, :] - centres
            rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
            cosmat = np.einsum("tai,tbi->tab", rays, rays)
            max_angle = np.degrees(np.arccos(np.clip(cosmat.min(axis=(1, 2)), -1, 1)))
            good = (
                ok
                & np.all(z > 0, axis=1)
                & np.all(err < thr, axis=1)
                & (max_angle >= self.opt.min_tri_angle_deg)
            )
            self.points[uniq[grp[good]]] = X[good]
            added += int(good.sum())
        return added

    def ba_problem(self, refine_c: np.ndarray, refine_f: np.ndarray, reference: int, rng,
                   max_points: int | None = None) -> tuple[BundleProblem, np.ndarray, np.ndarray]:
        max_points = self.opt.max_ba_points if max_points is None else max_points
        tr = self.tracks
        regs = np.flatnonzero(self.registered)
        cam_index = -np.ones(len(self.f), dtype=int)
        cam_index[regs] = np.arange(len(regs))
        valid_pt = ~np.isnan(self.points[:, 0])
        sel = self.registered[tr.obs_img] & self.active & valid_pt[tr.obs_track]
        tids = np.unique(tr.obs_track[sel])
        if len(tids) > max_points:
            counts = np.bincount(tr.obs_track[sel], minlength=tr.n_tracks)[tids]
            # prefer long tracks; random among equals
            key = counts + rng.random(len(tids))
            tids = np.sort(tids[np.argsort(-key)[:max_points]])
        pt_index = -np.ones(tr.n_tracks, dtype=int)
        pt_index[tids] = np.arange(len(tids))
        sel &= pt_index[tr.obs_track] >= 0
        obs = np.flatnonzero(sel)
        prob = BundleProblem(
            R=self.R[regs].copy(),
            t=self.t[regs].copy(),
            f=self.f[regs].copy(),
            c=self.c[regs].copy(),
            points=self.points[tids].copy(),
            obs_cam=cam_index[tr.obs_img[obs]],
            obs_pt=pt_index[tr.obs_track[obs]],
            obs_uv=self.uv[obs],
            refine_f=refine_f[regs].copy(),
            refine_c=refine_c[regs].copy(),
            fixed_pose=regs == reference,
        )
        long_side = np.array([max(self.feats[i].width, self.feats[i].height) for i in regs], dtype=np.float64)
        prob.pp_prior = self.c0[regs].copy()
        prob.pp_prior_sigma = self.opt.pp_prior_sigma * long_side
        return prob, regs, tids

    def store(self, prob: BundleProblem, regs: np.ndarray, tids: np.ndarray) -> None:
        self.R[regs] = prob.R
        self.t[regs] = prob.t
        self.f[regs] = prob.f
        self.c[regs] = prob.c
        self.points[tids] = prob.points

    def snapshot(self) -> tuple[np.ndarray, ...]:
        """Copy of the mutable state (cameras, points, active observations)."""
        return tuple(a.copy() for a in (self.f, self.c, self.R, self.t, self.points, self.active))

    def restore(self, state: tuple[np.ndarray, ...]) -> None:
        self.f, self.c, self.R, self.t, self.points, self.active = (a.copy() for a in state)

    def retriangulate_all(self) -> None:
        """Triangulate every track again from the refined cameras (drops the worse ones)."""
        self.points[:] = np.nan
        self.active[:] = True
        self.triangulate(only_new=False)
        self.filter_outliers()

    def filter_outliers(self, threshold: float | None = None) -> None:
        thr = self.opt.reproj_threshold_px if threshold is None else threshold
        tr = self.tracks
        valid = ~np.isnan(self.points[tr.obs_track, 0]) & self.registered[tr.obs_img]
        idx = np.flatnonzero(valid & self.active)
        X = self.points[tr.obs_track[idx]]
        cams = tr.obs_img[idx]
        Xc = np.einsum("kij,kj->ki", self.R[cams], X) + self.t[cams]
        z = Xc[:, 2]
        proj = Xc[:, :2] / np.where(z > 1e-12, z, 1e-12)[:, None] * self.f[cams][:, None] + self.c[cams]
        err = np.linalg.norm(proj - self.uv[idx], axis=1)
        bad = (z <= 0) | (err > thr)
        self.active[idx[bad]] = False
        sel = self.active & valid
        counts = np.bincount(tr.obs_track[sel], minlength=tr.n_tracks)
        self.points[counts < 2] = np.nan


def initial_pair(pairs: list[PairGeometry], feats: list[Features], f: np.ndarray, c: np.ndarray):
    import cv2

    best = None
    for pg in sorted(pairs, key=lambda p: -p.n_inliers)[:8]:
        K1, K2 = camera_matrices(f[pg.i], c[pg.i]), camera_matrices(f[pg.j], c[pg.j])
        E = K2.T @ pg.F @ K1
        x1 = feats[pg.i].keypoints[pg.matches[:, 0]]
        x2 = feats[pg.j].keypoints[pg.matches[:, 1]]
        n1 = cv2.undistortPoints(x1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
        n2 = cv2.undistortPoints(x2.reshape(-1, 1, 2), K2, None).reshape(-1, 2)
        _, R, t, mask = cv2.recoverPose(E, n1, n2, np.eye(3))
        good = mask.ravel() > 0
        if good.sum() < 20:
            continue
        P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
        P2 = np.hstack([R, t])
        Xh = cv2.triangulatePoints(P1, P2, n1[good].T, n2[good].T)
        X = (Xh[:3] / Xh[3]).T
        c2 = (-R.T @ t).ravel()
        a = X / np.linalg.norm(X, axis=1, keepdims=True)
        b = X - c2
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        angle = np.degrees(np.median(np.arccos(np.clip((a * b).sum(axis=1), -1, 1))))
        score = good.sum() * min(1.0, angle / 4.0) * (1.0 - 0.5 * pg.h_ratio)
        if best is None or score > best[0]:
            best = (score, pg, R, t.ravel())
    return best


def register_view(rec: Reconstruction, img: int, f_reliable: bool) -> bool:
    """PnP (EPnP in RANSAC) for image `img` from its tracks with 3D points; scans the focal when
    it is not reliable."""
    import cv2

    tr = rec.tracks
    sel = (tr.obs_img == img) & ~np.isnan(rec.points[tr.obs_track, 0])
    idx = np.flatnonzero(sel)
    if len(idx) < 12:
        return False
    X = rec.points[tr.obs_track[idx]]
    uv = rec.uv[idx]
    factors = [1.0] if f_reliable else list(np.geomspace(0.4, 2.5, 13))
    best = None
    for k in factors:
        f = rec.f[img] * k
        K = camera_matrices(f, rec.c[img])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, uv, K, None, iterationsCount=2000,
            reprojectionError=rec.opt.loose_threshold_factor * rec.opt.reproj_threshold_px,
            confidence=0.9999, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < 12:
            continue
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
        n_inl = len(inl)
        if best is None or n_inl > best[0] * 1.02:
            best = (n_inl, f, rvec, tvec)
    if best is None:
        return False
    _, f, rvec, tvec = best
    rec.f[img] = f
    rec.R[img] = cv2.Rodrigues(rvec)[0]
    rec.t[img] = tvec.ravel()
    rec.registered[img] = True
    return True


def reconstruct_incremental(prep: Prepared, f: np.ndarray, c: np.ndarray, has_f: np.ndarray, opt: MultiViewOptions,
                 rng: np.random.Generator) -> tuple[Reconstruction | None, int, dict[int, str]]:
    """Incremental reconstruction from the given starting intrinsics -> (rec, reference, reasons)."""
    n = prep.n
    unconstrained = dict(prep.unconstrained)
    rec = Reconstruction(prep.feats, prep.tracks, f, prep.c0, opt)
    rec.c[:] = c
    init = initial_pair(prep.pairs, prep.feats, rec.f, rec.c)
    if init is None:
        for k in range(n):
            unconstrained.setdefault(k, "no image pair with enough parallax for a reconstruction")
        return None, -1, unconstrained
    _, pg0, R01, t01 = init
    reference = pg0.i
    rec.registered[[pg0.i, pg0.j]] = True
    rec.R[pg0.j], rec.t[pg0.j] = R01, t01
    loose = opt.loose_threshold_factor * opt.reproj_threshold_px
    # the first pair's pose comes from E = K2^T F K1 with approximate intrinsics: triangulate
    # without a reprojection test, let the bundle adjustment make the pair consistent, then filter
    rec.triangulate(threshold=math.inf)
    refine_f = ~prep.known_mask
    # principal points are free (with the weak prior) during the reconstruction: a crop's
    # off-centre principal point otherwise leaves tens of pixels of systematic residual
    sfm_c = ~prep.known_mask if opt.estimate_principal_point is not False else np.zeros(n, dtype=bool)

    def bundle(iterations: int = 15, tol: float = 1e-5) -> None:
        prob, regs, tids = rec.ba_problem(sfm_c, refine_f, reference, rng, opt.max_sfm_points)
        if len(tids) < 8:
            return
        solve(prob, max_iterations=iterations, tol=tol)
        rec.store(prob, regs, tids)

    bundle()
    rec.filter_outliers(loose)
    bundle()
    rec.filter_outliers()
    tracks = prep.tracks
    while True:
        cands = [k for k in range(n) if not rec.registered[k] and prep.connected[k] and k not in unconstrained]
        if not cands:
            break
        valid = ~np.isnan(rec.points[tracks.obs_track, 0])
        counts = {k: int(np.sum(valid & (tracks.obs_img == k))) for k in cands}
        k = max(cands, key=lambda x: counts[x])
        if counts[k] < 12:
            for x in cands:
                if counts[x] < 12:
                    unconstrained[x] = "too few matches with the reconstructed images to register it"
            continue
        if not register_view(rec, k, bool(has_f[k])):
            unconstrained[k] = "could not be registered (PnP failed)"
            continue
        rec.triangulate(threshold=loose)
        bundle()
        rec.filter_outliers(loose / 2)
        bundle()
        rec.filter_outliers()
        rec.triangulate()
    rec.retriangulate_all()
    bundle(40, 1e-6)
    rec.filter_outliers()
    if int(np.sum(~np.isnan(rec.points[:, 0]))) < 8:
        for k in range(n):
            unconstrained.setdefault(k, "the reconstruction failed (too few consistent 3D points)")
        return None, reference, unconstrained
    return rec, reference, unconstrained
