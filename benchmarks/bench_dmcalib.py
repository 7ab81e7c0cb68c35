"""Benchmark of DM-Calib calibration: seconds per image, per step, per ensemble member, and peak memory,
with the whole ensemble in one UNet batch vs one member at a time (and, when available, depth timing).

Without --weights a tiny random model (tests/dm_tiny.py) is built in a temporary folder and run on
CPU in CI-size time (its Camera Images are random, so the K-fit stage is timed on a synthetic map of
the same size). With the real checkpoints: `--weights DIR --base DIR --device cuda [--dtype float16]`
(same script). Peak memory: CUDA max_memory_allocated on GPU, else the peak resident-set growth of
the process sampled every 5 ms. Timings on a shared machine are noisy: compare the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Self

import numpy as np


class PeakMemory:
    """Peak memory over a `with` block, in MiB: CUDA allocator peak, or RSS growth sampled on CPU."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.peak_mib = 0.0

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def __enter__(self) -> Self:
        import torch

        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated()
        else:
            self._base = self._rss()
            self._peak = self._base
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.005):
            self._peak = max(self._peak, self._rss())

    def __exit__(self, *exc: object) -> None:
        import torch

        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            self.peak_mib = (torch.cuda.max_memory_allocated() - self._base) / 2**20
        else:
            self._stop.set()
            self._thread.join()
            self._peak = max(self._peak, self._rss())
            self.peak_mib = (self._peak - self._base) / 2**20


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_calibration(model, image: np.ndarray, steps: int, ensemble: int, max_batch: int | None, repeats: int) -> dict[str, Any]:
    """Median stage times (s) of one calibration over `repeats` runs (after one warm-up) + peak memory."""
    from calib.camera import Intrinsics
    from calib.camera_image import encode, to_unit
    from calib.dmcalib import preprocess

    model.max_batch = max_batch
    device = str(model.device)
    res = model.processing_res
    synthetic = None
    records = []
    peak = 0.0
    for run in range(repeats + 1):
        with PeakMemory(device) as mem:
            t0 = time.perf_counter()
            batch, original, processing, padding = preprocess(image, res)
            cond = model.encode_image(batch).repeat_interleave(ensemble, dim=0)
            _sync(device)
            t1 = time.perf_counter()
            final = model.denoise(cond, model.initial_noise(666, ensemble), steps=steps)
            _sync(device)
            t2 = time.perf_counter()
            maps = model.decode_latents(final).numpy()
            t3 = time.perf_counter()
            try:
                model._fit(maps, original, processing, padding)
                fitted = "model"
            except ValueError:  # random tiny model: fit a synthetic map of the same size instead
                if synthetic is None:
                    k = Intrinsics.from_fov(60.0, processing[0], processing[1])
                    inner = to_unit(encode(k)).transpose(2, 0, 1)
                    synthetic = np.zeros((ensemble, 3, res, res), np.float32)
                    l, r, t, b = padding
                    synthetic[:, :, t : res - b, l : res - r] = np.round(inner * 255) / 255
                model._fit(synthetic, original, processing, padding)
                fitted = "synthetic"
            t4 = time.perf_counter()
        if run == 0:
            continue  # warm-up
        peak = max(peak, mem.peak_mib)
        records.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0))
    enc, den, dec, fit, total = (float(np.median(col)) for col in zip(*records))
    return {
        "mode": "batched" if not max_batch else f"{max_batch} member(s) at a time",
        "steps": steps, "ensemble": ensemble, "processing_res": res,
        "s_per_image": total, "s_encode": enc, "s_denoise": den, "s_per_step": den / steps,
        "s_per_member_step": den / (steps * ensemble), "s_vae_decode": dec, "s_fit": fit,
        "fit_on": fitted, "peak_mib": peak, "device": device, "dtype": str(model.dtype).replace("torch.", ""),
    }


def build_tiny(folder: Path) -> tuple[Path, Path]:
    from tests import dm_tiny

    base = dm_tiny.write_base(folder / "base")
    weights = dm_tiny.write_weights_root(folder / "weights", "calib")
    return weights, base


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = ("| mode | s/image | s/step | s/member-step | encode s | denoise s | VAE decode s | K fit s | peak MiB | ratio |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    baseline = rows[0]["s_per_image"]
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['mode']} | {r['s_per_image']:.3f} | {r['s_per_step']:.4f} | {r['s_per_member_step']:.4f} | "
            f"{r['s_encode']:.3f} | {r['s_denoise']:.3f} | {r['s_vae_decode']:.3f} | {r['s_fit']:.3f} | "
            f"{r['peak_mib']:.0f} | {r['s_per_image'] / baseline:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=None, help="DM-Calib weights folder (default: a tiny random model)")
    parser.add_argument("--base", type=Path, default=None, help="Stable Diffusion 2.1 folder (with --weights)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--steps", type=int, default=None, help="default 20 (real) / 4 (tiny)")
    parser.add_argument("--ensemble", type=int, default=3)
    parser.add_argument("--processing-res", type=int, default=None, help="default 768 (real) / 256 (tiny)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--size", default="640x480", help="input image WxH")
    parser.add_argument("--attention-slicing", action="store_true")
    parser.add_argument("--vae-tiling", action="store_true")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = parser.parse_args(argv)

    import torch

    from calib.dmcalib import DMCalib

    if args.threads:
        torch.set_num_threads(args.threads)
    tiny = args.weights is None
    steps = args.steps or (4 if tiny else 20)
    res = args.processing_res or (256 if tiny else 768)
    width, height = (int(v) for v in args.size.lower().split("x"))
    image = np.random.default_rng(0).random((height, width, 3)).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        weights, base = build_tiny(Path(tmp)) if tiny else (args.weights, args.base)
        t0 = time.perf_counter()
        model = DMCalib.from_pretrained(weights, base=base, device=args.device, dtype=args.dtype, processing_res=res,
                                        attention_slicing=args.attention_slicing, vae_tiling=args.vae_tiling)
        load_s = time.perf_counter() - t0
        rows = [time_calibration(model, image, steps, args.ensemble, None, args.repeats),
                time_calibration(model, image, steps, args.ensemble, 1, args.repeats)]
        depth_rows = _depth_rows(weights, base, args, tiny, (width, height))
    print(f"DM-Calib calibration ({'tiny random model' if tiny else weights}), {args.device} {args.dtype}, "
          f"{res}x{res}, {steps} steps, ensemble {args.ensemble}, image {width}x{height}, load {load_s:.1f} s; "
          f"torch threads {torch.get_num_threads()}")
    print(format_rows(rows))
    print("ratio = s/image relative to the batched row (same run).")
    if depth_rows:
        print("depth:", json.dumps(depth_rows))
    if args.json:
        args.json.write_text(json.dumps({"calibration": rows, "depth": depth_rows, "load_s": load_s}, indent=2))
    return 0


def _depth_rows(weights, base, args, tiny: bool, size: tuple[int, int]) -> list[dict[str, Any]]:
    """Depth timing through benchmarks/depth_timing.py, when it and a depth model exist."""
    try:
        from benchmarks.depth_timing import bench_depth_timing
        from depth.dmdepth import DMDepth
    except ImportError:
        return []
    try:
        if tiny:
            import safetensors.torch

            from tests import dm_tiny

            dm_tiny.write_weights_root(Path(weights), "depth")
            safetensors.torch.save_file(dm_tiny.tiny_vae().decoder.state_dict(),
                                        str(Path(weights) / "depth" / "vae_decoder.safetensors"))
        model = DMDepth.from_pretrained(weights, base=base, device=args.device, dtype=args.dtype)
        return bench_depth_timing(model, sizes=(size,), repeats=args.repeats)
    except Exception as exc:  # noqa: BLE001 - the depth row is optional in this benchmark
        return [{"error": f"{type(exc).__name__}: {exc}"}]


if __name__ == "__main__":
    raise SystemExit(main())
