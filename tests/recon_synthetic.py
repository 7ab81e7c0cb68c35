"""A tiny ray-cast scene for the reconstruction tests: three textured planes (back wall, floor,
left wall) and a textured box, seen by pinhole cameras with exact intrinsics, poses and depth.

OpenCV camera axes (x right, y down, z forward), world = camera 0's frame at the origin looking
along +z; metres. Rendering is numpy + cv2.remap only (about 20 ms per 320x240 view).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.camera import Intrinsics
from calib.geometry import look_at


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    import cv2

    tex = np.zeros((size, size, 3), np.float32)
    for cell, amp in ((64, 0.35), (16, 0.3), (4, 0.25), (2, 0.1)):
        n = size // cell + 2
        grid = rng.random((n, n, 3)).astype(np.float32)
        tex += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
    # sharp blobs give SIFT good keypoints
    for _ in range(600):
        x, y = rng.integers(0, size, 2)
        r = int(rng.integers(2, 9))
        cv2.circle(tex, (int(x), int(y)), r, tuple(float(c) for c in rng.random(3)), -1)
    return np.clip(tex / tex.max(), 0, 1)


@dataclass
class Plane:
    """Points o + s*u + t*v, (s, t) in [0, su] x [0, sv] metres; texture covers the whole patch."""

    o: np.ndarray
    u: np.ndarray
    v: np.ndarray
    su: float
    sv: float
    tex: np.ndarray

    def intersect(self, C: np.ndarray, D: np.ndarray):
        n = np.cross(self.u, self.v)
        den = D @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.o - C) @ n) / den
        P = C + t[:, None] * D
        s = (P - self.o) @ self.u
        r = (P - self.o) @ self.v
        ok = (t > 1e-6) & (s >= 0) & (s <= self.su) & (r >= 0) & (r <= self.sv) & np.isfinite(t)
        return np.where(ok, t, np.inf), s, r

    def colour(self, s: np.ndarray, r: np.ndarray) -> np.ndarray:
        import cv2

        h, w = self.tex.shape[:2]
        n = len(s)
        cols = 1024
        rows = (n + cols - 1) // cols
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        mx[:n] = s / self.su * (w - 1)
        my[:n] = r / self.sv * (h - 1)
        out = cv2.remap(self.tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        return out.reshape(-1, 3)[:n]


def make_planes(seed: int = 0) -> list[Plane]:
    rng = np.random.default_rng(seed)
    X, Y, Z = np.eye(3)
    planes = [
        Plane(np.array([-4.0, -3.0, 6.0]), X, Y, 8.0, 4.6, _texture(rng)),  # back wall z = 6
        Plane(np.array([-4.0, 1.6, 0.5]), X, Z, 8.0, 5.5, _texture(rng)),  # floor y = 1.6
        Plane(np.array([-2.6, -3.0, 0.5]), Z, Y, 5.5, 4.6, _texture(rng)),  # left wall x = -2.6
    ]
    # a box (front face and right face) in the middle of the room
    planes.append(Plane(np.array([-0.4, 0.2, 3.6]), X, Y, 1.0, 1.4, _texture(rng, 256)))
    planes.append(Plane(np.array([0.6, 0.2, 3.6]), Z, Y, 1.0, 1.4, _texture(rng, 256)))
    return planes


def render(planes: list[Plane], cam: Intrinsics, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) float32 in [0, 1], z-depth (H, W) float32 metres, 0 = no hit)."""
    rays = cam.pixel_rays().reshape(-1, 3)
    D = rays @ c2w[:3, :3].T
    C = c2w[:3, 3]
    best = np.full(len(D), np.inf)
    rgb = np.zeros((len(D), 3), np.float32)
    for pl in planes:
        t, s, r = pl.intersect(C, D)
        closer = t < best
        if closer.any():
            best[closer] = t[closer]
            rgb[closer] = pl.colour(s[closer], r[closer])
    depth = np.where(np.isfinite(best), best, 0.0)  # rays have z = 1 in the camera: t is z-depth
    return rgb.reshape(cam.height, cam.width, 3), depth.reshape(cam.height, cam.width).astype(np.float32)


def default_rig(n: int = 3, width: int = 320, height: int = 240) -> list[tuple[Intrinsics, np.ndarray]]:
    """n cameras on an arc (0.35 m apart) looking at the box, with different focal lengths and
    slightly off-centre principal points."""
    out = []
    focals = [300.0, 360.0, 270.0, 330.0, 390.0, 250.0]
    for k in range(n):
        f = focals[k % len(focals)] * width / 320
        cam = Intrinsics(f, f * 1.002, (width - 1) / 2 + 3 * (k % 2), (height - 1) / 2 - 2 * (k % 3), width, height)
        centre = np.array([-0.5 + 0.35 * k, -0.1 * k, 0.05 * k])
        out.append((cam, look_at(centre, [0.1, 0.6, 4.2])))
    return out


def write_scene(folder: Path, n: int = 3, seed: int = 0, with_intrinsics: bool = True, with_gt: bool = True,
                width: int = 320, height: int = 240, rig=None) -> Path:
    """Render a SCENE_DIR: images/view_k.png, intrinsics.json, gt/cameras.json, gt/depth/*.npy."""
    import json

    import cv2

    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    planes = make_planes(seed)
    rig = rig or default_rig(n, width, height)
    intr, gt = {}, {}
    for k, (cam, T) in enumerate(rig):
        rgb, depth = render(planes, cam, T)
        name = f"view_{k}.png"
        cv2.imwrite(str(folder / "images" / name), cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        intr[name] = dict(cam.to_dict(), source="given", confidence=1.0)
        gt[name] = {"intrinsics": cam.to_dict(), "cam_to_world": T.tolist()}
        if with_gt:
            (folder / "gt" / "depth").mkdir(parents=True, exist_ok=True)
            np.save(folder / "gt" / "depth" / f"view_{k}.npy", depth)
    if with_intrinsics:
        (folder / "intrinsics.json").write_text(json.dumps(intr))
    if with_gt:
        (folder / "gt" / "cameras.json").write_text(json.dumps({
            "pose_convention": "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)",
            "units": "metres", "images": gt}))
    return folder
