"""Benchmark of the DUSt3R network (recon.dust3r_model): seconds per pair and peak memory at 512x384.

The full-size DUSt3R_ViTLarge_BaseDecoder_512_dpt architecture (ViT-L encoder 1024x24, ViT-B
decoders 768x12, DPT heads; ~571 M parameters) with random weights unless --weights gives the
released checkpoint (the timing does not depend on the values). Each mode runs in its own
subprocess so that its peak memory is its own:
- "single": `--pairs` pairs one at a time (batch 1);
- "batched": the same pairs as one batch (both views of a pair are encoded together in either mode).
Peak memory: the process's peak resident set (ru_maxrss) on CPU, with the model's own footprint
(after building) reported separately; torch.cuda.max_memory_allocated on CUDA.
One warm-up pair precedes the timed runs. Report the ratio batched / single from the same run.

Usage: python -m benchmarks.bench_dust3r [--weights FILE] [--device cuda] [--dtype float16]
       [--pairs 2] [--threads N] [--width 512] [--height 384] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _child(args: argparse.Namespace) -> dict:
    import torch

    from recon import dust3r_model as dm

    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    t0 = time.perf_counter()
    if args.weights:
        model = dm.load(args.weights)
    else:
        torch.manual_seed(0)
        model = dm.build_model(**dm.CONFIG_512_DPT).eval()
    model = model.to(dev)
    build_s = time.perf_counter() - t0
    rss_model = _rss_mib()
    dtype = getattr(torch, args.dtype)
    g = torch.Generator().manual_seed(1)

    def views(b: int):
        mk = lambda: torch.rand((b, 3, args.height, args.width), generator=g).mul(2).sub(1).to(dev)  # noqa: E731
        shape = torch.tensor([[args.height, args.width]] * b, device=dev)
        return {"img": mk(), "true_shape": shape}, {"img": mk(), "true_shape": shape}

    def run(b: int) -> None:
        v1, v2 = views(b)
        with torch.inference_mode(), torch.autocast(dev.type, dtype=dtype, enabled=dtype != torch.float32):
            p1, p2 = model(v1, v2)
        p1["pts3d"].cpu()
        p2["conf"].cpu()

    run(1)  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    if args.mode == "single":
        for _ in range(args.pairs):
            run(1)
    else:
        run(args.pairs)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    elapsed = time.perf_counter() - t0
    out = {"mode": args.mode, "pairs": args.pairs, "seconds": elapsed, "seconds_per_pair": elapsed / args.pairs,
           "build_s": build_s, "threads": torch.get_num_threads(), "device": str(dev), "dtype": args.dtype,
           "size": f"{args.width}x{args.height}", "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
           "rss_after_model_mib": rss_model, "peak_rss_mib": _rss_mib()}
    if dev.type == "cuda":
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
        out["gpu"] = torch.cuda.get_device_name()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=None, help="a DUSt3R checkpoint (default: random weights)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=("float32", "float16", "bfloat16"))
    p.add_argument("--pairs", type=int, default=2, help="pairs per mode (default 2)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--modes", default="single,batched")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--mode", default=None, help=argparse.SUPPRESS)  # internal: run one mode in this process
    args = p.parse_args(argv)
    if args.mode:
        print(json.dumps(_child(args)))
        return 0
    results = []
    for mode in args.modes.split(","):
        cmd = [sys.executable, "-m", "benchmarks.bench_dust3r", "--mode", mode, "--device", args.device,
               "--dtype", args.dtype, "--pairs", str(args.pairs), "--threads", str(args.threads),
               "--width", str(args.width), "--height", str(args.height)]
        if args.weights:
            cmd += ["--weights", str(args.weights)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return res.returncode
        results.append(json.loads(res.stdout.strip().splitlines()[-1]))
        r = results[-1]
        mem = f"peak CUDA {r['peak_cuda_mib']:.0f} MiB" if "peak_cuda_mib" in r else \
            f"peak RSS {r['peak_rss_mib']:.0f} MiB (model alone {r['rss_after_model_mib']:.0f} MiB)"
        print(f"{mode:8s} {r['pairs']} pair(s) at {r['size']} on {r['device']} {r['dtype']} ({r['threads']} threads): "
              f"{r['seconds_per_pair']:.2f} s/pair, {mem}")
    if len(results) == 2:
        print(f"batched / single time per pair: {results[1]['seconds_per_pair'] / results[0]['seconds_per_pair']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
