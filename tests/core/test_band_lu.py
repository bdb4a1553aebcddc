"""The compiled banded LU (core/inverse/band_lu.py) against numpy's dense solve and LAPACK's dgbtrf."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import lapack

from core.inverse import band_lu


def _banded(rng: np.random.Generator, size: int, band: int, density: float) -> np.ndarray:
    """A sparse band matrix with a small diagonal, so that partial pivoting has to swap rows."""
    a = np.zeros((size, size))
    for i in range(size):
        for j in range(max(0, i - band), min(size, i + band + 1)):
            if i == j or rng.random() < density:
                a[i, j] = rng.standard_normal()
    a[np.arange(size), np.arange(size)] *= 1e-3
    return a


@pytest.mark.parametrize(("size", "band", "density"), [(300, 7, 0.4), (120, 14, 1.0), (40, 3, 0.2), (1, 0, 1.0)])
def test_solves_as_numpy_does(size: int, band: int, density: float) -> None:
    rng = np.random.default_rng(size + band)
    a = _banded(rng, size, band, density)
    rows, cols = np.nonzero(a)
    rhs = rng.standard_normal((size, 3))
    factors, pivots, info, solution, miss = band_lu.factorize_and_solve(rows, cols, a[rows, cols], size, band, rhs)
    expected = np.linalg.solve(a, rhs)
    assert info == 0
    assert miss < 1e-12
    assert np.abs(solution - expected).max() <= 1e-10 * np.abs(expected).max()
    assert np.array_equal(band_lu.solve(factors, pivots, band, rhs), solution)
    if size > 1:
        assert np.any(pivots != np.arange(size))  # the small diagonal made it pivot


def test_pivots_as_lapack_does() -> None:
    rng = np.random.default_rng(7)
    size, band = 200, 9
    a = _banded(rng, size, band, 0.5)
    rows, cols = np.nonzero(a)
    _, pivots, info, _, _ = band_lu.factorize_and_solve(rows, cols, a[rows, cols], size, band, np.ones((size, 1)))
    storage = np.zeros((3 * band + 1, size), order="F")
    storage[2 * band + rows - cols, cols] = a[rows, cols]
    _, lapack_pivots, lapack_info = lapack.dgbtrf(storage, band, band)
    assert info == lapack_info == 0
    assert np.array_equal(pivots, lapack_pivots)


def test_a_singular_matrix_is_reported() -> None:
    a = np.diag([1.0, 0.0, 2.0])
    rows, cols = np.nonzero(a)
    _, _, info, solution, miss = band_lu.factorize_and_solve(rows, cols, a[rows, cols], 3, 1, np.ones((3, 2)))
    assert info == 2  # LAPACK's convention: the zero pivot's column, counted from 1
    assert np.isnan(solution).all()
    assert not miss <= 1e-8  # NaN: the caller's check fails, and it falls back to SuperLU
