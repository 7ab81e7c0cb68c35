"""Timing of the DM-Calib depth model (`depth.dmdepth.DMDepth`): seconds per image by stage and peak memory.

`bench_depth_timing(model, sizes, repeats, batch)` is called by `benchmarks/bench_dmcalib.py`; run alone:
    python benchmarks/depth_timing.py [--weights DIR --base DIR --device cuda --dtype float16]
Without weights a tiny random model (tests/dm_tiny.py) is built in a temporary folder: its figures
measure the pipeline's overhead, not the real model (the real one needs a GPU machine).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calib.camera import Intrinsics  # noqa: E402


def _sync(device: Any) -> None:
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _peak_memory_mb(device: Any) -> float:
    """CUDA: max_memory_allocated since the last reset; CPU: the process's peak RSS (MiB)."""
    import torch

    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _stages(model: Any, images: list[np.ndarray], cams: list[Intrinsics], domain: str) -> dict[str, float]:
    """One batched pass through the stages of DMDepth.estimate_batch, each timed (seconds)."""
    import torch

    from depth.dmdepth import domain_scale, range_map, resize_back

    dev = model.device
    t = {}
    t0 = time.perf_counter()
    prepared = [model.prepare(im, K) for im, K in zip(images, cams)]
    t["prepare_s"] = time.perf_counter() - t0
    dt = model._dtype()
    with torch.no_grad():
        rgb = torch.from_numpy(np.stack([p.rgb for p in prepared])).to(dev, dt)
        cam = torch.from_numpy(np.stack([p.camera for p in prepared])).to(dev, dt)
        emb = model.text_embedding(domain).repeat(len(images), 1, 1)
        _sync(dev)
        t0 = time.perf_counter()
        x8 = torch.cat([model.encode_latent(rgb), model.encode_latent(cam)], dim=1)
        _sync(dev)
        t["encode_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ts = torch.full((len(images),), float(model.num_train_timesteps), device=dev)
        out = model.unet(x8, ts, encoder_hidden_states=emb).sample
        _sync(dev)
        t["unet_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        raw = model.decode_raw(out).float().cpu().numpy()
        t["decode_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scale = domain_scale(domain)
    for p, x in zip(prepared, raw):
        resize_back(range_map(x), p.size) * scale
    t["resize_back_s"] = time.perf_counter() - t0
    t["total_s"] = sum(t.values())
    return t


def bench_depth_timing(
    model: Any,
    sizes: Sequence[tuple[int, int]] = ((640, 480),),
    repeats: int = 2,
    batch: int = 1,
    domain: str = "indoor",
) -> list[dict[str, Any]]:
    """Per image size (W, H): median seconds per image of each stage over `repeats` runs after one
    warm-up, for a batch of `batch` identical-size images (seconds divided by the batch), plus the
    processing size, peak memory (MiB; see `_peak_memory_mb`), device and dtype."""
    import torch

    rows = []
    rng = np.random.default_rng(0)
    for W, H in sizes:
        images = [rng.random((H, W, 3)).astype(np.float32) for _ in range(batch)]
        cams = [Intrinsics.centred(0.8 * max(W, H), W, H)] * batch
        if torch.device(model.device).type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        _stages(model, images, cams, domain)  # warm-up
        runs = [_stages(model, images, cams, domain) for _ in range(max(1, repeats))]
        med = {k: statistics.median(r[k] for r in runs) / batch for k in runs[0]}
        from depth.dmdepth import processing_size

        rows.append({
            "stage": "depth", "width": W, "height": H, "processing_size": list(processing_size(W, H, model.max_side)),
            "batch": batch, "repeats": len(runs), **{f"{k[:-2]}_s_per_image": v for k, v in med.items()},
            "peak_memory_mb": _peak_memory_mb(model.device), "device": str(model.device), "dtype": str(model._dtype()),
        })
    return rows


def _tiny_model(folder: Path, max_side: int) -> Any:
    from safetensors.torch import save_file

    from depth.dmdepth import DMDepth
    from tests import dm_tiny

    root = dm_tiny.write_weights_root(folder / "weights", "depth_safe", seed=2)
    save_file({k: v.contiguous() for k, v in dm_tiny.tiny_vae(seed=5).decoder.state_dict().items()},
              str(root / "depth_safe" / "vae_decoder.safetensors"))
    base = dm_tiny.write_base(folder / "base")
    return DMDepth.from_pretrained(root, base=base, max_side=max_side)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=None, help="DM-Calib weights (default: a tiny random model)")
    p.add_argument("--base", type=Path, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None)
    p.add_argument("--size", action="append", default=None, metavar="WxH", help="image size (repeatable)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--processing-res", type=int, default=768)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in (args.size or ["640x480"])]
    with tempfile.TemporaryDirectory() as tmp:
        if args.weights is None:
            model = _tiny_model(Path(tmp), args.processing_res)
            label = "tiny random model"
        else:
            from depth.dmdepth import DMDepth

            model = DMDepth.from_pretrained(args.weights, base=args.base, device=args.device, dtype=args.dtype,
                                            max_side=args.processing_res)
            label = str(args.weights)
        rows = bench_depth_timing(model, sizes, args.repeats, args.batch)
    for r in rows:
        r["model"] = label
        print(f"depth {r['width']}x{r['height']} -> {r['processing_size'][0]}x{r['processing_size'][1]} "
              f"({label}, {r['device']}, {r['dtype']}, batch {r['batch']}): {r['total_s_per_image']:.3f} s/image "
              f"(prepare {r['prepare_s_per_image']:.3f}, encode {r['encode_s_per_image']:.3f}, "
              f"unet {r['unet_s_per_image']:.3f}, decode {r['decode_s_per_image']:.3f}, "
              f"resize back {r['resize_back_s_per_image']:.3f}); peak memory {r['peak_memory_mb']:.0f} MiB")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
