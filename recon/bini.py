"""Bilateral normal integration (BiNI, Cao et al., ECCV 2022): a normal map (+ an optional depth
prior) over a mask -> depth, with depth discontinuities kept.

Conventions: normals in the camera frame with OpenCV axes (x right, y down, z forward), unit
length, facing the camera (n_z < 0 for a surface seen head-on); pixel (u, v) = (column, row) with
the pixel centre at integer coordinates, as `calib.camera.Intrinsics`.

Method (reference: xucao-42/bilateral_normal_integration, restated in the OpenCV frame):
- perspective (`intrinsics` given): unknown z = ln(depth) per mask pixel; tangency gives, per
  pixel i and axis, n~_i * dz + n_i = 0 with n~_h = N_x (u - c_x) + N_y (v - c_y) f_x / f_y + f_x N_z,
  n~_v = N_x (u - c_x) f_y / f_x + N_y (v - c_y) + f_y N_z (exact ratios; the reference omits
  them, which only matters when f_x != f_y). Orthographic (`intrinsics=None`): unknown = depth,
  n~ = N_z / step_size.
- four one-sided residuals per pixel (forward/backward, horizontal/vertical), n~ taken at the
  centre pixel; bilateral weights w+ = sigmoid(k ((A- z)^2 - (A+ z)^2)), w- = 1 - w+;
- IRLS: fixed weights -> SPD solve of (A^T W A + lam M) z = A^T W b + lam M z_prior, warm-started,
  then new weights; stop when the relative change of the energy sum_j w_j (A_j z - b_j)^2 (prior
  excluded) is below `tol`, or after `max_iter` iterations.
- optional depth prior ("depth-normal fusion"): lam * sum over prior pixels of (z - z_prior)^2
  with z_prior = ln(prior depth) (perspective, scale-relative) or the prior depth (orthographic,
  absolute). Before each solve z is shifted by mean(z_prior - z) over the prior pixels. Default
  lam: automatic (see DEFAULT_LAMBDA), so that the prior keeps the metric depth and its jumps.

Solver: A^T W A is a weighted 5-point graph Laplacian on the mask. Each inner solve is a
conjugate-gradient solve to relative residual `cg_tol` (default 1e-3, as the reference),
warm-started from the previous z, preconditioned by one V-cycle of an aggregation multigrid built
on the pixel grid (2x2 aggregates split where edges are weak, i.e. across discontinuities;
red-black Gauss-Seidel smoothing; float32), instead of the reference's Jacobi. The CG tolerance
is the same, so the IRLS trajectory is close to the reference's (tests compare against a plain
SciPy implementation: benchmarks/bench_bini.py). `solver="jacobi"` gives Jacobi-preconditioned
CG (slow, for comparisons). All linear algebra on the unknowns is float64 except inside the
preconditioner. The per-pixel IRLS terms, the CG vector updates and the V-cycle (products,
red-black sweeps, transfers) run in numba kernels (recon.bini_kernels, imported on first use,
multithreaded on levels of >= 32k nodes, compiled once per machine and cached on disk; see
`warm_up`); the aggregation set-up is NumPy/SciPy.

Output: depth (H, W) float64, NaN outside the (effective) mask; see `integrate`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.camera import Intrinsics

logger = logging.getLogger(__name__)

#: Default prior weight: None = automatic, lam = (median |n~| / L)^2 with L = max(4 px, 2 % of the
#: larger side of the mask's bounding box): the prior dominates at scales above L pixels, the
#: normals below (about 1.4e3-3.5e3 in log-depth units for a 45 deg FoV, the same at any
#: resolution above ~200 px). The reference README's 1e-4 only fixes the global scale, and on
#: our synthetic scenes 1-100 still leave a jump that the normals cannot see smeared or take
#: 20-70 IRLS iterations to cut it; the prior must win at the scale of a few pixels for IRLS to
#: cut the edges there (tests/test_bini.py, benchmarks/bench_bini.py --lam).
DEFAULT_LAMBDA: float | None = None
AUTO_LAMBDA_MIN_PX = 4.0
AUTO_LAMBDA_FRACTION = 0.02
DEFAULT_K = 2.0
DEFAULT_MAX_ITER = 150
DEFAULT_TOL = 1e-4
DEFAULT_CG_TOL = 1e-3
DEFAULT_CG_MAX_ITER = 5000

#: Tiny proximal weight (relative to the mean diagonal) that keeps every inner system positive
#: definite when a region has no prior (free scale/offset); its effect on the result is ~1e-9.
_GAUGE = 1e-9


@dataclass
class BiniResult:
    """Outcome of `integrate_detailed`.

    depth: (H, W) float64; metres (or the prior's unit) when a prior anchors the component,
        else up to scale (perspective) / offset (orthographic); NaN outside the integrated mask.
    mask: (H, W) bool, pixels that were integrated (input mask minus invalid normals).
    wu, wv: (H, W) float32 horizontal / vertical forward weights (0.5 = smooth; near 0 or 1 =
        discontinuity on one side), NaN outside the mask.
    energies: energy after each IRLS iteration (the first entry is the initial 0.5 |b|^2).
    cg_iterations: inner CG iterations per IRLS iteration.
    """

    depth: np.ndarray
    mask: np.ndarray
    wu: np.ndarray
    wv: np.ndarray
    energies: list[float]
    cg_iterations: list[int]
    iterations: int
    converged: bool
    perspective: bool
    anchored: bool
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "iterations": self.iterations,
            "converged": self.converged,
            "perspective": self.perspective,
            "anchored_by_prior": self.anchored,
            "pixels": int(self.mask.sum()),
            "final_energy": self.energies[-1] if self.energies else None,
            "cg_iterations_total": int(sum(self.cg_iterations)),
            "seconds": round(self.seconds, 3),
            **self.info,
        }


def integrate(
    normals: np.ndarray,
    mask: np.ndarray | None,
    intrinsics: Intrinsics | None,
    depth_prior: np.ndarray | None = None,
    lam: float | None = DEFAULT_LAMBDA,
    k: float = DEFAULT_K,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
    **options: Any,
) -> np.ndarray:
    """Integrate a normal map into a depth map (H, W), NaN outside the mask.

    normals: (H, W, 3) camera-frame unit normals, OpenCV axes, facing the camera (n_z < 0);
        pixels with non-finite or zero-length normals are left out of the mask.
    mask: (H, W) bool of pixels to integrate (None = whole image).
    intrinsics: perspective camera of the normal map's size; None = orthographic projection
        with pixel size `step_size` (option, default 1; same unit as the returned depth).
    depth_prior: optional (H, W) depth (metres for perspective); pixels that are NaN, inf or
        <= 0 (perspective) are not used; `prior_mask` (option) restricts it further.
    lam: prior weight (log-depth units for perspective, depth^-2 units for orthographic); None
        (default) = automatic, (median |n~| / L)^2 with L = max(4, 2 % of the mask's larger
        side) pixels, i.e. the prior wins at scales above L pixels (see DEFAULT_LAMBDA).
    k: sigmoid sharpness of the bilateral weights (0 = plain smooth integration).
    max_iter, tol: IRLS iteration cap and relative energy-change tolerance.
    Other options: step_size, prior_mask, cg_tol (1e-3), cg_max_iter (5000), solver ("amg" |
    "jacobi").

    Without a prior each 4-connected mask component is defined up to scale (perspective) or
    offset (orthographic); it is returned with median depth 1 (perspective) or mean depth 0
    (orthographic); a component without prior pixels when a prior is given elsewhere gets the
    median prior depth (a warning is logged).
    """
    return integrate_detailed(normals, mask, intrinsics, depth_prior, lam, k, max_iter, tol, **options).depth


# --------------------------------------------------------------------------------------------
# problem set-up
# --------------------------------------------------------------------------------------------


class _Grid:
    """Per-pixel arrays on the mask's bounding box, for the IRLS kernels (array slicing instead
    of gathers). Horizontal quantities pair pixel (r, c) with (r, c + 1), vertical ones (r, c)
    with (r + 1, c); arrays are zero outside the mask. For the residuals: the forward residual of
    p is c_p dz + g_p and the backward residual of its neighbour q is c_q dz + g_q, with
    dz = z_q - z_p, c = n~ of the axis and g = N_x (horizontal) or N_y (vertical)."""

    def __init__(self, good: np.ndarray, ch: np.ndarray, cv: np.ndarray, nx: np.ndarray, ny: np.ndarray,
                 flat: np.ndarray):
        self.shape = good.shape
        self.flat = flat  # node -> flat index in the box
        self.vh = good[:, :-1] & good[:, 1:]
        self.vv = good[:-1, :] & good[1:, :]
        self.fh = self.vh.astype(np.float64)
        self.fv = self.vv.astype(np.float64)
        self.ch, self.cv = ch, cv
        self.nx, self.ny = nx, ny
        self.good = good
        # 0.5 |b|^2 with b = -[g; g] over both one-sided blocks of each axis
        self.initial_energy = float(np.einsum("ij,ij->", nx, nx) + np.einsum("ij,ij->", ny, ny))
        # edge ids on the grid (solver edge order: horizontal then vertical, row-major; -1 = none)
        n_h = int(self.vh.sum())
        self.n_edges = n_h + int(self.vv.sum())
        index_type = np.int32 if self.n_edges < 2**31 else np.int64
        self.edge_index_h = np.full(self.vh.shape, -1, index_type)
        self.edge_index_h[self.vh] = np.arange(n_h)
        self.edge_index_v = np.full(self.vv.shape, -1, index_type)
        self.edge_index_v[self.vv] = n_h + np.arange(self.n_edges - n_h)

    def to_grid(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros(self.shape)
        out.ravel()[self.flat] = values
        return out

    def weights(self, zg: np.ndarray, k: float):
        """Forward weights (wh, wv) on the grid and the edge differences (dzh, dzv): w+ =
        sigmoid(k ((A- z)^2 - (A+ z)^2)) per pixel and axis, a missing neighbour's term = 0."""
        H, W = self.shape
        K = _kernels().for_rows(H * W)
        wh, wv = np.empty((H, W)), np.empty((H, W))
        dzh, dzv = np.empty((H, W - 1)), np.empty((H - 1, W))
        K.grid_weights(zg, self.ch, self.cv, self.fh, self.fv, float(k), wh, wv, dzh, dzv)
        return wh, wv, dzh, dzv

    def energy(self, wh, wv, dzh, dzv) -> float:
        """sum_j w_j (A_j z - b_j)^2 over the four one-sided blocks; rows with a missing neighbour
        add w g^2 (as in the reference's stacked formulation)."""
        return float(_kernels().for_rows(self.fh.size).grid_energy(
            wh, wv, dzh, dzv, self.ch, self.cv, self.nx, self.ny, self.fh, self.fv, self.good,
        ))

    def normal_equations(self, wh, wv):
        """Edge weights (solver edge order: horizontal then vertical, row-major) and the
        right-hand side per node of A^T W A z = A^T W b."""
        edge_w = np.empty(self.n_edges)
        rhs = np.empty(self.shape)
        _kernels().for_rows(rhs.size).grid_normal_equations(
            wh, wv, self.ch, self.cv, self.nx, self.ny, self.fh, self.fv, self.edge_index_h, self.edge_index_v,
            edge_w, rhs,
        )
        return edge_w, rhs.ravel()[self.flat]


@dataclass
class _Problem:
    """The integration problem on the mask pixels ("nodes", ordered red first by (r + c) parity).

    Edges (ei, ej) join 4-neighbours inside the mask: all horizontal ones (ei left of ej), then
    all vertical ones (ei above ej), row-major.
    """

    shape: tuple[int, int]
    mask: np.ndarray
    node_r: np.ndarray  # full-image row / column of each node
    node_c: np.ndarray
    n: int
    n_red: int
    ei: np.ndarray
    ej: np.ndarray
    n_h: int  # number of horizontal edges (they come first)
    grid: _Grid
    z_prior: np.ndarray | None  # per node, NaN where unused
    prior_nodes: np.ndarray | None
    perspective: bool
    components: np.ndarray
    n_components: int


def _validate(
    normals: np.ndarray,
    mask: np.ndarray | None,
    intrinsics: Intrinsics | None,
    depth_prior: np.ndarray | None,
    prior_mask: np.ndarray | None,
    lam: float,
    k: float,
    max_iter: int,
    tol: float,
    step_size: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    normals = np.asarray(normals)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise ValueError(f"normals must be an (H, W, 3) array, got shape {normals.shape}")
    H, W = normals.shape[:2]
    if H == 0 or W == 0:
        raise ValueError("normals are empty (zero-size image)")
    if mask is None:
        mask = np.ones((H, W), bool)
    mask = np.asarray(mask)
    if mask.shape != (H, W):
        raise ValueError(f"mask has shape {mask.shape}, normals are {H}x{W} (rows x columns)")
    mask = mask.astype(bool)
    if intrinsics is not None:
        if not isinstance(intrinsics, Intrinsics):
            raise ValueError(f"intrinsics must be calib.camera.Intrinsics or None, got {type(intrinsics).__name__}")
        if (intrinsics.width, intrinsics.height) != (W, H):
            raise ValueError(
                f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the normal map is {W}x{H}; "
                "rescale them with Intrinsics.resized_to()"
            )
    if not (math.isfinite(k) and k >= 0):
        raise ValueError(f"k must be finite and >= 0, got {k}")
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam must be finite and >= 0, got {lam}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be finite and >= 0, got {tol}")
    if not (math.isfinite(step_size) and step_size > 0):
        raise ValueError(f"step_size must be positive, got {step_size}")
    if intrinsics is not None and step_size != 1.0:
        raise ValueError("step_size applies to the orthographic mode only (intrinsics=None)")
    prior = None
    if depth_prior is not None:
        prior = np.asarray(depth_prior, dtype=np.float64)
        if prior.shape != (H, W):
            raise ValueError(f"depth_prior has shape {prior.shape}, normals are {H}x{W}")
        if prior_mask is not None:
            prior_mask = np.asarray(prior_mask)
            if prior_mask.shape != (H, W):
                raise ValueError(f"prior_mask has shape {prior_mask.shape}, normals are {H}x{W}")
            prior = np.where(prior_mask.astype(bool), prior, np.nan)
    return normals, mask, prior


def _build_problem(
    normals: np.ndarray,
    mask: np.ndarray,
    intrinsics: Intrinsics | None,
    prior: np.ndarray | None,
    step_size: float,
) -> _Problem:
    from scipy import ndimage

    H, W = normals.shape[:2]
    with np.errstate(invalid="ignore", over="ignore"):
        N = normals.astype(np.float64, copy=False)
        length = np.sqrt(np.einsum("hwc,hwc->hw", N, N))
    good = mask & np.isfinite(length) & (length > 1e-8)
    if (mask & ~good).any():
        logger.info("BiNI: %d mask pixels with invalid normals left out", int((mask & ~good).sum()))
    if not good.any():
        raise ValueError("nothing to integrate: the mask is empty (or has no valid normal)")

    rr, cc = np.nonzero(good)
    r0, r1, c0, c1 = int(rr.min()), int(rr.max()) + 1, int(cc.min()), int(cc.max()) + 1
    box = good[r0:r1, c0:c1]
    h, w = box.shape
    rows, cols = np.nonzero(box)  # box coordinates, row-major
    red = (rows + cols) % 2 == 0
    order = np.concatenate([np.flatnonzero(red), np.flatnonzero(~red)])
    rows, cols = rows[order], cols[order]
    n = rows.size
    index = np.full((h, w), -1, np.int64)
    index[rows, cols] = np.arange(n)

    Nb = N[r0:r1, c0:c1] / np.where(box, length[r0:r1, c0:c1], 1.0)[..., None]
    Nb = np.where(box[..., None], Nb, 0.0)
    nx, ny, nz = Nb[..., 0], Nb[..., 1], Nb[..., 2]
    if intrinsics is not None:
        du = (np.arange(c0, c1, dtype=np.float64) - intrinsics.cx)[None, :]
        dv = (np.arange(r0, r1, dtype=np.float64) - intrinsics.cy)[:, None]
        ch = nx * du + ny * dv * (intrinsics.fx / intrinsics.fy) + intrinsics.fx * nz
        cv = nx * du * (intrinsics.fy / intrinsics.fx) + ny * dv + intrinsics.fy * nz
    else:
        ch = nz / step_size
        cv = ch.copy()
    grid = _Grid(box, ch, cv, nx, ny, rows * w + cols)
    ei = np.concatenate([index[:, :-1][grid.vh], index[:-1, :][grid.vv]])
    ej = np.concatenate([index[:, 1:][grid.vh], index[1:, :][grid.vv]])

    labels, n_comp = ndimage.label(box)
    components = labels[rows, cols] - 1

    z_prior = prior_nodes = None
    if prior is not None:
        values = prior[r0:r1, c0:c1][rows, cols]
        with np.errstate(invalid="ignore"):
            usable = np.isfinite(values)
            if intrinsics is not None:
                usable &= values > 0
        if not usable.any():
            raise ValueError(
                "depth_prior has no usable pixel inside the mask (all NaN, inf"
                + (", zero or negative)" if intrinsics is not None else ")")
            )
        z_prior = np.full(n, np.nan)
        z_prior[usable] = np.log(values[usable]) if intrinsics is not None else values[usable]
        prior_nodes = usable

    return _Problem(
        (H, W), good, rows + r0, cols + c0, n, int(red.sum()), ei, ej, int(grid.vh.sum()), grid, z_prior, prior_nodes,
        intrinsics is not None, components, int(n_comp),
    )


def _kernels():
    """The numba kernels (recon.bini_kernels), imported on first use: numba is slow to import."""
    from recon import bini_kernels

    return bini_kernels


def load_kernels() -> None:
    """Import numba and the kernels now (before forking worker processes, which then share them)."""
    _kernels()


# --------------------------------------------------------------------------------------------
# sparse operator with a fixed pattern: A = diag(mass + sum w) - W over an edge list
# --------------------------------------------------------------------------------------------


class _GraphMatrix:
    """CSR matrix of a graph Laplacian plus a diagonal, with a fixed pattern; nodes are ordered
    red first (`n_red`), so the first `n_red` rows are the red rows."""

    def __init__(self, n: int, n_red: int, ei: np.ndarray, ej: np.ndarray, dtype=np.float64, n_h: int | None = None,
                 sorted_upper: bool = False):
        """Edges (ei, ej), no duplicates. With `n_h` the edges are those of the pixel grid
        (the first n_h horizontal, each node at most once per side and axis); with
        `sorted_upper` they satisfy ei < ej and are sorted by (ei, ej). Both allow an O(nnz)
        construction without sorting."""
        import scipy.sparse as sp

        self.n, self.n_red, self.ei, self.ej = n, n_red, ei, ej
        ne = ei.size
        if sorted_upper:
            self._build_from_sorted_upper(ei, ej)
        elif n_h is not None:
            slots = np.full((n, 5), -1, np.int64)  # left, up, diagonal, right, down: edge ids
            eh = np.arange(n_h)
            ev = np.arange(n_h, ne)
            slots[ej[:n_h], 0] = eh
            slots[ej[n_h:], 1] = ev
            slots[ei[:n_h], 3] = eh
            slots[ei[n_h:], 4] = ev
            cols = np.empty((n, 5), np.int64)
            e = np.where(slots >= 0, slots, ne)  # index ne = padding entry (no edge)
            ei_pad, ej_pad = np.append(ei, 0), np.append(ej, 0)
            cols[:, 0], cols[:, 1] = ei_pad[e[:, 0]], ei_pad[e[:, 1]]
            cols[:, 3], cols[:, 4] = ej_pad[e[:, 3]], ej_pad[e[:, 4]]
            cols[:, 2] = np.arange(n)
            slots[:, 2] = ne + np.arange(n)
            present = slots >= 0
            self.indptr = np.zeros(n + 1, np.int32 if 5 * n < 2**31 else np.int64)
            np.cumsum(present.sum(axis=1), out=self.indptr[1:])
            self.indices = cols[present].astype(self.indptr.dtype)
            self.gather = slots[present]
        else:
            diag = np.arange(n)
            rows = np.concatenate([ei, ej, diag])
            cols = np.concatenate([ej, ei, diag])
            src = np.concatenate([np.arange(1, ne + 1), np.arange(1, ne + 1), ne + 1 + diag]).astype(np.float64)
            M = sp.csr_matrix((src, (rows, cols)), shape=(n, n))
            self.gather = M.data.astype(np.int64) - 1
            self.indices, self.indptr = M.indices, M.indptr
        self._views(dtype)
        self.degree = np.bincount(ei, minlength=n) + np.bincount(ej, minlength=n)

    def _build_from_sorted_upper(self, lo: np.ndarray, hi: np.ndarray) -> None:
        import scipy.sparse as sp

        n, ne = self.n, lo.size
        upper_ptr = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(lo, minlength=n), out=upper_ptr[1:])
        U = sp.csr_matrix((np.arange(1, ne + 1, dtype=np.float64), hi, upper_ptr), shape=(n, n))
        Lo = U.T.tocsr()  # rows hi, columns lo (a counting sort, no duplicates to sum)
        l_len = np.diff(Lo.indptr)
        u_len = np.diff(upper_ptr)
        indptr = np.zeros(n + 1, np.int64)
        np.cumsum(l_len + 1 + u_len, out=indptr[1:])
        nnz = int(indptr[-1])
        indices = np.empty(nnz, np.int64)
        gather = np.empty(nnz, np.int64)
        pos_l = np.repeat(indptr[:-1] - Lo.indptr[:-1], l_len) + np.arange(Lo.nnz)
        pos_d = indptr[:-1] + l_len
        pos_u = np.repeat(indptr[:-1] + l_len + 1 - upper_ptr[:-1], u_len) + np.arange(ne)
        indices[pos_l] = Lo.indices
        gather[pos_l] = Lo.data.astype(np.int64) - 1
        indices[pos_d] = np.arange(n)
        gather[pos_d] = ne + np.arange(n)
        indices[pos_u] = hi
        gather[pos_u] = np.arange(ne)
        small = nnz < 2**31 and n < 2**31
        self.indptr = indptr.astype(np.int32) if small else indptr
        self.indices = indices.astype(np.int32) if small else indices
        self.gather = gather

    def edge_sums(self, w: np.ndarray) -> np.ndarray:
        """Sum of the incident edge weights per node."""
        out = np.empty(self.n)
        self.kernels.row_edge_sums(self.indptr, self.gather, self.ei.size, np.ascontiguousarray(w, np.float64), out)
        return out

    def set(self, w: np.ndarray, mass: np.ndarray, sums: np.ndarray | None = None) -> None:
        D = mass + (self.edge_sums(w) if sums is None else sums)
        # in place: the CSR matrix A shares `data`
        self.kernels.fill_values(self.gather, self.ei.size, w.astype(self.dtype, copy=False), D.astype(self.dtype), self.data)
        self.diag[:] = D
        self.inv_diag[:] = 1.0 / np.maximum(D, 1e-300)

    def matvec(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(self.n, self.dtype) if out is None else out
        self.kernels.csr_matvec(self.indptr, self.indices, self.data, x, out)
        return out

    def jacobi(self, b: np.ndarray, x: np.ndarray, rows: slice, tmp: np.ndarray, in_place: bool) -> None:
        """x_i += inv_diag_i (b_i - A_i x) for the rows in `rows`, from the old x (see
        bini_kernels.jacobi_rows)."""
        self.kernels.jacobi_rows(self.indptr, self.indices, self.data, self.inv_diag, b, x, rows.start, rows.stop, tmp,
                               in_place)

    def copy_values(self, other: "_GraphMatrix") -> None:
        """Take the values of a matrix with the same pattern (e.g. its float64 twin)."""
        np.copyto(self.data, other.data, casting="same_kind")
        np.copyto(self.diag, other.diag, casting="same_kind")
        np.copyto(self.inv_diag, other.inv_diag, casting="same_kind")

    def _views(self, dtype) -> None:
        """Allocate the values; index arrays become unsigned (for the kernels)."""
        n = self.n
        self.dtype = dtype
        self.kernels = _kernels().for_rows(n)
        unsigned = _kernels().unsigned
        self.indptr, self.indices, self.gather = unsigned(self.indptr), unsigned(self.indices), unsigned(self.gather)
        self.data = np.zeros(self.gather.size, dtype)
        self.diag = np.zeros(n, dtype)
        self.inv_diag = np.zeros(n, dtype)

    @property
    def A(self):
        """The matrix as a SciPy CSR matrix (index copies: for small levels)."""
        import scipy.sparse as sp

        return sp.csr_matrix((self.data, self.indices.astype(np.int64), self.indptr.astype(np.int64)),
                             shape=(self.n, self.n))

    def twin(self, dtype) -> "_GraphMatrix":
        """A matrix with the same pattern (shared index arrays) and its own values of `dtype`."""
        t = object.__new__(_GraphMatrix)
        t.n, t.n_red, t.ei, t.ej, t.gather, t.degree = self.n, self.n_red, self.ei, self.ej, self.gather, self.degree
        t.indices, t.indptr = self.indices, self.indptr
        t._views(dtype)
        return t


# --------------------------------------------------------------------------------------------
# aggregation multigrid on the pixel grid
# --------------------------------------------------------------------------------------------


@dataclass
class _Level:
    """One multigrid level: its operator and the maps to the next-coarser level."""

    mat: _GraphMatrix
    coords: tuple  # (rows, cols) block coordinates of the nodes
    P: Any = None  # prolongation CSR (n, n_coarse), None on the coarsest level
    restrict: Any = None  # restriction P^T: CSR (indptr, indices) with unit values
    restrict_red: Any = None  # restriction of the red rows only (fine level, bipartite)
    edge_sorted: np.ndarray | None = None  # edges between aggregates, grouped by coarse edge
    edge_starts: np.ndarray | None = None  # start of each coarse edge's group
    kept: np.ndarray | None = None  # nodes that belong to an aggregate
    agg_kept: np.ndarray | None = None  # their aggregate
    agg: np.ndarray | None = None  # aggregate of every node, -1 for nodes left to the smoother
    x: np.ndarray | None = None  # work vectors of the V-cycle
    tmp: np.ndarray | None = None
    coarse_b: np.ndarray | None = None


class _AggregationMG:
    """Unsmoothed-aggregation multigrid preconditioner (symmetric V-cycle, float32).

    Aggregates are the strongly connected parts of 2x2 blocks of the previous level (an edge is
    strong when its weight is at least `theta` times the mean edge weight at either end), so
    depth discontinuities (near-zero edge weights) never join one aggregate; nodes without any
    strong edge are left to the smoother. Coarse edge weights are scaled by `beta`: piecewise-
    constant interpolation makes the Galerkin operator about twice too stiff on a grid; 0.5
    would match a uniform Laplacian but makes the V-cycle unstable with many levels and
    irregular weights, 0.7 is robust. Smoother: red-black Gauss-Seidel by block-coordinate
    parity (Jacobi among same-colour nodes, which are only weakly coupled), two sweeps before and
    after the coarse correction (real depth-derived normals give irregular, anisotropic weights
    where one sweep is not enough); coarsest: sparse LU.
    The aggregation is kept across IRLS iterations until an edge inside an aggregate weakens
    (below theta/3: hysteresis); only the values are refreshed otherwise. `forced_weak` fine
    edges (predicted discontinuities) are never merged.
    """

    STALE_CG_MARGIN = 10
    COARSE_LU_MAX = 20000
    FAST_CG = 3

    def __init__(self, fine64: _GraphMatrix, coords, forced_weak=None, *, beta=0.6, theta=0.1, coarsest=3000,
                 max_levels=12):
        self.beta, self.theta, self.coarsest, self.max_levels = beta, theta, coarsest, max_levels
        self.sweeps = 2  # red-black sweeps before and after the coarse correction
        self.fine64 = fine64
        self.fine = fine64.twin(np.float32)
        if isinstance(coords, np.ndarray) and coords.ndim == 2 and coords.shape[1] == 2:
            coords = (coords[:, 0], coords[:, 1])
        self.coords = (np.asarray(coords[0], np.int64), np.asarray(coords[1], np.int64))
        r2, c2 = self.coords[0] >> 1, self.coords[1] >> 1
        self.fine_intra = (r2[fine64.ei] == r2[fine64.ej]) & (c2[fine64.ei] == c2[fine64.ej])
        self.last_fresh_cg: int | None = None
        self.eager = False
        self.forced_weak = forced_weak
        self.merged: np.ndarray | None = None
        self.levels: list[_Level] = []
        self.lu = None
        self.n_aggregations = 0

    # -- setup ---------------------------------------------------------------------------
    @staticmethod
    def _strength_ratio(mat: _GraphMatrix, w: np.ndarray, sums: np.ndarray | None = None) -> np.ndarray:
        mean_w = (mat.edge_sums(w) if sums is None else sums) / np.maximum(mat.degree, 1)
        return w / np.maximum(np.maximum(mean_w[mat.ei], mean_w[mat.ej]), 1e-300)

    def setup(self, w: np.ndarray, mass: np.ndarray, sums: np.ndarray, last_cg: int | None = None) -> bool:
        """(Re)build the hierarchy for the fine edge weights w (float64; the fine values are
        taken from `fine64`, already set). Returns whether the aggregation was rebuilt.

        The aggregation is rebuilt when an edge inside an aggregate has weakened below theta / 3
        (a new discontinuity, which a stale aggregate straddles) and either the last solve with a
        stale hierarchy needed at least `STALE_CG_MARGIN` more CG iterations than the one after
        the last rebuild (a rebuild costs about as much as 7-10 iterations at 1 MP), or that has
        happened before in this run (then every such change triggers a rebuild, unless the last
        solve took at most `FAST_CG` iterations: then the hierarchy is good enough)."""
        ratio = self._strength_ratio(self.fine, w, sums)
        rebuild = self.merged is None
        quick = last_cg is not None and last_cg <= self.FAST_CG
        if not rebuild and not quick and bool(np.any(ratio[self.merged] < self.theta / 3)):
            if self.eager:
                rebuild = True
            elif last_cg is not None and self.last_fresh_cg is not None:
                rebuild = self.eager = last_cg >= self.last_fresh_cg + self.STALE_CG_MARGIN
        if rebuild:
            strong = ratio >= self.theta
            if self.forced_weak is not None:
                strong &= ~self.forced_weak
            self._aggregate(w, mass, strong)
            self.n_aggregations += 1
        self._numeric(w, mass)
        return rebuild

    def _aggregate(self, w: np.ndarray, mass: np.ndarray, strong_fine: np.ndarray) -> None:
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components

        levels = [_Level(self.fine, self.coords)]
        lw, lm = w, mass
        while levels[-1].mat.n > self.coarsest and len(levels) < self.max_levels:
            L = levels[-1]
            mat = L.mat
            n, ei, ej = mat.n, mat.ei, mat.ej
            br, bcol = L.coords[0] >> 1, L.coords[1] >> 1
            if len(levels) == 1:
                strong = strong_fine
                intra = strong & self.fine_intra
            else:
                strong = (self._strength_ratio(mat, lw) >= self.theta) & (lw > 0)
                key = br * (int(bcol.max()) + 2) + bcol
                intra = strong & (key[ei] == key[ej])
            G = sp.csr_matrix((np.ones(int(intra.sum()), np.int8), (ei[intra], ej[intra])), shape=(n, n))
            n_lab, lab = connected_components(G, directed=False)
            has_strong = np.zeros(n, bool)
            has_strong[ei[strong]] = True
            has_strong[ej[strong]] = True
            keep = np.zeros(n_lab, bool)
            keep[lab[has_strong]] = True
            lab_r = np.empty(n_lab, np.int64)
            lab_c = np.empty(n_lab, np.int64)
            lab_r[lab] = br
            lab_c[lab] = bcol
            odd = ((lab_r + lab_c) & 1).astype(bool)
            red, black = keep & ~odd, keep & odd
            n_red, n_black = int(red.sum()), int(black.sum())
            nc = n_red + n_black
            if nc == 0 or nc > 0.8 * n:
                break  # coarsening stalls (almost no strong couplings)
            if len(levels) == 1:
                self.merged = np.flatnonzero(intra)
            newid = np.full(n_lab, -1, np.int64)
            newid[red] = np.arange(n_red)
            newid[black] = n_red + np.arange(n_black)
            ccoords = (np.concatenate([lab_r[red], lab_r[black]]), np.concatenate([lab_c[red], lab_c[black]]))
            agg = newid[lab]
            ai, aj = agg[ei], agg[ej]
            ok = np.flatnonzero((ai >= 0) & (aj >= 0) & (ai != aj))
            lo = np.minimum(ai[ok], aj[ok])
            hi = np.maximum(ai[ok], aj[ok])
            ekey = lo * nc + hi
            order = np.argsort(ekey)
            sk = ekey[order]
            first = np.ones(sk.size, bool)
            first[1:] = sk[1:] != sk[:-1]
            starts = np.flatnonzero(first)
            uniq = sk[starts]
            kept = np.flatnonzero(agg >= 0)
            indptr = np.zeros(n + 1, np.int64)
            np.cumsum(agg >= 0, out=indptr[1:])
            P = sp.csr_matrix((np.ones(kept.size, np.float32), agg[kept], indptr), shape=(n, nc))
            L.P, L.agg = P, agg
            R = P.T.tocsr()
            L.restrict = (_kernels().unsigned(R.indptr), _kernels().unsigned(R.indices))
            if len(levels) == 1:
                R = P[: mat.n_red].T.tocsr()
                L.restrict_red = (_kernels().unsigned(R.indptr), _kernels().unsigned(R.indices))
            L.edge_sorted, L.edge_starts, L.kept, L.agg_kept = ok[order], starts, kept, agg[kept]
            coarse = _GraphMatrix(nc, n_red, uniq // nc, uniq % nc, np.float32, sorted_upper=True)
            levels.append(_Level(coarse, ccoords))
            lw = self._coarse_weights(L, lw)
            lm = np.bincount(L.agg_kept, lm[kept], nc)
        if len(levels) == 1:
            self.merged = np.zeros(0, np.int64)
        self.levels = levels

    def _coarse_weights(self, L: "_Level", lw: np.ndarray) -> np.ndarray:
        if L.edge_starts.size == 0:
            return np.zeros(0)
        return self.beta * np.add.reduceat(lw[L.edge_sorted], L.edge_starts)

    def _numeric(self, w: np.ndarray, mass: np.ndarray) -> None:
        from scipy.sparse.linalg import splu

        lw, lm = w, mass
        for depth, L in enumerate(self.levels):
            if depth == 0:
                L.mat.copy_values(self.fine64)
            else:
                L.mat.set(lw, lm)
            if L.P is None:
                break
            coarse = self.levels[depth + 1].mat
            lw = self._coarse_weights(L, lw)
            lm = np.bincount(L.agg_kept, lm[L.kept], coarse.n)
        last = self.levels[-1].mat
        # when coarsening stalled early (almost no strong couplings) the last level is big:
        # no factorisation then, symmetric Gauss-Seidel sweeps stand in for the coarse solve
        self.lu = splu(last.A.astype(np.float64).tocsc()) if last.n <= self.COARSE_LU_MAX else None

    # -- application ---------------------------------------------------------------------
    def _cycle(self, depth: int, b: np.ndarray) -> np.ndarray:
        """One V-cycle from x = 0 on level `depth`; returns the level's work vector x (valid
        until the next cycle on that level)."""
        L = self.levels[depth]
        mat = L.mat
        if L.P is None and self.lu is not None:
            return self.lu.solve(b.astype(np.float64)).astype(np.float32)
        if L.x is None:
            L.x = np.zeros(mat.n, np.float32)
            L.tmp = np.zeros(max(mat.n_red, mat.n - mat.n_red), np.float32)
        if L.P is None:
            return self._smooth_only(L, b)
        K = mat.kernels
        n, nr = mat.n, mat.n_red
        red, black = slice(0, nr), slice(nr, n)
        # red-black Jacobi among same-colour nodes; on the fine pixel grid (bipartite) in place
        bipartite = L.restrict_red is not None
        x = L.x
        # pre-smoothing: red then black (the first sweep from x = 0 in one pass)
        K.red_black_from_zero(mat.indptr, mat.indices, mat.data, mat.inv_diag, b, x, nr)
        for _ in range(self.sweeps - 1):
            mat.jacobi(b, x, red, L.tmp, bipartite)
            mat.jacobi(b, x, black, L.tmp, bipartite)
        coarse_n = self.levels[depth + 1].mat.n
        if L.coarse_b is None:
            L.coarse_b = np.zeros(coarse_n, np.float32)
        # on the fine pixel grid the black residual is exactly zero here: restrict the red one
        r_ptr, r_idx = L.restrict_red if bipartite else L.restrict
        K.restrict_residual(r_ptr, r_idx, mat.indptr, mat.indices, mat.data, b, x, L.coarse_b)
        K.prolong_add(L.agg, self._cycle(depth + 1, L.coarse_b), x)
        # post-smoothing: black then red (the adjoint order keeps the cycle symmetric)
        for _ in range(self.sweeps):
            mat.jacobi(b, x, black, L.tmp, bipartite)
            mat.jacobi(b, x, red, L.tmp, bipartite)
        return x

    @staticmethod
    def _smooth_only(L: "_Level", b: np.ndarray, sweeps: int = 4) -> np.ndarray:
        mat, x = L.mat, L.x
        red, black = slice(0, mat.n_red), slice(mat.n_red, mat.n)
        x[:] = 0.0
        for _ in range(sweeps):
            mat.jacobi(b, x, red, L.tmp, False)
            mat.jacobi(b, x, black, L.tmp, False)
        for _ in range(sweeps):
            mat.jacobi(b, x, black, L.tmp, False)
            mat.jacobi(b, x, red, L.tmp, False)
        return x

    def apply32(self, r32: np.ndarray) -> np.ndarray:
        """Preconditioned residual (float32, a work vector) of a float32 residual."""
        return self._cycle(0, r32)


def _pcg(A: _GraphMatrix, b, x0, precond, rtol, maxiter) -> tuple[np.ndarray, int]:
    """Preconditioned CG on the float64 graph matrix A; stops when |b - A x| <= rtol |b|
    (SciPy's rule). `precond` is an _AggregationMG (applied in float32) or a float64 callable."""
    K = A.kernels
    mg = precond if isinstance(precond, _AggregationMG) else None
    x = x0.copy()
    Ap = np.empty_like(b)
    r = b - A.matvec(x, Ap)
    r32 = r.astype(np.float32)
    threshold2 = rtol * rtol * K.dot(b, b)
    if K.dot(r, r) <= threshold2:
        return x, 0
    z = np.empty_like(b)

    def apply() -> float:
        """z = M r; returns r . z."""
        if mg is not None:
            return K.widen_dot(mg.apply32(r32), r, z)
        z[:] = precond(r)
        return K.dot(r, z)

    rz = apply()
    p = z.copy()
    for it in range(1, maxiter + 1):
        pAp = K.csr_matvec_dot(A.indptr, A.indices, A.data, p, Ap)
        if not pAp > 0 or not rz > 0:
            logger.debug("BiNI: CG breakdown at iteration %d", it)
            return x, it
        alpha = rz / pAp
        if K.cg_step(x, r, p, Ap, alpha, r32) <= threshold2:
            return x, it
        rz_new = apply()
        K.cg_direction(p, z, rz_new / rz)
        rz = rz_new
    return x, maxiter


#: Predicted discontinuity (for the multigrid only): the prior's log-depth step across an edge
#: differs from the normals' prediction by more than this.
_PRIOR_JUMP = 0.1


def _predicted_cuts(P: _Problem) -> np.ndarray | None:
    if P.prior_nodes is None or not P.perspective:
        return None
    G = P.grid
    zp = G.to_grid(np.nan_to_num(P.z_prior, nan=np.nan))
    has = G.to_grid(P.prior_nodes.astype(np.float64)) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out = []
        for dz, c_p, g_p, c_q, g_q, ok in (
            (zp[:, 1:] - zp[:, :-1], G.ch[:, :-1], G.nx[:, :-1], G.ch[:, 1:], G.nx[:, 1:], has[:, 1:] & has[:, :-1]),
            (zp[1:, :] - zp[:-1, :], G.cv[:-1, :], G.ny[:-1, :], G.cv[1:, :], G.ny[1:, :], has[1:, :] & has[:-1, :]),
        ):
            mismatch = np.minimum(np.abs(dz + g_p / c_p), np.abs(dz + g_q / c_q))
            out.append(ok & np.isfinite(mismatch) & (mismatch > _PRIOR_JUMP))
    return np.concatenate([out[0][G.vh], out[1][G.vv]])


# --------------------------------------------------------------------------------------------
# main loop
# --------------------------------------------------------------------------------------------


def integrate_detailed(
    normals: np.ndarray,
    mask: np.ndarray | None,
    intrinsics: Intrinsics | None,
    depth_prior: np.ndarray | None = None,
    lam: float | None = DEFAULT_LAMBDA,
    k: float = DEFAULT_K,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
    *,
    step_size: float = 1.0,
    prior_mask: np.ndarray | None = None,
    cg_tol: float = DEFAULT_CG_TOL,
    cg_max_iter: int = DEFAULT_CG_MAX_ITER,
    solver: str = "amg",
) -> BiniResult:
    """`integrate` returning a BiniResult (depth, weights, energies, iteration counts)."""
    t_start = time.perf_counter()
    if solver not in ("amg", "jacobi"):
        raise ValueError(f"solver must be 'amg' or 'jacobi', got {solver!r}")
    k, tol = float(k), float(tol)
    lam_value = None if lam is None else float(lam)
    normals, mask, prior = _validate(
        normals, mask, intrinsics, depth_prior, prior_mask, 0.0 if lam_value is None else lam_value, k,
        int(max_iter), tol, float(step_size),
    )
    P = _build_problem(normals, mask, intrinsics, prior, float(step_size))
    n = P.n
    lam = auto_lambda(P) if lam_value is None else lam_value

    use_prior = P.prior_nodes is not None
    prior_w = np.zeros(n)
    prior_rhs = np.zeros(n)
    if use_prior and lam > 0:
        prior_w[P.prior_nodes] = lam
        prior_rhs[P.prior_nodes] = lam * P.z_prior[P.prior_nodes]

    fine = _GraphMatrix(n, P.n_red, P.ei, P.ej, np.float64, n_h=P.n_h)
    mg = None
    if solver == "amg":
        mg = _AggregationMG(fine, (P.node_r, P.node_c), _predicted_cuts(P))

    G = P.grid
    z = np.zeros(n)
    wh = np.full(G.shape, 0.5)
    wv = np.full(G.shape, 0.5)
    energy = G.initial_energy
    energies = [energy]
    cg_iters: list[int] = []
    converged = False
    it = 0
    t_setup = t_solve = 0.0
    for it in range(1, int(max_iter) + 1):
        edge_w, rhs = G.normal_equations(wh, wv)
        if use_prior:
            z += float(np.mean(P.z_prior[P.prior_nodes] - z[P.prior_nodes]))
        sums = fine.edge_sums(edge_w)
        gauge = _GAUGE * max(float(sums.mean()) + lam, 1e-12)
        mass = prior_w + gauge
        b = rhs + prior_rhs + gauge * z
        fine.set(edge_w, mass, sums)
        t0 = time.perf_counter()
        if mg is not None:
            fresh = mg.setup(edge_w, mass, sums, cg_iters[-1] if cg_iters else None)
            precond = mg
        else:
            inv_d = 1.0 / np.maximum(fine.diag, 1e-5)
            precond = lambda r: inv_d * r  # noqa: E731
        t1 = time.perf_counter()
        z, n_cg = _pcg(fine, b, z, precond, cg_tol, int(cg_max_iter))
        t2 = time.perf_counter()
        t_setup += t1 - t0
        t_solve += t2 - t1
        cg_iters.append(n_cg)
        if mg is not None and fresh:
            mg.last_fresh_cg = n_cg
        wh, wv, dzh, dzv = G.weights(G.to_grid(z), k)
        energy_old = energy
        energy = G.energy(wh, wv, dzh, dzv)
        energies.append(energy)
        rel = abs(energy - energy_old) / max(energy_old, 1e-300)
        logger.debug("BiNI iteration %d: energy %.6g (rel %.2e), %d CG iterations", it, energy, rel, n_cg)
        if rel < tol:
            converged = True
            break

    z = _fix_free_components(P, z, lam)
    depth_nodes = np.exp(z) if P.perspective else z
    H, W = P.shape
    depth = np.full((H, W), np.nan)
    depth[P.node_r, P.node_c] = depth_nodes
    wu_map = np.full((H, W), np.nan, np.float32)
    wv_map = np.full((H, W), np.nan, np.float32)
    wu_map[P.node_r, P.node_c] = wh.ravel()[G.flat]
    wv_map[P.node_r, P.node_c] = wv.ravel()[G.flat]
    seconds = time.perf_counter() - t_start
    info = {
        "solver": solver,
        "lam": lam if use_prior else None,
        "k": k,
        "seconds_setup": round(t_setup, 3),
        "seconds_cg": round(t_solve, 3),
        "aggregations": mg.n_aggregations if mg is not None else 0,
    }
    if not converged:
        logger.info("BiNI stopped after max_iter=%d iterations (rel. energy change above tol=%g)", max_iter, tol)
    return BiniResult(
        depth, P.mask, wu_map, wv_map, energies, cg_iters, it, converged, P.perspective, use_prior, seconds, info
    )


def warm_up() -> float:
    """Compile (or load from numba's on-disk cache) every kernel `integrate` uses, serial and
    parallel, on a small sphere; returns the seconds it took. The first call on a machine
    compiles (~15-20 s of CPU); later processes load the cache (~1 s). For install scripts."""
    t0 = time.perf_counter()
    size = 200  # > bini_kernels.PARALLEL_MIN_ROWS pixels: the fine level runs the parallel kernels
    cam = Intrinsics.centred(1.2 * size, size, size)
    rays = cam.pixel_rays()
    centre = np.array([0.0, 0.0, 3.0])
    a = (rays**2).sum(-1)
    b = -2.0 * rays @ centre
    disc = b * b - 4.0 * a * (centre @ centre - 1.0)
    mask = disc > 0
    t = np.where(mask, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), 3.0)
    normals = rays * t[..., None] - centre
    normals[~mask] = (0.0, 0.0, -1.0)
    integrate(normals, None, cam, depth_prior=np.where(mask, t, 4.0), max_iter=3)
    return time.perf_counter() - t0


def auto_lambda(P: "_Problem") -> float:
    """The automatic prior weight (see DEFAULT_LAMBDA)."""
    G = P.grid
    coef = np.abs(np.concatenate([G.ch.ravel()[G.flat], G.cv.ravel()[G.flat]]))
    scale = float(np.median(coef)) if coef.size else 1.0
    side = max(G.shape)
    length = max(AUTO_LAMBDA_MIN_PX, AUTO_LAMBDA_FRACTION * side)
    return (scale / length) ** 2


def _fix_free_components(P: _Problem, z: np.ndarray, lam: float) -> np.ndarray:
    """Fix the free scale/offset of components that no prior anchors (see `integrate`)."""
    comp = P.components
    has_prior = np.zeros(P.n_components, bool)
    if P.prior_nodes is not None:
        has_prior[np.unique(comp[P.prior_nodes])] = True
    if P.prior_nodes is not None and lam == 0:
        # lam = 0: the prior only sets each component's scale/offset, by its median difference
        z = z.copy()
        for c in np.flatnonzero(has_prior):
            sel = (comp == c) & P.prior_nodes
            z[comp == c] += float(np.median(P.z_prior[sel] - z[sel]))
    free = np.flatnonzero(~has_prior)
    if free.size == 0:
        return z
    if P.prior_nodes is not None:
        logger.warning("BiNI: %d mask component(s) without prior pixels get the median prior depth", free.size)
        target = float(np.median(P.z_prior[P.prior_nodes]))
    else:
        target = 0.0
    z = z.copy()
    is_free = np.zeros(P.n_components, bool)
    is_free[free] = True
    sel_nodes = is_free[comp]
    # per-component centre: median (perspective) or mean (orthographic)
    order = np.argsort(comp[sel_nodes], kind="stable")
    zs = z[sel_nodes][order]
    cs = comp[sel_nodes][order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    ends = np.r_[starts[1:], cs.size]
    shift = np.zeros(P.n_components)
    for s, e in zip(starts, ends):
        use_median = P.perspective or P.prior_nodes is not None
        centre = float(np.median(zs[s:e])) if use_median else float(zs[s:e].mean())
        shift[cs[s]] = target - centre
    z[sel_nodes] += shift[comp[sel_nodes]]
    return z
