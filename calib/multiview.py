"""Multi-view self-calibration: every image of an overlapping set gets its own focal length (zoom)
and, where the data demand it, its own principal point (cropped photos).

Pipeline (at a working resolution, long side <= `max_side`; results scaled back exactly):
1. SIFT features (RootSIFT) and mutual ratio-test matches for every pair; fundamental matrices by
   MAGSAC++; pairs a homography explains (planar scene, pure rotation) give no focal.
2. Starting intrinsics, two hypotheses: (a) Bougnoux's closed-form focal pair per fundamental
   matrix with centred principal points, a robust consensus per image (weighted median of
   log f) refined by the Mendonça-Cipolla cost over the view graph; (b) `calib.selfcal`: focal
   lengths *and* principal points from the fundamental matrices together with each image's
   orthogonal vanishing points (needed when crops move the principal point far from the centre,
   where (a) is badly biased). When (a) and (b) agree, only one is reconstructed.
3. Per hypothesis: incremental reconstruction (relative pose of the best pair, EPnP for the
   others, multi-view triangulation) with bundle adjustment of one camera per image
   (`calib.bundle`; principal points free under a weak prior during this stage).
4. Where the scene is man-made, the images' line segments are tied to three orthogonal world
   directions shared by all views and the bundle adjustment frees every principal point. The set
   keeps its estimated principal points only when at least one image rejects the centre (Wald
   test on the covariance) by more than `pp_min_offset` of the image, and each image keeps it
   only if it is bounded (sigma < `pp_max_sigma`); otherwise all stay at the centre. Deciding
   for the set avoids the common-mode bias a partial reset causes. The final focal lengths
   come from the point reprojections with those principal points held. The winning start's
   estimated principal points must then also explain the tracks alone better than the same start
   with every principal point at the centre (a model comparison that catches line terms which
   slide all principal points and focal lengths together); otherwise the centred model is used.
5. The hypothesis that explains the data best (truncated reprojection + line error over the same
   tracks and segments) wins.

Images that share too few verified matches, are blank, only appear in homography pairs, cannot be
registered, or whose focal stays unconstrained (sigma > `max_focal_sigma`) are reported in
`unconstrained` with the reason; their intrinsics are None.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from calib.bundle import BundleProblem, solve
from calib.camera import Intrinsics
from calib.image_io import working_gray
from calib.twoview import DescriptorIndex, Features, PairGeometry, bougnoux_focals, essential_cost, extract_features, verify_pair

logger = logging.getLogger(__name__)


@dataclass
class MultiViewOptions:
    """Settings of `calibrate_multiview` (pixel thresholds at the working resolution)."""

    max_side: int = 1600
    max_features: int = 4000
    ratio: float = 0.8
    f_threshold_px: float = 1.0
    min_pair_inliers: int = 40
    min_features: int = 60
    max_h_ratio: float = 0.9  # pairs a homography explains this well give no focal
    max_set_h_ratio: float = 0.85  # ... and a set whose median pair does is planar / a rotation
    reproj_threshold_px: float = 3.0
    min_tri_angle_deg: float = 1.5
    max_ba_points: int = 4000  # final bundle adjustments
    max_sfm_points: int = 2000  # bundle adjustments during the incremental reconstruction
    use_lines: bool = True
    estimate_principal_point: bool | None = None  # None: decide per image (Wald test)
    pp_max_sigma: float = 0.1  # principal point kept only if its sigma < this x long side
    pp_min_views: int = 4  # fewer registered views: principal points stay at the centre (4 is the minimal
    # count for self-calibrating per-image focal lengths and principal points from points alone)
    pp_min_offset: float = 0.02  # ... and only if it lies this far (x long side) from the centre
    pp_test_chi2: float = 13.8  # chi-square(2) at 0.999: the centre is rejected above this
    pp_points_check: bool = True  # estimated principal points must also explain the tracks better
    pp_points_chi2_per_image: float = 13.8  # ... by this many sigma^2 per freed image
    min_line_segments: int = 20  # per image, for the Manhattan terms
    loose_assign_deg: float = 40.0  # first Manhattan assignment: candidate-to-axis angle
    vp_sigma_rad: float = 0.001  # precision floor of one image's vanishing direction (correlated errors)
    selfcal_starts: int = 8
    manhattan_axes: int = 3
    max_focal_sigma: float = 0.15  # images whose focal sigma exceeds this are reported unconstrained
    focal_from_points: bool = True  # final focal lengths from points only, principal points held  # random starts of the epipolar + Manhattan initialisation
    pp_prior_sigma: float = 0.25  # weak Gaussian prior of the principal point at the centre (x long side)
    loose_threshold_factor: float = 8.0  # first triangulation / PnP before any bundle adjustment
    seed: int = 0


@dataclass
class MultiViewResult:
    """Per-image outcome (lists indexed like the input images).

    intrinsics: in each input image's own pixel frame, None where not constrained.
    focal_sigma_rel: 1-sigma relative focal uncertainty from the bundle adjustment.
    pp_sigma_px: 1-sigma principal-point uncertainty (input pixels), inf where kept at the centre.
    pair_focals: Bougnoux estimates (input pixels) from each pair the image is part of.
    unconstrained: {index: reason}.
    """

    intrinsics: list[Intrinsics | None]
    confidence: list[float]
    principal_point_estimated: list[bool]
    focal_sigma_rel: list[float]
    pp_sigma_px: list[float]
    pair_focals: list[list[float]]
    unconstrained: dict[int, str]
    cam_from_world: list[np.ndarray | None]
    stats: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        def fin(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "intrinsics": [None if k is None else k.to_dict() for k in self.intrinsics],
            "confidence": list(self.confidence),
            "principal_point_estimated": list(self.principal_point_estimated),
            "focal_sigma_rel": [fin(x) for x in self.focal_sigma_rel],
            "pp_sigma_px": [fin(x) for x in self.pp_sigma_px],
            "pair_focals": self.pair_focals,
            "unconstrained": {str(k): v for k, v in self.unconstrained.items()},
            "stats": self.stats,
        }


# --- helpers -------------------------------------------------------------------------------------
def _K(f: float, c: np.ndarray) -> np.ndarray:
    return np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    v, w = values[order], weights[order]
    cw = np.cumsum(w)
    return float(v[np.searchsorted(cw, 0.5 * cw[-1])])


def _consensus_focals(
    n: int, pairs: list[PairGeometry], f_default: np.ndarray, known: np.ndarray, c0: np.ndarray, max_h: float
) -> tuple[np.ndarray, np.ndarray, list[list[float]]]:
    """Per-image focal from the pairs' Bougnoux estimates (weighted median of log f), refined by the
    essential-matrix cost over the view graph. Returns (focals, has_estimate, estimates per image)."""
    from scipy.optimize import least_squares

    est: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    for pg in pairs:
        if pg.h_ratio > max_h:
            continue
        w = pg.n_inliers * max(1e-3, 1.0 - pg.h_ratio)
        for idx, fval in ((pg.i, pg.focal_i), (pg.j, pg.focal_j)):
            if fval is not None:
                est[idx].append((fval, w))
    f = f_default.copy()
    has = np.zeros(n, dtype=bool)
    for k in range(n):
        if known[k]:
            has[k] = True
            continue
        if est[k]:
            vals = np.log([e[0] for e in est[k]])
            wts = np.array([e[1] for e in est[k]])
            f[k] = math.exp(_weighted_median(vals, wts))
            has[k] = True
    usable = [pg for pg in pairs if pg.h_ratio <= max_h]
    free = np.flatnonzero(~known & has)
    if len(free) and usable:

        def fun(x: np.ndarray) -> np.ndarray:
            ff = f.copy()
            ff[free] = np.exp(x)
            out = []
            for pg in usable:
                w = math.sqrt(pg.n_inliers / 100.0)
                out.append(w * essential_cost(pg.F, _K(ff[pg.i], c0[pg.i]), _K(ff[pg.j], c0[pg.j])))
            return np.asarray(out)

        res = least_squares(fun, np.log(f[free]), loss="cauchy", f_scale=0.05, max_nfev=200)
        refined = np.exp(res.x)
        # keep the refinement only where it stays near the closed-form consensus (factor 1.5)
        ok = np.abs(np.log(refined / f[free])) < math.log(1.5)
        f[free[ok]] = refined[ok]
    pair_est = [[e[0] for e in est[k]] for k in range(n)]
    return f, has, pair_est


class _Tracks:
    """Feature tracks from pairwise inlier matches (union-find); tracks that visit an image twice
    are dropped."""

    def __init__(self, n_kp: list[int], pairs: list[PairGeometry]):
        offsets = np.concatenate([[0], np.cumsum(n_kp)])
        parent = np.arange(offsets[-1])

        def find(a: int) -> int:
            root = a
            while parent[root] != root:
                root = parent[root]
            while parent[a] != root:
                parent[a], a = root, parent[a]
            return root

        for pg in pairs:
            for a, b in pg.matches:
                ra, rb = find(offsets[pg.i] + a), find(offsets[pg.j] + b)
                if ra != rb:
                    parent[ra] = rb
        used = np.zeros(offsets[-1], dtype=bool)
        for pg in pairs:
            used[offsets[pg.i] + pg.matches[:, 0]] = True
            used[offsets[pg.j] + pg.matches[:, 1]] = True
        nodes = np.flatnonzero(used)
        roots = np.array([find(int(x)) for x in nodes])
        img = np.searchsorted(offsets, nodes, side="right") - 1
        kp = nodes - offsets[img]
        order = np.lexsort((img, roots))
        roots, img, kp = roots[order], img[order], kp[order]
        _, start, count = np.unique(roots, return_index=True, return_counts=True)
        obs_track, obs_img, obs_kp = [], [], []
        t = 0
        for s, c in zip(start, count):
            ims = img[s : s + c]
            if c < 2 or len(np.unique(ims)) != c:
                continue
            obs_track.append(np.full(c, t))
            obs_img.append(ims)
            obs_kp.append(kp[s : s + c])
            t += 1
        self.n_tracks = t
        self.obs_track = np.concatenate(obs_track) if obs_track else np.zeros(0, int)
        self.obs_img = np.concatenate(obs_img) if obs_img else np.zeros(0, int)
        self.obs_kp = np.concatenate(obs_kp) if obs_kp else np.zeros(0, int)


# --- reconstruction ------------------------------------------------------------------------------
class _Reconstruction:
    def __init__(self, feats: list[Features], tracks: _Tracks, f: np.ndarray, c: np.ndarray, opt: MultiViewOptions):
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
        rows1 = xn[:, 0:1] * P[:, 2] - P[:, 0]
        rows2 = xn[:, 1:2] * P[:, 2] - P[:, 1]
        uniq, start, cnt = np.unique(t_of, return_index=True, return_counts=True)
        added = 0
        for length in np.unique(cnt):
            grp = np.flatnonzero(cnt == length)
            idx = start[grp][:, None] + np.arange(length)[None, :]
            A = np.concatenate([rows1[idx], rows2[idx]], axis=1)  # (T, 2L, 4)
            _, _, Vt = np.linalg.svd(A)
            Xh = Vt[:, -1]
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

    def _ba_problem(self, refine_c: np.ndarray, refine_f: np.ndarray, reference: int, rng,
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

    def _store(self, prob: BundleProblem, regs: np.ndarray, tids: np.ndarray) -> None:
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


def _initial_pair(pairs: list[PairGeometry], feats: list[Features], f: np.ndarray, c: np.ndarray):
    import cv2

    best = None
    for pg in sorted(pairs, key=lambda p: -p.n_inliers)[:8]:
        K1, K2 = _K(f[pg.i], c[pg.i]), _K(f[pg.j], c[pg.j])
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


def _register(rec: _Reconstruction, img: int, f_reliable: bool) -> bool:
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
        K = _K(f, rec.c[img])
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


# --- Manhattan frame from line segments ----------------------------------------------------------
def _manhattan_frame(rec: _Reconstruction, lines: dict[int, "VanishingResult"]) -> np.ndarray | None:
    """World directions of the vanishing-point candidates of all registered images, clustered on
    the sphere; the strongest orthogonal pair (within 6 deg) defines world_from_manhattan
    (columns = axes)."""
    dirs, wts = [], []
    for i, vr in lines.items():
        if not rec.registered[i]:
            continue
        total = sum(float(m.sum()) for _, m in vr.candidates) or 1.0
        Kinv = np.linalg.inv(_K(rec.f[i], rec.c[i]))
        for v, m in vr.candidates:
            d = rec.R[i].T @ (Kinv @ v)
            dirs.append(d / np.linalg.norm(d))
            wts.append(float(m.sum()) / total)
    if len(dirs) < 2:
        return None
    order = np.argsort(-np.asarray(wts))
    clusters: list[list[Any]] = []  # [weighted sum of directions, weight]
    cos_join = math.cos(math.radians(4.0))
    for k in order:
        d, w = dirs[k], wts[k]
        for cl in clusters:
            mean = cl[0] / np.linalg.norm(cl[0])
            dot = float(mean @ d)
            if abs(dot) > cos_join:
                cl[0] = cl[0] + w * (d if dot > 0 else -d)
                cl[1] += w
                break
        else:
            clusters.append([w * d, w])
    axes = [(cl[0] / np.linalg.norm(cl[0]), cl[1]) for cl in clusters]
    best = None
    sin_orth = math.sin(math.radians(6.0))
    for a in range(len(axes)):
        for b in range(a + 1, len(axes)):
            if abs(float(axes[a][0] @ axes[b][0])) < sin_orth:
                score = axes[a][1] + axes[b][1]
                if best is None or score > best[0]:
                    best = (score, a, b)
    if best is None:
        return None
    u = axes[best[1]][0]
    v = axes[best[2]][0]
    v = v - (u @ v) * u
    v /= np.linalg.norm(v)
    return np.column_stack([u, v, np.cross(u, v)])


def _assign_segments(
    R_cam: np.ndarray, f: float, c: np.ndarray, R_M: np.ndarray, vr: "VanishingResult", angle_deg: float,
    loose: bool, loose_deg: float = 40.0,
) -> np.ndarray:
    """Manhattan axis (0..2) or -1 for each segment of one image. `loose`: match whole
    vanishing-point candidates to the predicted axes (within `loose_deg`, one candidate per axis);
    else test each segment against the predicted vanishing points (within `angle_deg`)."""
    from calib.vanishing import _segment_geometry, _sin_angle

    K = _K(f, c)
    axes_cam = R_cam @ R_M  # columns: Manhattan axes in the camera frame
    seg = vr.segments
    out = -np.ones(0 if seg is None else len(seg), dtype=int)
    if seg is None or len(seg) == 0:
        return out
    if loose:
        Kinv = np.linalg.inv(K)
        taken: dict[int, float] = {}
        for v, m in vr.candidates:
            u = Kinv @ v
            u /= np.linalg.norm(u)
            cosang = np.abs(u @ axes_cam)
            k = int(np.argmax(cosang))
            ang = math.degrees(math.acos(min(1.0, float(cosang[k]))))
            if ang < loose_deg and (k not in taken or taken[k] > ang):
                out[out == k] = -1
                out[m] = k
                taken[k] = ang
        return out
    _, mid, direction, _ = _segment_geometry(seg)
    vps = (K @ axes_cam).T
    sin = _sin_angle(vps, mid, direction)
    best = np.argmin(sin, axis=0)
    ok = sin[best, np.arange(sin.shape[1])] < math.sin(math.radians(angle_deg))
    out[ok] = best[ok]
    return out


# --- stages --------------------------------------------------------------------------------------
@dataclass
class _Prepared:
    """Everything computed once per image set, before any hypothesis."""

    n: int
    grays: list[np.ndarray]
    sizes: list[tuple[int, int]]  # input (W, H)
    work: list[tuple[int, int]]  # working (w, h)
    scale: np.ndarray  # working / input
    c0: np.ndarray  # (n, 2) principal point prior (centre, or the known one), working pixels
    known_mask: np.ndarray
    f_known: np.ndarray
    feats: list[Features]
    pairs: list[PairGeometry]
    connected: np.ndarray
    unconstrained: dict[int, str]
    vanishing: dict[int, Any]
    tracks: _Tracks | None = None
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class _Hypothesis:
    name: str
    rec: _Reconstruction
    reference: int
    pp_free: np.ndarray
    R_M: np.ndarray | None
    report: Any
    regs: np.ndarray
    unconstrained: dict[int, str]
    score: float = math.inf
    pp_check: dict[str, Any] | None = None  # the tracks-only model comparison, when it ran


def _prepare(images: Sequence[Any], opt: MultiViewOptions, known: dict[int, Intrinsics]) -> _Prepared:
    from calib.vanishing import VanishingOptions, _calibrate_gray

    t0 = time.perf_counter()
    n = len(images)
    grays, sizes = [], []
    for img in images:
        g, W, H = working_gray(img, opt.max_side)
        grays.append(g)
        sizes.append((W, H))
    work = [(g.shape[1], g.shape[0]) for g in grays]
    scale = np.array([w / W for (w, _), (W, _) in zip(work, sizes)])
    c0 = np.array([[(w - 1) / 2, (h - 1) / 2] for w, h in work], dtype=np.float64)
    known_mask = np.zeros(n, dtype=bool)
    f_known = np.array([1.2 * max(w, h) for w, h in work], dtype=np.float64)
    for k, cam in known.items():
        kc = cam.resized_to(*work[k])
        known_mask[k] = True
        f_known[k] = 0.5 * (kc.fx + kc.fy)
        c0[k] = (kc.cx, kc.cy)
    unconstrained: dict[int, str] = {}
    feats = [extract_features(g, opt.max_features) for g in grays]
    t1 = time.perf_counter()
    for k, ft in enumerate(feats):
        if len(ft) < opt.min_features:
            unconstrained[k] = f"only {len(ft)} features (blank or featureless image)"
    pairs: list[PairGeometry] = []
    indices = [DescriptorIndex(ft) if k not in unconstrained else None for k, ft in enumerate(feats)]
    for i in range(n):
        for j in range(i + 1, n):
            if i in unconstrained or j in unconstrained:
                continue
            pg = verify_pair(i, j, feats[i], feats[j], opt.ratio, opt.f_threshold_px, opt.min_pair_inliers, opt.seed,
                             indices[i], indices[j])
            if pg is None:
                continue
            pg.focal_i, pg.focal_j = bougnoux_focals(pg.F, tuple(c0[i]), tuple(c0[j]))
            pairs.append(pg)
    t2 = time.perf_counter()
    connected = np.zeros(n, dtype=bool)
    general = np.zeros(n, dtype=bool)  # part of at least one pair that is not a homography
    for pg in pairs:
        connected[pg.i] = connected[pg.j] = True
        if pg.h_ratio <= opt.max_h_ratio:
            general[pg.i] = general[pg.j] = True
    for k in range(n):
        if k in unconstrained:
            continue
        if not connected[k]:
            unconstrained[k] = f"shares fewer than {opt.min_pair_inliers} verified matches with every other image"
        elif not general[k]:
            unconstrained[k] = ("every image pair it is part of is explained by one homography (a planar scene or "
                                "a pure rotation): multi-view self-calibration is degenerate")
    if pairs and float(np.median([pg.h_ratio for pg in pairs])) > opt.max_set_h_ratio:
        share = float(np.median([pg.h_ratio for pg in pairs]))
        for k in range(n):
            if connected[k]:
                unconstrained[k] = (
                    f"the image pairs are explained by homographies (median {100 * share:.0f}% of the matches): "
                    "a planar scene (a calibration board: use the pattern method) or a pure rotation; "
                    "multi-view self-calibration is degenerate")
    pairs = [pg for pg in pairs if pg.i not in unconstrained and pg.j not in unconstrained]
    connected &= np.array([k not in unconstrained for k in range(n)])
    vanishing: dict[int, Any] = {}
    if opt.use_lines and opt.estimate_principal_point is not False:
        for k in range(n):
            if connected[k] and not known_mask[k]:
                vanishing[k] = _calibrate_gray(grays[k], VanishingOptions(), None)
            elif connected[k]:
                vanishing[k] = _calibrate_gray(grays[k], VanishingOptions(), False)
    t3 = time.perf_counter()
    prep = _Prepared(n, grays, sizes, work, scale, c0, known_mask, f_known, feats, pairs, connected,
                     unconstrained, vanishing)
    prep.timings = {"features": t1 - t0, "matching": t2 - t1, "lines": t3 - t2}
    if pairs:
        prep.tracks = _Tracks([len(ft) for ft in feats], pairs)
    return prep


def _initial_hypotheses(prep: _Prepared, opt: MultiViewOptions) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, f, c, focal reliable) starting points: Bougnoux consensus with centred principal
    points, and the joint epipolar + Manhattan self-calibration where vanishing points exist."""
    f0, has_f, _ = _consensus_focals(prep.n, prep.pairs, prep.f_known, prep.known_mask, prep.c0, opt.max_h_ratio)
    out = [("bougnoux", f0, prep.c0.copy(), has_f)]
    if opt.estimate_principal_point is False or not opt.use_lines:
        return out
    from calib.selfcal import ViewLines, initial_intrinsics

    lines = {k: ViewLines(vr.free_vanishing_points) for k, vr in prep.vanishing.items()
             if vr.intrinsics is not None and len(vr.free_vanishing_points) >= 2}
    if len(lines) < 1:
        return out
    f_start = f0.copy()
    for k, vr in prep.vanishing.items():
        if vr.intrinsics is not None and not prep.known_mask[k] and not has_f[k]:
            f_start[k] = vr.intrinsics.fx
    # the strongest pairs of every image (at most 4 each) keep the cost linear in the image count
    chosen: set[int] = set()
    for k in range(prep.n):
        mine = sorted((q for q, pg in enumerate(prep.pairs) if k in (pg.i, pg.j)), key=lambda q: -prep.pairs[q].n_inliers)
        chosen.update(mine[:4])
    sc_pairs = [prep.pairs[q] for q in sorted(chosen)]
    sc = initial_intrinsics(
        prep.work, [(pg.i, pg.j, pg.F, pg.n_inliers) for pg in sc_pairs], lines, f_start,
        fixed=prep.known_mask, c_fixed=prep.c0, n_random_starts=opt.selfcal_starts, seed=opt.seed,
    )
    if sc is None:
        return out
    long_side = np.array([max(w, h) for w, h in prep.work], dtype=np.float64)
    agree = (np.max(np.abs(np.log(sc.f / f0)[has_f])) if has_f.any() else np.inf) < 0.05 and np.max(
        np.linalg.norm(sc.c - prep.c0, axis=1) / long_side) < 0.05
    manhattan = ("manhattan", sc.f, sc.c, np.ones(prep.n, dtype=bool))
    # both starts describe the same cameras: one reconstruction suffices
    return [manhattan] if agree else out + [manhattan]


def _reconstruct(prep: _Prepared, f: np.ndarray, c: np.ndarray, has_f: np.ndarray, opt: MultiViewOptions,
                 rng: np.random.Generator) -> tuple[_Reconstruction | None, int, dict[int, str]]:
    """Incremental reconstruction from the given starting intrinsics -> (rec, reference, reasons)."""
    n = prep.n
    unconstrained = dict(prep.unconstrained)
    rec = _Reconstruction(prep.feats, prep.tracks, f, prep.c0, opt)
    rec.c[:] = c
    init = _initial_pair(prep.pairs, prep.feats, rec.f, rec.c)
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
        prob, regs, tids = rec._ba_problem(sfm_c, refine_f, reference, rng, opt.max_sfm_points)
        if len(tids) < 8:
            return
        solve(prob, max_iterations=iterations, tol=tol)
        rec._store(prob, regs, tids)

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
        if not _register(rec, k, bool(has_f[k])):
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


def _line_sigmas(seg: np.ndarray, cams: np.ndarray, axes: np.ndarray, base: float, vp_sigma: float) -> np.ndarray:
    """Per-segment sigma (px): `base` inflated per (image, axis) group so that a group never
    claims a vanishing direction more precisely than `vp_sigma` (radians) - the errors of one
    group's segments are correlated (masonry, slightly non-orthogonal structures)."""
    half = 0.5 * np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    out = np.full(len(seg), base)
    for key in set(zip(cams.tolist(), axes.tolist())):
        sel = (cams == key[0]) & (axes == key[1])
        n_g = int(sel.sum())
        sigma_theta = base / max(float(np.median(half[sel])), 1.0)
        out[sel] = base * math.sqrt(1.0 + n_g * (vp_sigma / sigma_theta) ** 2)
    return out


def _refine(prep: _Prepared, rec: _Reconstruction, reference: int, opt: MultiViewOptions,
            rng: np.random.Generator) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray | None]:
    """Final bundle adjustment: principal points free where allowed, Manhattan line terms where
    available; principal points the data do not pin down are reset to the prior (centre).
    Returns (report, registered indices, pp_free mask, R_M)."""
    from calib.bundle import line_residuals_px

    n = prep.n
    refine_f = ~prep.known_mask
    refine_c = ~prep.known_mask & rec.registered
    if opt.estimate_principal_point is False or (
        opt.estimate_principal_point is None and int(rec.registered.sum()) < opt.pp_min_views
    ):
        refine_c[:] = False
    if not refine_c.any():
        # principal points held: back to the prior (centre) and the cameras re-fitted around it
        # (robust bundle adjustment first, then outliers and tracks re-evaluated)
        moved = not np.allclose(rec.c[~prep.known_mask], prep.c0[~prep.known_mask])
        rec.c[~prep.known_mask] = prep.c0[~prep.known_mask]
        if moved:
            prob, regs, tids = rec._ba_problem(refine_c, refine_f, reference, rng)
            if len(tids) >= 8:
                solve(prob, max_iterations=40, tol=1e-6)
                rec._store(prob, regs, tids)
            rec.retriangulate_all()
    lines = {k: v for k, v in prep.vanishing.items() if v.segments is not None and len(v.segments) >= opt.min_line_segments}
    R_M = _manhattan_frame(rec, lines) if lines and refine_c.any() else None

    def build(refine_c: np.ndarray, loose: bool, R_M_cur):
        prob, regs, tids = rec._ba_problem(refine_c, refine_f, reference, rng)
        if R_M_cur is None:
            return prob, regs, tids
        segs, cams, axes = [], [], []
        for pos, i in enumerate(regs):
            vr = lines.get(int(i))
            if vr is None:
                continue
            a = _assign_segments(rec.R[i], rec.f[i], rec.c[i], R_M_cur, vr, 1.5, loose, opt.loose_assign_deg)
            keep = a >= 0
            if keep.sum() < opt.min_line_segments:
                continue
            segs.append(vr.segments[keep])
            cams.append(np.full(int(keep.sum()), pos))
            axes.append(a[keep])
        if segs and opt.manhattan_axes < 3:
            cat_axes = np.concatenate(axes)
            support = np.bincount(cat_axes, minlength=3)
            keep_axes = np.argsort(-support)[: opt.manhattan_axes]
            for q in range(len(segs)):
                m = np.isin(axes[q], keep_axes)
                segs[q], cams[q], axes[q] = segs[q][m], cams[q][m], axes[q][m]
        if segs:
            prob.R_M = R_M_cur.copy()
            prob.seg = np.concatenate(segs)
            prob.seg_cam = np.concatenate(cams)
            prob.seg_axis = np.concatenate(axes)
            prob.sigma_line = 1.0
            base = max(0.5, 1.4826 * float(np.median(line_residuals_px(prob))))
            prob.sigma_line = _line_sigmas(prob.seg, prob.seg_cam, prob.seg_axis, base, opt.vp_sigma_rad)
        return prob, regs, tids

    R_cur = R_M
    for loose in ([True, False, False] if R_M is not None else [False]):
        prob, regs, tids = build(refine_c, loose, R_cur)
        if len(tids) < 8:
            return None, regs, refine_c, R_cur
        solve(prob, max_iterations=25, tol=1e-5)
        rec._store(prob, regs, tids)
        if prob.has_lines:
            R_cur = prob.R_M.copy()
        rec.filter_outliers()
    prob, regs, tids = build(refine_c, False, R_cur)
    report = solve(prob, max_iterations=40, tol=1e-6, covariance=True)
    rec._store(prob, regs, tids)
    if prob.has_lines:
        R_cur = prob.R_M.copy()
    if refine_c.any() and opt.estimate_principal_point is None:
        # Decide for the set, not per image: partial resets bias the others through the common
        # mode (a shared principal-point shift plus a global rotation). Principal points are
        # estimated when at least one image's centre is rejected (Wald test) by a clear margin
        # (offset > pp_min_offset of the image: small offsets of real cameras trade a little
        # e_b for a better-conditioned focal length); images whose principal point stays
        # unbounded (sigma > pp_max_sigma) keep the centre.
        cov = report.intrinsics_cov
        bounded, decisive = {}, False
        for pos, i in enumerate(regs):
            if not refine_c[i]:
                continue
            C = cov[pos, 1:3, 1:3]
            d = rec.c[i] - prep.c0[i]
            long_side = max(prep.work[i])
            sig = math.sqrt(max(C[0, 0], C[1, 1])) if np.all(np.isfinite(C)) else math.inf
            try:
                chi2 = float(d @ np.linalg.solve(C, d)) if math.isfinite(sig) else 0.0
            except np.linalg.LinAlgError:
                chi2 = 0.0
            bounded[int(i)] = math.isfinite(sig) and sig < opt.pp_max_sigma * long_side
            # "clearly off-centre": significant even along the least certain direction (the line
            # terms' errors are correlated, so a thin covariance ellipse alone is not evidence)
            offset = float(np.linalg.norm(d))
            clear = (
                bounded[int(i)]
                and chi2 > opt.pp_test_chi2
                and offset > math.sqrt(opt.pp_test_chi2) * sig
                and offset > opt.pp_min_offset * long_side
            )
            decisive |= clear
            logger.debug("image %d: pp offset %s px, sigma %.1f px, chi2 %.1f%s", i, d.round(1), sig, chi2,
                         " (clearly off-centre)" if clear else "")
        reset = False
        for i, ok in bounded.items():
            if not (ok and decisive):
                refine_c[i] = False
                rec.c[i] = prep.c0[i]
                reset = True
        if reset:
            # lines serve the principal points; with none left free, the focal lengths come from
            # the point reprojections alone (the line terms carry correlated model errors)
            prob, regs, tids = build(refine_c, False, R_cur if refine_c.any() else None)
            report = solve(prob, max_iterations=40, tol=1e-6, covariance=True)
            rec._store(prob, regs, tids)
            if prob.has_lines:
                R_cur = prob.R_M.copy()
    if opt.focal_from_points and prob.has_lines:
        # the line terms fix the principal points; the focal lengths come from the reprojection of
        # the points with those principal points held (line errors are correlated and biased f
        # by ~1% on Herz-Jesu); the principal-point covariance is the line-aided one
        cov_lines = report.intrinsics_cov
        rec.retriangulate_all()
        for final in (False, True):
            prob, regs, tids = build(np.zeros(n, dtype=bool), False, None)
            report = solve(prob, max_iterations=40, tol=1e-6, covariance=final)
            rec._store(prob, regs, tids)
            if not final:
                rec.filter_outliers()
        report.intrinsics_cov[:, 1:, 1:] = cov_lines[:, 1:, 1:]
        report.intrinsics_cov[:, 0, 1:] = report.intrinsics_cov[:, 1:, 0] = 0.0
        report.rms_line = float("nan")
    return report, regs, refine_c, R_cur


def _consistency_score(prep: _Prepared, rec: _Reconstruction, R_M: np.ndarray | None, tau: float = 2.0,
                       lines: bool = True) -> float:
    """Truncated squared error (px²) of every track observation and (with `lines`) every line
    segment under a hypothesis' cameras - the same data for every hypothesis, so lower is better.
    Tracks are re-triangulated (DLT) from the hypothesis' registered cameras; what it cannot
    explain costs tau²."""
    tr = prep.tracks
    total = 0.0
    sel = rec.registered[tr.obs_img]
    counts = np.bincount(tr.obs_track[sel], minlength=tr.n_tracks)
    n_obs_all = len(tr.obs_track)
    ok_track = counts >= 2
    idx = np.flatnonzero(sel & ok_track[tr.obs_track])
    explained = 0
    if len(idx):
        cams = tr.obs_img[idx]
        uv = rec.uv[idx]
        xn = np.column_stack([(uv[:, 0] - rec.c[cams, 0]) / rec.f[cams], (uv[:, 1] - rec.c[cams, 1]) / rec.f[cams]])
        P = np.concatenate([rec.R[cams], rec.t[cams][:, :, None]], axis=2)
        A = np.zeros((tr.n_tracks, 4, 4))
        rows1 = xn[:, 0:1] * P[:, 2] - P[:, 0]
        rows2 = xn[:, 1:2] * P[:, 2] - P[:, 1]
        np.add.at(A, tr.obs_track[idx], np.einsum("ki,kj->kij", rows1, rows1) + np.einsum("ki,kj->kij", rows2, rows2))
        _, vecs = np.linalg.eigh(A[ok_track])
        Xh = np.zeros((tr.n_tracks, 4))
        Xh[ok_track] = vecs[:, :, 0]
        w = Xh[:, 3]
        X = Xh[:, :3] / np.where(np.abs(w) > 1e-12, w, 1e-12)[:, None]
        Xc = np.einsum("kij,kj->ki", rec.R[cams], X[tr.obs_track[idx]]) + rec.t[cams]
        z = Xc[:, 2]
        proj = Xc[:, :2] / np.where(z > 1e-12, z, 1e-12)[:, None] * rec.f[cams][:, None] + rec.c[cams]
        err = np.linalg.norm(proj - uv, axis=1)
        err[z <= 0] = np.inf
        total += float(np.sum(np.minimum(err, tau) ** 2))
        explained = len(idx)
    total += (n_obs_all - explained) * tau**2
    for i, vr in (prep.vanishing.items() if lines else ()):
        if vr.segments is None or len(vr.segments) == 0:
            continue
        if R_M is None or not rec.registered[i]:
            total += len(vr.segments) * tau**2
            continue
        from calib.vanishing import _endpoint_residuals

        K = _K(rec.f[i], rec.c[i])
        vps = (K @ rec.R[i] @ R_M).T
        r = np.min(np.abs(np.stack([_endpoint_residuals(vps, vr.segments, np.full(len(vr.segments), k))
                                    for k in range(3)])), axis=0)
        total += float(np.sum(np.minimum(r, tau) ** 2))
    return total


# --- entry point ---------------------------------------------------------------------------------
def calibrate_multiview(
    images: Sequence[Any],
    options: MultiViewOptions | None = None,
    known: dict[int, Intrinsics] | None = None,
    initial: dict[int, Intrinsics] | None = None,
) -> MultiViewResult:
    """Per-image intrinsics of an overlapping image set (see the module docstring).

    images: paths, LoadedImages or arrays. known: {index: Intrinsics (input pixels)} held fixed;
    they anchor the others. initial: {index: Intrinsics} extra starting guess (tried as its own
    hypothesis). Works from two views; with fewer, every image is unconstrained.
    """
    opt = options or MultiViewOptions()
    t_start = time.perf_counter()
    n = len(images)
    known = dict(known or {})
    if n < 2:
        reasons = {k: "multi-view calibration needs at least two overlapping images" for k in range(n)}
        return _empty_result(n, reasons)
    prep = _prepare(images, opt, known)
    if not prep.pairs:
        return _empty_result(n, dict(prep.unconstrained))
    hyps = _initial_hypotheses(prep, opt)
    if initial:
        f = hyps[0][1].copy()
        c = prep.c0.copy()
        for k, cam in initial.items():
            kc = cam.resized_to(*prep.work[k])
            f[k], c[k] = 0.5 * (kc.fx + kc.fy), (kc.cx, kc.cy)
        hyps.append(("initial", f, c, np.ones(n, dtype=bool)))
    t_init = time.perf_counter()
    results: list[_Hypothesis] = []
    last_reasons = dict(prep.unconstrained)
    for name, f, c, has_f in hyps:
        hyp, last_reasons = _run_hypothesis(prep, name, f, c, has_f, opt, last_reasons)
        if hyp is not None:
            results.append(hyp)
    if not results:
        return _empty_result(n, last_reasons)
    best = min(results, key=lambda h: h.score)
    if opt.estimate_principal_point is None and opt.pp_points_check and best.pp_free.any():
        best = _check_principal_points_by_points(prep, best, hyps, opt)
    t_end = time.perf_counter()
    timings = dict(prep.timings, init=t_init - t_start - sum(prep.timings.values()), reconstruct_refine=t_end - t_init)
    return _result(prep, best, known, results, timings, t_end - t_start, opt)


def _run_hypothesis(prep: _Prepared, name: str, f: np.ndarray, c: np.ndarray, has_f: np.ndarray,
                    opt: MultiViewOptions, reasons: dict[int, str]) -> tuple["_Hypothesis | None", dict[int, str]]:
    """Reconstruct and refine one start -> (hypothesis or None, the reasons of unconstrained images)."""
    rng = np.random.default_rng(opt.seed)
    try:
        rec, reference, reasons = _reconstruct(prep, f, c, has_f, opt, rng)
        if rec is None:
            logger.debug("hypothesis %s: reconstruction failed", name)
            return None, reasons
        report, regs, pp_free, R_M = _refine(prep, rec, reference, opt, rng)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
        logger.warning("multi-view: the %s start failed numerically (%s)", name, exc)
        return None, reasons
    if report is None:
        return None, reasons
    hyp = _Hypothesis(name, rec, reference, pp_free, R_M, report, regs, reasons)
    hyp.score = _consistency_score(prep, rec, R_M)
    logger.debug("hypothesis %s: score %.1f, %d registered", name, hyp.score, len(regs))
    return hyp, reasons


def _check_principal_points_by_points(prep: _Prepared, best: "_Hypothesis", hyps: list, opt: MultiViewOptions
                                      ) -> "_Hypothesis":
    """Model selection by the point reprojections alone. The line terms that move principal points
    off the centre carry correlated model errors (a misassigned or not quite orthogonal direction
    on a facade slides every principal point and focal length together), so the estimated
    principal points stay only if the tracks are explained clearly better with them than by the
    same start reconstructed with every principal point at the centre: by more than
    `pp_points_chi2_per_image` x sigma^2 per freed image (sigma^2: the mean truncated squared
    reprojection error of the estimated model)."""
    from dataclasses import replace

    start = next(h for h in hyps if h[0] == best.name)
    alt, _ = _run_hypothesis(prep, best.name + "+centre", start[1], start[2], start[3],
                             replace(opt, estimate_principal_point=False), {})
    if alt is None:
        return best
    score_est = _consistency_score(prep, best.rec, None, lines=False)
    score_centre = _consistency_score(prep, alt.rec, None, lines=False)
    n_free = int(np.count_nonzero(best.pp_free))
    sigma2 = max(score_est / max(1, len(prep.tracks.obs_track)), 1e-4)
    margin = opt.pp_points_chi2_per_image * n_free * sigma2
    logger.debug("principal points by the tracks: estimated %.1f px^2, centre %.1f px^2 (margin %.1f)",
                 score_est, score_centre, margin)
    check = {"tracks_cost_estimated_px2": score_est, "tracks_cost_centre_px2": score_centre, "margin_px2": margin,
             "kept_estimated": score_centre > score_est + margin}
    if not check["kept_estimated"]:
        logger.info("multi-view: the estimated principal points do not explain the tracks better than the "
                    "centre (%.1f vs %.1f px^2); they stay at the centre", score_est, score_centre)
        alt.pp_check = check
        return alt
    best.pp_check = check
    return best


def _empty_result(n: int, reasons: dict[int, str]) -> MultiViewResult:
    for k in range(n):
        reasons.setdefault(k, "not constrained")
    return MultiViewResult([None] * n, [0.0] * n, [False] * n, [math.inf] * n, [math.inf] * n,
                           [[] for _ in range(n)], reasons, [None] * n)


def _result(prep: _Prepared, best: _Hypothesis, known: dict[int, Intrinsics], all_hyps: list[_Hypothesis],
            timings: dict[str, float], seconds: float, opt: MultiViewOptions) -> MultiViewResult:
    n = prep.n
    rec, report = best.rec, best.report
    unconstrained = dict(best.unconstrained)
    intr: list[Intrinsics | None] = [None] * n
    conf = [0.0] * n
    pp_est = [False] * n
    sig_f = [math.inf] * n
    sig_c = [math.inf] * n
    cam_from_world: list[np.ndarray | None] = [None] * n
    cov = report.intrinsics_cov
    for pos, i in enumerate(best.regs):
        i = int(i)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rec.R[i], rec.t[i]
        cam_from_world[i] = T
        if prep.known_mask[i]:
            intr[i] = known[i]
            conf[i] = 1.0
            continue
        w, h = prep.work[i]
        sig_f[i] = float(math.sqrt(max(cov[pos, 0, 0], 0.0)))
        if not sig_f[i] < opt.max_focal_sigma:
            unconstrained[i] = (f"registered, but the views leave its focal length unconstrained "
                                f"(sigma {100 * sig_f[i]:.0f} %; too little parallax or too few views)")
            sig_f[i] = math.inf
            continue
        cam = Intrinsics(rec.f[i], rec.f[i], rec.c[i, 0], rec.c[i, 1], w, h)
        intr[i] = cam.resized_to(*prep.sizes[i])
        if best.pp_free[i]:
            sig_c[i] = float(math.sqrt(max(cov[pos, 1, 1], cov[pos, 2, 2], 0.0)) / prep.scale[i])
        pp_est[i] = bool(best.pp_free[i])
        n_obs = int(report.n_obs_per_camera[pos])
        # 0.9 at a precise focal, 0.64 at a 2 % sigma, 0.4 at 4 %; fewer than 100 observations scale it down
        conf[i] = float(0.9 / math.sqrt(1.0 + (sig_f[i] / 0.02) ** 2) * min(1.0, n_obs / 100.0))
    for i in range(n):
        if intr[i] is None and i not in unconstrained:
            unconstrained[i] = "not registered in the reconstruction"
    _, _, pair_est = _consensus_focals(n, prep.pairs, prep.f_known, prep.known_mask, prep.c0, 1.0)
    pair_focals = [[float(x / prep.scale[k]) for x in pair_est[k]] for k in range(n)]
    stats = {
        "n_pairs": len(prep.pairs),
        "n_points": int(np.sum(~np.isnan(rec.points[:, 0]))),
        "rms_px": float(report.rms_point),
        "rms_line_px": float(report.rms_line) if math.isfinite(report.rms_line) else None,
        "manhattan": best.R_M is not None,
        "reference_image": int(best.reference),
        "hypothesis": best.name,
        "hypothesis_scores": {h.name: h.score for h in all_hyps},
        "principal_point_check": best.pp_check,
        "seconds": timings,
    }
    logger.info("multiview: %d/%d images calibrated (%s start), %d points, rms %.2f px, %.1f s",
                sum(x is not None for x in intr), n, best.name, stats["n_points"], stats["rms_px"], seconds)
    return MultiViewResult(intr, conf, pp_est, sig_f, sig_c, pair_focals, unconstrained, cam_from_world, stats)
