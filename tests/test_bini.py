"""recon.bini: accuracy on analytic scenes with exact normals and depth (sphere, slanted plane with
a step, stair), faithfulness to the straightforward implementation, and bad input.

Targets (relative depth error = mean |d - d_gt| / d_gt):
- sphere, no prior: < 0.1 % after median scale alignment; with an exact prior: < 0.5 % raw.
- slanted plane with a 0.5 m step (invisible to the normals): with the prior (default lambda)
  < 0.5 % overall and the jump recovered within 1 %; with lambda = 1e-4 the jump is smeared.
- stair (treads and risers, creases): < 5 % aligned without prior (at 96 px the oblique treads
  change depth by ~2 % per row and neither one-sided difference is exact across a crease; the
  plain implementation gives the same 4.0 %, halving with the resolution), < 0.5 % raw with prior.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from calib.camera import Intrinsics
from recon import bini


def rel_err(d, gt, mask=None, align=False):
    m = np.isfinite(d) & (gt > 0) if mask is None else mask
    s = float(np.median(gt[m] / d[m])) if align else 1.0
    return float(np.mean(np.abs(s * d[m] - gt[m]) / gt[m]))


def sphere_scene(size=96, f=110.0):
    cam = Intrinsics.centred(f, size, size)
    rays = cam.pixel_rays()
    C = np.array([0.1, -0.05, 3.0])
    a = (rays**2).sum(-1)
    b = -2 * rays @ C
    disc = b * b - 4 * a * (C @ C - 1.0)
    mask = disc > 0
    t = np.where(mask, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.nan)
    normals = rays * t[..., None] - C  # outward, so camera-facing on the visible side
    return cam, normals, t, mask


def step_plane_scene(size=80, f=96.0, sx=0.3, sy=0.2, z0=2.0, step=0.5):
    cam = Intrinsics.centred(f, size, size)
    rays = cam.pixel_rays()
    off = np.where(np.arange(size)[None, :] >= size // 2, z0 + step, z0)
    depth = off / (1 - sx * rays[..., 0] - sy * rays[..., 1])
    n = np.array([sx, sy, -1.0]) / np.linalg.norm([sx, sy, -1.0])
    return cam, np.broadcast_to(n, (size, size, 3)).copy(), depth, np.ones((size, size), bool)


def stair_scene(size=96, f=100.0, y0=1.2, z0=2.0, tread=0.35, riser=0.2, steps=5):
    """Camera at the origin looking along +z at a staircase rising away from it (OpenCV y down:
    treads are planes y = const facing up (0, -1, 0), risers planes z = const facing the camera).
    All treads lie below the camera, so the surface is continuous (creases, no jumps)."""
    cam = Intrinsics.centred(f, size, size)
    rays = cam.pixel_rays()
    y = rays[..., 1]
    depth = np.full((size, size), np.nan)
    normals = np.zeros((size, size, 3))
    for i in range(steps):
        zr = z0 + i * tread
        top, bottom = y0 - (i + 1) * riser, y0 - i * riser
        yr = y * zr
        hit_riser = np.isnan(depth) & (yr >= top) & (yr <= bottom)
        depth[hit_riser] = zr
        normals[hit_riser] = (0, 0, -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            zt = top / y
        hit_tread = np.isnan(depth) & (y > 0) & (zt >= zr) & (zt <= zr + tread)
        depth[hit_tread] = zt[hit_tread]
        normals[hit_tread] = (0, -1.0, 0)
    mask = np.isfinite(depth)
    return cam, normals, depth, mask


def test_sphere_without_prior():
    cam, N, D, M = sphere_scene()
    res = bini.integrate_detailed(N, M, cam)
    assert res.converged and res.iterations < 20
    assert rel_err(res.depth, D, M, align=True) < 1e-3
    assert np.isnan(res.depth[~M]).all()
    # without a prior the free scale is fixed to median depth 1 (documented)
    assert abs(np.median(res.depth[M]) - 1.0) < 1e-9


def test_sphere_with_prior_keeps_metric_depth():
    cam, N, D, M = sphere_scene()
    depth = bini.integrate(N, M, cam, depth_prior=D)
    assert rel_err(depth, D, M) < 5e-3
    # the prior's scale is taken over (here +2 %)
    depth = bini.integrate(N, M, cam, depth_prior=1.02 * D)
    assert abs(np.median(depth[M] / D[M]) - 1.02) < 2e-3


def test_step_recovered_with_prior():
    cam, N, D, M = step_plane_scene()
    c = D.shape[1] // 2
    res = bini.integrate_detailed(N, M, cam, depth_prior=D)
    d = res.depth
    assert rel_err(d, D, M) < 5e-3
    jump_true = D[:, c] - D[:, c - 1]
    jump = d[:, c] - d[:, c - 1]
    assert np.median(np.abs(jump - jump_true) / jump_true) < 0.01
    # the bilateral weights switch off the edge across the jump (w+ -> 0 left of it)
    assert np.median(res.wu[:, c - 1]) < 0.05 and np.median(res.wu[:, c]) > 0.95
    # a weak prior (the reference README's 1e-4) only fixes the global scale: the jump is smeared
    weak = bini.integrate(N, M, cam, depth_prior=D, lam=1e-4)
    assert np.median((weak[:, c] - weak[:, c - 1]) / jump_true) < 0.2
    assert rel_err(weak, D, M) > 0.02


def test_stair_creases():
    cam, N, D, M = stair_scene()
    assert M.sum() > 4000
    d = bini.integrate(N, M, cam)
    assert rel_err(d, D, M, align=True) < 0.05
    d = bini.integrate(N, M, cam, depth_prior=D)
    assert rel_err(d, D, M) < 5e-3


def test_orthographic_plane():
    H, W, s = 40, 50, 0.01
    a, b = 0.3, -0.2
    r, c = np.mgrid[0:H, 0:W].astype(float)
    depth = 1.0 + a * c * s + b * r * s
    n = np.array([a, b, -1.0]) / np.linalg.norm([a, b, -1.0])
    N = np.broadcast_to(n, (H, W, 3)).copy()
    d = bini.integrate(N, None, None, step_size=s)
    assert np.abs((d - d.mean()) - (depth - depth.mean())).max() < 1e-6
    assert abs(d.mean()) < 1e-9  # free offset: mean 0 without a prior (documented)
    d = bini.integrate(N, None, None, depth_prior=depth, lam=1.0, step_size=s)
    assert np.abs(d - depth).max() < 1e-6


def _baseline():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_bini.py"
    spec = importlib.util.spec_from_file_location("bench_bini", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_matches_straightforward_implementation():
    """Same method as the plain SciPy version: same depth (within the CG tolerance's effect on
    the IRLS trajectory) and an equal or better error on the wall-and-box scene."""
    mod = _baseline()
    K, N, D, prior = mod.wall_box_scene(64)
    M = np.ones(D.shape, bool)
    res = bini.integrate_detailed(N, M, K, depth_prior=prior)
    base, _ = mod.bini_baseline(N, M, K, depth_prior=prior, lam=res.info["lam"])
    assert np.mean(np.abs(res.depth - base) / base) < 2e-3
    assert rel_err(res.depth, D, M, align=True) <= 1.05 * rel_err(base, D, M, align=True)
    # and with a weak prior (long IRLS run) the two still agree
    res = bini.integrate_detailed(N, M, K, depth_prior=prior, lam=10.0)
    base, info = mod.bini_baseline(N, M, K, depth_prior=prior, lam=10.0)
    assert np.mean(np.abs(res.depth - base) / base) < 2e-3


def test_jacobi_solver_option_agrees():
    cam, N, D, M = sphere_scene(48, 60.0)
    a = bini.integrate(N, M, cam, depth_prior=D)
    b = bini.integrate(N, M, cam, depth_prior=D, solver="jacobi")
    assert np.mean(np.abs(a - b)[M] / D[M]) < 1e-3
    assert rel_err(b, D, M) < 5e-3


def test_components_and_single_pixel():
    cam = Intrinsics.centred(50.0, 30, 30)
    N = np.broadcast_to(np.array([0, 0, -1.0]), (30, 30, 3)).copy()
    M = np.zeros((30, 30), bool)
    M[2:10, 2:10] = True
    M[20:28, 15:25] = True
    d = bini.integrate(N, M, cam)
    assert np.allclose(d[2:10, 2:10], 1.0) and np.allclose(d[20:28, 15:25], 1.0)
    one = np.zeros((30, 30), bool)
    one[5, 7] = True
    d = bini.integrate(N, one, cam)
    assert d[5, 7] == pytest.approx(1.0) and np.isnan(d[~one]).all()
    prior = np.full((30, 30), 2.5)
    d = bini.integrate(N, one, cam, depth_prior=prior)
    assert d[5, 7] == pytest.approx(2.5, rel=1e-6)


def test_bad_input():
    cam = Intrinsics.centred(50.0, 20, 16)
    N = np.broadcast_to(np.array([0, 0, -1.0]), (16, 20, 3)).copy()
    with pytest.raises(ValueError, match="mask is empty"):
        bini.integrate(N, np.zeros((16, 20), bool), cam)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        bini.integrate(N[..., :2], None, cam)
    with pytest.raises(ValueError, match="intrinsics are for"):
        bini.integrate(N[:15], None, cam)
    with pytest.raises(ValueError, match="mask has shape"):
        bini.integrate(N, np.ones((10, 10), bool), cam)
    with pytest.raises(ValueError, match="depth_prior has shape"):
        bini.integrate(N, None, cam, depth_prior=np.ones((3, 3)))
    with pytest.raises(ValueError, match="no usable pixel"):
        bini.integrate(N, None, cam, depth_prior=np.full((16, 20), np.nan))
    with pytest.raises(ValueError, match="k must be"):
        bini.integrate(N, None, cam, k=-1)
    with pytest.raises(ValueError, match="lam must be"):
        bini.integrate(N, None, cam, lam=float("nan"))
    with pytest.raises(ValueError, match="max_iter"):
        bini.integrate(N, None, cam, max_iter=0)
    # NaN / zero normals are left out; zero / negative / inf prior pixels are ignored
    bad = N.copy()
    bad[3, 4] = np.nan
    bad[5, 6] = 0.0
    prior = np.full((16, 20), 2.0)
    prior[0, :5] = 0.0
    prior[1, :5] = -1.0
    prior[2, :5] = np.inf
    res = bini.integrate_detailed(bad, None, cam, depth_prior=prior)
    assert not res.mask[3, 4] and not res.mask[5, 6] and np.isnan(res.depth[3, 4])
    assert np.nanmax(np.abs(res.depth - 2.0)) < 1e-6
    assert set(res.to_json()) >= {"iterations", "converged", "pixels", "seconds"}
