"""Benchmark of calib.camera_image.decode on a 768 x 768 Camera Image.

Prints the median decode time and its ratio to a plain, non-robust all-pixel least-squares fit
(np.linalg.lstsq over every pixel) timed in the same run, then the fit errors (e_f, e_b, HFoV) of
both on the clean map and on maps with 10 % random outliers (float and 8-bit).
For one core: OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_camera_image_decode.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from calib.camera import Intrinsics
from calib.camera_image import decode, encode, map_to_angles, quantize_uint8
from calib.metrics import intrinsics_errors


def lstsq_decode(camera_image: np.ndarray) -> Intrinsics:
    """Baseline: u = fx·tanθ + cx and v = fy·cotφ/cosθ + cy by plain least squares over all pixels."""
    theta, phi = map_to_angles(camera_image)
    h, w = theta.shape
    v, u = np.mgrid[0:h, 0:w]
    x = np.tan(theta).ravel()
    y = (1.0 / (np.tan(phi) * np.cos(theta))).ravel()
    ones = np.ones_like(x)
    fx, cx = np.linalg.lstsq(np.stack([x, ones], axis=1), u.ravel().astype(np.float64), rcond=None)[0]
    fy, cy = np.linalg.lstsq(np.stack([y, ones], axis=1), v.ravel().astype(np.float64), rcond=None)[0]
    return Intrinsics(fx, fy, cx, cy, w, h)


def median_time(fn, camera_image: np.ndarray, repeats: int) -> float:
    fn(camera_image)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(camera_image)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def with_outliers(camera_image: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = camera_image.copy()
    flat = out.reshape(-1, out.shape[2])
    idx = rng.choice(flat.shape[0], size=int(fraction * flat.shape[0]), replace=False)
    flat[idx, :2] = rng.uniform(-1.0, 1.0, size=(idx.size, 2))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--size", type=int, default=768)
    args = parser.parse_args(argv)

    size = args.size
    gt = Intrinsics(560.0, 590.0, size / 2 + 23.0, size / 2 - 17.0, size, size)  # ~69° HFoV, off centre
    clean = encode(gt)

    t_decode = median_time(lambda m: decode(m), clean, args.repeats)
    t_lstsq = median_time(lstsq_decode, clean, args.repeats)
    print(f"map {size}x{size}, median of {args.repeats} runs")
    print(f"decode (RANSAC + weighted LS)  {t_decode * 1e3:8.2f} ms")
    print(f"all-pixel np.linalg.lstsq       {t_lstsq * 1e3:8.2f} ms")
    print(f"ratio decode / lstsq            {t_decode / t_lstsq:8.2f}")

    maps = {
        "clean float": clean,
        "clean uint8": quantize_uint8(clean),
        "10% outliers float": with_outliers(clean, 0.10, seed=0),
        "10% outliers uint8": quantize_uint8(with_outliers(clean, 0.10, seed=0)),
    }
    print(f"\nerrors against {gt}")
    print(f"{'map':20s} {'method':7s} {'e_f':>10s} {'e_b':>10s} {'HFoV err °':>11s}")
    for name, camera_image in maps.items():
        for method, fn in (("decode", lambda m: decode(m)[0]), ("lstsq", lstsq_decode)):
            err = intrinsics_errors(fn(camera_image), gt)
            print(f"{name:20s} {method:7s} {err.e_f:10.2e} {err.e_b:10.2e} {err.hfov_err_deg:11.4f}")


if __name__ == "__main__":
    main()
