"""Feature tracks of the multi-view self-calibration: pairwise inlier matches joined by union-find."""

from __future__ import annotations

import numpy as np

from calib.twoview import PairGeometry


class Tracks:
    """Feature tracks from pairwise inlier matches (union-find); tracks that visit an image twice
    are dropped."""

    def __init__(self, n_kp: list[int], pairs: list[PairGeometry]):
        offsets = np.concatenate([[0], np.cumsum(n_kp)])
        parent = np.arange(offsets[-1])

        def find(a: int) -> int:
            root = a
            while parent[root] != root:
                root = parent[root]
            while parent[a] != root:
                parent[a], a = root, parent[a]
            return root

        for pg in pairs:
            for a, b in pg.matches:
                ra, rb = find(offsets[pg.i] + a), find(offsets[pg.j] + b)
                if ra != rb:
                    parent[ra] = rb
        used = np.zeros(offsets[-1], dtype=bool)
        for pg in pairs:
            used[offsets[pg.i] + pg.matches[:, 0]] = True
            used[offsets[pg.j] + pg.matches[:, 1]] = True
        nodes = np.flatnonzero(used)
        roots = np.array([find(int(x)) for x in nodes])
        img = np.searchsorted(offsets, nodes, side="right") - 1
        kp = nodes - offsets[img]
        order = np.lexsort((img, roots))
        roots, img, kp = roots[order], img[order], kp[order]
        _, start, count = np.unique(roots, return_index=True, return_counts=True)
        obs_track, obs_img, obs_kp = [], [], []
        t = 0
        for s, c in zip(start, count):
            ims = img[s : s + c]
            if c < 2 or len(np.unique(ims)) != c:
                continue
            obs_track.append(np.full(c, t))
            obs_img.append(ims)
            obs_kp.append(kp[s : s + c])
            t += 1
        self.n_tracks = t
        self.obs_track = np.concatenate(obs_track) if obs_track else np.zeros(0, int)
        self.obs_img = np.concatenate(obs_img) if obs_img else np.zeros(0, int)
        self.obs_kp = np.concatenate(obs_kp) if obs_kp else np.zeros(0, int)
