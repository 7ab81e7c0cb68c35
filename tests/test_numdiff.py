"""calib.numdiff: the batched forward differences equal scipy's own '2-point' Jacobian, and
least_squares reaches the same solution with them."""

import numpy as np
from scipy.optimize import least_squares
from scipy.optimize._numdiff import approx_derivative
from scipy.sparse import issparse

from calib.numdiff import batched_jacobian, forward_steps


def _residuals_batch(X: np.ndarray) -> np.ndarray:
    # two independent blocks (params 0-1 and 2-3) and a coupling residual: a sparse pattern
    a, b, c, d = X.T
    return np.stack([np.exp(a) - 2.0, a * b - 1.5, np.sin(c) + d**2 - 0.3, c * d + 0.2, (b - c) ** 2], axis=1)


SPARSITY = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1], [0, 1, 1, 0]], dtype=bool)


def test_forward_steps_follow_scipy_rules_at_bounds() -> None:
    x = np.array([0.0, -3.0, 0.999999999, 5.0])
    lower, upper = np.array([-1.0, -5.0, 0.0, 4.0]), np.array([1.0, 5.0, 1.0, 5.0])
    h = forward_steps(x, lower, upper)
    eps = np.sqrt(np.finfo(float).eps)
    assert h[0] == eps  # positive at zero
    assert h[1] == -3.0 * eps  # the sign of x, scaled by |x|
    assert h[2] < 0  # flipped: a forward step would leave the upper bound
    assert h[3] == -5.0 * eps  # at the upper bound: backwards


def test_jacobian_equals_scipy_two_point_dense_and_sparse() -> None:
    x = np.array([0.3, -0.7, 1.1, 0.4])
    lower, upper = np.full(4, -2.0), np.array([2.0, 2.0, 1.1, 2.0])  # x[2] sits on its bound
    fun = lambda v: _residuals_batch(v[None])[0]  # noqa: E731
    ref = approx_derivative(fun, x, method="2-point", bounds=(lower, upper))
    dense = batched_jacobian(_residuals_batch, lower, upper)(x)
    np.testing.assert_array_equal(dense, ref)
    sparse = batched_jacobian(_residuals_batch, lower, upper, SPARSITY)(x)
    assert issparse(sparse)
    ref_sparse = approx_derivative(fun, x, method="2-point", bounds=(lower, upper), sparsity=SPARSITY)
    np.testing.assert_array_equal(sparse.toarray(), ref_sparse.toarray())


def test_least_squares_solution_unchanged() -> None:
    fun = lambda v: _residuals_batch(v[None])[0]  # noqa: E731
    x0 = np.array([0.1, 0.1, 0.2, 0.2])
    lower, upper = np.full(4, -3.0), np.full(4, 3.0)
    for sparsity in (None, SPARSITY):
        kw = {} if sparsity is None else {"jac_sparsity": sparsity}
        ref = least_squares(fun, x0, bounds=(lower, upper), **kw)
        ours = least_squares(fun, x0, jac=batched_jacobian(_residuals_batch, lower, upper, sparsity),
                             bounds=(lower, upper))
        np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-12)
        assert ours.nfev == ref.nfev
