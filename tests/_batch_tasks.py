"""Helpers of tests/test_batch.py and tests/test_run_batch.py: task functions and a toy model that
Ray workers import by module path, and one Ray session shared by the test modules."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest


def square(x: int) -> int:
    return x * x


def fail(x: int) -> int:
    raise ValueError(f"bad input {x}")


def die_once(x: int, marker: str) -> dict:
    """Kill this worker process on the first attempt (the marker file records its PID), then
    return x * x and both PIDs."""
    m = Path(marker)
    if not m.exists():
        m.write_text(str(os.getpid()))
        os.kill(os.getpid(), 9)
    return {"value": x * x, "first_pid": int(m.read_text()), "pid": os.getpid()}


def always_die() -> None:
    os.kill(os.getpid(), 9)


class Scaler:
    """A stand-in for a learned model: `from_pretrained(scale=..., device=...)`, batch in, batch out."""

    def __init__(self, scale: float, device: str):
        self.scale, self.device = scale, device
        self.batch_sizes: list[int] = []

    @classmethod
    def from_pretrained(cls, scale: float, device: str = "cpu") -> Scaler:
        return cls(scale, device)

    def __call__(self, batch: list[float]) -> list[tuple[float, int, str]]:
        self.batch_sizes.append(len(batch))
        return [(self.scale * x, len(batch), self.device) for x in batch]


@pytest.fixture(scope="session")
def ray_cpus():
    """One in-process Ray instance with 2 CPUs for the batch tests (start-up takes a few seconds)."""
    pytest.importorskip("ray")
    import ray

    from pipelines.batch import EngineOptions, start_ray

    start_ray(EngineOptions(workers=2, object_store_mb=256))
    yield 2
    ray.shutdown()


class GroundTruthDepth:
    """A stand-in for the learned depth model on an actor: `from_pretrained(weights=ROOT, ...)`
    returns the true depth (ROOT/<scene>/gt/depth/<stem>.npy) of each image it is given, found by
    the image's pixels, and logs each call's batch size into ROOT/calls/."""

    def __init__(self, weights, base=None, dtype=None, device="cpu"):
        from calib.image_io import read_image

        self.root = Path(weights)
        self.by_pixels = {}
        for depth_file in sorted(self.root.glob("*/gt/depth/*.npy")):
            scene = depth_file.parents[2]
            image = next((scene / "images").glob(depth_file.stem + ".*"))
            self.by_pixels[self._key(read_image(image).rgb)] = np.load(depth_file)

    @staticmethod
    def _key(rgb) -> str:
        import hashlib

        return hashlib.sha1(np.clip(np.round(np.asarray(rgb) * 255), 0, 255).astype(np.uint8).tobytes()).hexdigest()

    @classmethod
    def from_pretrained(cls, **kwargs):
        return cls(**kwargs)

    def __call__(self, items, domain="outdoor"):
        (self.root / "calls").mkdir(exist_ok=True)
        (self.root / "calls" / f"{os.getpid()}-{len(list((self.root / 'calls').iterdir()))}.txt").write_text(
            f"{len(items)} {domain}")
        return [self.by_pixels[self._key(rgb)] for rgb, _ in items]


def suite_measure(ctx, row: str, rec: dict) -> str:
    """A stand-in for a benchmark's measure: records what the run was given."""
    rec.update(registered=len(ctx.view_names), ok=True, max_rel_rot_deg=float(ctx.seed), zoom_seen=ctx.args.zoom,
               size_seen=ctx.args.max_side, views_seen=list(ctx.view_names))
    return "ok"
