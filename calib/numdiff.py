"""Forward-difference Jacobians from one batched residual evaluation.

`scipy.optimize.least_squares` differentiates a residual function numerically by calling it once
per parameter (or per group of structurally independent parameters) and, with a sparsity pattern,
assembles a sparse matrix entry by entry - for the small problems of this package that Python
overhead dominates. `batched_jacobian` builds the same forward differences (scipy's '2-point'
step rule, bounds respected the same way) from a single call of a residual function that takes a
stack of parameter vectors, and returns the Jacobian dense or, given a sparsity pattern, as CSR,
so `least_squares` picks the same trust-region solver as with its own finite differences.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

BatchedResiduals = Callable[[np.ndarray], np.ndarray]  # (m, n_params) -> (m, n_residuals)

_REL_STEP = float(np.sqrt(np.finfo(np.float64).eps))


def forward_steps(x0: np.ndarray, lower: np.ndarray | float = -np.inf, upper: np.ndarray | float = np.inf) -> np.ndarray:
    """Absolute forward-difference steps: sqrt(eps) * max(1, |x|) with the sign of x (+ at 0),
    flipped where the step would leave the bounds and shortened where neither direction fits."""
    x0 = np.asarray(x0, dtype=np.float64)
    sign = np.where(x0 >= 0, 1.0, -1.0)
    h = _REL_STEP * sign * np.maximum(1.0, np.abs(x0))
    lower = np.broadcast_to(np.asarray(lower, dtype=np.float64), x0.shape)
    upper = np.broadcast_to(np.asarray(upper, dtype=np.float64), x0.shape)
    if np.all(np.isneginf(lower) & np.isposinf(upper)):
        return h
    lower_dist, upper_dist = x0 - lower, upper - x0
    x = x0 + h
    violated = (x < lower) | (x > upper)
    fitting = np.abs(h) <= np.maximum(lower_dist, upper_dist)
    h = h.copy()
    h[violated & fitting] *= -1
    forward = (upper_dist >= lower_dist) & ~fitting
    h[forward] = upper_dist[forward]
    backward = (upper_dist < lower_dist) & ~fitting
    h[backward] = -lower_dist[backward]
    return h


def batched_jacobian(
    residuals_batch: BatchedResiduals,
    lower: np.ndarray | float = -np.inf,
    upper: np.ndarray | float = np.inf,
    sparsity: np.ndarray | None = None,
) -> Callable[[np.ndarray], np.ndarray | csr_matrix]:
    """A `jac=` callable for `least_squares`: forward differences at x from one call of
    `residuals_batch` on the stack [x, x + h_1 e_1, ..., x + h_n e_n]. With `sparsity`
    ((n_residuals, n_params), nonzero where a residual depends on a parameter) the result is a CSR
    matrix holding only those entries."""
    mask = None if sparsity is None else np.asarray(sparsity) != 0

    def jac(x: np.ndarray) -> np.ndarray | csr_matrix:
        x = np.asarray(x, dtype=np.float64)
        h = forward_steps(x, lower, upper)
        stack = np.vstack([x[None], x[None] + np.diag(h)])
        values = residuals_batch(stack)
        dx = (x + h) - x
        J = ((values[1:] - values[0]) / dx[:, None]).T
        if mask is None:
            return J
        from scipy.sparse import csr_matrix

        return csr_matrix(np.where(mask, J, 0.0))

    return jac
