"""A primal-dual interior-point method for the game's stage-wise QP; each Newton step is a Riccati sweep.

The problem, in scaled units (core/forward/solvers/riccati_ipm.py builds it):

    min  sum_k 1/2 x_k' diag(q_k) x_k + 1/2 u_k' diag(r) u_k
    s.t. x_{k+1} = A x_k + B u_k + drift          x_0 given; A = I_N (x) A_robot, B = diag(B_i)
         n_{c,k}.(p_ego,k - p_obs,k) >= h_{c,k}    k = 1..K, one row per couple
         -u_max <= u_k <= u_max

Why a Riccati sweep: a sparse LDL of the whole KKT system (PIQP) pays for generality, while one
backward sweep over the K stages costs O(K n_x^2 n_u) and Mehrotra's predictor and corrector share
it (only the right-hand side changes). The method is textbook (Nocedal & Wright 14.2 and 16.6;
Rao, Wright & Rawlings 1998 for the Riccati form): slacks s and multipliers lam >= 0 for every
inequality, Newton on the perturbed KKT conditions, then ds = G dz + r_i and
dlam = -(r_c + lam*ds)/s leave an equality-constrained LQ problem with Hessian H + G' diag(lam/s) G,
whose costates are the dynamics multipliers' step.

Two choices make it fast:
- It iterates in drift-free coordinates w_k = A^-k x_k, where the dynamics read
  w_{k+1} = w_k + A^-(k+1) (B u_k + drift). With the identity as transition the sweep needs no
  products with A at all (less than half the arithmetic). Newton's method is invariant under this
  linear change of variables, so the iterates are those of the x-coordinates; the answer is mapped
  back before it is returned.
- It is compiled with numba, in explicit loops whose block sizes (the robot's state and control
  dimensions) are compile-time constants, so they unroll: the matrices have a few dozen entries,
  where a BLAS call's overhead would cost more than the arithmetic.

Layout: ``_solve`` is the method in prose, one call per step: ``_start``; then in every iteration
``_costates`` and ``_residuals`` (the convergence test), ``_barrier_weights``, ``_factorize``,
``_direction`` for the predictor and, after ``_centring_target``, for the corrector, ``_step_length``
and ``_take_step``; last ``_to_state_coordinates``. The steps share two containers of arrays:
``StageData``, the problem in w-coordinates (read only), and ``Workspace``, everything the iterations
write (allocated once, before the first iteration).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import literally, njit

# Fraction of the distance to the boundary an iterate may travel: raised towards 1 as mu -> 0 for
# fast final convergence, but never 1, which would put a slack or multiplier exactly on zero.
STEP_TO_BOUNDARY, LAST_STEP_TO_BOUNDARY = 0.995, 1.0 - 1e-8
SOLVED, MAX_ITERATIONS, NUMERICAL_FAILURE = 0, 1, 2
# Stationarity within this factor of its tolerance counts as converged once it is within
# ROUNDING_FLOOR of the magnitudes it is summed from (K steps of double-precision sums); so does
# an iterate within this factor of every tolerance whose next Newton step is no longer finite or
# is blocked below BLOCKED_STEP by the boundary (rounding, not progress, then decides the step).
STALL_FACTOR, ROUNDING_FLOOR, BLOCKED_STEP = 100.0, 1e-12, 0.1
# Slacks of the hyperplane rows start at least this far from zero (scaled metres, rows of order
# one): positive, so no step is blocked at the start, but small, because the rows that bind have
# zero slack at the solution and a start far from it costs iterations (a floor of 1.0 takes about
# 1.5 times as many on the reference set-ups).
INITIAL_ROW_SLACK = 0.1

# The entry points, callable from Python.
_jit = njit(cache=True, nogil=True, error_model="numpy")
# Everything else is called only from compiled code, so it needs no wrapper converting Python objects
# (unboxing a workspace of ~40 arrays is much code to compile, for every function that takes one).
_internal = njit(cache=True, nogil=True, error_model="numpy", no_cpython_wrapper=True)
# Inlined by numba into their caller. A compiled function counts a reference to every array of the
# tuples it receives, on entry and on exit, and numba prunes those counts only in a function that calls
# no other (after LLVM's inlining); the callees of _direction and _step_length are inlined to make
# them such leaves, as they run twice an iteration.
_inlined = njit(cache=True, nogil=True, error_model="numpy", no_cpython_wrapper=True, inline="always")

# The stage data in w-coordinates: A^k and A^-k (K+1, nxr, nxr); b_hat (K, N, nxr, d) = A^-(k+1) B_i;
# d_hat (K, N*nxr) = A^-(k+1) drift; q_hat (K+1, N, nxr, nxr) = A^k' diag(q_k) A^k per robot;
# rows (K+1, C, nxr) the couples' rows on a robot's w-block; and the data used as given.
StageData = namedtuple("StageData", (
    "powers", "inverse_powers", "b_hat", "d_hat", "q_hat", "rows", "couples", "offsets", "r_diag", "u_max"))

# Shapes: states (K+1, N*nxr), controls and box rows (K, N*d), hyperplane rows (K+1, C) (row 0, x_0's,
# is unused), y and y_size (K+2, N*nxr) (y_{K+1} = 0 closes the backward recursion).
Workspace = namedtuple("Workspace", (
    # the iterate: states, controls, costates (and the magnitudes they are summed from), slacks, multipliers
    "w", "u", "y", "y_size", "s_h", "lam_h", "s_lo", "lam_lo", "s_hi", "lam_hi",
    # residuals of stationarity in u and of the inequality rows; barrier weights lam/s
    "r_u", "r_h", "r_lo", "r_hi", "sigma_h", "sigma_lo", "sigma_hi",
    # the factorization: value Hessians P_k, gains, Cholesky factors of H_uu, and its scratch
    "value_hessians", "gains", "factors", "bp", "huu", "floors",
    # the right-hand side: complementarity residuals c and the reduced gradients; the sweep's vectors
    "c_h", "c_lo", "c_hi", "q_rhs", "r_rhs", "linear", "feedforward",
    # the direction
    "dw", "du", "ds_h", "dl_h", "ds_lo", "dl_lo", "ds_hi", "dl_hi"))


# --- small dense pieces ----------------------------------------------------------------------------

@_internal
def _cholesky(matrix, floors, factors, k):
    """Lower Cholesky factor L of H_uu = R~ + B'PB into factors[k], with 1/L_ii on its diagonal (the
    solves then multiply instead of divide).

    Every pivot of D + M (D diagonal positive, M positive semidefinite) is at least D_ii, so the
    pivots are floored at ``floors`` = diag(R~): late in the iterations the barrier terms of active
    rows reach ~1/mu and rounding in P can otherwise push a pivot of a nearly free thrust below zero.
    """
    n = matrix.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = matrix[i, j]
            for m in range(j):
                acc -= factors[k, i, m] * factors[k, j, m]
            if i == j:
                factors[k, i, i] = 1.0 / np.sqrt(max(acc, floors[i]))
            else:
                factors[k, i, j] = acc * factors[k, j, j]


@_inlined
def _max_step(values, steps, alpha):
    """Largest alpha' <= alpha keeping values + alpha'*steps >= 0."""
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            if steps[i, j] < 0.0:
                candidate = -values[i, j] / steps[i, j]
                if candidate < alpha:
                    alpha = candidate
    return alpha


@_internal
def _row_value(rows, couples, k, c, w, nxr):
    """n'(p_ego - p_obs) at step k from w: the row acts on ego's block and, negated, on the obstacle's."""
    ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
    acc = 0.0
    for j in range(nxr):
        acc += rows[k, c, j] * (w[k, ego + j] - w[k, obstacle + j])
    return acc


@_internal
def _rollout_step(b_hat, w, u, k, nxr, d):
    """w[k+1] = w[k] + B_k u[k] (drift-free coordinates)."""
    for r in range(b_hat.shape[1]):
        for i in range(nxr):
            acc = w[k, r * nxr + i]
            for j in range(d):
                acc += b_hat[k, r, i, j] * u[k, r * d + j]
            w[k + 1, r * nxr + i] = acc


@_internal
def _rollout(b_hat, d_hat, w, u, k, nxr, d):
    """w[k+1] = w[k] + B_k u[k] + d_k: the iterate's states, always the rollout of its controls."""
    _rollout_step(b_hat, w, u, k, nxr, d)
    for i in range(w.shape[1]):
        w[k + 1, i] += d_hat[k, i]


# --- the stage data and the workspace --------------------------------------------------------------

@_internal
def _stage_data(a_robot, a_inverse, b_robots, drift, q_diag, r_diag, couples, normals, offsets, u_max, nxr, d):
    """Powers of A, and B, drift, the state Hessian and the hyperplane rows in w-coordinates."""
    steps = q_diag.shape[0] - 1
    n_robots = b_robots.shape[0]
    n_c = couples.shape[0]
    powers = np.zeros((steps + 1, nxr, nxr))
    inverse_powers = np.zeros((steps + 1, nxr, nxr))
    for i in range(nxr):
        powers[0, i, i] = 1.0
        inverse_powers[0, i, i] = 1.0
    for k in range(steps):
        for i in range(nxr):
            for j in range(nxr):
                acc, acc_inv = 0.0, 0.0
                for m in range(nxr):
                    acc += a_robot[i, m] * powers[k, m, j]
                    acc_inv += inverse_powers[k, i, m] * a_inverse[m, j]
                powers[k + 1, i, j] = acc
                inverse_powers[k + 1, i, j] = acc_inv
    # b_hat_k = A^-(k+1) B_i per robot, d_hat_k = A^-(k+1) drift.
    b_hat = np.zeros((steps, n_robots, nxr, d))
    d_hat = np.zeros((steps, n_robots * nxr))
    for k in range(steps):
        inv = inverse_powers[k + 1]
        for r in range(n_robots):
            for i in range(nxr):
                acc = 0.0
                for m in range(nxr):
                    acc += inv[i, m] * drift[r * nxr + m]
                d_hat[k, r * nxr + i] = acc
                for j in range(d):
                    acc = 0.0
                    for m in range(nxr):
                        acc += inv[i, m] * b_robots[r, m, j]
                    b_hat[k, r, i, j] = acc
    # Q_hat_k = Phi_k' diag(q_k) Phi_k per robot block.
    q_hat = np.zeros((steps + 1, n_robots, nxr, nxr))
    for k in range(1, steps + 1):
        phi = powers[k]
        for r in range(n_robots):
            for i in range(nxr):
                for j in range(nxr):
                    acc = 0.0
                    for m in range(nxr):
                        acc += phi[m, i] * q_diag[k, r * nxr + m] * phi[m, j]
                    q_hat[k, r, i, j] = acc
    # Row of couple c at step k on w: n'(Phi_k[0:2] w_ego) - n'(Phi_k[0:2] w_obs).
    rows = np.zeros((steps + 1, n_c, nxr))
    for k in range(1, steps + 1):
        for c in range(n_c):
            for j in range(nxr):
                rows[k, c, j] = normals[k, c, 0] * powers[k, 0, j] + normals[k, c, 1] * powers[k, 1, j]
    return StageData(powers, inverse_powers, b_hat, d_hat, q_hat, rows, couples, offsets, r_diag, u_max)


@_internal
def _allocate(steps, n_x, n_u, n_c):
    """Every array the iterations write, zeroed (y_{K+1} = 0 and row 0 of ds_h stay so)."""
    states, controls, rows = (steps + 1, n_x), (steps, n_u), (steps + 1, n_c)
    return Workspace(
        w=np.zeros(states), u=np.zeros(controls), y=np.zeros((steps + 2, n_x)), y_size=np.zeros((steps + 2, n_x)),
        s_h=np.zeros(rows), lam_h=np.zeros(rows), s_lo=np.zeros(controls), lam_lo=np.zeros(controls),
        s_hi=np.zeros(controls), lam_hi=np.zeros(controls),
        r_u=np.zeros(controls), r_h=np.zeros(rows), r_lo=np.zeros(controls), r_hi=np.zeros(controls),
        sigma_h=np.zeros(rows), sigma_lo=np.zeros(controls), sigma_hi=np.zeros(controls),
        value_hessians=np.zeros((steps + 1, n_x, n_x)), gains=np.zeros((steps, n_u, n_x)),
        factors=np.zeros((steps, n_u, n_u)), bp=np.zeros((n_u, n_x)), huu=np.zeros((n_u, n_u)), floors=np.zeros(n_u),
        c_h=np.zeros(rows), c_lo=np.zeros(controls), c_hi=np.zeros(controls), q_rhs=np.zeros(states),
        r_rhs=np.zeros(controls), linear=np.zeros(states), feedforward=np.zeros(controls),
        dw=np.zeros(states), du=np.zeros(controls), ds_h=np.zeros(rows), dl_h=np.zeros(rows),
        ds_lo=np.zeros(controls), dl_lo=np.zeros(controls), ds_hi=np.zeros(controls), dl_hi=np.zeros(controls))


# --- the steps of an iteration ---------------------------------------------------------------------

@_internal
def _start(data, ws, x0, nxr, d):
    """The starting point: u = 0 and its rollout, box slacks exact, row slacks max(G w - h, INITIAL_ROW_SLACK),
    every multiplier 1."""
    b_hat, d_hat, rows, couples = data.b_hat, data.d_hat, data.rows, data.couples
    offsets, u_max = data.offsets, data.u_max
    w, u, s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.w, ws.u, ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    steps, n_x, n_u, n_c = u.shape[0], w.shape[1], u.shape[1], s_h.shape[1]
    # Loops rather than slice assignments, which numba compiles into much more code (seconds of compile time).
    for i in range(n_x):
        w[0, i] = x0[i]
    for k in range(steps):
        for i in range(n_u):
            u[k, i] = 0.0
        _rollout(b_hat, d_hat, w, u, k, nxr, d)
        for i in range(n_u):
            s_lo[k, i] = u[k, i] + u_max[i]
            s_hi[k, i] = u_max[i] - u[k, i]
            lam_lo[k, i], lam_hi[k, i] = 1.0, 1.0
    for k in range(steps + 1):
        for c in range(n_c):
            # Row 0 stands for x_0, which has no rows: never used, it stays at s = lam = 1.
            s_h[k, c] = max(_row_value(rows, couples, k, c, w, nxr) - offsets[k, c], INITIAL_ROW_SLACK) if k else 1.0
            lam_h[k, c] = 1.0


@_internal
def _costates(data, ws, nxr):
    """Costates from stationarity in w, backwards: y_k = y_{k+1} - Q_k w_k + D_k' lam_k, with y_size_k
    the same recursion on magnitudes. Returns scale_w, the largest term |Q_k w_k| or |D_k' lam_k|.

    Stationarity in u is judged against y_size, the size of its rounding error, rather than against
    the (much smaller) net thrust gradient.
    """
    q_hat, rows, couples = data.q_hat, data.rows, data.couples
    w, y, y_size, lam_h = ws.w, ws.y, ws.y_size, ws.lam_h
    steps, n_robots, n_c = w.shape[0] - 1, q_hat.shape[1], couples.shape[0]
    scale_w = 0.0
    for k in range(steps, 0, -1):
        for r in range(n_robots):
            o = r * nxr
            for i in range(nxr):
                term, size = 0.0, 0.0
                for j in range(nxr):
                    product = q_hat[k, r, i, j] * w[k, o + j]
                    term += product
                    size += abs(product)
                y[k, o + i] = y[k + 1, o + i] - term
                y_size[k, o + i] = y_size[k + 1, o + i] + size
                scale_w = max(scale_w, abs(term))
        for c in range(n_c):
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(nxr):
                force = rows[k, c, j] * lam_h[k, c]
                y[k, ego + j] += force
                y[k, obstacle + j] -= force
                y_size[k, ego + j] += abs(force)
                y_size[k, obstacle + j] += abs(force)
                scale_w = max(scale_w, abs(force))
    return scale_w


@_internal
def _residuals(data, ws, scale_w, tolerance, nxr, d):
    """Residuals of the rest of the KKT conditions: r_u = R u_k - B_k' y_{k+1} - lam_lo + lam_hi, r_h = G w - h - s_h,
    r_lo = u + u_max - s_lo, r_hi = u_max - u - s_hi; and the mean complementarity mu = s'lam / m.

    Returns (finite, mu, worst, relative_dual, at_rounding_floor): whether the residuals are finite;
    mu; the largest of primal/tolerance and each kind's max s*lam / (tolerance * its scale);
    max |r_u| relative to its terms; and whether max |r_u| is within ROUNDING_FLOOR of the sums of
    magnitudes it is made of.
    """
    b_hat, rows, couples = data.b_hat, data.rows, data.couples
    offsets, r_diag, u_max = data.offsets, data.r_diag, data.u_max
    w, u, y, y_size = ws.w, ws.u, ws.y, ws.y_size
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    r_u, r_h, r_lo, r_hi = ws.r_u, ws.r_h, ws.r_lo, ws.r_hi
    steps, n_u, n_c, n_robots = u.shape[0], u.shape[1], couples.shape[0], b_hat.shape[1]
    n_inequalities = steps * n_c + 2 * steps * n_u
    primal, gap, complementarity_h = 0.0, 0.0, 0.0
    for k in range(steps, 0, -1):
        for c in range(n_c):
            r_h[k, c] = _row_value(rows, couples, k, c, w, nxr) - offsets[k, c] - s_h[k, c]
            primal = max(primal, abs(r_h[k, c]))
            product = s_h[k, c] * lam_h[k, c]
            gap += product
            complementarity_h = max(complementarity_h, product)
    dual_u, scale_u, size_u, complementarity_u = 0.0, 0.0, 0.0, 0.0
    for k in range(steps):
        for r in range(n_robots):
            for i in range(d):
                pushed, pushed_size = 0.0, 0.0
                for m in range(nxr):
                    pushed -= b_hat[k, r, m, i] * y[k + 1, r * nxr + m]
                    pushed_size += abs(b_hat[k, r, m, i]) * y_size[k + 1, r * nxr + m]
                j = r * d + i
                term = r_diag[j] * u[k, j]
                r_u[k, j] = term + pushed - lam_lo[k, j] + lam_hi[k, j]
                scale_u = max(scale_u, abs(term), abs(pushed))
                size_u = max(size_u, pushed_size)
                dual_u = max(dual_u, abs(r_u[k, j]))
        for i in range(n_u):
            r_lo[k, i] = u[k, i] + u_max[i] - s_lo[k, i]
            r_hi[k, i] = u_max[i] - u[k, i] - s_hi[k, i]
            primal = max(primal, abs(r_lo[k, i]), abs(r_hi[k, i]))
            lo, hi = s_lo[k, i] * lam_lo[k, i], s_hi[k, i] * lam_hi[k, i]
            gap += lo + hi
            complementarity_u = max(complementarity_u, lo, hi)
    mu = gap / n_inequalities
    finite = np.isfinite(dual_u) and np.isfinite(primal) and np.isfinite(mu)
    worst = max(primal / tolerance, complementarity_h / (tolerance * scale_w),
                complementarity_u / (tolerance * scale_u))
    return finite, mu, worst, dual_u / scale_u, dual_u <= ROUNDING_FLOOR * size_u


@_internal
def _barrier_weights(ws):
    """sigma = lam / s for every inequality row: the barrier's curvature in the Newton system."""
    s_h, lam_h, sigma_h = ws.s_h, ws.lam_h, ws.sigma_h
    s_lo, lam_lo, sigma_lo, s_hi, lam_hi, sigma_hi = ws.s_lo, ws.lam_lo, ws.sigma_lo, ws.s_hi, ws.lam_hi, ws.sigma_hi
    for k in range(1, s_h.shape[0]):
        for c in range(s_h.shape[1]):
            sigma_h[k, c] = lam_h[k, c] / s_h[k, c]
    for k in range(s_lo.shape[0]):
        for i in range(s_lo.shape[1]):
            sigma_lo[k, i] = lam_lo[k, i] / s_lo[k, i]
            sigma_hi[k, i] = lam_hi[k, i] / s_hi[k, i]


@_internal
def _factorize(data, ws, nxr, d):
    """Backward sweep for the matrices: value Hessians P_k, feedback gains K_k, Cholesky factors of H_uu.

    With the identity as transition: H_uu = R + B'PB, H_ux = B'P, P_k = Q_k + P - P B H_uu^-1 B' P.
    Every innermost loop runs along a row of length n_x, so it vectorizes; arrays are indexed in
    place rather than through row views, whose reference counting would cost more than the loops.
    """
    b_hat, q_hat, r_diag, couples, rows = data.b_hat, data.q_hat, data.r_diag, data.couples, data.rows
    sigma_h, sigma_lo, sigma_hi = ws.sigma_h, ws.sigma_lo, ws.sigma_hi
    value_hessians, gains, factors, bp, huu, floors = ws.value_hessians, ws.gains, ws.factors, ws.bp, ws.huu, ws.floors
    steps = q_hat.shape[0] - 1
    n_robots = q_hat.shape[1]
    n_x, n_u = n_robots * nxr, n_robots * d
    for i in range(n_x):
        for c in range(n_x):
            value_hessians[steps, i, c] = 0.0
    _add_stage_hessian(value_hessians, steps, q_hat, couples, rows, sigma_h, nxr)
    for k in range(steps - 1, -1, -1):
        # bp = B'P (n_u, n_x): row r*d+j is sum_m b[r, m, j] P[r*nxr + m, :] (P symmetric).
        for r in range(n_robots):
            for j in range(d):
                i = r * d + j
                for c in range(n_x):
                    bp[i, c] = 0.0
                for m in range(nxr):
                    coefficient = b_hat[k, r, m, j]
                    for c in range(n_x):
                        bp[i, c] += coefficient * value_hessians[k + 1, r * nxr + m, c]
        # huu = B'PB + R + box barrier terms.
        for i in range(n_u):
            for r in range(n_robots):
                for j in range(d):
                    acc = 0.0
                    for m in range(nxr):
                        acc += bp[i, r * nxr + m] * b_hat[k, r, m, j]
                    huu[i, r * d + j] = acc
            floors[i] = r_diag[i] + sigma_lo[k, i] + sigma_hi[k, i]
            huu[i, i] += floors[i]
        _cholesky(huu, floors, factors, k)
        # gains[k] <- L^-1 B'P, row by row.
        for i in range(n_u):
            for c in range(n_x):
                gains[k, i, c] = bp[i, c]
            for j in range(i):
                coefficient = factors[k, i, j]
                for c in range(n_x):
                    gains[k, i, c] -= coefficient * gains[k, j, c]
            scale = factors[k, i, i]
            for c in range(n_x):
                gains[k, i, c] *= scale
        if k >= 1:
            for i in range(n_x):
                for c in range(n_x):
                    value_hessians[k, i, c] = value_hessians[k + 1, i, c]
            for m in range(n_u):  # P - g'g
                for i in range(n_x):
                    coefficient = gains[k, m, i]
                    for c in range(n_x):
                        value_hessians[k, i, c] -= coefficient * gains[k, m, c]
            _add_stage_hessian(value_hessians, k, q_hat, couples, rows, sigma_h, nxr)
        # gains[k] <- -L'^-1 gains[k] = -H_uu^-1 B'P, row by row from the last.
        for i in range(n_u - 1, -1, -1):
            for j in range(i + 1, n_u):
                coefficient = factors[k, j, i]
                for c in range(n_x):
                    gains[k, i, c] += coefficient * gains[k, j, c]  # rows j > i are already negated
            scale = -factors[k, i, i]
            for c in range(n_x):
                gains[k, i, c] *= scale


@_internal
def _add_stage_hessian(p, k, q_hat, couples, rows, sigma_h, nxr):
    """p[k] += blockdiag(Q_hat_k) + sum_c sigma_c a_c a_c', a_c the couple's row (ego block +, obstacle block -)."""
    for r in range(q_hat.shape[1]):
        o = r * nxr
        for i in range(nxr):
            for j in range(nxr):
                p[k, o + i, o + j] += q_hat[k, r, i, j]
    for c in range(couples.shape[0]):
        ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
        for i in range(nxr):
            for j in range(nxr):
                value = sigma_h[k, c] * rows[k, c, i] * rows[k, c, j]
                p[k, ego + i, ego + j] += value
                p[k, obstacle + i, obstacle + j] += value
                p[k, ego + i, obstacle + j] -= value
                p[k, obstacle + i, ego + j] -= value


@_internal
def _direction(data, ws, corrector, target, nxr, d):
    """The Newton direction (dw, du, ds, dlam) towards s*lam = target on the stored factorization; for the
    corrector, s*lam + ds_aff*dlam_aff = target (the affine step's second-order term, from ds, dl as they
    stand). Returns whether du is finite."""
    _newton_rhs(data, ws, corrector, target, nxr)
    _solve_step(data, ws, nxr, d)
    _inequality_steps(data, ws, nxr)
    return np.isfinite(ws.du.sum())


@_inlined
def _newton_rhs(data, ws, corrector, target, nxr):
    """c = s*lam (+ ds*dlam) - target per row, and the reduced gradients q_rhs = D'(c_h/s_h + sigma_h r_h)
    in w, r_rhs = r_u + (c_lo/s_lo + sigma_lo r_lo) - (c_hi/s_hi + sigma_hi r_hi) in u.

    Stationarity in w holds by construction (r_w = 0), so only the rows enter q_rhs.
    """
    rows, couples = data.rows, data.couples
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    r_u, r_h, r_lo, r_hi = ws.r_u, ws.r_h, ws.r_lo, ws.r_hi
    sigma_h, sigma_lo, sigma_hi = ws.sigma_h, ws.sigma_lo, ws.sigma_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    c_h, c_lo, c_hi, q_rhs, r_rhs = ws.c_h, ws.c_lo, ws.c_hi, ws.q_rhs, ws.r_rhs
    steps, n_x = q_rhs.shape[0] - 1, q_rhs.shape[1]
    n_u, n_c = r_rhs.shape[1], couples.shape[0]
    for k in range(1, steps + 1):
        for i in range(n_x):
            q_rhs[k, i] = 0.0
        for c in range(n_c):
            cross = ds_h[k, c] * dl_h[k, c] if corrector else 0.0
            c_h[k, c] = s_h[k, c] * lam_h[k, c] + cross - target
            weight = c_h[k, c] / s_h[k, c] + sigma_h[k, c] * r_h[k, c]
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(nxr):
                q_rhs[k, ego + j] += rows[k, c, j] * weight
                q_rhs[k, obstacle + j] -= rows[k, c, j] * weight
    for k in range(steps):
        for i in range(n_u):
            cross_lo = ds_lo[k, i] * dl_lo[k, i] if corrector else 0.0
            cross_hi = ds_hi[k, i] * dl_hi[k, i] if corrector else 0.0
            c_lo[k, i] = s_lo[k, i] * lam_lo[k, i] + cross_lo - target
            c_hi[k, i] = s_hi[k, i] * lam_hi[k, i] + cross_hi - target
            r_rhs[k, i] = (r_u[k, i] + c_lo[k, i] / s_lo[k, i] + sigma_lo[k, i] * r_lo[k, i]
                           - c_hi[k, i] / s_hi[k, i] - sigma_hi[k, i] * r_hi[k, i])


@_inlined
def _solve_step(data, ws, nxr, d):
    """Right-hand-side sweep on the stored factorization, then the forward rollout (dw_0 = 0).

    q_rhs[k], r_rhs[k] are the reduced gradients in w_k and u_k. The iterates always satisfy the
    dynamics (states are the rollout of the controls), so the step has no dynamics defect.
    """
    b_hat = data.b_hat
    gains, factors, q_rhs, r_rhs = ws.gains, ws.factors, ws.q_rhs, ws.r_rhs
    linear, feedforward, dw, du = ws.linear, ws.feedforward, ws.dw, ws.du
    steps, n_x = q_rhs.shape[0] - 1, q_rhs.shape[1]
    n_robots = b_hat.shape[1]
    n_u = n_robots * d
    for c in range(n_x):
        linear[steps, c] = q_rhs[steps, c]
    for k in range(steps - 1, -1, -1):
        # h_u = r + B' p_{k+1}, kept in feedforward[k] until it is solved for below.
        for r in range(n_robots):
            for i in range(d):
                acc = r_rhs[k, r * d + i]
                for m in range(nxr):
                    acc += b_hat[k, r, m, i] * linear[k + 1, r * nxr + m]
                feedforward[k, r * d + i] = acc
        if k >= 1:  # p_k = q_k + p_{k+1} + K' h_u
            for c in range(n_x):
                linear[k, c] = q_rhs[k, c] + linear[k + 1, c]
            for i in range(n_u):
                coefficient = feedforward[k, i]
                for c in range(n_x):
                    linear[k, c] += coefficient * gains[k, i, c]
        # feedforward[k] <- -H_uu^-1 h_u
        for i in range(n_u):
            acc = feedforward[k, i]
            for j in range(i):
                acc -= factors[k, i, j] * feedforward[k, j]
            feedforward[k, i] = acc * factors[k, i, i]
        for i in range(n_u - 1, -1, -1):  # rows j > i already hold -x_j
            acc = feedforward[k, i]
            for j in range(i + 1, n_u):
                acc += factors[k, j, i] * feedforward[k, j]
            feedforward[k, i] = -acc * factors[k, i, i]
    for c in range(n_x):
        dw[0, c] = 0.0
    for k in range(steps):
        for i in range(n_u):
            acc = feedforward[k, i]
            for c in range(n_x):
                acc += gains[k, i, c] * dw[k, c]
            du[k, i] = acc
        _rollout_step(b_hat, dw, du, k, nxr, d)


@_inlined
def _inequality_steps(data, ws, nxr):
    """The slacks' and multipliers' steps from (dw, du): ds = G dz + r_i, dlam = -(c + lam*ds)/s."""
    rows, couples = data.rows, data.couples
    dw, du = ws.dw, ws.du
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    r_h, r_lo, r_hi, c_h, c_lo, c_hi = ws.r_h, ws.r_lo, ws.r_hi, ws.c_h, ws.c_lo, ws.c_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    steps, n_u, n_c = du.shape[0], du.shape[1], couples.shape[0]
    for k in range(1, steps + 1):
        for c in range(n_c):
            ds_h[k, c] = _row_value(rows, couples, k, c, dw, nxr) + r_h[k, c]
            dl_h[k, c] = -(c_h[k, c] + lam_h[k, c] * ds_h[k, c]) / s_h[k, c]
    for k in range(steps):
        for i in range(n_u):
            ds_lo[k, i] = du[k, i] + r_lo[k, i]
            ds_hi[k, i] = -du[k, i] + r_hi[k, i]
            dl_lo[k, i] = -(c_lo[k, i] + lam_lo[k, i] * ds_lo[k, i]) / s_lo[k, i]
            dl_hi[k, i] = -(c_hi[k, i] + lam_hi[k, i] * ds_hi[k, i]) / s_hi[k, i]


@_internal
def _step_length(ws):
    """The largest alpha <= 1 keeping every slack and multiplier of (s, lam) + alpha (ds, dlam) >= 0."""
    alpha = _max_step(ws.s_h, ws.ds_h, 1.0)
    alpha = _max_step(ws.lam_h, ws.dl_h, alpha)
    alpha = _max_step(ws.s_lo, ws.ds_lo, alpha)
    alpha = _max_step(ws.lam_lo, ws.dl_lo, alpha)
    alpha = _max_step(ws.s_hi, ws.ds_hi, alpha)
    return _max_step(ws.lam_hi, ws.dl_hi, alpha)


@_internal
def _centring_target(ws, alpha, mu):
    """Mehrotra's target sigma*mu with sigma = (mu_aff / mu)^3, mu_aff the mean of (s + alpha ds)(lam + alpha dlam)
    after the affine step (ds, dlam) of length alpha."""
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    steps, n_u, n_c = s_lo.shape[0], s_lo.shape[1], s_h.shape[1]
    n_inequalities = steps * n_c + 2 * steps * n_u
    affine_gap = 0.0
    for k in range(1, steps + 1):
        for c in range(n_c):
            affine_gap += (s_h[k, c] + alpha * ds_h[k, c]) * (lam_h[k, c] + alpha * dl_h[k, c])
    for k in range(steps):
        for i in range(n_u):
            affine_gap += (s_lo[k, i] + alpha * ds_lo[k, i]) * (lam_lo[k, i] + alpha * dl_lo[k, i])
            affine_gap += (s_hi[k, i] + alpha * ds_hi[k, i]) * (lam_hi[k, i] + alpha * dl_hi[k, i])
    return (affine_gap / n_inequalities / mu) ** 3 * mu


@_internal
def _take_step(data, ws, alpha, nxr, d):
    """(u, s, lam) += alpha (du, ds, dlam), and w the rollout of the new controls (not w + alpha dw:
    the same up to rounding, which the rollout keeps from accumulating)."""
    b_hat, d_hat = data.b_hat, data.d_hat
    w, u, du = ws.w, ws.u, ws.du
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    steps, n_u, n_c = u.shape[0], u.shape[1], s_h.shape[1]
    for k in range(1, steps + 1):
        for c in range(n_c):
            s_h[k, c] += alpha * ds_h[k, c]
            lam_h[k, c] += alpha * dl_h[k, c]
    for k in range(steps):
        for i in range(n_u):
            u[k, i] += alpha * du[k, i]
            s_lo[k, i] += alpha * ds_lo[k, i]
            lam_lo[k, i] += alpha * dl_lo[k, i]
            s_hi[k, i] += alpha * ds_hi[k, i]
            lam_hi[k, i] += alpha * dl_hi[k, i]
        _rollout(b_hat, d_hat, w, u, k, nxr, d)


@_internal
def _to_state_coordinates(data, ws, nxr):
    """x_k = A^k w_k, and y_k = A^-k' y_hat_k (the w-row is A^-k times the x-row)."""
    powers, inverse_powers = data.powers, data.inverse_powers
    w, y = ws.w, ws.y
    steps, n_x = w.shape[0] - 1, w.shape[1]
    x = np.zeros((steps + 1, n_x))
    y_x = np.zeros((steps + 1, n_x))
    for k in range(steps + 1):
        for r in range(data.b_hat.shape[1]):
            o = r * nxr
            for i in range(nxr):
                acc, acc_y = 0.0, 0.0
                for j in range(nxr):
                    acc += powers[k, i, j] * w[k, o + j]
                    acc_y += inverse_powers[k, j, i] * y[k, o + j]
                x[k, o + i] = acc
                y_x[k, o + i] = acc_y
    return x, y_x


# --- the method ------------------------------------------------------------------------------------

@_internal
def _solve(a_robot, a_inverse, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets,
           u_max, tolerance, dual_tolerance, max_iterations, nxr, d):
    """Mehrotra predictor-corrector on the stage-wise QP above.

    Shapes: a_robot and a_inverse (nxr, nxr), b_robots (N, nxr, d), drift and x0 (N*nxr,), q_diag
    (K+1, N*nxr) (row 0 unused), r_diag (N*d,), couples (C, 2) robot indices, normals (K+1, C, 2)
    and offsets (K+1, C) (index 0 unused), u_max (N*d,). ``nxr`` and ``d`` are the robot's state
    and control dimensions, compiled in as constants.

    The equality constraints never need a residual: the states are always the rollout of the
    controls, and the dynamics multipliers y are always those that make stationarity in the states
    hold (solved backwards from the last step). Both are exactly what the Newton update would give,
    since these conditions are linear and hold at the start; computing them directly is cheaper and
    keeps rounding from accumulating. What remains to converge is stationarity in the controls,
    the inequality rows and complementarity.

    Returns x (K+1, N*nxr), u (K, N*d), the dynamics multipliers y (K+1, N*nxr) of the rows
    x_k - A x_{k-1} - B u_{k-1} - drift = 0 (Lagrangian f + y'(row); index 0 unused), the
    hyperplane multipliers (K+1, C), the lower and upper box multipliers (K, N*d), the iteration
    count and a status code. Converged means: rows and boxes met to ``tolerance`` (scaled units),
    every s*lam to ``tolerance`` times the dual scale of its kind, and stationarity in u to
    ``dual_tolerance`` relative to its terms (the costates sum forces of very different sizes, so
    this residual has a higher rounding floor than the others).
    """
    literally(nxr)
    literally(d)
    steps, n_x = q_diag.shape[0] - 1, q_diag.shape[1]
    data = _stage_data(a_robot, a_inverse, b_robots, drift, q_diag, r_diag, couples, normals, offsets, u_max, nxr, d)
    ws = _allocate(steps, n_x, r_diag.shape[0], couples.shape[0])
    _start(data, ws, x0, nxr, d)

    status, iterations = MAX_ITERATIONS, max_iterations
    for iteration in range(max_iterations + 1):
        scale_w = _costates(data, ws, nxr)
        finite, mu, worst, relative_dual, at_rounding_floor = _residuals(data, ws, scale_w, tolerance, nxr, d)
        if not finite:
            status, iterations = NUMERICAL_FAILURE, iteration
            break
        # Converged; or, within STALL_FACTOR of the tolerances, at the rounding floor of stationarity,
        # where further iterations only grow the barrier terms until the factorization overflows.
        if worst <= 1.0 and (relative_dual <= dual_tolerance or (
                relative_dual <= STALL_FACTOR * dual_tolerance and at_rounding_floor)):
            status, iterations = SOLVED, iteration
            break
        nearly_converged = max(worst, relative_dual / dual_tolerance) <= STALL_FACTOR
        if iteration == max_iterations:
            break

        _barrier_weights(ws)
        _factorize(data, ws, nxr, d)
        # Predictor (affine scaling, target mu = 0), then the corrector on the same factorization.
        finite = _direction(data, ws, False, 0.0, nxr, d)
        if finite:
            finite = _direction(data, ws, True, _centring_target(ws, _step_length(ws), mu), nxr, d)
        alpha = _step_length(ws) if finite else 0.0
        if not finite or (nearly_converged and alpha < BLOCKED_STEP):
            # The barrier terms (~1/mu) outgrew double precision (a non-finite or blocked step): keep
            # the current iterate, which counts as solved if it is within STALL_FACTOR of every tolerance.
            status, iterations = (SOLVED if nearly_converged else NUMERICAL_FAILURE), iteration
            break
        alpha *= min(max(STEP_TO_BOUNDARY, 1.0 - mu), LAST_STEP_TO_BOUNDARY)
        _take_step(data, ws, alpha, nxr, d)

    x, y = _to_state_coordinates(data, ws, nxr)
    return x, ws.u, y, ws.lam_h, ws.lam_lo, ws.lam_hi, iterations, status


# Entry points with the robot's block sizes fixed at compile time (state [p, v] of 2*dims, thrust of dims).
@_jit
def solve_planar(a_robot, a_inverse, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                 tolerance, dual_tolerance, max_iterations):
    return _solve(a_robot, a_inverse, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, 4, 2)


@_jit
def solve_spatial(a_robot, a_inverse, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations):
    return _solve(a_robot, a_inverse, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, 6, 3)
