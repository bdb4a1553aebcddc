"""BLAS and LAPACK routines the Riccati kernel calls that numba does not wrap: a symmetric rank-k update,
a triangular solve, a matrix-vector product into an existing vector and a Cholesky factorization in
place, from the libraries scipy loads (the BLAS numba's own products call).

numba's ``np.dot`` gives only the general product. The sweep's two biggest products are a triangular
solve (L^-1 B'P) and a symmetric downdate (P - g'g), and the general product does twice the arithmetic
of each. In the right-hand-side sweeps, the products with the gains are sums along rows, which
compiled loops evaluate one term after another (strict floating point forbids reordering them).

The routines are called through their addresses, passed in at run time (``routines()``) rather than
compiled in, so that the compiled kernels stay cacheable across processes, whose addresses differ.
numba's on-disk cache keys a compiled kernel on its own file only: after an edit here, clear the
kernels' cache (or touch riccati_kernel.py) for them to see it. The Fortran interface takes every
argument by reference, so each scalar travels in a one-element array. A C-ordered array is, to
Fortran, its own transpose: each wrapper says what that makes of its operands.
"""

from __future__ import annotations

import functools

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import get_cython_function_address, intrinsic

# Indices into routines().
SYRK, TRSM, GEMV, POTRF = 0, 1, 2, 3


@functools.cache
def routines() -> np.ndarray:
    """The routines' addresses in this process, in the order SYRK, TRSM, GEMV, POTRF (looked up once;
    the array is shared, so callers must not write to it)."""
    return np.array([get_cython_function_address("scipy.linalg.cython_blas", "dsyrk"),
                     get_cython_function_address("scipy.linalg.cython_blas", "dtrsm"),
                     get_cython_function_address("scipy.linalg.cython_blas", "dgemv"),
                     get_cython_function_address("scipy.linalg.cython_lapack", "dpotrf")], dtype=np.int64)


@intrinsic
def _fortran_call(typingctx, address, arrays):
    """Call the void routine at ``address`` with the data pointer of every array of the tuple ``arrays``."""
    if not isinstance(address, types.Integer) or not isinstance(arrays, types.BaseTuple):
        return None
    # Fortran reads each operand as one contiguous block: a strided view would be read wrongly, so it
    # does not compile.
    if not all(isinstance(each, types.Array) and each.layout == "C" for each in arrays.types):
        return None

    def codegen(context, builder, signature, arguments):
        address_value, tuple_value = arguments
        pointers = []
        for i, array_type in enumerate(signature.args[1].types):
            array = context.make_array(array_type)(context, builder, builder.extract_value(tuple_value, i))
            pointers.append(builder.bitcast(array.data, ir.IntType(8).as_pointer()))
        routine_type = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer()] * len(pointers))
        builder.call(builder.inttoptr(address_value, routine_type.as_pointer()), pointers)
        return context.get_dummy_value()

    return types.void(address, arrays), codegen


_by_reference = njit(cache=True, nogil=True, no_cpython_wrapper=True, inline="always")


@_by_reference
def _letter(character):
    return np.full(1, ord(character), dtype=np.uint8)


@_by_reference
def _integer(value):
    return np.full(1, value, dtype=np.int32)


@_by_reference
def _real(value):
    return np.full(1, value, dtype=np.float64)


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def lower_minus_gram(address, p, g):
    """p's lower triangle -= (g'g)'s, in place: p (n, n) and g (m, n) C-contiguous.

    A C-ordered array is its transpose to Fortran: p's lower triangle is Fortran's upper one, and g is
    Fortran's n x m matrix F with g'g = F F'.
    """
    n, m = _integer(p.shape[0]), _integer(g.shape[0])
    _fortran_call(address, (_letter("U"), _letter("N"), n, m, _real(-1.0), g, n, _real(1.0), p, n))


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def solve_lower(address, lower, b):
    """b <- L^-1 b in place: L (m, m) lower triangular (its upper triangle is not read), b (m, n), both
    C-contiguous.

    To Fortran, b is the n x m matrix B' and L is U = L', upper triangular; L^-1 b transposed is
    B' U^-1, a solve from the right.
    """
    m, n = _integer(lower.shape[0]), _integer(b.shape[1])
    _fortran_call(address, (_letter("R"), _letter("U"), _letter("N"), _letter("N"), n, m, _real(1.0),
                            lower, m, b, n))


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def add_product(address, scale, matrix, vector, out):
    """out += scale * matrix @ vector in place: matrix (m, n) C-contiguous, vector (n,), out (m,).

    To Fortran, matrix is its n x m transpose, so the product is the transposed one.
    """
    m, n, one = _integer(matrix.shape[0]), _integer(matrix.shape[1]), _integer(1)
    _fortran_call(address, (_letter("T"), n, m, _real(scale), matrix, n, vector, one, _real(1.0), out, one))


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def add_transposed_product(address, scale, matrix, vector, out):
    """out += scale * matrix' @ vector in place: matrix (m, n) C-contiguous, vector (m,), out (n,)."""
    m, n, one = _integer(matrix.shape[0]), _integer(matrix.shape[1]), _integer(1)
    _fortran_call(address, (_letter("N"), n, m, _real(scale), matrix, n, vector, one, _real(1.0), out, one))


@njit(cache=True, nogil=True, no_cpython_wrapper=True)
def cholesky_lower(address, matrix):
    """matrix's lower triangle <- L, matrix = L L', in place (its strict upper triangle is not touched);
    returns whether the factorization succeeded (LAPACK stops at the first pivot that is not positive).
    """
    n, info = _integer(matrix.shape[0]), _integer(0)
    _fortran_call(address, (_letter("U"), n, matrix, n, info))
    return info[0] == 0
