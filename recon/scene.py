"""Result types shared by the reconstruction steps: pairwise pointmaps and the aligned scene."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics


@dataclass
class PairPrediction:
    """Pointmaps of the ordered view pair (i, j), both expressed in camera i's frame (OpenCV axes).

    points_i_in_i: (H_i, W_i, 3) float32, view i's pixels lifted into camera i's frame.
    points_j_in_i: (H_j, W_j, 3) float32, view j's pixels in camera i's frame.
    conf_i, conf_j: (H, W) float32 confidences >= 0 (0 where invalid); larger is better.
    valid_i, valid_j: (H, W) bool masks of pixels that carry a point.
    The arrays are at the working resolution of `intrinsics_i` / `intrinsics_j`.
    `metric` says whether the scale is metres; otherwise it is arbitrary per pair.
    """

    i: int
    j: int
    points_i_in_i: np.ndarray
    points_j_in_i: np.ndarray
    conf_i: np.ndarray
    conf_j: np.ndarray
    valid_i: np.ndarray
    valid_j: np.ndarray
    intrinsics_i: Intrinsics
    intrinsics_j: Intrinsics
    metric: bool = False
    cam_j_to_cam_i: np.ndarray | None = None  # 4x4 relative pose when the generator knows it
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.i}_{self.j}"

    @property
    def score(self) -> float:
        """Edge strength for spanning trees: mean confidence of both sides (DUSt3R's product form)."""
        ci = float(self.conf_i[self.valid_i].mean()) if self.valid_i.any() else 0.0
        cj = float(self.conf_j[self.valid_j].mean()) if self.valid_j.any() else 0.0
        return ci * cj * min(self.valid_i.mean(), self.valid_j.mean())

    def swapped(self) -> "PairPrediction":
        """The same prediction seen from view j (requires cam_j_to_cam_i)."""
        if self.cam_j_to_cam_i is None:
            raise ValueError("swapped() needs the relative pose cam_j_to_cam_i")
        T = np.linalg.inv(self.cam_j_to_cam_i)
        R, t = T[:3, :3], T[:3, 3]
        pj = (self.points_j_in_i.reshape(-1, 3) @ R.T + t).reshape(self.points_j_in_i.shape)
        pi = (self.points_i_in_i.reshape(-1, 3) @ R.T + t).reshape(self.points_i_in_i.shape)
        return PairPrediction(
            self.j, self.i, pj.astype(np.float32), pi.astype(np.float32), self.conf_j, self.conf_i,
            self.valid_j, self.valid_i, self.intrinsics_j, self.intrinsics_i, self.metric,
            T, dict(self.info),
        )


@dataclass
class Scene:
    """A globally aligned reconstruction.

    cam_to_world: list of 4x4 float64 camera-to-world poses (OpenCV camera axes).
    intrinsics: per-view Intrinsics at the working resolution of `depth`.
    depth: per-view (H, W) float32 z-depth; scale in metres when `metric`, else arbitrary.
    conf: per-view (H, W) float32 confidence; `masks`: per-view bool of trusted pixels.
    view_names: names of the reconstructed views; `skipped`: {name: reason} for the others.
    """

    view_names: list[str]
    cam_to_world: list[np.ndarray]
    intrinsics: list[Intrinsics]
    depth: list[np.ndarray]
    conf: list[np.ndarray]
    masks: list[np.ndarray]
    metric: bool = False
    skipped: dict[str, str] = field(default_factory=dict)
    loss: float = float("nan")
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.view_names)

    def points_world(self, k: int) -> np.ndarray:
        """(H, W, 3) world points of view k."""
        rays = self.intrinsics[k].pixel_rays()
        pts_cam = rays * self.depth[k][..., None]
        T = self.cam_to_world[k]
        return (pts_cam.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]).reshape(pts_cam.shape)

    def to_json(self) -> dict[str, Any]:
        return {
            "views": [
                {
                    "name": name,
                    "intrinsics": cam.to_dict(),
                    "cam_to_world": np.asarray(T).tolist(),
                }
                for name, cam, T in zip(self.view_names, self.intrinsics, self.cam_to_world)
            ],
            "metric": self.metric,
            "skipped": self.skipped,
            "loss": self.loss,
            "pose_convention": "camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)",
        }
