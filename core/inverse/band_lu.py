"""The banded LU of the active-set KKT matrix (core/inverse/sensitivity.py), compiled with numba.

LAPACK's dgbtrf factorizes a band this narrow (half bandwidth 14 on the paper scenario) column by
column with four BLAS calls per column, whose overhead is most of its cost, and around it numpy
spent as long again building the band storage, solving the probe and checking it. One learn
factorizes ~85 such matrices, so the assembly, the factorization, the solves and the residual
check are one compiled call here. The algorithm is LAPACK's dgbtf2/dgbtrs (partial pivoting
within the band, the pivot's reciprocal scaling the column) in its band storage, transposed, so a
factorization is the same as LAPACK's up to rounding.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from core.forward.solvers.kernels import signatures_compiled

_jit = njit(cache=True, nogil=True, error_model="numpy")


@_jit
def factorize_and_solve(prow: np.ndarray, pcol: np.ndarray, vals: np.ndarray, size: int, band: int,
                        rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, float]:
    """(band storage of the factors, pivots, info, solution, relative residual of the first column).

    The matrix is given by its triplets in band order (prow, pcol: positions; entries never repeat);
    ``rhs`` is (size, c) in band order, its first column a probe whose residual on the matrix itself
    is returned (||A x - b|| / ||b||); info > 0 is LAPACK's: an exactly zero pivot at column info - 1.
    The storage is LAPACK's transposed, ab[j, 2*band + i - j] = A[i, j], so that a column is contiguous.
    """
    kv = 2 * band
    ab = np.zeros((size, 3 * band + 1))
    for e in range(len(vals)):
        ab[pcol[e], kv + prow[e] - pcol[e]] = vals[e]
    pivots = np.zeros(size, dtype=np.int64)
    nonzero = np.zeros(band + 1, dtype=np.int64)
    info = 0
    ju = 0  # last column U reaches so far
    for j in range(size):
        km = min(band, size - 1 - j)
        jp = 0
        largest = abs(ab[j, kv])
        for t in range(1, km + 1):
            if abs(ab[j, kv + t]) > largest:
                largest, jp = abs(ab[j, kv + t]), t
        pivots[j] = j + jp
        if ab[j, kv + jp] == 0.0:
            if info == 0:
                info = j + 1
            continue
        ju = max(ju, min(j + band + jp, size - 1))
        if jp != 0:
            for c in range(j, ju + 1):
                a, b = kv + jp + j - c, kv + j - c
                ab[c, a], ab[c, b] = ab[c, b], ab[c, a]
        if km > 0:
            reciprocal = 1.0 / ab[j, kv]
            # The KKT matrix is sparse within its band (a fifth of it filled on the paper scenario),
            # and so are the multipliers: the update runs over the nonzero ones only.
            count = 0
            for t in range(1, km + 1):
                ab[j, kv + t] *= reciprocal
                if ab[j, kv + t] != 0.0:
                    nonzero[count] = t
                    count += 1
            for c in range(j + 1, ju + 1):
                top = kv + j - c
                factor = ab[c, top]
                if factor != 0.0:
                    for i in range(count):
                        t = nonzero[i]
                        ab[c, top + t] -= ab[j, kv + t] * factor
    solution = solve(ab, pivots, band, rhs) if info == 0 else np.full(rhs.shape, np.nan)
    miss = rhs[:, 0].copy()
    for e in range(len(vals)):
        miss[prow[e]] -= vals[e] * solution[pcol[e], 0]
    norm = np.sqrt(np.sum(rhs[:, 0] ** 2))
    return ab, pivots, info, solution, np.sqrt(np.sum(miss**2)) / norm if norm > 0.0 else np.inf


@_jit
def solve(ab: np.ndarray, pivots: np.ndarray, band: int, rhs: np.ndarray) -> np.ndarray:
    """A^-1 rhs from factorize_and_solve's factors; rhs (size, c) in band order.

    Row by row over all right-hand sides at once: each factor entry is read once for all of them."""
    size, columns = rhs.shape
    kv = 2 * band
    x = rhs.copy()
    for j in range(size - 1):
        p = pivots[j]
        if p != j:
            for k in range(columns):
                x[p, k], x[j, k] = x[j, k], x[p, k]
        for t in range(1, min(band, size - 1 - j) + 1):
            multiplier = ab[j, kv + t]
            if multiplier != 0.0:
                for k in range(columns):
                    x[j + t, k] -= multiplier * x[j, k]
    for j in range(size - 1, -1, -1):
        pivot = ab[j, kv]
        for k in range(columns):
            x[j, k] /= pivot
        for i in range(max(0, j - kv), j):
            entry = ab[j, kv + i - j]
            if entry != 0.0:
                for k in range(columns):
                    x[i, k] -= entry * x[j, k]
    return x


def compile_band_lu() -> int:
    """Compile (or load from numba's cache) the factorization and the solve, on a 3 x 3 band in the
    types core/inverse/sensitivity.py passes; returns how many signatures this call compiled."""
    compiled_before = signatures_compiled(factorize_and_solve, solve)
    prow = np.array([0, 0, 1, 1, 1, 2, 2])
    pcol = np.array([0, 1, 0, 1, 2, 1, 2])
    vals = np.array([2.0, 1.0, 1.0, 2.0, 1.0, 1.0, 2.0])
    factors, pivots, _, _, _ = factorize_and_solve(prow, pcol, vals, 3, 1, np.ones((3, 2)))
    solve(factors, pivots, 1, np.ones((3, 1)))
    return signatures_compiled(factorize_and_solve, solve) - compiled_before
