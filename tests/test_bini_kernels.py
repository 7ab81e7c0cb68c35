"""recon.bini_kernels: the serial and parallel builds agree with SciPy / NumPy formulas on a
random weighted grid Laplacian (exact up to float rounding)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

pytest.importorskip("numba")

from recon import bini_kernels as K  # noqa: E402


def grid_matrix(h=40, w=50, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    idx = np.arange(h * w).reshape(h, w)
    ei = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    ej = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    wts = rng.uniform(0.1, 2.0, ei.size)
    n = h * w
    L = sp.coo_matrix((-wts, (ei, ej)), shape=(n, n))
    L = L + L.T
    A = (L + sp.diags(-np.asarray(L.sum(axis=1)).ravel() + 0.5)).tocsr().astype(dtype)
    A.sort_indices()
    return A, rng


@pytest.mark.parametrize("kernels", [K.serial, K.parallel], ids=["serial", "parallel"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_products_and_sweeps(kernels, dtype):
    A, rng = grid_matrix(dtype=dtype)
    n = A.shape[0]
    ptr, idx = K.unsigned(A.indptr), K.unsigned(A.indices)
    x = rng.standard_normal(n).astype(dtype)
    b = rng.standard_normal(n).astype(dtype)
    tol = 1e-12 if dtype == np.float64 else 1e-4
    out = np.empty(n, dtype)
    kernels.csr_matvec(ptr, idx, A.data, x, out)
    assert np.allclose(out, A @ x, rtol=tol, atol=tol)
    xdot = kernels.csr_matvec_dot(ptr, idx, A.data, x, out)
    assert xdot == pytest.approx(float(x.astype(np.float64) @ (A @ x)), rel=1e-5)
    # Jacobi on rows [10, 900), all from the old x (through tmp: these rows are coupled)
    inv_d = (1.0 / A.diagonal()).astype(dtype)
    expect = x.copy()
    expect[10:900] += inv_d[10:900] * (b - A @ x)[10:900]
    y = x.copy()
    kernels.jacobi_rows(ptr, idx, A.data, inv_d, b, y, 10, 900, np.empty(890, dtype), False)
    assert np.allclose(y, expect, rtol=tol, atol=tol)
    # restriction of the residual over aggregates, and prolongation
    agg = rng.integers(-1, 30, n)
    agg[:30] = np.arange(30)  # every aggregate non-empty
    kept = np.flatnonzero(agg >= 0)
    P = sp.csr_matrix((np.ones(kept.size), (kept, agg[kept])), shape=(n, 30))
    R = P.T.tocsr()
    coarse = np.empty(30, dtype)
    kernels.restrict_residual(K.unsigned(R.indptr), K.unsigned(R.indices), ptr, idx, A.data, b, x, coarse)
    assert np.allclose(coarse, R @ (b - A @ x), rtol=10 * tol, atol=10 * tol)
    y = x.copy()
    kernels.prolong_add(agg, coarse, y)
    assert np.allclose(y, x + P @ coarse, rtol=tol, atol=tol)


@pytest.mark.parametrize("kernels", [K.serial, K.parallel], ids=["serial", "parallel"])
def test_cg_vector_kernels(kernels):
    rng = np.random.default_rng(1)
    x, r, p, ap = (rng.standard_normal(1000) for _ in range(4))
    x0, r0 = x.copy(), r.copy()
    r32 = np.empty(1000, np.float32)
    rr = kernels.cg_step(x, r, p, ap, 0.3, r32)
    assert np.allclose(x, x0 + 0.3 * p) and np.allclose(r, r0 - 0.3 * ap)
    assert rr == pytest.approx(float(r @ r)) and np.allclose(r32, r, rtol=1e-6)
    z = np.empty(1000)
    assert kernels.widen_dot(r32, x, z) == pytest.approx(float(x @ r32.astype(np.float64)))
    p0 = p.copy()
    kernels.cg_direction(p, z, 0.5)
    assert np.allclose(p, z + 0.5 * p0)
    assert kernels.dot(p, x) == pytest.approx(float(p @ x))
