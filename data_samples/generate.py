"""Render the bundled toy room: a textured room with an object cluster, seen by 8 cameras with
different focal lengths, with exact intrinsics, camera-to-world poses and z-depth.

Pure numpy ray casting (no OpenGL): every primitive has a vectorised ray intersection; the
colour of a pixel is the mean of `supersample`² jittered rays (stratified inside the pixel),
its depth the z-depth of the ray through the pixel centre.

Frames and units: world z up, floor at z = 0, metres. Cameras use OpenCV axes (x right,
y down, z forward) and OpenCV pixels (centre of pixel (u, v) at (u, v); the ray of pixel
(u, v) is K⁻¹ [u, v, 1]). Poses are camera-to-world 4x4.

Determinism: everything random comes from `numpy.random.default_rng` seeded by the scene seed
and the view index; no threads. The same seed gives the same PNG pixels and depth values.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.camera import Intrinsics
from calib.geometry import look_at

logger = logging.getLogger(__name__)

#: Bump when the rendered output changes for the same seed.
GENERATOR_VERSION = "1"
POSE_CONVENTION = "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)"
DEFAULT_OUT = Path(__file__).resolve().parent / "toy_room"
DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 240
DEFAULT_SUPERSAMPLE = 3
DEFAULT_VIEWS = 8

# Room: x in [-2, 2] (width), y in [-1.5, 4] (depth, open at y = -1.5 behind the cameras),
# z in [0, 3] (height). Metres.
ROOM_X = (-2.0, 2.0)
ROOM_Y = (-1.5, 4.0)
ROOM_Z = (0.0, 3.0)
#: Point the cameras look at (centre of the object cluster), metres.
CLUSTER_CENTRE = np.array([0.0, 2.6, 0.45])
#: Direction towards the light (world frame), and the ambient / diffuse shares of the shading.
LIGHT_DIR = np.array([-0.45, -0.6, 0.75]) / np.linalg.norm([-0.45, -0.6, 0.75])
AMBIENT, DIFFUSE = 0.5, 0.5
#: Horizontal fields of view (degrees) of views 0..7; neighbours 5-7° apart so overlaps stay large.
VIEW_HFOV_DEG = (35.0, 40.0, 45.0, 50.0, 56.0, 62.0, 68.0, 75.0)
#: Camera distance from the cluster centre: r = a + b * (75° - hfov) / 40° (metres).
CAMERA_DISTANCE_M = (2.3, 0.8)
#: Mean camera height above the floor (metres).
CAMERA_HEIGHT_M = 1.35
#: Azimuth step between neighbouring cameras on the arc around the cluster (degrees).
AZIMUTH_STEP_DEG = 9.0
#: Principal-point offsets (pixels at 320 px width, scaled with the width) of the off-centre views.
PRINCIPAL_OFFSETS = {3: (5.0, -3.0), 6: (-4.0, 4.0)}

_EPS = 1e-6


# ----------------------------------------------------------------------------------------
# textures
# ----------------------------------------------------------------------------------------
@dataclass
class Texture:
    """Albedo image (h, w, 3) float32 in [0, 1] covering a surface patch at `density` texels/metre;
    surface coordinate (s, r) metres maps to texel (s * density, r * density)."""

    albedo: np.ndarray
    density: float

    def sample(self, s: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Bilinear lookup (clamped at the border) at surface coordinates (s, r) metres -> (N, 3)."""
        h, w = self.albedo.shape[:2]
        x = np.clip(np.asarray(s) * self.density, 0.0, w - 1.0)
        y = np.clip(np.asarray(r) * self.density, 0.0, h - 1.0)
        x0 = np.minimum(x.astype(np.int64), w - 2)
        y0 = np.minimum(y.astype(np.int64), h - 2)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        a = self.albedo
        top = a[y0, x0] * (1 - fx) + a[y0, x0 + 1] * fx
        bottom = a[y0 + 1, x0] * (1 - fx) + a[y0 + 1, x0 + 1] * fx
        return top * (1 - fy) + bottom * fy


def _smooth_upsample(grid: np.ndarray, height: int, width: int, cell: float) -> np.ndarray:
    """Value-noise interpolation (smoothstep weights) of a coarse (gh, gw, C) grid with `cell`
    texels between lattice points onto (height, width, C)."""
    y = np.arange(height) / cell
    x = np.arange(width) / cell
    y0 = y.astype(np.int64)
    x0 = x.astype(np.int64)
    wy = y - y0
    wx = x - x0
    wy = (wy * wy * (3 - 2 * wy)).astype(grid.dtype)[:, None, None]
    wx = (wx * wx * (3 - 2 * wx)).astype(grid.dtype)[None, :, None]
    rows = grid[y0] * (1 - wy) + grid[y0 + 1] * wy  # (height, gw, C)
    return rows[:, x0] * (1 - wx) + rows[:, x0 + 1] * wx


def _noise(rng: np.random.Generator, height: int, width: int, cell: float, channels: int) -> np.ndarray:
    gh = int(math.ceil(height / cell)) + 2
    gw = int(math.ceil(width / cell)) + 2
    grid = rng.standard_normal((gh, gw, channels)).astype(np.float32)
    return _smooth_upsample(grid, height, width, cell)


def _fbm(rng: np.random.Generator, height: int, width: int, cells: tuple[float, ...], channels: int) -> np.ndarray:
    """Multi-scale noise: octaves with lattice spacings `cells` (texels), amplitude ~ cell^0.5."""
    total = np.zeros((height, width, channels), np.float32)
    norm = 0.0
    for cell in cells:
        amp = cell**0.5
        total += amp * _noise(rng, height, width, cell, channels)
        norm += amp * amp
    return total / np.float32(math.sqrt(norm))


def _random_colours(rng: np.random.Generator, n: int, saturation: np.ndarray | float) -> np.ndarray:
    """n random colours (n, 3) in [0.05, 0.95]: a random hue on a smooth wheel, random value."""
    hue = rng.uniform(0, 1, (n, 1))
    wheel = 0.5 + 0.5 * np.cos(2 * np.pi * ((np.array([0.0, 2.0, 4.0]) / 6.0 + hue) % 1.0))
    value = rng.uniform(0.2, 0.95, (n, 1))
    sat = np.broadcast_to(np.asarray(saturation, float).reshape(-1, 1), (n, 1))
    return np.clip(value * ((1 - sat) + sat * wheel), 0.05, 0.95).astype(np.float32)


def _draw_blobs(rng: np.random.Generator, img: np.ndarray, count: int, r_min: float, r_max: float) -> None:
    """Paint `count` soft-edged ellipses of random colour, size (texels) and opacity in place."""
    h, w = img.shape[:2]
    radius = np.exp(rng.uniform(math.log(r_min), math.log(r_max), count))
    aspect = rng.uniform(0.4, 1.0, count)
    angle = rng.uniform(0, np.pi, count)
    centre_x, centre_y = rng.uniform(0, w, count), rng.uniform(0, h, count)
    colours = _random_colours(rng, count, rng.uniform(0.2, 0.9, count))
    alpha = rng.uniform(0.45, 1.0, count)
    for k in range(count):
        rad, cx, cy = radius[k], centre_x[k], centre_y[k]
        x0, x1 = max(0, int(cx - rad - 2)), min(w, int(cx + rad + 3))
        y0, y1 = max(0, int(cy - rad - 2)), min(h, int(cy + rad + 3))
        if x0 >= x1 or y0 >= y1:
            continue
        dx = np.arange(x0, x1)[None, :] - cx
        dy = np.arange(y0, y1)[:, None] - cy
        ca, sa = math.cos(angle[k]), math.sin(angle[k])
        u = (ca * dx + sa * dy) / rad
        v = (ca * dy - sa * dx) / (rad * aspect[k])
        # ~1 texel wide soft edge, so the painted texture itself is antialiased
        cover = (np.clip((1.0 - np.sqrt(u * u + v * v)) * rad, 0.0, 1.0) * alpha[k]).astype(np.float32)
        patch = img[y0:y1, x0:x1]
        patch += (colours[k] - patch) * cover[..., None]


def _checker(rng: np.random.Generator, height: int, width: int, cell: int) -> np.ndarray:
    """Checkerboard of random-coloured cells (no two cells alike, so matching is unambiguous)."""
    gh, gw = height // cell + 1, width // cell + 1
    colours = _random_colours(rng, gh * gw, rng.uniform(0.3, 0.9, gh * gw)).reshape(gh, gw, 3)
    colours[(np.add.outer(np.arange(gh), np.arange(gw)) % 2) == 1] *= 0.55
    ys = np.arange(height) // cell
    xs = np.arange(width) // cell
    return colours[ys[:, None], xs[None, :]]


def _blob_count(area_texels: float, r_min: float, r_max: float, coverage: float) -> int:
    """Number of blobs with log-uniform radii in [r_min, r_max] texels covering `coverage` x area."""
    mean_r2 = (r_max**2 - r_min**2) / (2 * math.log(r_max / r_min))
    return int(coverage * area_texels / (math.pi * 0.7 * mean_r2))


#: Per style: blob radii (metres) and coverage (total blob area / surface area).
_BLOBS = {"floor": (0.008, 0.05, 0.6), "wall": (0.012, 0.12, 1.1), "object": (0.005, 0.045, 1.4)}


def make_texture(rng: np.random.Generator, size_m: tuple[float, float], density: float, style: str) -> Texture:
    """Procedural, non-repetitive albedo for a (width, height) metre patch at `density` texels/m.

    style: "floor" (random-colour tiles), "wall" (wallpaper of blobs), "object" (vivid blobs,
    half of them over a random-colour checker). All: multi-scale noise and fine grain.
    """
    width = int(math.ceil(size_m[0] * density)) + 2
    height = int(math.ceil(size_m[1] * density)) + 2
    base = _random_colours(rng, 1, 0.5 if style != "object" else 0.8)[0]
    cells = tuple(c * density for c in (0.6, 0.2, 0.07, 0.025)) + (3.0,)
    lum = _fbm(rng, height, width, cells, 1)
    chroma = _fbm(rng, height, width, (0.35 * density, 0.1 * density), 3)
    img = base + 0.24 * lum + 0.10 * chroma
    if style == "floor":
        img = 0.55 * img + 0.45 * _checker(rng, height, width, max(4, int(0.3 * density)))
    elif style == "object" and rng.uniform() < 0.5:
        img = 0.5 * img + 0.5 * _checker(rng, height, width, max(4, int(rng.uniform(0.06, 0.12) * density)))
    r_min, r_max, coverage = _BLOBS[style]
    r_min, r_max = max(1.5, r_min * density), max(2.0, r_max * density)
    _draw_blobs(rng, img, _blob_count(width * height, r_min, r_max, coverage), r_min, r_max)
    grain = _fbm(rng, height, width, (2.0, 1.2), 1)
    img = img * (1.0 + 0.16 * grain)
    return Texture(np.clip(img, 0.03, 0.97).astype(np.float32), float(density))


# ----------------------------------------------------------------------------------------
# primitives: intersect(o, d) -> t (z-depth because d has z_cam = 1), shade(points) -> albedo, normal
# ----------------------------------------------------------------------------------------
class Primitive:
    name: str

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:  # (N,) t, inf on miss
        raise NotImplementedError

    def shade(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # albedo (N,3), normal (N,3)
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        raise NotImplementedError


@dataclass
class Rectangle(Primitive):
    """Planar rectangle p0 + s e1 + r e2, s in [0, a], r in [0, b]; normal = e1 x e2 (world)."""

    name: str
    p0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    extent: tuple[float, float]
    texture: Texture

    def __post_init__(self) -> None:
        self.normal = np.cross(self.e1, self.e2)

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        denom = dirs @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.p0 - origin) @ self.normal) / denom
        q = origin + dirs * t[:, None] - self.p0
        s, r = q @ self.e1, q @ self.e2
        ok = (t > _EPS) & (s >= 0) & (s <= self.extent[0]) & (r >= 0) & (r <= self.extent[1])
        return np.where(ok, t, np.inf)

    def shade(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = points - self.p0
        return self.texture.sample(q @ self.e1, q @ self.e2), np.broadcast_to(self.normal, points.shape)

    def describe(self) -> dict[str, Any]:
        return {"type": "rectangle", "name": self.name, "p0": self.p0, "e1": self.e1, "e2": self.e2,
                "extent_m": list(self.extent)}


def _yaw(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box(Primitive):
    """Box with centre `centre`, half sizes `half` along its local axes, rotated by `yaw_deg`
    about world z. Each face has its own texture (index: 2 * axis + (sign > 0))."""

    name: str
    centre: np.ndarray
    half: np.ndarray
    yaw_deg: float
    textures: list[Texture]

    def __post_init__(self) -> None:
        self.R = _yaw(self.yaw_deg)  # local -> world

    def _slab(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit ray parameters of the box (slab method in the box frame)."""
        o_local = (origin - self.centre) @ self.R
        t_near = np.full(len(dirs), -np.inf)
        t_far = np.full(len(dirs), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):
                d_k = dirs[:, 0] * self.R[0, k] + dirs[:, 1] * self.R[1, k] + dirs[:, 2] * self.R[2, k]
                o_k = o_local[..., k]
                t1 = (-self.half[k] - o_k) / d_k
                t2 = (self.half[k] - o_k) / d_k
                t_near = np.fmax(t_near, np.fmin(t1, t2))  # fmax/fmin skip the NaN of 0/0
                t_far = np.fmin(t_far, np.fmax(t1, t2))
        return t_near, t_far

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        t_near, t_far = self._slab(origin, dirs)
        ok = (t_near <= t_far) & (t_near > _EPS)
        return np.where(ok, t_near, np.inf)

    def shade(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        local = (points - self.centre) @ self.R
        rel = np.abs(local) / self.half
        axis = np.argmax(rel, axis=1)
        sign = np.sign(local[np.arange(len(local)), axis])
        normal_local = np.zeros_like(local)
        normal_local[np.arange(len(local)), axis] = sign
        albedo = np.empty_like(local)
        face = 2 * axis + (sign > 0)
        for f in range(6):
            sel = face == f
            if not np.any(sel):
                continue
            a1, a2 = [k for k in range(3) if k != f // 2]
            s = local[sel, a1] + self.half[a1]
            r = self.half[a2] - local[sel, a2] if a2 == 2 else local[sel, a2] + self.half[a2]
            albedo[sel] = self.textures[f].sample(s, r)
        return albedo, normal_local @ self.R.T

    def describe(self) -> dict[str, Any]:
        return {"type": "box", "name": self.name, "centre": self.centre, "half_size_m": self.half,
                "yaw_deg": self.yaw_deg}


@dataclass
class Sphere(Primitive):
    """Sphere; texture coordinates (R * longitude, R * colatitude) metres, seam facing +y (away)."""

    name: str
    centre: np.ndarray
    radius: float
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        oc = origin - self.centre
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = np.sum(dirs * oc, axis=-1)
        c = np.sum(oc * oc, axis=-1) - self.radius**2
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t = (-b - sq) / a
        return np.where((disc >= 0) & (t > _EPS), t, np.inf)

    def shade(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = (points - self.centre) / self.radius
        lon = np.arctan2(n[:, 0], -n[:, 1]) + np.pi  # 0 / 2 pi seam on the +y side, away from the cameras
        colat = np.arccos(np.clip(n[:, 2], -1, 1))
        return self.texture.sample(self.radius * lon, self.radius * colat), n

    def describe(self) -> dict[str, Any]:
        return {"type": "sphere", "name": self.name, "centre": self.centre, "radius_m": self.radius}


@dataclass
class Cylinder(Primitive):
    """Vertical cylinder standing on z = base[2], closed by a top cap; side texture
    (R * angle, height), cap texture (x, y) metres."""

    name: str
    base: np.ndarray
    radius: float
    height: float
    side_texture: Texture
    cap_texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = (origin - self.base).T  # (3,) or (3, N)
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        a = dx * dx + dy * dy
        b = dx * o[0] + dy * o[1]
        c = o[0] ** 2 + o[1] ** 2 - self.radius**2
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            z = o[2] + t_side * dz
            side_ok = (disc >= 0) & (a > 0) & (t_side > _EPS) & (z >= 0) & (z <= self.height)
            t_cap = (self.height - o[2]) / dz
        xc = o[0] + t_cap * dx
        yc = o[1] + t_cap * dy
        cap_ok = (t_cap > _EPS) & (xc * xc + yc * yc <= self.radius**2)
        t = np.where(side_ok, t_side, np.inf)
        return np.where(cap_ok & (t_cap < t), t_cap, t)

    def shade(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = points - self.base
        on_cap = p[:, 2] >= self.height - 1e-7
        normal = np.zeros_like(p)
        normal[:, :2] = p[:, :2] / self.radius
        normal[on_cap] = (0.0, 0.0, 1.0)
        albedo = np.empty_like(p)
        side = ~on_cap
        angle = np.arctan2(p[side, 0], -p[side, 1]) + np.pi
        albedo[side] = self.side_texture.sample(self.radius * angle, self.height - p[side, 2])
        albedo[on_cap] = self.cap_texture.sample(p[on_cap, 0] + self.radius, p[on_cap, 1] + self.radius)
        return albedo, normal

    def describe(self) -> dict[str, Any]:
        return {"type": "cylinder", "name": self.name, "base": self.base, "radius_m": self.radius,
                "height_m": self.height}


# ----------------------------------------------------------------------------------------
# scene and cameras
# ----------------------------------------------------------------------------------------
@dataclass
class ToyRoom:
    """The primitives of the room and its objects (world frame, metres), with their textures."""

    seed: int
    primitives: list[Primitive] = field(default_factory=list)

    def describe(self) -> list[dict[str, Any]]:
        return [p.describe() for p in self.primitives]


def build_room(seed: int = 0) -> ToyRoom:
    """Room (floor, 3 walls, ceiling) and a cluster of boxes, spheres and a cylinder, textured
    deterministically from `seed`."""
    rng = np.random.default_rng([seed, 7919])
    (x0, x1), (y0, y1), (z0, z1) = ROOM_X, ROOM_Y, ROOM_Z
    W, D, H = x1 - x0, y1 - y0, z1 - z0
    ex, ey, ez = np.eye(3)
    wall_density, obj_density = 220.0, 400.0  # texels per metre: ~ the pixel footprint at 640 px
    room = ToyRoom(seed)
    prims = room.primitives
    # Rectangles with normals pointing into the room (e1 x e2).
    prims.append(Rectangle("floor", np.array([x0, y0, z0]), ex, ey, (W, D),
                           make_texture(rng, (W, D), wall_density, "floor")))
    prims.append(Rectangle("back_wall", np.array([x1, y1, z1]), -ex, -ez, (W, H),
                           make_texture(rng, (W, H), wall_density, "wall")))
    prims.append(Rectangle("left_wall", np.array([x0, y1, z1]), -ey, -ez, (D, H),
                           make_texture(rng, (D, H), wall_density, "wall")))
    prims.append(Rectangle("right_wall", np.array([x1, y0, z1]), ey, -ez, (D, H),
                           make_texture(rng, (D, H), wall_density, "wall")))
    prims.append(Rectangle("ceiling", np.array([x0, y1, z1]), ex, -ey, (W, D),
                           make_texture(rng, (W, D), 60.0, "wall")))  # out of view

    def box(name: str, centre, half, yaw: float) -> Box:
        half = np.asarray(half, float)
        texs = []
        for f in range(6):
            a1, a2 = [k for k in range(3) if k != f // 2]
            texs.append(make_texture(rng, (2 * half[a1], 2 * half[a2]), obj_density, "object"))
        return Box(name, np.asarray(centre, float), half, yaw, texs)

    def sphere(name: str, centre, radius: float) -> Sphere:
        tex = make_texture(rng, (2 * np.pi * radius, np.pi * radius), obj_density, "object")
        return Sphere(name, np.asarray(centre, float), radius, tex)

    prims.append(box("box_a", (-0.55, 2.5, 0.30), (0.30, 0.25, 0.30), 20.0))
    prims.append(box("box_b_tall", (0.45, 2.95, 0.50), (0.22, 0.22, 0.50), -15.0))
    prims.append(box("box_c_on_a", (-0.52, 2.48, 0.72), (0.15, 0.12, 0.12), 52.0))
    prims.append(box("crate", (0.85, 2.05, 0.13), (0.26, 0.18, 0.13), 35.0))
    prims.append(sphere("ball_floor", (0.05, 2.05, 0.25), 0.25))
    prims.append(sphere("ball_on_b", (0.45, 2.95, 1.18), 0.18))
    radius, height = 0.2, 0.8
    prims.append(Cylinder("cylinder", np.array([-0.2, 3.35, 0.0]), radius, height,
                          make_texture(rng, (2 * np.pi * radius, height), obj_density, "object"),
                          make_texture(rng, (2 * radius, 2 * radius), obj_density, "object")))
    return room


def view_name(index: int) -> str:
    return f"view_{index:02d}.png"


def make_cameras(seed: int = 0, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                 n_views: int = DEFAULT_VIEWS) -> list[tuple[str, Intrinsics, np.ndarray]]:
    """[(file name, Intrinsics, cam_to_world 4x4)] for cameras on an arc around the cluster.

    HFoV 35° ... 75° (VIEW_HFOV_DEG); narrow views stand farther away (r = 3.1 m at 35°,
    2.3 m at 75°) so the cluster keeps a similar size; neighbours are 9° apart in azimuth
    (baselines 0.40-0.49 m, ~10 % of the scene depth); two views have an off-centre principal
    point; looks at jittered points near the cluster with a roll of up to 3°.
    """
    if not 2 <= n_views <= len(VIEW_HFOV_DEG):
        raise ValueError(f"n_views must be in [2, {len(VIEW_HFOV_DEG)}], got {n_views}")
    rng = np.random.default_rng([seed, 104729])
    cams = []
    for i in range(n_views):
        hfov = VIEW_HFOV_DEG[i]
        fx = 0.5 * width / math.tan(math.radians(hfov) / 2)
        du, dv = PRINCIPAL_OFFSETS.get(i, (0.0, 0.0))
        scale = width / DEFAULT_WIDTH
        K = Intrinsics(fx, fx, (width - 1) / 2 + du * scale, (height - 1) / 2 + dv * scale, width, height)
        az = math.radians((i - (n_views - 1) / 2) * AZIMUTH_STEP_DEG)
        r = CAMERA_DISTANCE_M[0] + CAMERA_DISTANCE_M[1] * (75.0 - hfov) / 40.0
        eye = CLUSTER_CENTRE + np.array([r * math.sin(az), -r * math.cos(az), 0.0])
        eye[2] = CAMERA_HEIGHT_M + 0.12 * math.sin(0.8 * i + 0.3)  # smooth: neighbours <= 0.1 m apart
        target = CLUSTER_CENTRE + rng.uniform(-0.12, 0.12, 3) * np.array([1.0, 1.0, 0.5])
        cams.append((view_name(i), K, look_at(eye, target, up=(0.0, 0.0, 1.0), roll=math.radians(rng.uniform(-3.0, 3.0)))))
    return cams


# ----------------------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------------------
@dataclass
class RenderedView:
    """One rendered view: rgb (H, W, 3) uint8, depth_m (H, W) float32 z-depth in metres of the ray
    through each pixel centre, exact intrinsics and the camera-to-world pose (OpenCV axes)."""

    name: str
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    cam_to_world: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "intrinsics": self.intrinsics.to_dict(),
                "cam_to_world": self.cam_to_world.tolist()}


def _trace(room: ToyRoom, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray: (t (N,), primitive index (N,), -1 on a miss)."""
    best_t = np.full(len(dirs), np.inf)
    best_id = np.full(len(dirs), -1, np.int64)
    for k, prim in enumerate(room.primitives):
        t = prim.intersect(origin, dirs)
        closer = t < best_t
        best_t[closer] = t[closer]
        best_id[closer] = k
    return best_t, best_id


def _in_shadow(room: ToyRoom, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) bool: the light (directional, inside the room) is blocked by an object."""
    origins = points + 1e-5 * normals
    dirs = np.broadcast_to(LIGHT_DIR, points.shape)
    blocked = np.zeros(len(points), bool)
    for prim in room.primitives:
        if not isinstance(prim, Rectangle):  # walls and ceiling cast no shadow
            blocked |= np.isfinite(prim.intersect(origins, dirs))
    return blocked


def _shade(room: ToyRoom, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Lambertian colour (N, 3) with object shadows of the nearest hit of every ray (black on a miss)."""
    t, ids = _trace(room, origin, dirs)
    colour = np.zeros((len(dirs), 3))
    for k, prim in enumerate(room.primitives):
        sel = np.nonzero(ids == k)[0]
        if len(sel) == 0:
            continue
        points = origin + dirs[sel] * t[sel, None]
        albedo, normal = prim.shade(points)
        lambert = np.clip(normal @ LIGHT_DIR, 0.0, None)
        lit = lambert > 0
        lambert[np.nonzero(lit)[0][_in_shadow(room, points[lit], normal[lit])]] = 0.0
        colour[sel] = albedo * (AMBIENT + DIFFUSE * lambert)[:, None]
    return colour


def _pixel_dirs_world(K: Intrinsics, cam_to_world: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World directions R K⁻¹ [u, v, 1] (camera z = 1, so ray parameter t is the z-depth)."""
    x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    R = cam_to_world[:3, :3]
    return np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] for i in range(3)], axis=-1)


def render_view(index: int, seed: int = 0, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                supersample: int = DEFAULT_SUPERSAMPLE, n_views: int = DEFAULT_VIEWS,
                room: ToyRoom | None = None, rows_per_chunk: int = 32) -> RenderedView:
    """Render view `index` of the toy room (pass `room` to reuse the built textures)."""
    if not 0 <= index < n_views:
        raise ValueError(f"view index {index} outside [0, {n_views})")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    room = build_room(seed) if room is None else room
    if room.seed != seed:
        raise ValueError(f"room was built with seed {room.seed}, not {seed}")
    name, K, c2w = make_cameras(seed, width, height, n_views)[index]
    origin = c2w[:3, 3].copy()
    rng = np.random.default_rng([seed, 31337, index])
    ss = supersample
    # Stratified jitter: sample (a, b) of pixel (u, v) at u - 0.5 + (a + U) / ss.
    jitter = rng.uniform(0.0, 1.0, (height, width, ss * ss, 2))
    strata = np.stack(np.meshgrid(np.arange(ss), np.arange(ss), indexing="xy"), -1).reshape(-1, 2)
    offsets = (strata[None, None] + jitter) / ss - 0.5  # (H, W, ss², 2): (du, dv)
    rgb = np.empty((height, width, 3))
    depth = np.empty((height, width))
    u_grid = np.arange(width, dtype=np.float64)
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        v_pix, u_pix = np.meshgrid(np.arange(r0, r1, dtype=np.float64), u_grid, indexing="ij")
        off = offsets[r0:r1]
        u = (u_pix[..., None] + off[..., 0]).reshape(-1)
        v = (v_pix[..., None] + off[..., 1]).reshape(-1)
        colour = _shade(room, origin, _pixel_dirs_world(K, c2w, u, v))
        rgb[r0:r1] = colour.reshape(r1 - r0, width, ss * ss, 3).mean(axis=2)
        t, _ = _trace(room, origin, _pixel_dirs_world(K, c2w, u_pix.reshape(-1), v_pix.reshape(-1)))
        depth[r0:r1] = t.reshape(r1 - r0, width)
    depth[~np.isfinite(depth)] = 0.0
    rgb8 = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    return RenderedView(name, rgb8, depth.astype(np.float32), K, c2w)


def scene_description(seed: int, width: int, height: int, supersample: int, n_views: int,
                      room: ToyRoom | None = None) -> dict[str, Any]:
    """Content of gt/scene.json: generator version and parameters (no timings, so it is reproducible)."""
    room = build_room(seed) if room is None else room
    return {
        "generator": "data_samples.generate", "version": GENERATOR_VERSION, "seed": seed,
        "width": width, "height": height, "supersample": supersample, "n_views": n_views,
        "units": "metres", "world_frame": "z up, floor at z = 0",
        "pose_convention": POSE_CONVENTION,
        "room_m": {"x": ROOM_X, "y": ROOM_Y, "z": ROOM_Z, "open_side": "y = %.1f" % ROOM_Y[0]},
        "cluster_centre_m": CLUSTER_CENTRE, "light_dir_world": LIGHT_DIR,
        "shading": {"model": "lambertian", "ambient": AMBIENT, "diffuse": DIFFUSE},
        "depth": "float32 z-depth in metres of the ray through each pixel centre; 0 = no hit",
        "primitives": room.describe(),
    }


def cameras_json(views: list[tuple[str, Intrinsics, np.ndarray]]) -> dict[str, Any]:
    """gt/cameras.json content in the project format."""
    return {
        "pose_convention": POSE_CONVENTION,
        "units": "metres",
        "images": {name: {"intrinsics": K.to_dict(), "cam_to_world": np.asarray(T).tolist()}
                   for name, K, T in views},
    }


def save_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(rgb, mode="RGB").save(path, format="PNG", optimize=True)


def render_scene(out_dir: str | Path = DEFAULT_OUT, seed: int = 0, width: int = DEFAULT_WIDTH,
                 height: int = DEFAULT_HEIGHT, supersample: int = DEFAULT_SUPERSAMPLE,
                 n_views: int = DEFAULT_VIEWS, overwrite: bool = False) -> Path:
    """Render all views into `out_dir` (images/, gt/cameras.json, gt/depth/*.npy, gt/scene.json).

    The folder is written under a temporary name and renamed at the end; an existing
    `out_dir` is replaced only with `overwrite=True`. Returns `out_dir`.
    """
    from pipelines._common import atomic_output_dir, write_json

    out_dir = Path(out_dir)
    start = time.perf_counter()
    with atomic_output_dir(out_dir, overwrite=overwrite) as tmp:
        room = build_room(seed)
        logger.info("built room textures in %.1f s", time.perf_counter() - start)
        (tmp / "images").mkdir()
        (tmp / "gt" / "depth").mkdir(parents=True)
        views = make_cameras(seed, width, height, n_views)
        for i in range(n_views):
            view = render_view(i, seed, width, height, supersample, n_views, room=room)
            save_png(tmp / "images" / view.name, view.rgb)
            np.save(tmp / "gt" / "depth" / f"{Path(view.name).stem}.npy", view.depth_m)
            logger.info("rendered %s (%.1f s so far)", view.name, time.perf_counter() - start)
        write_json(tmp / "gt" / "cameras.json", cameras_json(views))
        write_json(tmp / "gt" / "scene.json", scene_description(seed, width, height, supersample, n_views, room))
    logger.info("wrote %s in %.1f s", out_dir, time.perf_counter() - start)
    return out_dir


def main(argv: list[str] | None = None) -> int:
    """Console script `make_sample_scene [-o OUT] [--seed N] [--overwrite]`."""
    from pipelines._common import cli_entry, setup_logging

    @cli_entry
    def _run(args_list: list[str] | None) -> int:
        parser = argparse.ArgumentParser(prog="make_sample_scene", description=__doc__.splitlines()[0])
        parser.add_argument("-o", "--out", type=Path, default=DEFAULT_OUT, help="output folder (default: %(default)s)")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--width", type=int, default=DEFAULT_WIDTH)
        parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT)
        parser.add_argument("--supersample", type=int, default=DEFAULT_SUPERSAMPLE,
                            help="jittered rays per pixel = N x N (default: %(default)s)")
        parser.add_argument("--views", type=int, default=DEFAULT_VIEWS, help="2 to 8 (default: %(default)s)")
        parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
        parser.add_argument("-q", "--quiet", action="store_true")
        args = parser.parse_args(args_list)
        setup_logging(args.quiet)
        for name in ("width", "height", "supersample"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name} must be positive, got {getattr(args, name)}")
        make_cameras(args.seed, args.width, args.height, args.views)  # validates --views before any work
        render_scene(args.out, args.seed, args.width, args.height, args.supersample, args.views, args.overwrite)
        return 0

    return _run(argv)


if __name__ == "__main__":
    raise SystemExit(main())
