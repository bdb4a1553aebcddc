"""The BLAS and LAPACK routines the Riccati kernel calls by address, against numpy's own algebra, in
the C-ordered layouts the kernel passes (each is Fortran's transpose)."""

import numpy as np
from numba import njit

from core.forward.solvers import blas


@njit
def _apply(routines, p, g, lower, rhs, matrix, vector, out, transposed_out, spd):
    blas.lower_minus_gram(routines[blas.SYRK], p, g)
    blas.solve_lower(routines[blas.TRSM], lower, rhs)
    blas.add_product(routines[blas.GEMV], -2.0, matrix, vector, out)
    blas.add_transposed_product(routines[blas.GEMV], 0.5, matrix, out[: matrix.shape[0]] * 0.0 + 1.0, transposed_out)
    return blas.cholesky_lower(routines[blas.POTRF], spd)


@njit
def _cholesky(routines, matrix):
    return blas.cholesky_lower(routines[blas.POTRF], matrix)


def test_each_routine_matches_numpy_and_leaves_the_other_triangle_alone():
    rng = np.random.default_rng(7)
    n_u, n_x = 40, 80
    g = rng.standard_normal((n_u, n_x))
    p0 = rng.standard_normal((n_x, n_x))
    p0 += p0.T
    lower = np.tril(rng.standard_normal((n_u, n_u))) + 8.0 * np.eye(n_u)
    garbage_above = lower + np.triu(np.full((n_u, n_u), 123.0), 1)  # the solve must read the lower triangle only
    rhs0 = rng.standard_normal((n_u, n_x))
    vector, out0, transposed0 = rng.standard_normal(n_x), rng.standard_normal(n_u), rng.standard_normal(n_x)
    root = rng.standard_normal((n_u, n_u))
    spd0 = root @ root.T + n_u * np.eye(n_u)
    p, rhs, out, transposed, spd = p0.copy(), rhs0.copy(), out0.copy(), transposed0.copy(), spd0.copy()

    assert _apply(blas.routines(), p, g, garbage_above, rhs, g, vector, out, transposed, spd)

    assert np.allclose(np.tril(p), np.tril(p0 - g.T @ g), rtol=0, atol=1e-12)
    assert np.array_equal(np.triu(p, 1), np.triu(p0, 1))
    assert np.allclose(rhs, np.linalg.solve(lower, rhs0), rtol=0, atol=1e-12)
    assert np.allclose(out, out0 - 2.0 * g @ vector, rtol=0, atol=1e-12)
    assert np.allclose(transposed, transposed0 + 0.5 * g.T @ np.ones(n_u), rtol=0, atol=1e-12)
    assert np.allclose(np.tril(spd), np.linalg.cholesky(spd0), rtol=0, atol=1e-12)
    assert np.array_equal(np.triu(spd, 1), np.triu(spd0, 1))


def test_the_cholesky_reports_an_indefinite_matrix_and_keeps_its_upper_triangle():
    """The kernel falls back to its floored factorization when LAPACK's fails, rebuilding H_uu from the
    strict upper triangle LAPACK leaves alone."""
    matrix = np.array([[4.0, 2.0, 1.0], [2.0, 1.0, 3.0], [1.0, 3.0, 2.0]])  # second pivot 1 - 1 = 0
    factored = matrix.copy()
    assert not _cholesky(blas.routines(), factored)
    assert np.array_equal(np.triu(factored, 1), np.triu(matrix, 1))
