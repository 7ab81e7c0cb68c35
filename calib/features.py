"""Local features and descriptor matching, the one implementation the calibration and the
reconstruction share.

- `extract_features`: OpenCV SIFT with RootSIFT descriptors on an RGB or gray image.
- `match_features`: nearest neighbours on the descriptors with Lowe's ratio test and a mutual
  (cross) check; `method="exact"` (blockwise from one matrix product, the reconstruction's
  default) or `method="flann"` (approximate, FLANN randomised kd-trees, the calibration's).

Keypoints are OpenCV pixel coordinates (pixel centre of (u, v) at (u, v)) of the image that was
given (the working resolution).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from calib.image_io import to_gray_uint8

MATCH_METHODS = ("exact", "flann")


@dataclass
class Features:
    """SIFT keypoints and RootSIFT descriptors of one image.

    keypoints: (N, 2) float64 OpenCV pixel coordinates in an image of `size` = (width, height).
    descriptors: (N, 128) float32, L2-normalised RootSIFT.
    scales: (N,) float32 keypoint sizes in pixels.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray
    size: tuple[int, int]

    @property
    def width(self) -> int:
        return int(self.size[0])

    @property
    def height(self) -> int:
        return int(self.size[1])

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def to_json(self) -> dict[str, Any]:
        return {"num_keypoints": len(self), "size": list(self.size)}


def detect_rootsift(gray_u8: np.ndarray, max_features: int, contrast_threshold: float,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV SIFT on a (H, W) uint8 image -> (keypoints (N, 2) float64 OpenCV pixels, RootSIFT
    descriptors (N, 128) float32 with unit L2 norm, keypoint sizes (N,) float64 px). `mask` (H, W)
    bool limits detection."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=contrast_threshold)
    cv_mask = None if mask is None else (np.asarray(mask, dtype=np.uint8) * 255)
    kps, desc = sift.detectAndCompute(gray_u8, cv_mask)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0)
    # RootSIFT: L1-normalise, square root -> unit L2 norm
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    desc = np.sqrt(desc)
    # OpenCV keypoints use pixel centres at integers already (same convention as the project)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    return pts, desc, np.array([k.size for k in kps], dtype=np.float64)


def extract_features(image: np.ndarray, max_features: int = 8000, mask: np.ndarray | None = None,
                     contrast_threshold: float = 0.02) -> Features:
    """SIFT (at most `max_features`, the strongest) with RootSIFT descriptors on an (H, W, 3) RGB
    or (H, W) gray image, float in [0, 1] or uint8 gray. `mask` (H, W) bool limits detection
    (e.g. to the foreground of an object on black). The calibration uses contrast_threshold 0.015
    (more keypoints on weakly textured walls), the reconstruction 0.02."""
    gray = to_gray_uint8(image)
    h, w = gray.shape
    pts, desc, scales = detect_rootsift(gray, max_features, contrast_threshold, mask)
    return Features(pts, desc, scales.astype(np.float32), (w, h))


class DescriptorIndex:
    """Approximate nearest-neighbour index (FLANN randomised kd-trees) over one image's
    descriptors, built once and queried by every other image (`match_features(method="flann")`)."""

    def __init__(self, features: Features):
        import cv2

        self.n = len(features)
        self.matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
        if self.n >= 2:
            self.matcher.add([features.descriptors])
            self.matcher.train()

    def knn(self, query: np.ndarray, k: int):
        return self.matcher.knnMatch(query, k=k)


def build_indices(features: Sequence[Features | None]) -> list[DescriptorIndex | None]:
    """FLANN indices of several images, in order (None stays None). The randomised kd-trees draw
    from OpenCV's global generator, so it is first reset to its default state: the trees, and the
    matches, are then those of a fresh process, whatever ran before (or ran in another process)."""
    import cv2

    cv2.setRNGSeed(0)  # seed 0 -> OpenCV's default state
    return [DescriptorIndex(f) if f is not None else None for f in features]


def match_features(
    f1: Features,
    f2: Features,
    ratio: float = 0.8,
    mutual: bool = True,
    block: int = 2048,
    method: str = "exact",
    index_1: DescriptorIndex | None = None,
    index_2: DescriptorIndex | None = None,
) -> np.ndarray:
    """(M, 2) int64 index pairs (into f1, f2) of nearest neighbours passing Lowe's ratio test
    (distance to the best < ratio x distance to the second best), and with `mutual` also the
    reverse test and the cross check.

    method "exact": every distance, from one matrix product per `block` rows of f1 (the reverse
    direction keeps a running top-2 per column). method "flann": approximate neighbours from
    FLANN indices (`index_1`, `index_2`: prebuilt ones to reuse, else built here); its mutual check
    asks that f1's match is f2's nearest neighbour (no reverse ratio test).
    """
    if method not in MATCH_METHODS:
        raise ValueError(f"unknown matching method {method!r}; choose one of {', '.join(MATCH_METHODS)}")
    if method == "flann":
        return _match_flann(f1, f2, ratio, mutual, index_1, index_2)
    return _match_exact(f1.descriptors, f2.descriptors, ratio, mutual, block)


def _match_flann(f1: Features, f2: Features, ratio: float, mutual: bool, index_1: DescriptorIndex | None,
                 index_2: DescriptorIndex | None) -> np.ndarray:
    if len(f1) < 2 or len(f2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # built in this order from the reset generator (FLANN's randomised trees draw from it)
    if (mutual and index_1 is None) or index_2 is None:
        built = build_indices([f1 if mutual and index_1 is None else None, f2 if index_2 is None else None])
        index_1 = index_1 or built[0]
        index_2 = index_2 or built[1]
    ab = index_2.knn(f1.descriptors, 2)
    out = np.asarray([(m.queryIdx, m.trainIdx) for m, n in (p for p in ab if len(p) == 2)
                      if m.distance < ratio * n.distance], dtype=np.int64).reshape(-1, 2)
    if mutual and len(out):
        # the reverse nearest neighbour of the matched f2 descriptors only: each query is searched
        # on its own, so this is what querying all of f2 would give, at a fraction of the cost
        targets = np.unique(out[:, 1])
        back = np.full(len(f2), -1)
        for q, m in zip(targets, index_1.knn(f2.descriptors[targets], 1)):
            if m:
                back[q] = m[0].trainIdx
        out = out[back[out[:, 1]] == out[:, 0]]
    return out


def _match_exact(d1: np.ndarray, d2: np.ndarray, ratio: float, mutual: bool, block: int) -> np.ndarray:
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    n1, n2 = len(d1), len(d2)
    best12 = np.empty(n1, np.int64)
    ok12 = np.empty(n1, bool)
    # running top-2 over columns for the reverse direction
    col_best = np.full(n2, -np.inf, np.float32)
    col_second = np.full(n2, -np.inf, np.float32)
    col_arg = np.zeros(n2, np.int64)
    cols = np.arange(n2)
    for start in range(0, n1, block):
        sim = d1[start:start + block] @ d2.T  # cosine similarity of unit vectors
        m = sim.shape[0]
        rows = np.arange(m)
        # row direction: best and second best (argmax twice is much faster than argpartition)
        r_arg = np.argmax(sim, axis=1)
        r_best = sim[rows, r_arg].copy()
        sim[rows, r_arg] = -np.inf
        r_second = sim.max(axis=1)
        sim[rows, r_arg] = r_best
        # column direction within this block
        c_arg = np.argmax(sim, axis=0)
        c_best = sim[c_arg, cols].copy()
        if m > 1:
            sim[c_arg, cols] = -np.inf
            c_second = sim.max(axis=0)
        else:
            c_second = np.full(n2, -np.inf, np.float32)
        dist_b = np.sqrt(np.maximum(2.0 - 2.0 * r_best, 0.0))
        dist_s = np.sqrt(np.maximum(2.0 - 2.0 * r_second, 0.0))
        best12[start:start + m] = r_arg
        ok12[start:start + m] = dist_b < ratio * dist_s
        new_best = c_best > col_best
        col_second = np.where(new_best, np.maximum(col_best, c_second), np.maximum(col_second, c_best))
        col_arg = np.where(new_best, c_arg + start, col_arg)
        col_best = np.where(new_best, c_best, col_best)
    idx1 = np.nonzero(ok12)[0]
    idx2 = best12[idx1]
    if mutual:
        dist_b = np.sqrt(np.maximum(2.0 - 2.0 * col_best, 0.0))
        dist_s = np.sqrt(np.maximum(2.0 - 2.0 * col_second, 0.0))
        ok21 = dist_b < ratio * dist_s
        keep = (col_arg[idx2] == idx1) & ok21[idx2]
        idx1, idx2 = idx1[keep], idx2[keep]
    return np.stack([idx1, idx2], axis=1).astype(np.int64)
