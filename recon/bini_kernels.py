"""Multithreaded numba kernels for recon.bini: CSR products, red-black smoothing sweeps,
multigrid transfers, fused conjugate-gradient updates and the per-pixel IRLS terms.

Imported lazily by recon.bini (numba takes ~0.5 s to import); compiled kernels are cached on
disk (`cache=True`), so only the first call on a machine pays the compile time (~10-20 s).
Every kernel is a plain loop over rows / pixels split across threads with `prange`; dot products
accumulate in float64. CSR arrays follow SciPy's layout (indptr,
indices, data); rows are processed independently, so results do not depend on the thread count
except for the order of float64 summation in the dot products. Row sums accumulate in the
array dtype (as SciPy's CSR product). Index arrays are unsigned (numba then skips the
negative-index wrap-around, which halves the speed of a CSR product).
"""

from __future__ import annotations

import os
import types

import numpy as np
from numba import config, njit, prange

# numba's default OpenMP layer spin-waits at the end of every parallel region: on a busy machine
# (more runnable threads than cores) that burns CPU and multiplies the wall time (~2x measured);
# its own work-queue layer sleeps instead. An explicit NUMBA_THREADING_LAYER is respected.
if "NUMBA_THREADING_LAYER" not in os.environ:
    config.THREADING_LAYER = "workqueue"

#: Arrays shorter than this go to the serial twin of a kernel: starting the threads costs more
#: than it saves there, and on a busy machine every parallel region waits for its slowest thread.
PARALLEL_MIN_ROWS = 32768

# --------------------------------------------------------------------------------------------
# sparse rows
# --------------------------------------------------------------------------------------------


def csr_matvec(indptr, indices, data, x, out):
    """out = A x for the CSR matrix A (out has A's row count; every row non-empty)."""
    for i in prange(out.size):
        k0 = indptr[i]
        s = data[k0] * x[indices[k0]]
        for k in range(k0 + 1, indptr[i + 1]):
            s += data[k] * x[indices[k]]
        out[i] = s


def csr_matvec_dot(indptr, indices, data, x, out):
    """out = A x for a square A (every row non-empty); returns x . out (float64)."""
    acc = 0.0
    for i in prange(out.size):
        k0 = indptr[i]
        s = data[k0] * x[indices[k0]]
        for k in range(k0 + 1, indptr[i + 1]):
            s += data[k] * x[indices[k]]
        out[i] = s
        acc += x[i] * s
    return acc


def jacobi_rows(indptr, indices, data, inv_diag, b, x, row0, row1, tmp, in_place):
    """x_i += inv_diag_i (b_i - A_i x) for rows row0 <= i < row1, all from the old x (Jacobi
    among these rows). `in_place` is allowed when these rows do not couple to each other (the
    bipartite pixel grid: a red row reads only black values and its own); otherwise the new
    values go through `tmp` (length >= row1 - row0)."""
    if in_place:
        for i in prange(row0, row1):
            r = b[i]
            for k in range(indptr[i], indptr[i + 1]):
                r -= data[k] * x[indices[k]]
            x[i] += inv_diag[i] * r
    else:
        for i in prange(row0, row1):
            r = b[i]
            for k in range(indptr[i], indptr[i + 1]):
                r -= data[k] * x[indices[k]]
            tmp[i - row0] = x[i] + inv_diag[i] * r
        for i in prange(row0, row1):
            x[i] = tmp[i - row0]


def red_black_from_zero(indptr, indices, data, inv_diag, b, x, n_red):
    """The first red-black sweep from x = 0 in one pass: red x_i = inv_diag_i b_i, then black
    x_i = inv_diag_i (b_i - A_i x) with the red values recomputed on the fly (black ones are 0)."""
    for i in prange(x.size):
        if i < n_red:
            x[i] = inv_diag[i] * b[i]
        else:
            r = b[i]
            for k in range(indptr[i], indptr[i + 1]):
                j = indices[k]
                if j < n_red:
                    r -= data[k] * (inv_diag[j] * b[j])
            x[i] = inv_diag[i] * r


def restrict_residual(r_indptr, r_indices, indptr, indices, data, b, x, out):
    """out_a = sum over the fine nodes i of aggregate a (CSR rows of R = P^T, unit values, every
    row non-empty) of the residual b_i - A_i x."""
    for a in prange(out.size):
        acc = b[0] - b[0]  # zero of b's dtype
        for m in range(r_indptr[a], r_indptr[a + 1]):
            i = r_indices[m]
            r = b[i]
            for k in range(indptr[i], indptr[i + 1]):
                r -= data[k] * x[indices[k]]
            acc += r
        out[a] = acc


def prolong_add(agg, coarse, x):
    """x_i += coarse[agg_i] where agg_i >= 0 (piecewise-constant prolongation)."""
    for i in prange(x.size):
        a = agg[i]
        if a >= 0:
            x[i] += coarse[a]


def fill_values(gather, n_edges, w, diag, data):
    """Values of a graph matrix with a fixed pattern: data_k = -w[g] (edge g < n_edges) or
    diag[g - n_edges] (the diagonal entry of node g - n_edges), g = gather_k."""
    for k in prange(gather.size):
        g = gather[k]
        if g < n_edges:
            data[k] = -w[g]
        else:
            data[k] = diag[g - n_edges]


def row_edge_sums(indptr, gather, n_edges, w, out):
    """Sum of the incident edge weights per node, read through a graph matrix's pattern."""
    for i in prange(out.size):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            g = gather[k]
            if g < n_edges:
                s += w[g]
        out[i] = s


# --------------------------------------------------------------------------------------------
# conjugate gradients
# --------------------------------------------------------------------------------------------


def dot(a, b):
    acc = 0.0
    for i in prange(a.size):
        acc += a[i] * b[i]
    return acc


def cg_step(x, r, p, ap, alpha, r32):
    """x += alpha p; r -= alpha A p; r32 = float32 copy of r; returns r . r."""
    acc = 0.0
    for i in prange(x.size):
        x[i] += alpha * p[i]
        ri = r[i] - alpha * ap[i]
        r[i] = ri
        r32[i] = ri
        acc += ri * ri
    return acc


def widen_dot(z32, r, z):
    """z = float64 copy of z32; returns r . z."""
    acc = 0.0
    for i in prange(z.size):
        zi = np.float64(z32[i])
        z[i] = zi
        acc += r[i] * zi
    return acc


def cg_direction(p, z, beta):
    """p = z + beta p."""
    for i in prange(p.size):
        p[i] = z[i] + beta * p[i]


# --------------------------------------------------------------------------------------------
# per-pixel IRLS terms on the mask's bounding box (see recon.bini._Grid)
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _sigmoid(x, k):
    """Stable logistic 1 / (1 + exp(-k x))."""
    return 0.5 + 0.5 * np.tanh(0.5 * k * x)


def grid_weights(zg, ch, cv, fh, fv, k, wh, wv, dzh, dzv):
    """Bilateral forward weights wh, wv (H, W) and the masked edge differences dzh (H, W-1),
    dzv (H-1, W) of the log-depth (or depth) grid zg; see recon.bini._Grid.weights."""
    H, W = zg.shape
    for r in prange(H):
        for c in range(W):
            # horizontal: forward term (edge c -> c+1) and backward term (edge c-1 -> c)
            af = 0.0
            ab = 0.0
            if c + 1 < W:
                d = (zg[r, c + 1] - zg[r, c]) * fh[r, c]
                dzh[r, c] = d
                af = ch[r, c] * d
            if c > 0:
                ab = ch[r, c] * ((zg[r, c] - zg[r, c - 1]) * fh[r, c - 1])
            wh[r, c] = _sigmoid(ab * ab - af * af, k)
            af = 0.0
            ab = 0.0
            if r + 1 < H:
                d = (zg[r + 1, c] - zg[r, c]) * fv[r, c]
                dzv[r, c] = d
                af = cv[r, c] * d
            if r > 0:
                ab = cv[r, c] * ((zg[r, c] - zg[r - 1, c]) * fv[r - 1, c])
            wv[r, c] = _sigmoid(ab * ab - af * af, k)


@njit(cache=True)
def _energy_row(r, wh, wv, dzh, dzv, ch, cv, nx, ny, fh, fv, good):
    H, W = wh.shape
    s = 0.0
    for c in range(W):
        if not good[r, c]:
            continue
        right = c + 1 < W and fh[r, c] != 0.0
        left = c > 0 and fh[r, c - 1] != 0.0
        down = r + 1 < H and fv[r, c] != 0.0
        up = r > 0 and fv[r - 1, c] != 0.0
        if right:
            d = dzh[r, c]
            rf = ch[r, c] * d + nx[r, c]
            rb = ch[r, c + 1] * d + nx[r, c + 1]
            s += wh[r, c] * rf * rf + (1.0 - wh[r, c + 1]) * rb * rb
        if down:
            d = dzv[r, c]
            rf = cv[r, c] * d + ny[r, c]
            rb = cv[r + 1, c] * d + ny[r + 1, c]
            s += wv[r, c] * rf * rf + (1.0 - wv[r + 1, c]) * rb * rb
        gx2 = nx[r, c] * nx[r, c]
        gy2 = ny[r, c] * ny[r, c]
        if not right:
            s += wh[r, c] * gx2
        if not left:
            s += (1.0 - wh[r, c]) * gx2
        if not down:
            s += wv[r, c] * gy2
        if not up:
            s += (1.0 - wv[r, c]) * gy2
    return s


def grid_energy(wh, wv, dzh, dzv, ch, cv, nx, ny, fh, fv, good):
    """sum_j w_j (A_j z - b_j)^2 over the four one-sided blocks (rows with a missing neighbour
    add w g^2); see recon.bini._Grid.energy."""
    e = 0.0
    for r in prange(wh.shape[0]):
        e += _energy_row(r, wh, wv, dzh, dzv, ch, cv, nx, ny, fh, fv, good)
    return e


def grid_normal_equations(wh, wv, ch, cv, nx, ny, fh, fv, edge_index_h, edge_index_v, edge_w, rhs_grid):
    """Edge weights (written at edge_index_h / edge_index_v, -1 = no edge) and the right-hand
    side on the grid of A^T W A z = A^T W b; see recon.bini._Grid.normal_equations. Per edge
    p -> q: weight w+_p c_p^2 + w-_q c_q^2, right-hand side +-(w+_p c_p g_p + w-_q c_q g_q)."""
    H, W = wh.shape
    for r in prange(H):
        for c in range(W):
            acc = 0.0
            if c + 1 < W:
                a = wh[r, c]
                b = 1.0 - wh[r, c + 1]
                e = edge_index_h[r, c]
                if e >= 0:
                    edge_w[e] = a * (ch[r, c] * ch[r, c]) + b * (ch[r, c + 1] * ch[r, c + 1])
                acc += (a * (ch[r, c] * nx[r, c]) + b * (ch[r, c + 1] * nx[r, c + 1])) * fh[r, c]
            if c > 0:
                a = wh[r, c - 1]
                b = 1.0 - wh[r, c]
                acc -= (a * (ch[r, c - 1] * nx[r, c - 1]) + b * (ch[r, c] * nx[r, c])) * fh[r, c - 1]
            if r + 1 < H:
                a = wv[r, c]
                b = 1.0 - wv[r + 1, c]
                e = edge_index_v[r, c]
                if e >= 0:
                    edge_w[e] = a * (cv[r, c] * cv[r, c]) + b * (cv[r + 1, c] * cv[r + 1, c])
                acc += (a * (cv[r, c] * ny[r, c]) + b * (cv[r + 1, c] * ny[r + 1, c])) * fv[r, c]
            if r > 0:
                a = wv[r - 1, c]
                b = 1.0 - wv[r, c]
                acc -= (a * (cv[r - 1, c] * ny[r - 1, c]) + b * (cv[r, c] * ny[r, c])) * fv[r - 1, c]
            rhs_grid[r, c] = acc


# --------------------------------------------------------------------------------------------
# dispatchers: a parallel and a serial build of every kernel
# --------------------------------------------------------------------------------------------

_KERNELS = (
    csr_matvec, csr_matvec_dot, jacobi_rows, red_black_from_zero, restrict_residual, prolong_add, fill_values,
    row_edge_sums, dot, cg_step, widen_dot, cg_direction, grid_weights, grid_energy,
    grid_normal_equations,
)


def _renamed(fn, suffix: str):
    """A copy of fn under another name, so that numba caches its serial build separately."""
    clone = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__, fn.__closure__)
    clone.__qualname__ = fn.__qualname__ + suffix
    return clone


parallel = types.SimpleNamespace(**{fn.__name__: njit(parallel=True, cache=True)(fn) for fn in _KERNELS})
serial = types.SimpleNamespace(**{fn.__name__: njit(cache=True)(_renamed(fn, "_serial")) for fn in _KERNELS})


def unsigned(index: np.ndarray) -> np.ndarray:
    """Index array as unsigned integers (see the module docstring)."""
    if index.dtype in (np.uint32, np.uint64):
        return index
    return index.astype(np.uint32 if index.size == 0 or int(index.max()) < 2**32 else np.uint64)


def for_rows(n: int) -> types.SimpleNamespace:
    """The kernels to use on arrays of n rows (parallel from PARALLEL_MIN_ROWS on)."""
    return parallel if n >= PARALLEL_MIN_ROWS else serial
