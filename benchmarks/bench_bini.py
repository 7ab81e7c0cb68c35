"""BiNI speed and accuracy: recon.bini.integrate (multigrid-preconditioned CG on the pixel grid)
against a straightforward implementation of the same method (SciPy sparse matrices A_1..A_4,
A^T W A assembled each iteration, scipy.sparse.linalg.cg with a Jacobi preconditioner, at most
150 IRLS iterations), measured in the same run on the same synthetic scene.

Scenes (perspective, exact normals):
- "smooth" (wall_box): a wavy wall at 3 m and a fronto-parallel box face at 2 m (a 1 m jump the
  normals cannot see), size x size pixels, f = 1.2 W; the depth prior is the ground truth with a
  +5 % scale error and 1 % multiplicative noise.
- "jump" (sphere_plane): a sphere (radius 0.6 m, centre 2.2 m away) in front of a slanted plane
  (3 m on the axis, tilted about both image axes): a real depth discontinuity at the sphere's rim
  where the normals turn grazing; (9/8 size) x (27/32 size) pixels (1152 x 864 at the default
  size), f = 0.9 W; the prior is the ground truth with 2 % multiplicative noise.
Errors are mean |d - d_gt| / d_gt, raw and after median scale alignment (the smooth scene's +5 %
prior scale is kept by design).

Each method runs in its own child process (peak RSS per method, ru_maxrss; the scene arrays
count too); "fast" is timed twice in the same process when --repeat 2 (the first call includes
one-off costs such as loading compiled kernels). Usage:
    python benchmarks/bench_bini.py                 # both scenes at 1 MP, default lambda
    python benchmarks/bench_bini.py --scene jump --size 512 --lam 100 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calib.camera import Intrinsics  # noqa: E402

# ---------------------------------------------------------------------------------------------
# scene
# ---------------------------------------------------------------------------------------------


def wall_box_scene(size: int = 1024, seed: int = 0, wall: float = 3.0, box: float = 2.0, wavy: float = 0.05):
    """(intrinsics, normals (H, W, 3) OpenCV camera-facing, depth_gt (H, W), prior (H, W))."""
    H = W = int(size)
    f = 1.2 * W
    K = Intrinsics(f, f, (W - 1) / 2, (H - 1) / 2, W, H)
    rays = K.pixel_rays()
    x, y = rays[..., 0], rays[..., 1]
    Z = np.full((H, W), wall)
    for _ in range(60):  # fixed point of Z = wall + a sin(2 pi X / 0.6) cos(2 pi Y / 0.8), X = x Z
        Z = wall + wavy * np.sin(2 * np.pi * x * Z / 0.6) * np.cos(2 * np.pi * y * Z / 0.8)
    X, Y = x * Z, y * Z
    gx = wavy * 2 * np.pi / 0.6 * np.cos(2 * np.pi * X / 0.6) * np.cos(2 * np.pi * Y / 0.8)
    gy = -wavy * 2 * np.pi / 0.8 * np.sin(2 * np.pi * X / 0.6) * np.sin(2 * np.pi * Y / 0.8)
    N = np.stack([gx, gy, -np.ones_like(gx)], axis=-1)
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    inside = np.zeros((H, W), bool)
    inside[int(0.3 * H): int(0.7 * H), int(0.3 * W): int(0.7 * W)] = True
    depth = np.where(inside, box, Z)
    N = np.where(inside[..., None], np.array([0.0, 0.0, -1.0]), N)
    rng = np.random.default_rng(seed)
    prior = depth * 1.05 * (1.0 + 0.01 * rng.standard_normal(depth.shape))
    return K, N, depth, prior


def sphere_plane_scene(size: int = 1024, seed: int = 0, plane: float = 3.0, sx: float = 0.25, sy: float = -0.15,
                       centre=(0.15, 0.05, 2.2), radius: float = 0.6, noise: float = 0.02):
    """A sphere in front of a slanted plane, (9/8 size) x (27/32 size) pixels: (intrinsics, normals,
    depth_gt, prior) as wall_box_scene. Plane: depth = plane / (1 - sx x - sy y) along the ray
    (x, y, 1); the sphere's rim is a depth jump of ~0.7-1 m."""
    W, H = round(size * 9 / 8), round(size * 27 / 32)
    K = Intrinsics.centred(0.9 * W, W, H)
    rays = K.pixel_rays()
    depth = plane / (1.0 - sx * rays[..., 0] - sy * rays[..., 1])
    n_plane = np.array([sx, sy, -1.0]) / np.linalg.norm([sx, sy, -1.0])
    N = np.broadcast_to(n_plane, (H, W, 3)).copy()
    C = np.asarray(centre, float)
    a = (rays**2).sum(-1)
    b = -2.0 * rays @ C
    disc = b * b - 4.0 * a * (C @ C - radius**2)
    hit = disc > 0
    t = (-b[hit] - np.sqrt(disc[hit])) / (2.0 * a[hit])  # depth (ray z = 1) of the near side
    depth[hit] = t
    n_sphere = rays[hit] * t[:, None] - C
    N[hit] = n_sphere / np.linalg.norm(n_sphere, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    prior = depth * (1.0 + noise * rng.standard_normal(depth.shape))
    return K, N, depth, prior


SCENES = {"smooth": wall_box_scene, "jump": sphere_plane_scene}


def depth_errors(depth: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    ok = np.isfinite(depth) & (depth > 0)
    d, g = depth[ok], gt[ok]
    s = float(np.median(g / d))
    return {
        "rel_error_raw": float(np.mean(np.abs(d - g) / g)),
        "rel_error_scale_aligned": float(np.mean(np.abs(s * d - g) / g)),
        "scale_vs_gt": 1.0 / s,
    }


# ---------------------------------------------------------------------------------------------
# the straightforward implementation (the comparison baseline)
# ---------------------------------------------------------------------------------------------


def bini_baseline(normals, mask, K: Intrinsics, depth_prior=None, lam=1.0, k=2.0, max_iter=150, tol=1e-4,
                  cg_max_iter=5000, cg_tol=1e-3):
    """Perspective BiNI written the plain way: stacked sparse difference matrices, A^T W A built
    with SciPy each iteration, Jacobi-preconditioned scipy CG warm-started. Same equations,
    weights, prior handling and stopping rule as recon.bini (see its docstring)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg

    H, W = mask.shape
    n = int(mask.sum())
    index = np.full((H, W), -1, np.int64)
    index[mask] = np.arange(n)
    rows, cols = np.nonzero(mask)
    Nm = normals[mask].astype(np.float64)
    Nm /= np.linalg.norm(Nm, axis=1, keepdims=True)
    nx, ny, nz = Nm[:, 0], Nm[:, 1], Nm[:, 2]
    du, dv = cols - K.cx, rows - K.cy
    coef_h = nx * du + ny * dv * (K.fx / K.fy) + K.fx * nz
    coef_v = nx * du * (K.fy / K.fx) + ny * dv + K.fy * nz

    def neighbour(dr, dc):
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
        out = np.full(n, -1, np.int64)
        out[inside] = index[r[inside], c[inside]]
        return out

    def difference(coef, nbr, forward):
        has = nbr >= 0
        i = np.flatnonzero(has)
        sign = 1.0 if forward else -1.0
        data = np.concatenate([sign * coef[i], -sign * coef[i]])
        rr = np.concatenate([i, i])
        cc = np.concatenate([nbr[i], i])
        return sp.csr_matrix((data, (rr, cc)), shape=(n, n))

    A_right = difference(coef_h, neighbour(0, 1), True)   # n~_h (z_right - z)
    A_left = difference(coef_h, neighbour(0, -1), False)  # n~_h (z - z_left)
    A_down = difference(coef_v, neighbour(1, 0), True)
    A_up = difference(coef_v, neighbour(-1, 0), False)
    A = sp.vstack([A_right, A_left, A_down, A_up]).tocsr()
    b = -np.concatenate([nx, nx, ny, ny])

    def sigmoid(x):
        return 0.5 + 0.5 * np.tanh(0.5 * k * x)

    z = np.zeros(n)
    W_diag = sp.diags(np.full(4 * n, 0.5))
    energy = 0.5 * float(b @ b)
    prior_sel = None
    if depth_prior is not None:
        zp_all = depth_prior[mask]
        prior_sel = np.isfinite(zp_all) & (zp_all > 0)
        z_prior = np.zeros(n)
        z_prior[prior_sel] = np.log(zp_all[prior_sel])
        M = sp.diags(prior_sel.astype(np.float64))
    cg_total = 0
    it = 0
    for it in range(1, max_iter + 1):
        A_mat = (A.T @ W_diag @ A).tocsr()
        b_vec = A.T @ (W_diag @ b)
        if prior_sel is not None:
            z = z + float(np.mean(z_prior[prior_sel] - z[prior_sel]))
            A_mat = A_mat + lam * M
            b_vec = b_vec + lam * (M @ z_prior)
        D = sp.diags(1.0 / np.clip(A_mat.diagonal(), 1e-5, None))
        counter = [0]

        def count(_):
            counter[0] += 1

        z, _ = cg(A_mat, b_vec, x0=z, M=D, maxiter=cg_max_iter, rtol=cg_tol, callback=count)
        cg_total += counter[0]
        wh = sigmoid((A_left @ z) ** 2 - (A_right @ z) ** 2)
        wv = sigmoid((A_up @ z) ** 2 - (A_down @ z) ** 2)
        W_diag = sp.diags(np.concatenate([wh, 1 - wh, wv, 1 - wv]))
        res = A @ z - b
        energy_old = energy
        energy = float(res @ (W_diag @ res))
        if abs(energy - energy_old) / energy_old < tol:
            break
    depth = np.full((H, W), np.nan)
    depth[mask] = np.exp(z)
    return depth, {"iterations": it, "cg_iterations": cg_total}


# ---------------------------------------------------------------------------------------------
# runner
# ---------------------------------------------------------------------------------------------


def worker(method: str, scene: str, size: int, lam: float | None, repeat: int = 1) -> dict:
    K, N, depth_gt, prior = SCENES[scene](size)
    mask = np.ones(depth_gt.shape, bool)
    first = None
    if method == "fast":
        from recon import bini

        for i in range(max(1, repeat)):
            t0 = time.perf_counter()
            c0 = time.process_time()
            res = bini.integrate_detailed(N, mask, K, depth_prior=prior, lam=lam)
            if i == 0 and repeat > 1:
                first = time.perf_counter() - t0
        depth = res.depth
        info = {"iterations": res.iterations, "cg_iterations": int(sum(res.cg_iterations)), "lam": res.info["lam"],
                "aggregations": res.info["aggregations"]}
    else:
        t0 = time.perf_counter()
        c0 = time.process_time()
        if lam is None:
            raise SystemExit("the baseline needs an explicit --lam (the parent passes the fast run's value)")
        depth, info = bini_baseline(N, mask, K, depth_prior=prior, lam=lam)
        info["lam"] = lam
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    out = {"method": method, "scene": scene, "width": int(K.width), "height": int(K.height), "seconds": seconds,
           "cpu_seconds": cpu, **info, **depth_errors(depth, depth_gt),
           "prior_rel_error": float(np.mean(np.abs(prior - depth_gt) / depth_gt))}
    if first is not None:
        out["first_call_seconds"] = first
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def run_child(method: str, scene: str, size: int, lam: float | None, repeat: int = 1) -> dict:
    cmd = [sys.executable, __file__, "--worker", method, "--scene", scene, "--size", str(size), "--repeat", str(repeat)]
    if lam is not None:
        cmd += ["--lam", repr(lam)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{method} run on {scene} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_scene(scene: str, size: int, lam: float | None, baseline: bool, repeat: int) -> dict:
    fast = run_child("fast", scene, size, lam, repeat)
    rows = [fast]
    if baseline:
        rows.append(run_child("baseline", scene, size, fast["lam"]))
    print(f"\nBiNI benchmark, scene {scene!r}: {fast['width']}x{fast['height']} "
          f"({fast['width'] * fast['height'] / 1e6:.2f} MP), perspective, prior lambda={fast['lam']:.4g} "
          f"(prior error {fast['prior_rel_error']:.4f}); cpus={os.cpu_count()}, load={os.getloadavg()[0]:.1f}")
    print(f"{'method':<10}{'seconds':>9}{'cpu s':>8}{'IRLS':>6}{'CG':>7}{'err raw':>10}{'err aligned':>13}"
          f"{'peak RSS MB':>13}")
    for r in rows:
        print(f"{r['method']:<10}{r['seconds']:>9.2f}{r['cpu_seconds']:>8.1f}{r['iterations']:>6}{r['cg_iterations']:>7}"
              f"{r['rel_error_raw']:>10.5f}{r['rel_error_scale_aligned']:>13.6f}{r['peak_rss_mb']:>13.0f}")
    if "first_call_seconds" in fast:
        print(f"fast, first call in its process: {fast['first_call_seconds']:.2f} s")
    summary = {"scene": scene, "width": fast["width"], "height": fast["height"], "lam": fast["lam"],
               "load": os.getloadavg()[0], "runs": rows}
    if len(rows) == 2:
        summary["speedup"] = rows[1]["seconds"] / rows[0]["seconds"]
        print(f"speed-up vs baseline (wall time): {summary['speedup']:.1f}x; aligned error fast/baseline: "
              f"{rows[0]['rel_error_scale_aligned'] / rows[1]['rel_error_scale_aligned']:.3f}")
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=1024,
                    help="scene size (default 1024: smooth 1024x1024, jump 1152x864, both ~1 MP)")
    ap.add_argument("--scene", choices=["smooth", "jump", "both"], default="both")
    ap.add_argument("--lam", type=float, default=None, help="prior weight (default: recon.bini automatic)")
    ap.add_argument("--repeat", type=int, default=2,
                    help="fast runs per process; the last is reported, the first call's time too (default 2)")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    ap.add_argument("--worker", choices=["fast", "baseline"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.scene, args.size, args.lam, args.repeat)))
        return 0
    scenes = ["smooth", "jump"] if args.scene == "both" else [args.scene]
    results = [bench_scene(s, args.size, args.lam, not args.skip_baseline, args.repeat) for s in scenes]
    if args.json:
        args.json.write_text(json.dumps({"size": args.size, "cpus": os.cpu_count(), "scenes": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
