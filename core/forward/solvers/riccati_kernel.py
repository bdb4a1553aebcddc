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

It iterates in the states themselves, where the problem's data are exactly the game's: the state
Hessian is diagonal and a hyperplane row touches two robots' positions only. (Drift-free coordinates
w_k = A^-k x_k save the products with A in the sweep, but their data, A^k' Q A^k, n' A^k and
A^-(k+1) B, carry rounding that grows with k; the costates are small differences of large forces,
so on long horizons that rounding, amplified ~1e9, left stationarity in the controls 1e-5 from
the independent check however long the iterations ran.)

It is compiled with numba, in explicit loops whose block sizes (the robot's state and control
dimensions) are compile-time constants, so they unroll: the matrices have a few dozen entries,
where a BLAS call's overhead would cost more than the arithmetic. The fleet's size may be compiled
in too (``fleet``; 0 reads it from the data): for two planar robots every loop over the states and
thrusts then has constant bounds (``solve_planar_pair``).

Layout: ``_solve`` is the method in prose, one call per step: ``_start``; then in every iteration
``_costates`` and ``_residuals`` (the convergence test), ``_barrier_weights``, ``_factorize``,
``_direction`` for the predictor and, after ``_centring_target``, for the corrector, ``_step_length``
and ``_take_step``. The steps share two containers of arrays: ``StageData``, the problem (read
only), and ``Workspace``, everything the iterations write (allocated once, before the first iteration).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import literally, njit

from core.forward.solvers.blas import GEMV, POTRF, SYRK, TRSM, add_product, add_transposed_product, cholesky_lower, lower_minus_gram, solve_lower

# Fraction of the distance to the boundary an iterate may travel: raised towards 1 as mu -> 0 for
# fast final convergence, but never 1, which would put a slack or multiplier exactly on zero; and
# raised only as far as no slack-multiplier pair falls below CENTRED times its kind's mean after
# the step (Mehrotra's step heuristic, for every pair): pushed to 1 - 1e-8 regardless, a blocking
# slack fell ~5000x in one step on some long horizons, its barrier term then outgrew the value
# Hessians' precision and the next Newton step was not finite.
STEP_TO_BOUNDARY, LAST_STEP_TO_BOUNDARY, CENTRED = 0.995, 1.0 - 1e-8, 0.01
SOLVED, MAX_ITERATIONS, NUMERICAL_FAILURE = 0, 1, 2
# Stationarity in u is the small difference of large forces (goal pulls and hyperplane pushes ~1e9
# times the thrust gradients on long horizons), so double precision evaluates it only to a floor.
# Once everything else has converged it is evaluated in twice the working precision, and it counts
# as converged when within FLOOR_FACTOR of the error a double-precision evaluation makes of it: the
# precision to which any check in double precision can see it.
FLOOR_FACTOR = 1.0
# When the Newton step is no longer finite, is blocked below BLOCKED_STEP by the boundary once an
# iterate came within STALL_FACTOR of every tolerance, or the iterations run out, the best iterate that
# came within STALL_FACTOR counts as solved (rounding, not progress, then decides the steps); the
# independent KKT check has the last word. So it does when only stationarity is left, evaluated exactly,
# and the best iterate has not been bettered by a factor PROGRESS in STAGNANT_ITERATIONS: paper horizons
# whose exact stationarity sat at 16-340x its tolerance spent ~90 iterations there (K = 756: 120 in all).
# There an iterate counts whatever its stationarity: where rounding in the goal pull swamps the thrust
# terms (a single 215 s step, goal 1e8 times the thrusts' weight) stationarity stays ~1e-3 however long
# the kernel runs, and only a second solver can judge the answer (core/forward/pipeline.py).
STALL_FACTOR, BLOCKED_STEP, STAGNANT_ITERATIONS = 1e3, 0.1, 8
# Each kind of complementarity (hyperplane rows, thrust bounds) is driven towards its own target no
# lower than TARGET_FLOOR times its tolerance: further down, the barrier terms ~lam^2/(s*lam) only
# cost precision in the value Hessians (rounding in P - g'g grows with them) and gain nothing.
TARGET_FLOOR = 0.1
# Once converged, up to SHARPENING_ITERATIONS more iterations aim complementarity at SHARP times its
# tolerance (targets floored SHARP lower): a row binding with a zero multiplier then shows margin and
# multiplier (each ~sqrt of their product) ~1e-7 of their scales, below core/inverse/sensitivity.py's
# DEGENERACY_LEVEL, and a margin below 1e-6 m instead of ~1e-3 m. Where the directions lose accuracy
# first (long horizons), the converged iterate stands, and the iterations were spent in vain (at
# K = 2000 all 8, 28% of the solve). Where it succeeds it mostly takes one or two (of 809 of a learn's
# solves: one in 797, two in 5, three to six in 3), so a plain answer (core.solve) gets
# ANSWER_SHARPENING_ITERATIONS; the sensitivities keep the full budget.
SHARP, SHARPENING_ITERATIONS, ANSWER_SHARPENING_ITERATIONS = 1e-4, 8, 2
# A corrector whose error in stationarity exceeds REFINEMENT_THRESHOLD times the residual it corrects is
# refined on the same factorization, at most MAX_REFINEMENTS times.
MAX_REFINEMENTS, REFINEMENT_THRESHOLD = 2, 1e-3
# Slacks of the hyperplane rows start at least this far from zero (scaled metres, rows of order
# one): positive, so no step is blocked at the start, but small, because the rows that bind have
# zero slack at the solution and a start far from it costs iterations (a floor of 1.0 takes about
# 1.5 times as many on the reference set-ups).
INITIAL_ROW_SLACK = 0.1
# In fleets of RAISED_START_FROM_CONTROLS thrust components or more (8 planar robots), a row whose start
# slack s is below 1 (near its boundary, or past it at INITIAL_ROW_SLACK) starts its multiplier at 1/s,
# complementarity 1 as at s = 1, instead of 1: dense fleets start with many such rows, and multipliers
# of 1 there blocked the steps at the boundary for ~20 iterations (20 robots x 190 couples at K = 44:
# 52 -> 31 iterations; 44 fleet set-ups of 8-20 planar and 6-8 spatial robots, K = 15-150: 1459 -> 1271,
# the same answers). For two robots it cost the long horizons (paper K = 2000: 20 -> 28 iterations), so
# there every start is 1.
RAISED_START_FROM_CONTROLS = 16
# Mehrotra's second-order term can hold an iterate in place: a row whose affine step overshoots its
# boundary (1 + sqrt 5)/2 times blocks that step at its inverse, and the term then cancels the row's
# whole decrease; or iterates cycle. An iterate whose worst residual is not below PROGRESS times the
# least one so far gets a corrector without the term, a plain Newton step towards the target. Once that
# happens with the hyperplane rows' mean complementarity within SETTLED of its floor and both targets
# floored, every later corrector until convergence is plain: there the term and the plain step had
# alternated, the iterates cycling between two points at full steps (paper K = 90: a thrust near its
# bound and a hyperplane row, for 80 of 100 iterations, the rows' mean at its floor and the thrust
# bounds' 500-1200x above theirs; now 25). Floored targets alone are no sign of that endgame: a good
# affine step floors them while mu is still 1e8 times above (paper K = 300 at its 5th iteration, where
# a plain corrector from there cost 2 iterations). Sharpening starts afresh with the term, its floor
# 1e4 lower.
PROGRESS = 0.9
SETTLED = 10.0
# Gondzio's centrality correctors: while the step is shorter than CENTRALITY_BELOW, up to
# MAX_CENTRALITY_CORRECTORS corrections aim every s*lam at [CENTRALITY_LOW, CENTRALITY_HIGH] times its
# target at a longer trial step (CENTRALITY_STRETCH times the step, plus CENTRALITY_REACH); one is kept
# only if it lengthens the step by CENTRALITY_GAIN of what it aimed for. Longer steps are left alone:
# there a corrector costs more (a sweep and its refinements) than the iterations it saves.
MAX_CENTRALITY_CORRECTORS, CENTRALITY_LOW, CENTRALITY_HIGH, CENTRALITY_BELOW = 2, 0.1, 10.0, 0.5
CENTRALITY_STRETCH, CENTRALITY_REACH, CENTRALITY_GAIN = 1.5, 0.1, 0.1
# From this many thrust components in the fleet (8 planar robots), the sweeps' dense algebra goes to BLAS
# and LAPACK (core/forward/solvers/blas.py): H_uu's Cholesky factor, L^-1 B'P by a triangular solve, P - g'g
# by a symmetric rank-k update, (M - g'g)A, and the right-hand-side sweeps' products with the gains: for 20
# planar robots the products were half the factorization in loops, and the routines do them ~4x faster; a
# triangular solve and a symmetric update do half a general product's arithmetic, and sums along rows are
# what compiled loops cannot vectorize. Below, a call's overhead costs more than the arithmetic. Callers hold
# BLAS to one thread (riccati_ipm.py): at these sizes its threads cost more than they gain.
BLAS_FROM_CONTROLS = 16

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

# The stage data: A (nxr, nxr) of one robot, B (N, nxr, d) per robot, drift (N*nxr,), the state
# Hessian's diagonal q (K+1, N*nxr), the couples (C, 2), their unit normals (K+1, C, 2) on the
# positions (components 0 and 1 of a robot's block) and offsets (K+1, C), r (N*d,) and u_max (N*d,).
StageData = namedtuple("StageData", ("a", "b", "drift", "q_diag", "couples", "normals", "offsets", "r_diag", "u_max", "blas"))

# Shapes: states (K+1, N*nxr), controls and box rows (K, N*d), hyperplane rows (K+1, C) (row 0, x_0's,
# is unused), y (K+2, N*nxr) (y_{K+1} = 0 closes the backward recursion) and its double-double twin
# y_high + y_low (_exact_stationarity).
Workspace = namedtuple("Workspace", (
    # the iterate: states, controls, costates (and the magnitudes they are summed from), slacks, multipliers
    "x", "u", "y", "y_high", "y_low", "s_h", "lam_h", "s_lo", "lam_lo", "s_hi", "lam_hi",
    # residuals of stationarity in u and of the inequality rows; barrier weights lam/s
    "r_u", "r_h", "r_lo", "r_hi", "sigma_h", "sigma_lo", "sigma_hi",
    # the factorization: per step L^-1 B'P_{k+1} (the square-root sweep's L^-1 B'P_{k+1} A) and the
    # Cholesky factor L of H_uu; the value Hessian being swept (or its square root) and its scratch,
    # B'P and H_uu, the pivots' floors and H_uu's diagonal
    "gains", "factors", "hessian", "scratch", "bp", "huu", "floors", "pivots",
    # the right-hand side: complementarity residuals c and the reduced gradients; the sweep's vectors
    "c_h", "c_lo", "c_hi", "q_rhs", "r_rhs", "linear", "feedforward", "predicted",
    # the direction
    "dx", "du", "ds_h", "dl_h", "ds_lo", "dl_lo", "ds_hi", "dl_hi", "dy", "cx", "cu",
    # per robot: its thrust terms' scale, and stationarity and complementarity of its bounds
    "robot_scale", "robot_dual", "robot_gap",
    # the square-root factorization (_factorize_root): the stacked matrix it triangularizes, a Householder
    # vector, a row being folded into the value Hessian's factor; mode[0] = 1 once it is in use
    "stacked", "reflector", "fold", "mode",
    # the converged iterate, kept while sharpening
    "kept_x", "kept_u", "kept_h", "kept_lo", "kept_hi",
    # the direction before a centrality corrector, back if the corrector does not lengthen the step
    "saved_dx", "saved_du", "saved_ds_h", "saved_dl_h", "saved_ds_lo", "saved_dl_lo", "saved_ds_hi", "saved_dl_hi"))


# --- small dense pieces ----------------------------------------------------------------------------

@_internal
def _cholesky(matrix, floors, factors, k):
    """Lower Cholesky factor L of H_uu = R~ + B'PB into factors[k], with 1/L_ii on its diagonal (the
    solves then multiply instead of divide).

    Every pivot of D + M (D diagonal positive, M positive semidefinite) is at least D_ii, so the
    pivots are floored at ``floors`` = diag(R~): late in the iterations the barrier terms of active
    rows reach ~1/mu and rounding in P can otherwise push a pivot of a nearly free thrust below zero. Returns
    whether one was floored.
    """
    n = matrix.shape[0]
    floored = False
    for i in range(n):
        for j in range(i + 1):
            acc = matrix[i, j]
            for m in range(j):
                acc -= factors[k, i, m] * factors[k, j, m]
            if i == j:
                floored = floored or not acc >= floors[i]
                factors[k, i, i] = 1.0 / np.sqrt(max(acc, floors[i]))
            else:
                factors[k, i, j] = acc * factors[k, j, j]
    return floored


@_inlined
def _copy_factor(source, target):
    """A lower triangular factor's strict lower triangle from source into target, with its diagonal
    inverted: between LAPACK's layout (the true diagonal) and the kernel's (1/L_ii, see _cholesky)."""
    for i in range(source.shape[0]):
        for c in range(i):
            target[i, c] = source[i, c]
        target[i, i] = 1.0 / source[i, i]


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
def _row_value(normals, couples, k, c, x, nxr):
    """n'(p_ego - p_obs) at step k: the row acts on ego's positions and, negated, on the obstacle's."""
    ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
    return (normals[k, c, 0] * (x[k, ego] - x[k, obstacle])
            + normals[k, c, 1] * (x[k, ego + 1] - x[k, obstacle + 1]))


@_inlined
def _fleet_size(fleet, b):
    """The number of robots: ``fleet`` where it is compiled in (then every loop over the fleet's states
    has constant bounds and unrolls), else B's first dimension (fleet 0)."""
    return fleet if fleet else b.shape[0]


@_internal
def _transition(a, x, k, out, nxr):
    """out = A x[k], robot by robot."""
    for o in range(0, x.shape[1], nxr):
        for i in range(nxr):
            acc = 0.0
            for j in range(nxr):
                acc += a[i, j] * x[k, o + j]
            out[o + i] = acc


@_internal
def _rollout(data, x, u, k, nxr, d):
    """x[k+1] = A x[k] + B u[k] + drift: the starting point's states, the rollout of its controls."""
    a, b, drift = data.a, data.b, data.drift
    for r in range(b.shape[0]):
        o = r * nxr
        for i in range(nxr):
            acc = drift[o + i]
            for j in range(nxr):
                acc += a[i, j] * x[k, o + j]
            for j in range(d):
                acc += b[r, i, j] * u[k, r * d + j]
            x[k + 1, o + i] = acc


# --- the workspace ---------------------------------------------------------------------------------

@_internal
def _allocate(steps, n_x, n_u, n_c, n_robots):
    """Every array the iterations write, zeroed (y_{K+1} = 0 and row 0 of ds_h stay so)."""
    states, controls, rows = (steps + 1, n_x), (steps, n_u), (steps + 1, n_c)
    return Workspace(
        x=np.zeros(states), u=np.zeros(controls), y=np.zeros((steps + 2, n_x)),
        y_high=np.zeros((steps + 2, n_x)), y_low=np.zeros((steps + 2, n_x)),
        s_h=np.zeros(rows), lam_h=np.zeros(rows), s_lo=np.zeros(controls), lam_lo=np.zeros(controls),
        s_hi=np.zeros(controls), lam_hi=np.zeros(controls),
        r_u=np.zeros(controls), r_h=np.zeros(rows), r_lo=np.zeros(controls), r_hi=np.zeros(controls),
        sigma_h=np.zeros(rows), sigma_lo=np.zeros(controls), sigma_hi=np.zeros(controls),
        gains=np.zeros((steps, n_u, n_x)), factors=np.zeros((steps, n_u, n_u)),
        hessian=np.zeros((n_x, n_x)), scratch=np.zeros((n_x, n_x)), bp=np.zeros((n_u, n_x)),
        huu=np.zeros((n_u, n_u)), floors=np.zeros(n_u), pivots=np.zeros(n_u),
        c_h=np.zeros(rows), c_lo=np.zeros(controls), c_hi=np.zeros(controls), q_rhs=np.zeros(states),
        r_rhs=np.zeros(controls), linear=np.zeros(n_x), feedforward=np.zeros(controls), predicted=np.zeros(n_x),
        dx=np.zeros(states), du=np.zeros(controls), ds_h=np.zeros(rows), dl_h=np.zeros(rows),
        ds_lo=np.zeros(controls), dl_lo=np.zeros(controls), ds_hi=np.zeros(controls), dl_hi=np.zeros(controls),
        dy=np.zeros((steps + 2, n_x)), cx=np.zeros(states), cu=np.zeros(controls),
        robot_scale=np.zeros(n_robots), robot_dual=np.zeros(n_robots), robot_gap=np.zeros(n_robots),
        stacked=np.zeros((n_u + n_x, n_u + n_x)), reflector=np.zeros(n_u + n_x), fold=np.zeros(n_x),
        mode=np.zeros(1, dtype=np.int64),
        kept_x=np.zeros(states), kept_u=np.zeros(controls), kept_h=np.zeros(rows), kept_lo=np.zeros(controls),
        kept_hi=np.zeros(controls),
        saved_dx=np.zeros(states), saved_du=np.zeros(controls), saved_ds_h=np.zeros(rows), saved_dl_h=np.zeros(rows),
        saved_ds_lo=np.zeros(controls), saved_dl_lo=np.zeros(controls), saved_ds_hi=np.zeros(controls),
        saved_dl_hi=np.zeros(controls))


# --- the steps of an iteration ---------------------------------------------------------------------

@_internal
def _start(data, ws, x0, nxr, d):
    """The starting point: u = 0 and its rollout, box slacks exact, row slacks max(G x - h, INITIAL_ROW_SLACK),
    every multiplier 1 (a fleet's row multipliers max(1, 1/s), see RAISED_START_FROM_CONTROLS)."""
    normals, couples, offsets, u_max = data.normals, data.couples, data.offsets, data.u_max
    x, u, s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.x, ws.u, ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    steps, n_x, n_u, n_c = u.shape[0], x.shape[1], u.shape[1], s_h.shape[1]
    # Loops rather than slice assignments, which numba compiles into much more code (seconds of compile time).
    for i in range(n_x):
        x[0, i] = x0[i]
    for k in range(steps):
        for i in range(n_u):
            u[k, i] = 0.0
        _rollout(data, x, u, k, nxr, d)
    for k in range(steps):
        for i in range(n_u):
            s_lo[k, i] = u[k, i] + u_max[i]
            s_hi[k, i] = u_max[i] - u[k, i]
            lam_lo[k, i], lam_hi[k, i] = 1.0, 1.0
    for k in range(steps + 1):
        for c in range(n_c):
            # Row 0 stands for x_0, which has no rows: never used, it stays at s = lam = 1.
            s_h[k, c] = max(_row_value(normals, couples, k, c, x, nxr) - offsets[k, c], INITIAL_ROW_SLACK) if k else 1.0
            lam_h[k, c] = max(1.0, 1.0 / s_h[k, c]) if n_u >= RAISED_START_FROM_CONTROLS else 1.0


@_internal
def _costates(data, ws, nxr, fleet):
    """Costates from stationarity in x, backwards: y_k = A' y_{k+1} - Q_k x_k + D_k' lam_k. Returns scale_x,
    the largest term |Q_k x_k| or |D_k' lam_k|."""
    a, q_diag, normals, couples = data.a, data.q_diag, data.normals, data.couples
    x, y, lam_h = ws.x, ws.y, ws.lam_h
    steps, n_x, n_c = x.shape[0] - 1, _fleet_size(fleet, data.b) * nxr, couples.shape[0]
    scale_x = 0.0
    for k in range(steps, 0, -1):
        for o in range(0, n_x, nxr):
            for i in range(nxr):
                acc = 0.0
                for m in range(nxr):
                    acc += a[m, i] * y[k + 1, o + m]
                term = q_diag[k, o + i] * x[k, o + i]
                y[k, o + i] = acc - term
                scale_x = max(scale_x, abs(term))
        for c in range(n_c):
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(2):
                force = normals[k, c, j] * lam_h[k, c]
                y[k, ego + j] += force
                y[k, obstacle + j] -= force
                scale_x = max(scale_x, abs(force))
    return scale_x


@_inlined
def _two_sum(a, b):
    """a + b = total + error exactly (Knuth)."""
    total = a + b
    virtual = total - a
    return total, (a - (total - virtual)) + (b - virtual)


@_inlined
def _two_product(a, b):
    """a * b = product + error exactly (Dekker's splitting; no fused multiply-add needed)."""
    product = a * b
    t = 134217729.0 * a
    a_high = t - (t - a)
    a_low = a - a_high
    t = 134217729.0 * b
    b_high = t - (t - b)
    b_low = b - b_high
    return product, ((a_high * b_high - product) + a_high * b_low + a_low * b_high) + a_low * b_low


@_internal
def _exact_stationarity(data, ws, nxr, d, fleet):
    """Stationarity in u evaluated in twice the working precision (the costates as double-double
    numbers, every sum and product with its rounding error carried along: Ogita, Rump & Oishi's Dot2).

    Writes it into r_u and returns (max |r_u| relative to its robot's thrust terms, whether every
    robot's max |r_u| is within FLOOR_FACTOR of max |r_u - r_u as _residuals computed it|): the
    residual itself, and whether it is down to the rounding error of evaluating it in double
    precision, which is also the precision to which any check in double precision (the independent
    KKT check) can see it.
    """
    a, b, q_diag, normals, couples, r_diag = data.a, data.b, data.q_diag, data.normals, data.couples, data.r_diag
    x, u, lam_h, lam_lo, lam_hi, r_u = ws.x, ws.u, ws.lam_h, ws.lam_lo, ws.lam_hi, ws.r_u
    high, low = ws.y_high, ws.y_low
    n_robots = _fleet_size(fleet, b)
    steps, n_x, n_c = x.shape[0] - 1, n_robots * nxr, couples.shape[0]
    for k in range(steps, 0, -1):
        for o in range(0, n_x, nxr):
            for i in range(nxr):
                total, error = 0.0, 0.0
                for m in range(nxr):
                    product, product_error = _two_product(a[m, i], high[k + 1, o + m])
                    total, sum_error = _two_sum(total, product)
                    error += sum_error + product_error + a[m, i] * low[k + 1, o + m]
                product, product_error = _two_product(q_diag[k, o + i], x[k, o + i])
                total, sum_error = _two_sum(total, -product)
                high[k, o + i], low[k, o + i] = total, error + sum_error - product_error
        for c in range(n_c):
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(2):
                force, force_error = _two_product(normals[k, c, j], lam_h[k, c])
                total, sum_error = _two_sum(high[k, ego + j], force)
                high[k, ego + j], low[k, ego + j] = total, low[k, ego + j] + sum_error + force_error
                total, sum_error = _two_sum(high[k, obstacle + j], -force)
                high[k, obstacle + j], low[k, obstacle + j] = total, low[k, obstacle + j] + sum_error - force_error
    residual, rounding = ws.robot_dual, ws.robot_gap
    for r in range(n_robots):
        residual[r], rounding[r] = 0.0, 0.0
    for k in range(steps):
        for r in range(n_robots):
            for i in range(d):
                j = r * d + i
                total, error = _two_product(r_diag[j], u[k, j])
                for m in range(nxr):
                    product, product_error = _two_product(b[r, m, i], high[k + 1, r * nxr + m])
                    total, sum_error = _two_sum(total, -product)
                    error += sum_error - product_error - b[r, m, i] * low[k + 1, r * nxr + m]
                total, sum_error = _two_sum(total, -lam_lo[k, j])
                error += sum_error
                total, sum_error = _two_sum(total, lam_hi[k, j])
                exact = total + (error + sum_error)
                residual[r] = max(residual[r], abs(exact))
                rounding[r] = max(rounding[r], abs(exact - r_u[k, j]))
                r_u[k, j] = exact
    # Per robot, relative to its thrust terms (_residuals' robot_scale).
    relative, at_floor = 0.0, True
    for r in range(n_robots):
        relative = max(relative, residual[r] / ws.robot_scale[r])
        at_floor = at_floor and residual[r] <= FLOOR_FACTOR * rounding[r]
    return relative, at_floor


@_internal
def _residuals(data, ws, scale_x, tolerance, complementarity_tolerance, nxr, d, fleet):
    """Residuals of the rest of the KKT conditions: r_u = R u_k - B' y_{k+1} - lam_lo + lam_hi, r_h = G x - h - s_h,
    r_lo = u + u_max - s_lo, r_hi = u_max - u - s_hi; and the mean complementarity of each kind of row.

    Returns (finite, mu_h, mu_u, worst, relative_dual, scale_x, scale_u): whether the residuals are
    finite; the mean s*lam of the hyperplane rows and of the thrust bounds; the largest of
    primal/tolerance and each kind's max s*lam / (tolerance * its scale); max |r_u| relative to its
    terms; and the scales: the largest force on the states (scale_x, from _costates) and the
    largest term of stationarity in u (scale_u).
    """
    b, normals, couples = data.b, data.normals, data.couples
    offsets, r_diag, u_max = data.offsets, data.r_diag, data.u_max
    x, u, y = ws.x, ws.u, ws.y
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    r_u, r_h, r_lo, r_hi = ws.r_u, ws.r_h, ws.r_lo, ws.r_hi
    n_robots = _fleet_size(fleet, b)
    steps, n_u, n_c = u.shape[0], n_robots * d, couples.shape[0]
    primal, gap_h, gap_u, complementarity_h = 0.0, 0.0, 0.0, 0.0
    for k in range(steps, 0, -1):
        for c in range(n_c):
            r_h[k, c] = _row_value(normals, couples, k, c, x, nxr) - offsets[k, c] - s_h[k, c]
            primal = max(primal, abs(r_h[k, c]))
            product = s_h[k, c] * lam_h[k, c]
            gap_h += product
            complementarity_h = max(complementarity_h, product)
    robot_scale, robot_dual, robot_gap = ws.robot_scale, ws.robot_dual, ws.robot_gap
    for r in range(n_robots):
        robot_scale[r], robot_dual[r], robot_gap[r] = 0.0, 0.0, 0.0
    for k in range(steps):
        for r in range(n_robots):
            for i in range(d):
                pushed = 0.0
                for m in range(nxr):
                    pushed -= b[r, m, i] * y[k + 1, r * nxr + m]
                j = r * d + i
                term = r_diag[j] * u[k, j]
                r_u[k, j] = term + pushed - lam_lo[k, j] + lam_hi[k, j]
                robot_scale[r] = max(robot_scale[r], abs(term), abs(pushed), abs(lam_hi[k, j] - lam_lo[k, j]))
                robot_dual[r] = max(robot_dual[r], abs(r_u[k, j]))
                r_lo[k, j] = u[k, j] + u_max[j] - s_lo[k, j]
                r_hi[k, j] = u_max[j] - u[k, j] - s_hi[k, j]
                primal = max(primal, abs(r_lo[k, j]), abs(r_hi[k, j]))
                lo, hi = s_lo[k, j] * lam_lo[k, j], s_hi[k, j] * lam_hi[k, j]
                gap_u += lo + hi
                robot_gap[r] = max(robot_gap[r], lo, hi)
    # Stationarity in u and the bounds' complementarity relative to each robot's own thrust terms,
    # as the independent check judges them (one robot's thrusts may be far smaller than another's).
    relative_dual, complementarity_u, scale_u, dual_u = 0.0, 0.0, np.inf, 0.0
    for r in range(n_robots):
        robot_scale[r] = max(robot_scale[r], 1e-300)
        relative_dual = max(relative_dual, robot_dual[r] / robot_scale[r])
        complementarity_u = max(complementarity_u, robot_gap[r] / robot_scale[r])
        scale_u = min(scale_u, robot_scale[r])
        dual_u = max(dual_u, robot_dual[r])
    scale_x = max(scale_x, 1e-300)
    mu_h, mu_u = gap_h / max(steps * n_c, 1), gap_u / (2 * steps * n_u)
    finite = np.isfinite(dual_u) and np.isfinite(primal) and np.isfinite(mu_h) and np.isfinite(mu_u)
    worst = max(primal / tolerance, complementarity_h / (complementarity_tolerance * scale_x),
                complementarity_u / complementarity_tolerance)
    return finite, mu_h, mu_u, worst, relative_dual, scale_x, scale_u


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
def _factorize(data, ws, nxr, d, fleet):
    """Backward sweep for the matrices: per step the Cholesky factor L of H_uu and g = L^-1 B'P_{k+1}.

    With M = P_{k+1}: H_uu = R + B'MB, H_ux = B'MA and P_k = Q_k + A'(M - g'g)A, the textbook
    recursion with H_ux' H_uu^-1 H_ux = A'g'gA. Only the running P is kept (the right-hand-side
    sweeps need g and L alone), and only its lower triangle is computed. Every innermost loop runs
    along a row, so it vectorizes; arrays are indexed in place rather than through row views, whose
    reference counting would cost more than the loops.
    """
    a, b, q_diag, r_diag, couples, normals = data.a, data.b, data.q_diag, data.r_diag, data.couples, data.normals
    sigma_h, sigma_lo, sigma_hi = ws.sigma_h, ws.sigma_lo, ws.sigma_hi
    gains, factors, p, t, bp, huu, floors = ws.gains, ws.factors, ws.hessian, ws.scratch, ws.bp, ws.huu, ws.floors
    pivots = ws.pivots
    steps = q_diag.shape[0] - 1
    n_robots = _fleet_size(fleet, b)
    n_x, n_u = n_robots * nxr, n_robots * d
    for i in range(n_x):
        for c in range(n_x):
            p[i, c] = 0.0
    _add_stage_hessian(p, steps, q_diag, couples, normals, sigma_h, nxr)
    many = n_u >= BLAS_FROM_CONTROLS
    lost = False
    for k in range(steps - 1, -1, -1):
        # bp = B'P (n_u, n_x): row r*d+j is sum_m b[r, m, j] P[r*nxr + m, :] (P symmetric). For many thrusts
        # straight into gains[k], which the triangular solve below turns into g in place.
        if many:
            bp = gains[k]
        for r in range(n_robots):
            for j in range(d):
                i = r * d + j
                for c in range(n_x):
                    bp[i, c] = 0.0
                for m in range(nxr):
                    coefficient = b[r, m, j]
                    for c in range(n_x):
                        bp[i, c] += coefficient * p[r * nxr + m, c]
        # huu = B'PB + R + box barrier terms.
        for i in range(n_u):
            for r in range(n_robots):
                for j in range(d):
                    acc = 0.0
                    for m in range(nxr):
                        acc += bp[i, r * nxr + m] * b[r, m, j]
                    huu[i, r * d + j] = acc
            floors[i] = r_diag[i] + sigma_lo[k, i] + sigma_hi[k, i]
            huu[i, i] += floors[i]
        if many:
            # LAPACK's Cholesky in place (huu's lower triangle; the upper keeps H_uu), unless a pivot came
            # below its floor (see _cholesky), which takes the floored factorization instead.
            for i in range(n_u):
                pivots[i] = huu[i, i]
            factored = cholesky_lower(data.blas[POTRF], huu)
            for i in range(n_u):
                factored = factored and huu[i, i] * huu[i, i] >= floors[i]
            lost = lost or not factored
            if factored:
                _copy_factor(huu, factors[k])
            else:
                for i in range(n_u):
                    for c in range(i):
                        huu[i, c] = huu[c, i]
                    huu[i, i] = pivots[i]
                _cholesky(huu, floors, factors, k)
                _copy_factor(factors[k], huu)
            # gains[k] <- L^-1 B'P by BLAS's triangular solve, on L with its true diagonal in huu's lower triangle.
            solve_lower(data.blas[TRSM], huu, gains[k])
        else:
            lost = _cholesky(huu, floors, factors, k) or lost
            # gains[k] <- L^-1 B'P: by substitution, row by row.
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
        if k == 0:
            break
        # M - g'g, lower triangle, mirrored (for many thrusts by BLAS's symmetric rank-k update).
        if many:
            lower_minus_gram(data.blas[SYRK], p, gains[k])
        else:
            for m in range(n_u):
                for i in range(n_x):
                    coefficient = gains[k, m, i]
                    for c in range(i + 1):
                        p[i, c] -= coefficient * gains[k, m, c]
        for i in range(n_x):
            lost = lost or not p[i, i] >= 0.0  # NaN too: the square-root sweep starts afresh
            for c in range(i):
                p[c, i] = p[i, c]
        # t = (M - g'g) A, block column by block column (A is block diagonal): for many thrusts one product
        # of P's rows, cut into a robot's state blocks, with A's block (in compiled loops its 4-term sums
        # were ~10% of a 20-robot solve).
        if many:
            np.dot(p.reshape((n_x * n_robots, nxr)), a, t.reshape((n_x * n_robots, nxr)))
        else:
            for i in range(n_x):
                for o in range(0, n_x, nxr):
                    for j in range(nxr):
                        acc = 0.0
                        for m in range(nxr):
                            acc += p[i, o + m] * a[m, j]
                        t[i, o + j] = acc
        # P_k = A' t (lower triangle, mirrored: P stays exactly symmetric, which a recursion over a thousand
        # steps needs) + the stage's own Hessian.
        for o in range(0, n_x, nxr):
            for i in range(nxr):
                row = o + i
                for c in range(row + 1):
                    p[row, c] = 0.0
                for m in range(nxr):
                    coefficient = a[m, i]
                    for c in range(row + 1):
                        p[row, c] += coefficient * t[o + m, c]
        for i in range(n_x):
            for c in range(i):
                p[c, i] = p[i, c]
        _add_stage_hessian(p, k, q_diag, couples, normals, sigma_h, nxr)
    return lost


@_internal
def _factorize_root(data, ws, nxr, d, fleet):
    """The same backward sweep on a square root of the value Hessian, P = F'F, F upper triangular.

    Per step, one QR factorization of the stacked matrix [[D^1/2, 0], [F B, F A]] (D = diag(R~), the
    thrusts' own curvature with their bounds' barrier terms) gives [[L', G], [0, F~]] with L L' = H_uu,
    G = L^-1 B'PA and F~'F~ = A'(M - g'g)A; the stage's own Hessian (the goal's diagonal and each
    hyperplane row's sigma a a') is folded into F~ by Givens rotations, row by row. No difference of
    large terms is formed, so P stays positive semidefinite whatever the barrier weights: in the
    classical sweep, rows whose sigma is ~1e10 times the rest of P left M - g'g negative by rounding,
    the floored pivots then blew the gains up, and P overflowed within a few hundred steps.

    It stores G = gA (not g) in gains, which _solve_step reads when mode[0] is set; it costs about
    twice the classical sweep, which is why it runs only once that has lost precision.
    """
    a, b, q_diag, r_diag, couples, normals = data.a, data.b, data.q_diag, data.r_diag, data.couples, data.normals
    sigma_h, sigma_lo, sigma_hi = ws.sigma_h, ws.sigma_lo, ws.sigma_hi
    gains, factors, f, stacked, reflector, fold = ws.gains, ws.factors, ws.hessian, ws.stacked, ws.reflector, ws.fold
    steps = q_diag.shape[0] - 1
    n_robots = _fleet_size(fleet, b)
    n_x, n_u = n_robots * nxr, n_robots * d
    size = n_u + n_x
    for i in range(n_x):
        for c in range(n_x):
            f[i, c] = 0.0
    _fold_stage_hessian(f, fold, steps, q_diag, couples, normals, sigma_h, nxr)
    for k in range(steps - 1, -1, -1):
        for i in range(size):
            for c in range(size):
                stacked[i, c] = 0.0
        for i in range(n_u):
            stacked[i, i] = np.sqrt(r_diag[i] + sigma_lo[k, i] + sigma_hi[k, i])
        # F B and F A below it (B and A block diagonal by robot; F upper triangular).
        for i in range(n_x):
            for r in range(n_robots):
                o = r * nxr
                for j in range(d):
                    acc = 0.0
                    for m in range(nxr):
                        acc += f[i, o + m] * b[r, m, j]
                    stacked[n_u + i, r * d + j] = acc
                for j in range(nxr):
                    acc = 0.0
                    for m in range(nxr):
                        acc += f[i, o + m] * a[m, j]
                    stacked[n_u + i, n_u + o + j] = acc
        _householder_triangularize(stacked, reflector, size)
        for i in range(n_u):
            for c in range(i):
                factors[k, i, c] = stacked[c, i]
            factors[k, i, i] = 1.0 / stacked[i, i]
            for c in range(n_x):
                gains[k, i, c] = stacked[i, n_u + c]
        if k == 0:
            break
        for i in range(n_x):
            for c in range(n_x):
                f[i, c] = stacked[n_u + i, n_u + c] if c >= i else 0.0
        _fold_stage_hessian(f, fold, k, q_diag, couples, normals, sigma_h, nxr)


@_internal
def _householder_triangularize(matrix, reflector, size):
    """matrix (size x size) <- R of its QR factorization, in place, with R's diagonal made nonnegative (so
    that R's leading block is the transposed Cholesky factor)."""
    for j in range(size):
        norm = 0.0
        for i in range(j, size):
            norm = max(norm, abs(matrix[i, j]))
        if norm == 0.0:
            continue
        # Scaled by the column's largest entry, so that squares neither overflow nor underflow.
        length = 0.0
        for i in range(j, size):
            reflector[i] = matrix[i, j] / norm
            length += reflector[i] * reflector[i]
        length = np.sqrt(length)
        alpha = -length if reflector[j] > 0.0 else length
        reflector[j] -= alpha
        squared = 0.0  # > 0: the column is not zero, and alpha has the sign that avoids cancellation
        for i in range(j, size):
            squared += reflector[i] * reflector[i]
        for c in range(j + 1, size):
            acc = 0.0
            for i in range(j, size):
                acc += reflector[i] * matrix[i, c]
            acc *= 2.0 / squared
            for i in range(j, size):
                matrix[i, c] -= acc * reflector[i]
        matrix[j, j] = alpha * norm
        for i in range(j + 1, size):
            matrix[i, j] = 0.0
    for j in range(size):
        if matrix[j, j] < 0.0:
            for c in range(j, size):
                matrix[j, c] = -matrix[j, c]


@_internal
def _fold_stage_hessian(f, fold, k, q_diag, couples, normals, sigma_h, nxr):
    """F <- the upper triangular factor of F'F + diag(q_k) + sum_c sigma_c a_c a_c' (see _add_stage_hessian),
    each term a row w (sqrt(q_i) e_i, or sqrt(sigma_c) a_c) folded in by Givens rotations."""
    n_x = f.shape[0]
    for i in range(n_x):
        if q_diag[k, i] > 0.0:
            for c in range(n_x):
                fold[c] = 0.0
            fold[i] = np.sqrt(q_diag[k, i])
            _fold_row(f, fold, i)
    for c in range(couples.shape[0]):
        if sigma_h[k, c] > 0.0:
            for i in range(n_x):
                fold[i] = 0.0
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            weight = np.sqrt(sigma_h[k, c])
            for j in range(2):
                fold[ego + j] += weight * normals[k, c, j]
                fold[obstacle + j] -= weight * normals[k, c, j]
            _fold_row(f, fold, min(ego, obstacle))


@_inlined
def _fold_row(f, fold, first):
    """Rotate the row ``fold`` (zero before ``first``) into the upper triangular f: f'f += fold fold'."""
    n_x = f.shape[0]
    for i in range(first, n_x):
        w = fold[i]
        if w == 0.0:
            continue
        pivot = f[i, i]
        radius = np.hypot(pivot, w)
        cosine, sine = pivot / radius, w / radius
        f[i, i] = radius
        fold[i] = 0.0
        for c in range(i + 1, n_x):
            upper, lower = f[i, c], fold[c]
            f[i, c] = cosine * upper + sine * lower
            fold[c] = cosine * lower - sine * upper


@_internal
def _add_stage_hessian(p, k, q_diag, couples, normals, sigma_h, nxr):
    """p += diag(q_k) + sum_c sigma_c a_c a_c', a_c the couple's row (ego positions +n, obstacle's -n)."""
    for i in range(p.shape[0]):
        p[i, i] += q_diag[k, i]
    for c in range(couples.shape[0]):
        ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
        for i in range(2):
            for j in range(2):
                value = sigma_h[k, c] * normals[k, c, i] * normals[k, c, j]
                p[ego + i, ego + j] += value
                p[obstacle + i, obstacle + j] += value
                p[ego + i, obstacle + j] -= value
                p[obstacle + i, ego + j] -= value


@_internal
def _direction(data, ws, corrector, cross_weight, target_h, target_u, nxr, d, fleet):
    """The Newton direction (dx, du, ds, dlam) towards s*lam = target on the stored factorization; for the
    corrector, s*lam + cross_weight ds_aff*dlam_aff = target (the affine step's second-order term, from
    ds, dl as they stand). Returns whether du is finite, and whether the
    corrector's error in stationarity came below REFINEMENT_THRESHOLD of the residual it corrects
    within MAX_REFINEMENTS refinements."""
    _complementarity_gaps(ws, cross_weight, target_h, target_u)
    return _solve_direction(data, ws, corrector, nxr, d, fleet)


@_internal
def _centrality_correction(data, ws, trial, target_h, target_u, nxr, d, fleet):
    """Gondzio's centrality corrector: the direction changed so that, at step ``trial``, every s*lam comes
    within [CENTRALITY_LOW, CENTRALITY_HIGH] times its kind's target (products far below it block the
    step at the boundary; products far above it lag and stall convergence). Same returns as _direction."""
    _centrality_gaps(ws.s_h, ws.lam_h, ws.ds_h, ws.dl_h, ws.c_h, trial, target_h, 1)
    _centrality_gaps(ws.s_lo, ws.lam_lo, ws.ds_lo, ws.dl_lo, ws.c_lo, trial, target_u, 0)
    _centrality_gaps(ws.s_hi, ws.lam_hi, ws.ds_hi, ws.dl_hi, ws.c_hi, trial, target_u, 0)
    return _solve_direction(data, ws, True, nxr, d, fleet)


@_inlined
def _centrality_gaps(s, lam, ds, dl, gaps, trial, target, first):
    """gaps -= t - v, v = (s + trial ds)(lam + trial dl), t = v clipped to [LOW, HIGH] * target; the
    decrease asked of a large v is at most HIGH * target (Gondzio 1996)."""
    low, high = CENTRALITY_LOW * target, CENTRALITY_HIGH * target
    for k in range(first, s.shape[0]):
        for i in range(s.shape[1]):
            v = (s[k, i] + trial * ds[k, i]) * (lam[k, i] + trial * dl[k, i])
            if v < low:
                gaps[k, i] -= low - v
            elif v > high:
                gaps[k, i] -= max(high - v, -high)


@_inlined
def _solve_direction(data, ws, refine, nxr, d, fleet):
    """The direction for the gaps c in ws (lam ds + s dlam = -c), refined when ``refine``."""
    _reduced_gradients(data, ws, nxr, d, fleet)
    dx, du = ws.dx, ws.du
    accurate = True
    for refinement in range(MAX_REFINEMENTS + 1):
        # The first pass solves for the direction; each later one for the correction that the direction's
        # own error in stationarity calls for (iterative refinement on the same factorization).
        _solve_step(data, ws, dx, du, nxr, d, fleet)
        if refinement:
            for k in range(ws.du.shape[0]):
                for i in range(ws.du.shape[1]):
                    ws.du[k, i] += du[k, i]
                for i in range(ws.dx.shape[1]):
                    ws.dx[k + 1, i] += dx[k + 1, i]
        _inequality_steps(data, ws, nxr, d, fleet)
        if not refine:
            break
        error, residual = _stationarity_error(data, ws, nxr, d, fleet)
        if not error > REFINEMENT_THRESHOLD * residual:
            break
        if refinement == MAX_REFINEMENTS:
            accurate = False
            break
        for k in range(ws.q_rhs.shape[0]):
            for i in range(ws.q_rhs.shape[1]):
                ws.q_rhs[k, i] = 0.0
        dx, du = ws.cx, ws.cu
    return np.isfinite(ws.du.sum()), accurate


@_inlined
def _complementarity_gaps(ws, cross_weight, target_h, target_u):
    """c = s*lam + cross_weight ds*dlam - target per row."""
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    c_h, c_lo, c_hi = ws.c_h, ws.c_lo, ws.c_hi
    for k in range(1, s_h.shape[0]):
        for c in range(s_h.shape[1]):
            c_h[k, c] = s_h[k, c] * lam_h[k, c] + cross_weight * ds_h[k, c] * dl_h[k, c] - target_h
    for k in range(s_lo.shape[0]):
        for i in range(s_lo.shape[1]):
            c_lo[k, i] = s_lo[k, i] * lam_lo[k, i] + cross_weight * ds_lo[k, i] * dl_lo[k, i] - target_u
            c_hi[k, i] = s_hi[k, i] * lam_hi[k, i] + cross_weight * ds_hi[k, i] * dl_hi[k, i] - target_u


@_inlined
def _reduced_gradients(data, ws, nxr, d, fleet):
    """From the gaps c: q_rhs = D'(c_h/s_h + sigma_h r_h) in x, r_rhs = r_u + (c_lo/s_lo + sigma_lo r_lo)
    - (c_hi/s_hi + sigma_hi r_hi) in u.

    Stationarity in x holds by construction (r_x = 0), so only the rows enter q_rhs.
    """
    normals, couples = data.normals, data.couples
    s_h, s_lo, s_hi = ws.s_h, ws.s_lo, ws.s_hi
    r_u, r_h, r_lo, r_hi = ws.r_u, ws.r_h, ws.r_lo, ws.r_hi
    sigma_h, sigma_lo, sigma_hi = ws.sigma_h, ws.sigma_lo, ws.sigma_hi
    c_h, c_lo, c_hi, q_rhs, r_rhs = ws.c_h, ws.c_lo, ws.c_hi, ws.q_rhs, ws.r_rhs
    n_robots = _fleet_size(fleet, data.b)
    steps, n_x = q_rhs.shape[0] - 1, n_robots * nxr
    n_u, n_c = n_robots * d, couples.shape[0]
    for k in range(1, steps + 1):
        for i in range(n_x):
            q_rhs[k, i] = 0.0
        for c in range(n_c):
            weight = c_h[k, c] / s_h[k, c] + sigma_h[k, c] * r_h[k, c]
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(2):
                q_rhs[k, ego + j] += normals[k, c, j] * weight
                q_rhs[k, obstacle + j] -= normals[k, c, j] * weight
    for k in range(steps):
        for i in range(n_u):
            r_rhs[k, i] = (r_u[k, i] + c_lo[k, i] / s_lo[k, i] + sigma_lo[k, i] * r_lo[k, i]
                           - c_hi[k, i] / s_hi[k, i] - sigma_hi[k, i] * r_hi[k, i])


@_inlined
def _solve_step(data, ws, dx, du, nxr, d, fleet):
    """Right-hand-side sweep on the stored factorization, then the forward rollout (dx_0 = 0).

    q_rhs[k], r_rhs[k] are the reduced gradients in x_k and u_k; with the value function's gradient
    p_{k+1}, h_u = r + B'p_{k+1} and v_k = L^-1 h_u, the control step is du_k = -L'^-1 (g_k A dx_k + v_k)
    and p_k = q_k + A'(p_{k+1} - g_k' v_k). The iterates always satisfy the dynamics (states are the
    rollout of the controls), so the step has no dynamics defect.
    """
    a, b = data.a, data.b
    gains, factors, q_rhs, r_rhs = ws.gains, ws.factors, ws.q_rhs, ws.r_rhs
    linear, feedforward, predicted = ws.linear, ws.feedforward, ws.predicted
    n_robots = _fleet_size(fleet, b)
    steps, n_x, n_u = q_rhs.shape[0] - 1, n_robots * nxr, n_robots * d
    many = n_u >= BLAS_FROM_CONTROLS
    root = ws.mode[0] == 1
    for c in range(n_x):
        linear[c] = q_rhs[steps, c]
    for k in range(steps - 1, -1, -1):
        # v = L^-1 (r + B' p_{k+1}), kept in feedforward[k].
        for r in range(n_robots):
            for i in range(d):
                acc = r_rhs[k, r * d + i]
                for m in range(nxr):
                    acc += b[r, m, i] * linear[r * nxr + m]
                feedforward[k, r * d + i] = acc
        for i in range(n_u):
            acc = feedforward[k, i]
            for j in range(i):
                acc -= factors[k, i, j] * feedforward[k, j]
            feedforward[k, i] = acc * factors[k, i, i]
        if k >= 1:  # p_k = q_k + A'(p_{k+1} - g' v); in root mode q_k + A' p_{k+1} - G' v, G = gA
            if many and not root:
                add_transposed_product(data.blas[GEMV], -1.0, gains[k], feedforward[k], linear)
            elif not root:
                for i in range(n_u):
                    coefficient = feedforward[k, i]
                    for c in range(n_x):
                        linear[c] -= coefficient * gains[k, i, c]
            for o in range(0, n_x, nxr):
                for i in range(nxr):
                    acc = q_rhs[k, o + i]
                    for m in range(nxr):
                        acc += a[m, i] * linear[o + m]
                    predicted[o + i] = acc
            if root:
                for i in range(n_u):
                    coefficient = feedforward[k, i]
                    for c in range(n_x):
                        predicted[c] -= coefficient * gains[k, i, c]
            for c in range(n_x):
                linear[c] = predicted[c]
    for c in range(n_x):
        dx[0, c] = 0.0
    for k in range(steps):
        _transition(a, dx, k, predicted, nxr)
        # du = -L'^-1 (g A dx_k + v), from the last row up (G dx_k for g A dx_k in root mode).
        if root:
            for i in range(n_u):
                acc = feedforward[k, i]
                for c in range(n_x):
                    acc += gains[k, i, c] * dx[k, c]
                du[k, i] = acc
        elif many:
            for i in range(n_u):
                du[k, i] = feedforward[k, i]
            add_product(data.blas[GEMV], 1.0, gains[k], predicted, du[k])
        else:
            for i in range(n_u):
                acc = feedforward[k, i]
                for c in range(n_x):
                    acc += gains[k, i, c] * predicted[c]
                du[k, i] = acc
        for i in range(n_u - 1, -1, -1):
            acc = du[k, i]
            for j in range(i + 1, n_u):
                acc -= factors[k, j, i] * du[k, j]
            du[k, i] = acc * factors[k, i, i]
        for i in range(n_u):
            du[k, i] = -du[k, i]
        for r in range(n_robots):
            o = r * nxr
            for i in range(nxr):
                acc = predicted[o + i]
                for j in range(d):
                    acc += b[r, i, j] * du[k, r * d + j]
                dx[k + 1, o + i] = acc


@_inlined
def _inequality_steps(data, ws, nxr, d, fleet):
    """The slacks' and multipliers' steps from (dx, du): ds = G dz + r_i, dlam = -(c + lam*ds)/s."""
    normals, couples = data.normals, data.couples
    dx, du = ws.dx, ws.du
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    r_h, r_lo, r_hi, c_h, c_lo, c_hi = ws.r_h, ws.r_lo, ws.r_hi, ws.c_h, ws.c_lo, ws.c_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    steps, n_u, n_c = du.shape[0], _fleet_size(fleet, data.b) * d, couples.shape[0]
    for k in range(1, steps + 1):
        for c in range(n_c):
            ds_h[k, c] = _row_value(normals, couples, k, c, dx, nxr) + r_h[k, c]
            dl_h[k, c] = -(c_h[k, c] + lam_h[k, c] * ds_h[k, c]) / s_h[k, c]
    for k in range(steps):
        for i in range(n_u):
            ds_lo[k, i] = du[k, i] + r_lo[k, i]
            ds_hi[k, i] = -du[k, i] + r_hi[k, i]
            dl_lo[k, i] = -(c_lo[k, i] + lam_lo[k, i] * ds_lo[k, i]) / s_lo[k, i]
            dl_hi[k, i] = -(c_hi[k, i] + lam_hi[k, i] * ds_hi[k, i]) / s_hi[k, i]


@_internal
def _stationarity_error(data, ws, nxr, d, fleet):
    """e_u = r_u + R du - B'dy - dl_lo + dl_hi into r_rhs, dy from x-stationarity of the direction; returns max |e_u|."""
    a, b, q_diag, normals, couples, r_diag = data.a, data.b, data.q_diag, data.normals, data.couples, data.r_diag
    dx, du, dy, r_rhs = ws.dx, ws.du, ws.dy, ws.r_rhs
    n_robots = _fleet_size(fleet, b)
    steps, n_x, n_c = dx.shape[0] - 1, n_robots * nxr, couples.shape[0]
    for k in range(steps, 0, -1):
        for o in range(0, n_x, nxr):
            for i in range(nxr):
                acc = 0.0
                for m in range(nxr):
                    acc += a[m, i] * dy[k + 1, o + m]
                dy[k, o + i] = acc - q_diag[k, o + i] * dx[k, o + i]
        for c in range(n_c):
            ego, obstacle = couples[c, 0] * nxr, couples[c, 1] * nxr
            for j in range(2):
                force = normals[k, c, j] * ws.dl_h[k, c]
                dy[k, ego + j] += force
                dy[k, obstacle + j] -= force
    worst, residual = 0.0, 0.0
    for k in range(steps):
        for r in range(n_robots):
            for i in range(d):
                j = r * d + i
                acc = ws.r_u[k, j] + r_diag[j] * du[k, j] - ws.dl_lo[k, j] + ws.dl_hi[k, j]
                for m in range(nxr):
                    acc -= b[r, m, i] * dy[k + 1, r * nxr + m]
                r_rhs[k, j] = acc
                worst = max(worst, abs(acc))
                residual = max(residual, abs(ws.r_u[k, j]))
    return worst, residual


@_internal
def _step_length(ws):
    """The largest alpha <= 1 keeping every slack and multiplier of (s, lam) + alpha (ds, dlam) >= 0."""
    alpha = _max_step(ws.s_h, ws.ds_h, 1.0)
    alpha = _max_step(ws.lam_h, ws.dl_h, alpha)
    alpha = _max_step(ws.s_lo, ws.ds_lo, alpha)
    alpha = _max_step(ws.lam_lo, ws.dl_lo, alpha)
    alpha = _max_step(ws.s_hi, ws.ds_hi, alpha)
    return _max_step(ws.lam_hi, ws.dl_hi, alpha)


@_inlined
def _kept_above(values, steps, lam, dlam, alpha, floor, fraction):
    """The least of ``fraction`` and, for each pair (s, lam) above ``floor`` now that would end below it
    at ``fraction`` of the step alpha, the fraction where its product first falls to ``floor``."""
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            slack, d_slack, multiplier, d_multiplier = values[i, j], steps[i, j], lam[i, j], dlam[i, j]
            now = slack * multiplier
            if now <= floor or ((slack + fraction * alpha * d_slack) * (multiplier + fraction * alpha * d_multiplier)
                                >= floor):
                continue
            # (slack + t d_slack)(multiplier + t d_multiplier) - floor = a t^2 + b t + c, with c > 0 now
            a, b, c = d_slack * d_multiplier, slack * d_multiplier + multiplier * d_slack, now - floor
            if abs(a) * alpha <= 1e-12 * abs(b):
                t = -c / b
            else:
                root = np.sqrt(max(b * b - 4.0 * a * c, 0.0))
                t1, t2 = (-b - root) / (2.0 * a), (-b + root) / (2.0 * a)
                t = min(t1, t2) if min(t1, t2) > 0.0 else max(t1, t2)
            if 0.0 < t < fraction * alpha:
                fraction = t / alpha
    return fraction


@_internal
def _means_after(ws, alpha):
    """The mean of (s + alpha ds)(lam + alpha dlam) over the hyperplane rows and over the thrust bounds."""
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    steps, n_u, n_c = s_lo.shape[0], s_lo.shape[1], s_h.shape[1]
    gap_h, gap_u = 0.0, 0.0
    for k in range(1, steps + 1):
        for c in range(n_c):
            gap_h += (s_h[k, c] + alpha * ds_h[k, c]) * (lam_h[k, c] + alpha * dl_h[k, c])
    for k in range(steps):
        for i in range(n_u):
            gap_u += (s_lo[k, i] + alpha * ds_lo[k, i]) * (lam_lo[k, i] + alpha * dl_lo[k, i])
            gap_u += (s_hi[k, i] + alpha * ds_hi[k, i]) * (lam_hi[k, i] + alpha * dl_hi[k, i])
    return gap_h / max(steps * n_c, 1), gap_u / (2 * steps * n_u)


@_internal
def _centred_fraction(ws, alpha):
    """The largest fraction (<= 1) of the step alpha after which no slack-multiplier pair has fallen below
    CENTRED times its kind's mean complementarity at the full step (a pair already below it is left alone)."""
    mean_h, mean_u = _means_after(ws, alpha)
    fraction = 1.0
    if ws.s_h.shape[1]:
        fraction = _kept_above(ws.s_h[1:], ws.ds_h[1:], ws.lam_h[1:], ws.dl_h[1:], alpha, CENTRED * mean_h, fraction)
    fraction = _kept_above(ws.s_lo, ws.ds_lo, ws.lam_lo, ws.dl_lo, alpha, CENTRED * mean_u, fraction)
    return _kept_above(ws.s_hi, ws.ds_hi, ws.lam_hi, ws.dl_hi, alpha, CENTRED * mean_u, fraction)


@_internal
def _centring_target(ws, alpha, mu_h, mu_u):
    """Mehrotra's target sigma*mu with sigma = (mu_aff / mu)^3, mu_aff the mean of (s + alpha ds)(lam + alpha dlam)
    after the affine step (ds, dlam) of length alpha."""
    mean_h, mean_u = _means_after(ws, alpha)
    target_h = (mean_h / mu_h) ** 3 * mu_h if mu_h > 0.0 else 0.0
    target_u = (mean_u / mu_u) ** 3 * mu_u
    return target_h, target_u


@_internal
def _take_step(data, ws, alpha, nxr, d, fleet):
    """(x, u, s, lam) += alpha (dx, du, ds, dlam).

    x + alpha dx, not the rollout of the new controls: the two differ by rounding, ~K units in the
    last place of the states, which the rollout would make anew every iteration and which, through
    the costates, is ~1e-7 of the thrust gradients on long horizons; Newton's update instead moves
    stationarity exactly as linearized. The dynamics then hold to rounding accumulated over the
    iterations (~1e-15 of the states), far inside every tolerance.
    """
    x, u, dx, du = ws.x, ws.u, ws.dx, ws.du
    s_h, lam_h, s_lo, lam_lo, s_hi, lam_hi = ws.s_h, ws.lam_h, ws.s_lo, ws.lam_lo, ws.s_hi, ws.lam_hi
    ds_h, dl_h, ds_lo, dl_lo, ds_hi, dl_hi = ws.ds_h, ws.dl_h, ws.ds_lo, ws.dl_lo, ws.ds_hi, ws.dl_hi
    n_robots = _fleet_size(fleet, data.b)
    steps, n_x, n_u, n_c = u.shape[0], n_robots * nxr, n_robots * d, s_h.shape[1]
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
        for i in range(n_x):
            x[k + 1, i] += alpha * dx[k + 1, i]


@_internal
def _centre(data, ws, alpha, target_h, target_u, nxr, d, fleet):
    """Centrality correctors on the direction in ws while they lengthen its step ``alpha``; returns the step."""
    for _ in range(MAX_CENTRALITY_CORRECTORS):
        if alpha >= CENTRALITY_BELOW:
            break
        trial = min(1.0, CENTRALITY_STRETCH * alpha + CENTRALITY_REACH)
        _swap_direction(ws, True)
        finite, _ = _centrality_correction(data, ws, trial, target_h, target_u, nxr, d, fleet)
        corrected = _step_length(ws) if finite else 0.0
        if corrected < alpha + CENTRALITY_GAIN * (trial - alpha):
            _swap_direction(ws, False)
            break
        alpha = corrected
    return alpha


@_internal
def _copy_pairs(pairs, forward):
    """Each (current, other) pair of equal-shape arrays: current into other (``forward``), or back."""
    for current, other in pairs:
        for k in range(current.shape[0]):
            for i in range(current.shape[1]):
                if forward:
                    other[k, i] = current[k, i]
                else:
                    current[k, i] = other[k, i]


@_internal
def _swap_direction(ws, save):
    """The direction into the saved_* arrays (``save``), or back from them."""
    _copy_pairs(((ws.dx, ws.saved_dx), (ws.du, ws.saved_du), (ws.ds_h, ws.saved_ds_h), (ws.dl_h, ws.saved_dl_h),
                 (ws.ds_lo, ws.saved_ds_lo), (ws.dl_lo, ws.saved_dl_lo), (ws.ds_hi, ws.saved_ds_hi),
                 (ws.dl_hi, ws.saved_dl_hi)), save)


@_internal
def _kept_pairs(ws):
    return ((ws.u, ws.kept_u), (ws.lam_lo, ws.kept_lo), (ws.lam_hi, ws.kept_hi), (ws.x, ws.kept_x), (ws.lam_h, ws.kept_h))


@_internal
def _keep(ws):
    """The iterate's states, controls and multipliers into the kept_* arrays."""
    _copy_pairs(_kept_pairs(ws), True)


@_internal
def _restore(ws):
    """The kept iterate back (its costates are recomputed by the caller)."""
    _copy_pairs(_kept_pairs(ws), False)


# --- the method ------------------------------------------------------------------------------------

@_internal
def _solve(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets,
           u_max, tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines, nxr, d, fleet):
    """Mehrotra predictor-corrector on the stage-wise QP above.

    Shapes: a_robot (nxr, nxr), b_robots (N, nxr, d), drift and x0 (N*nxr,), q_diag (K+1, N*nxr)
    (row 0 unused), r_diag (N*d,), couples (C, 2) robot indices, normals (K+1, C, 2) and offsets
    (K+1, C) (index 0 unused), u_max (N*d,). ``nxr`` and ``d`` are the robot's state and control
    dimensions, compiled in as constants; ``fleet`` is N compiled in, or 0 to read N from b_robots.
    ``sharpening_iterations``: at most this many iterations after convergence towards SHARP
    complementarity (0: none).

    The equality constraints never need a residual: the states start as the rollout of the controls
    and move with them by Newton's steps, which keep the (linear) dynamics, and the dynamics
    multipliers y are always those that make stationarity in the states hold (solved backwards from
    the last step), exactly what the Newton update would give; computing them directly is cheaper.
    What remains to converge is stationarity in the controls, the inequality rows and complementarity.

    Each kind of complementarity (hyperplane rows, thrust bounds) has its own mean, centring target
    and tolerance scale (the bounds' that of the smallest robot's thrust terms): the thrust bounds' multipliers are the size of thrust gradients, ~1e-7 of
    the hyperplane multipliers on the paper, and one common target would drive the rows' barrier
    terms that much further than their own tolerance needs, until rounding in the value Hessians
    spoils the directions.

    Returns x (K+1, N*nxr), u (K, N*d), the dynamics multipliers y (K+2, N*nxr) of the rows
    x_k - A x_{k-1} - B u_{k-1} - drift = 0 (Lagrangian f + y'(row); indices 0 and K+1 unused), the
    hyperplane multipliers (K+1, C), the lower and upper box multipliers (K, N*d), the iteration
    count and a status code. Converged means: rows and boxes met to ``tolerance`` (scaled units),
    every s*lam to ``tolerance`` times the dual scale of its kind, and stationarity in u to
    ``dual_tolerance`` relative to its terms, or, evaluated exactly, to within FLOOR_FACTOR of the
    error of evaluating it in double precision (the costates sum forces of very different sizes,
    so this residual has a rounding floor that grows with the horizon).
    """
    literally(nxr)
    literally(d)
    literally(fleet)
    steps, n_x = q_diag.shape[0] - 1, q_diag.shape[1]
    data = StageData(a_robot, b_robots, drift, q_diag, couples, normals, offsets, r_diag, u_max, blas_routines)
    ws = _allocate(steps, n_x, r_diag.shape[0], couples.shape[0], b_robots.shape[0])
    _start(data, ws, x0, nxr, d)

    status, iterations = MAX_ITERATIONS, max_iterations
    exact, target_floor, sharpening, converged_at = False, TARGET_FLOOR, False, 0
    # The kept iterate: the converged one while sharpening, before that the best one within STALL_FACTOR
    # of every tolerance, which is the answer if precision runs out first (the independent KKT check
    # has the last word).
    least_worst, kept_measure, kept_at = np.inf, np.inf, -1
    # The kept measure when it last fell by a factor PROGRESS, and the iteration it did.
    progress_measure, progressed_at = np.inf, 0
    plain = False  # every corrector plain from here on (PROGRESS)
    for iteration in range(max_iterations + 1):
        scale_x = _costates(data, ws, nxr, fleet)
        finite, mu_h, mu_u, worst, relative_dual, scale_x, scale_u = _residuals(
            data, ws, scale_x, tolerance, tolerance * (SHARP if sharpening else 1.0), nxr, d, fleet)
        if not finite:
            status, iterations = NUMERICAL_FAILURE, iteration
            break
        at_floor = False
        if exact or (worst <= 1.0 and relative_dual > dual_tolerance):
            # Only stationarity is left: judge it, and aim the next step at it, evaluated exactly.
            exact = True
            relative_dual, at_floor = _exact_stationarity(data, ws, nxr, d, fleet)
        measure = max(worst, relative_dual / dual_tolerance)
        if worst <= 1.0 and (relative_dual <= dual_tolerance or at_floor):
            if sharpening:
                status, iterations, kept_at = SOLVED, iteration, -1
                break
            # Converged. Keep this iterate, and try a few more iterations towards SHARP complementarity.
            _keep(ws)
            status, iterations, converged_at, kept_at = SOLVED, iteration, iteration, iteration
            sharpening, target_floor, least_worst, plain = True, SHARP * TARGET_FLOOR, np.inf, False
        elif not sharpening and (measure <= STALL_FACTOR or (exact and worst <= 1.0)) and measure < kept_measure:
            _keep(ws)
            kept_measure, kept_at = measure, iteration
        if kept_measure < PROGRESS * progress_measure:
            progress_measure, progressed_at = kept_measure, iteration
        elif not sharpening and kept_at >= 0 and worst <= 1.0 and iteration - progressed_at >= STAGNANT_ITERATIONS:
            # worst <= 1 unconverged: only stationarity is left, now evaluated exactly. The kept iterate answers.
            iterations = iteration
            break
        if sharpening and iteration - converged_at >= sharpening_iterations:
            break
        stalled, least_worst = worst > PROGRESS * least_worst, min(worst, least_worst)
        if iteration == max_iterations:
            break

        _barrier_weights(ws)
        # Once rounding has broken the classical sweep, the square-root one serves the rest of the solve.
        if ws.mode[0] == 0 and _factorize(data, ws, nxr, d, fleet):
            ws.mode[0] = 1
        if ws.mode[0] == 1:
            _factorize_root(data, ws, nxr, d, fleet)
        # Predictor (affine scaling, target mu = 0), then the corrector on the same factorization.
        finite, _ = _direction(data, ws, False, 0.0, 0.0, 0.0, nxr, d, fleet)
        if finite:
            affine_step = _step_length(ws)
            target_h, target_u = _centring_target(ws, affine_step, mu_h, mu_u)
            floor_h, floor_u = target_floor * tolerance * scale_x, target_floor * tolerance * scale_u
            # Sticky (see PROGRESS): a stall once the rows' complementarity sits at its floor and both targets are floored.
            if stalled and not sharpening and mu_h <= SETTLED * floor_h and target_h <= floor_h and target_u <= floor_u:
                plain = True
            target_h = max(target_h, floor_h)
            target_u = max(target_u, floor_u)
            finite, _ = _direction(data, ws, True, 0.0 if (stalled or plain) else 1.0, target_h, target_u, nxr, d, fleet)
        alpha = _step_length(ws) if finite else 0.0
        if finite:
            alpha = _centre(data, ws, alpha, target_h, target_u, nxr, d, fleet)
        if not finite or (kept_at >= 0 and kept_measure <= STALL_FACTOR and alpha < BLOCKED_STEP):
            # The barrier terms (~1/mu) outgrew double precision (a non-finite or blocked step).
            status, iterations = NUMERICAL_FAILURE, iteration
            break
        alpha *= min(max(STEP_TO_BOUNDARY, min(1.0 - max(mu_h / scale_x, mu_u / scale_u), _centred_fraction(ws, alpha))),
                     LAST_STEP_TO_BOUNDARY)
        _take_step(data, ws, alpha, nxr, d, fleet)
    if kept_at >= 0:
        _restore(ws)
        _costates(data, ws, nxr, fleet)
        # Where sharpening failed, the answer is the converged iterate; elsewhere the iterations run.
        status, iterations = SOLVED, kept_at if sharpening else iterations

    return ws.x, ws.u, ws.y, ws.lam_h, ws.lam_lo, ws.lam_hi, iterations, status


# Entry points with the robot's block sizes fixed at compile time (state [p, v] of 2*dims, thrust of dims),
# and, for a pair of planar robots, the fleet's size.
@_jit
def solve_planar(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                 tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines):
    return _solve(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines, 4, 2, 0)


@_jit
def solve_spatial(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines):
    return _solve(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines, 6, 3, 0)


@_jit
def solve_planar_pair(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                      tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines):
    return _solve(a_robot, b_robots, drift, x0, q_diag, r_diag, couples, normals, offsets, u_max,
                  tolerance, dual_tolerance, max_iterations, sharpening_iterations, blas_routines, 4, 2, 2)
