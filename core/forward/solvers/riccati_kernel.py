"""A primal-dual interior-point method for the game's stage-wise QP; each Newton step is a Riccati sweep.

The problem, in scaled units (core/riccati_ipm.py builds it):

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
"""

from __future__ import annotations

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
# Slacks of the hyperplane rows start at least this far from zero (scaled metres): 1.0 cost the
# reference set-up 30 iterations and a random velocity case its convergence, 0.1 took 20 and
# solved it; over 31 feasible cases the mean fell from 18.7 to 16.3 iterations (paper 17 -> 15).
INITIAL_ROW_SLACK = 0.1

_jit = njit(cache=True, nogil=True, error_model="numpy")


# --- small dense pieces ----------------------------------------------------------------------------

@_jit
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


@_jit
def _max_step(values, steps, alpha):
    """Largest alpha' <= alpha keeping values + alpha'*steps >= 0."""
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            if steps[i, j] < 0.0:
                candidate = -values[i, j] / steps[i, j]
                if candidate < alpha:
                    alpha = candidate
    return alpha


# --- the stage data in drift-free coordinates ------------------------------------------------------

@_jit
def _transformed_data(a_robot, a_inverse, b_robots, drift, q_diag, couples, normals, nxr, d):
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
    return powers, inverse_powers, b_hat, d_hat, q_hat, rows


@_jit
def _row_value(rows, couples, k, c, w, nxr):
    """n'(p_ego - p_obs) at step k from w: the row acts on ego's block and, negated, on the obstacle's."""
    ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
    acc = 0.0
    for j in range(nxr):
        acc += rows[k, c, j] * (w[k, ego + j] - w[k, obstacle + j])
    return acc


# --- the Newton step -------------------------------------------------------------------------------

@_jit
def _factorize(b_hat, q_hat, r_diag, couples, rows, sigma_h, sigma_lo, sigma_hi,
               value_hessians, gains, factors, bp, huu, nxr, d):
    """Backward sweep for the matrices: value Hessians P_k, feedback gains K_k, Cholesky factors of H_uu.

    With the identity as transition: H_uu = R + B'PB, H_ux = B'P, P_k = Q_k + P - P B H_uu^-1 B' P.
    Every innermost loop runs along a row of length n_x, so it vectorizes; arrays are indexed in
    place rather than through row views, whose reference counting would cost more than the loops.
    """
    steps = q_hat.shape[0] - 1
    n_robots = q_hat.shape[1]
    n_x, n_u = n_robots * nxr, n_robots * d
    floors = np.empty(n_u)
    value_hessians[steps, :, :] = 0.0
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
    return True


@_jit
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


@_jit
def _solve_step(b_hat, value_hessians, gains, factors, q_rhs, r_rhs, linear, feedforward, dw, du, nxr, d):
    """Right-hand-side sweep on a stored factorization, then the forward rollout (dw_0 = 0).

    q_rhs[k], r_rhs[k] are the reduced gradients in w_k and u_k. The iterates always satisfy the
    dynamics (states are the rollout of the controls), so the step has no dynamics defect.
    """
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


@_jit
def _rollout_step(b_hat, w, u, k, nxr, d):
    """w[k+1] = w[k] + B_k u[k] (drift-free coordinates)."""
    for r in range(b_hat.shape[1]):
        for i in range(nxr):
            acc = w[k, r * nxr + i]
            for j in range(d):
                acc += b_hat[k, r, i, j] * u[k, r * d + j]
            w[k + 1, r * nxr + i] = acc


# --- the method ------------------------------------------------------------------------------------

@_jit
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
    n_robots = b_robots.shape[0]
    n_u, n_c = r_diag.shape[0], couples.shape[0]
    n_inequalities = steps * n_c + 2 * steps * n_u
    powers, inverse_powers, b_hat, d_hat, q_hat, rows = _transformed_data(
        a_robot, a_inverse, b_robots, drift, q_diag, couples, normals, nxr, d)

    w = np.zeros((steps + 1, n_x))
    u = np.zeros((steps, n_u))
    y = np.zeros((steps + 2, n_x))  # y[K+1] = 0 closes the backward recursion
    y_size = np.zeros((steps + 2, n_x))
    s_h = np.ones((steps + 1, n_c))
    lam_h = np.ones((steps + 1, n_c))
    s_lo = np.empty((steps, n_u))
    s_hi = np.empty((steps, n_u))
    lam_lo = np.ones((steps, n_u))
    lam_hi = np.ones((steps, n_u))
    # Start: u = 0 and its rollout, box slacks exact, row slacks at least INITIAL_ROW_SLACK, multipliers 1.
    w[0] = x0
    for k in range(steps):
        _rollout(b_hat, d_hat, w, u, k, nxr, d)
        for i in range(n_u):
            s_lo[k, i] = u[k, i] + u_max[i]
            s_hi[k, i] = u_max[i] - u[k, i]
    for k in range(1, steps + 1):
        for c in range(n_c):
            s_h[k, c] = max(_row_value(rows, couples, k, c, w, nxr) - offsets[k, c], INITIAL_ROW_SLACK)

    value_hessians = np.zeros((steps + 1, n_x, n_x))
    gains = np.zeros((steps, n_u, n_x))
    factors = np.zeros((steps, n_u, n_u))
    bp = np.zeros((n_u, n_x))
    huu = np.zeros((n_u, n_u))
    linear = np.zeros((steps + 1, n_x))
    feedforward = np.zeros((steps, n_u))
    r_u = np.zeros((steps, n_u))
    r_h = np.zeros((steps + 1, n_c))
    r_lo = np.zeros((steps, n_u))
    r_hi = np.zeros((steps, n_u))
    sigma_h = np.zeros((steps + 1, n_c))
    sigma_lo = np.zeros((steps, n_u))
    sigma_hi = np.zeros((steps, n_u))
    q_rhs = np.zeros((steps + 1, n_x))
    r_rhs = np.zeros((steps, n_u))
    dw = np.zeros((steps + 1, n_x))
    du = np.zeros((steps, n_u))
    ds_h = np.zeros((steps + 1, n_c))
    dl_h = np.zeros((steps + 1, n_c))
    ds_lo = np.zeros((steps, n_u))
    dl_lo = np.zeros((steps, n_u))
    ds_hi = np.zeros((steps, n_u))
    dl_hi = np.zeros((steps, n_u))
    c_h = np.zeros((steps + 1, n_c))
    c_lo = np.zeros((steps, n_u))
    c_hi = np.zeros((steps, n_u))

    status, iterations = MAX_ITERATIONS, max_iterations
    for iteration in range(max_iterations + 1):
        # Costates from stationarity in w_k: y_k = y_{k+1} - Q_k w_k + D_k' lam_k, and beside them the
        # sums of the magnitudes they are made of: stationarity in u is judged against those, the
        # size of its rounding error, rather than against the (much smaller) net thrust gradient.
        primal, gap, scale_w = 0.0, 0.0, 0.0
        complementarity_h = 0.0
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
        if not (np.isfinite(dual_u) and np.isfinite(primal) and np.isfinite(mu)):
            status, iterations = NUMERICAL_FAILURE, iteration
            break
        worst = max(primal / tolerance, complementarity_h / (tolerance * scale_w),
                    complementarity_u / (tolerance * scale_u))
        relative_dual = dual_u / scale_u
        # Converged; or, within STALL_FACTOR of the tolerances, at the rounding floor of stationarity
        # (measured against the magnitudes the costates are summed from), where further iterations
        # only grow the barrier terms until the factorization overflows.
        if worst <= 1.0 and (relative_dual <= dual_tolerance or (
                relative_dual <= STALL_FACTOR * dual_tolerance and dual_u <= ROUNDING_FLOOR * size_u)):
            status, iterations = SOLVED, iteration
            break
        nearly_converged = max(worst, relative_dual / dual_tolerance) <= STALL_FACTOR
        if iteration == max_iterations:
            break

        for k in range(1, steps + 1):
            for c in range(n_c):
                sigma_h[k, c] = lam_h[k, c] / s_h[k, c]
        for k in range(steps):
            for i in range(n_u):
                sigma_lo[k, i] = lam_lo[k, i] / s_lo[k, i]
                sigma_hi[k, i] = lam_hi[k, i] / s_hi[k, i]
        _factorize(b_hat, q_hat, r_diag, couples, rows, sigma_h, sigma_lo, sigma_hi,
                   value_hessians, gains, factors, bp, huu, nxr, d)

        # Predictor (affine scaling, target mu = 0), then the corrector on the same factorization.
        alpha = 1.0
        for corrector in range(2):
            if corrector == 0:
                target = 0.0
            else:
                affine_gap = 0.0
                for k in range(1, steps + 1):
                    for c in range(n_c):
                        affine_gap += (s_h[k, c] + alpha * ds_h[k, c]) * (lam_h[k, c] + alpha * dl_h[k, c])
                for k in range(steps):
                    for i in range(n_u):
                        affine_gap += (s_lo[k, i] + alpha * ds_lo[k, i]) * (lam_lo[k, i] + alpha * dl_lo[k, i])
                        affine_gap += (s_hi[k, i] + alpha * ds_hi[k, i]) * (lam_hi[k, i] + alpha * dl_hi[k, i])
                target = (affine_gap / n_inequalities / mu) ** 3 * mu
            # c = s*lam (+ ds_aff*dlam_aff - sigma*mu); reduced rhs r_d + G'(c/s + sigma*r_i), where
            # stationarity in w holds by construction (r_w = 0).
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
            _solve_step(b_hat, value_hessians, gains, factors, q_rhs, r_rhs, linear, feedforward, dw, du, nxr, d)
            alpha = 1.0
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
            if not np.isfinite(du.sum()):
                break
            alpha = _max_step(s_h, ds_h, alpha)
            alpha = _max_step(lam_h, dl_h, alpha)
            alpha = _max_step(s_lo, ds_lo, alpha)
            alpha = _max_step(lam_lo, dl_lo, alpha)
            alpha = _max_step(s_hi, ds_hi, alpha)
            alpha = _max_step(lam_hi, dl_hi, alpha)
        if not np.isfinite(du.sum()) or (nearly_converged and alpha < BLOCKED_STEP):
            # The barrier terms (~1/mu) outgrew double precision (a non-finite or blocked step): keep
            # the current iterate, which counts as solved if it is within STALL_FACTOR of every tolerance.
            status, iterations = (SOLVED if nearly_converged else NUMERICAL_FAILURE), iteration
            break
        alpha *= min(max(STEP_TO_BOUNDARY, 1.0 - mu), LAST_STEP_TO_BOUNDARY)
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

    # Back to x-coordinates: x_k = A^k w_k, and y_k = A^-k' y_hat_k (the w-row is A^-k times the x-row).
    x = np.zeros((steps + 1, n_x))
    y_x = np.zeros((steps + 1, n_x))
    for k in range(steps + 1):
        for r in range(n_robots):
            o = r * nxr
            for i in range(nxr):
                acc, acc_y = 0.0, 0.0
                for j in range(nxr):
                    acc += powers[k, i, j] * w[k, o + j]
                    acc_y += inverse_powers[k, j, i] * y[k, o + j]
                x[k, o + i] = acc
                y_x[k, o + i] = acc_y
    return x, u, y_x, lam_h, lam_lo, lam_hi, iterations, status


@_jit
def _rollout(b_hat, d_hat, w, u, k, nxr, d):
    """w[k+1] = w[k] + B_k u[k] + d_k: the iterate's states, always the rollout of its controls."""
    _rollout_step(b_hat, w, u, k, nxr, d)
    for i in range(w.shape[1]):
        w[k + 1, i] += d_hat[k, i]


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
