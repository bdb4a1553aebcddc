"""The game's QP in stage-wise form, solved by the Riccati interior point of riccati_kernel.py.

The same QP as core/forward/template.py's, with the same scaling (core/forward/scaling.py), written as
per-stage data straight from GameParameters: the robots' joint state x_k stacks each robot's
[position - goal, velocity], A is block diagonal, the Hessian is diagonal, and each couple gives
one row on x_k per step. The answer comes back in the template's layout and CasADi's multiplier
signs (core/forward/solution.py), so the KKT check and the sensitivities treat it like any other path's.
Preparing the data and assembling the answer are compiled too: in numpy their few dozen small
array operations cost as much as the solve.
"""

from __future__ import annotations

import contextlib
import functools
import time

import numpy as np
from numba import njit
from threadpoolctl import ThreadpoolController

from core.forward.scaling import physical_scales
from core.forward.solution import QPSolution, QPStatus
from core.forward.solvers import blas, kernels
from core.forward.solvers.riccati_kernel import (
    ANSWER_SHARPENING_ITERATIONS,
    BLAS_FROM_CONTROLS,
    MAX_ITERATIONS,
    NUMERICAL_FAILURE,
    SHARPENING_ITERATIONS,
    SOLVED,
    solve_planar,
    solve_planar_pair,
    solve_spatial,
)
from core.model.game import GameParameters, GameShape

# Feasibility and complementarity on the scaled problem (numbers of order one, complementarity
# relative to the multipliers' scale), and stationarity relative to its terms. Complementarity
# tighter than stationarity keeps the active set sharp for the sensitivities (a 3-couple learn
# stopped short of its exact fit with 1e-9 everywhere); stationarity in the thrusts has a rounding
# floor near 1e-9 on the paper, where the goal and thrust curvatures differ by 4e8.
TOLERANCE = 1e-10
DUAL_TOLERANCE = 1e-9
# The paper takes 17 iterations (20 at K = 2000, 101 at K = 90, at most 66 on K = 1, 6, ..., 1996), the
# reference 6-robot game 17, the reference layout at dt 5 s 23 at K = 44 and 58 at K = 2000, 20 robots
# x 190 couples 31 at K = 44 and 109 at K = 2000; infeasible games run to this limit before the
# phase-1 certificate and PIQP take over.
MAX_ITER = 120
_STATUS = {SOLVED: QPStatus.SOLVED, MAX_ITERATIONS: QPStatus.MAX_ITERATIONS, NUMERICAL_FAILURE: QPStatus.NUMERICAL_FAILURE}

_jit = njit(cache=True, nogil=True, error_model="numpy")


def solve_riccati(shape: GameShape, params: GameParameters, *, for_sensitivities: bool = True) -> QPSolution:
    """Solve the game's QP by the structured interior point; same contract as the PIQP path.

    Once converged, the kernel iterates on towards complementarity 1e-4 of the tolerance, so that a
    row binding with a zero multiplier shows a margin below 1e-6 m instead of ~1e-3 m: for the
    sensitivities (``for_sensitivities``), which must tell such a row, up to SHARPENING_ITERATIONS;
    for an answer, up to ANSWER_SHARPENING_ITERATIONS, which is where sharpening mostly succeeds if it
    can, while on long horizons, where it cannot, few are lost (riccati_kernel).

    Declines (status NOT_READY) while a background warm-up is still compiling the kernels.
    """
    if not kernels.available():
        empty = np.zeros(0)
        return QPSolution(z=empty, lam_a=empty, lam_x=empty, objective=float("nan"), status=QPStatus.NOT_READY,
                          solver="riccati-ipm", iterations=None, solve_ms=0.0)
    return _solve_compiled(shape, params, for_sensitivities)


def stage_problem(shape: GameShape, params: GameParameters):
    """The kernel's data in scaled units (_stage_problem), the couples as an index array, and the scales:
    (problem tuple, couples, scales)."""
    scales = physical_scales(shape, params)
    couples = np.array(shape.couples, dtype=np.int64).reshape(-1, 2)
    # Contiguous float arrays always, so one compiled signature serves every call.
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (
        params.state_matrix, params.input_matrices, params.initial_states,
        params.goals, params.goal_weight, params.control_weight, params.max_thrust)]
    problem = _stage_problem(
        *arrays, couples, np.ascontiguousarray(params.rotation_rate, dtype=float),
        np.ascontiguousarray(params.koz_radius, dtype=float), float(params.dt_s),
        shape.steps, shape.goal_cost == "running", scales.travel_m, scales.speed_m_s, scales.cost,
    )
    return problem, couples, scales


def _solve_compiled(shape: GameShape, params: GameParameters, for_sensitivities: bool) -> QPSolution:
    start = time.perf_counter()
    problem, couples, scales = stage_problem(shape, params)
    a_scaled, b_scaled, drift, x0, q_diag, r_diag, normals, offsets, u_max, state_scale, control_scale = problem
    kernel = _kernel(shape)
    # Where the kernel multiplies through BLAS: on blocks of a few dozen rows BLAS's threads cost more
    # than they gain (1.6x the single-thread time on 2 cores), and they would compete with the service's
    # other workers, one per core.
    one_thread = (_blas_threads().limit(limits=1, user_api="blas") if r_diag.shape[0] >= BLAS_FROM_CONTROLS
                  else contextlib.nullcontext())
    with one_thread:
        *answer, iterations, status = kernel(a_scaled, b_scaled, drift, x0, q_diag, r_diag, couples, normals, offsets,
                                             u_max, TOLERANCE, DUAL_TOLERANCE, MAX_ITER,
                                             SHARPENING_ITERATIONS if for_sensitivities else ANSWER_SHARPENING_ITERATIONS,
                                             blas.routines())
    z, lam_a, lam_x, objective = _template_layout(*answer, state_scale, control_scale, q_diag, r_diag, scales.cost)
    return QPSolution(
        z=z, lam_a=lam_a, lam_x=lam_x, objective=objective,
        status=_STATUS[status], solver="riccati-ipm",
        iterations=int(iterations), solve_ms=(time.perf_counter() - start) * 1e3,
    )


@functools.cache
def _blas_threads() -> ThreadpoolController:
    # Made once: it inspects the loaded libraries (~0.5 ms). scipy's BLAS, the one numba's compiled
    # products call, is imported first so that the controller sees it.
    import scipy.linalg.cython_blas  # noqa: F401

    return ThreadpoolController()


@_jit
def _stage_problem(state_matrix, input_matrices, initial_states, goals, goal_weight,
                   control_weight, max_thrust, couples, rotation_rate, koz_radius, dt_s, steps, running, travel_m,
                   speed_m_s, cost_scale):
    """The kernel's data in scaled units: x = Sx x~ (positions by travel, velocities by speed),
    u = u_max u~, the cost times c, hyperplane rows divided by travel; then Sx and Su."""
    n_robots, nxr, d = input_matrices.shape
    n_x, n_u, n_c = n_robots * nxr, n_robots * d, couples.shape[0]
    robot_scale = np.empty(nxr)
    robot_scale[:d] = travel_m
    robot_scale[d:] = speed_m_s
    a_scaled = np.empty((nxr, nxr))
    for i in range(nxr):
        for j in range(nxr):  # S^-1 A S
            a_scaled[i, j] = state_matrix[i, j] * robot_scale[j] / robot_scale[i]
    b_scaled = np.empty((n_robots, nxr, d))
    state_scale, control_scale = np.empty(n_x), np.empty(n_u)
    drift, x0 = np.zeros(n_x), np.zeros(n_x)
    averaging = 1.0 / (steps + 1) if running else 1.0
    q_diag = np.zeros((steps + 1, n_x))
    r_diag = np.empty(n_u)
    for r in range(n_robots):
        for i in range(nxr):
            state_scale[r * nxr + i] = robot_scale[i]
            for j in range(d):
                b_scaled[r, i, j] = input_matrices[r, i, j] * max_thrust[r] / robot_scale[i]
            # Goal-shifted coordinates d = x - [goal; 0]: x0 - goal, and the drift A g - g.
            goal_i = goals[r, i] if i < d else 0.0
            x0[r * nxr + i] = (initial_states[r, i] - goal_i) / robot_scale[i]
            acc = -goal_i
            for j in range(d):
                acc += state_matrix[i, j] * goals[r, j]
            drift[r * nxr + i] = acc / robot_scale[i]
        for j in range(d):
            control_scale[r * d + j] = max_thrust[r]
            r_diag[r * d + j] = cost_scale * 2 * averaging * control_weight[r] * max_thrust[r] ** 2
            curvature = cost_scale * 2 * averaging * goal_weight[r] * travel_m**2
            if running:  # row 0 is unused by the kernel but gives the objective its constant
                q_diag[:, r * nxr + j] = curvature
            else:
                q_diag[steps, r * nxr + j] = curvature
    # Row n_k.(p_ego - p_obs) >= rho - n_k.(g_ego - g_obs), n_k at alpha + omega k dt, alpha from the
    # initial positions (as in core/forward/template.py); divided by travel, its coefficients are n_k itself.
    normals = np.zeros((steps + 1, n_c, 2))
    offsets = np.zeros((steps + 1, n_c))
    for c in range(n_c):
        ego, obstacle = couples[c, 0], couples[c, 1]
        alpha = np.arctan2(initial_states[ego, 1] - initial_states[obstacle, 1],
                           initial_states[ego, 0] - initial_states[obstacle, 0])
        for k in range(steps + 1):
            angle = alpha + rotation_rate[c] * k * dt_s
            nx_k, ny_k = np.cos(angle), np.sin(angle)
            normals[k, c, 0], normals[k, c, 1] = nx_k, ny_k
            goal_offset = nx_k * (goals[ego, 0] - goals[obstacle, 0]) + ny_k * (goals[ego, 1] - goals[obstacle, 1])
            offsets[k, c] = (koz_radius[c] - goal_offset) / travel_m
    return (a_scaled, b_scaled, drift, x0, q_diag, r_diag, normals, offsets, np.ones(n_u),
            state_scale, control_scale)


@_jit
def _template_layout(x, u, y, lam_h, lam_lo, lam_hi, state_scale, control_scale, q_diag, r_diag, cost_scale):
    """The kernel's scaled answer as the template's z = [u_0, d_1, u_1, ...], lam_a, lam_x and objective.

    Multipliers return to original units as y = R y~ / c (R = 1/Sx, the dynamics rows' scale),
    mu = lam~ / (travel c) and box multipliers lam~ / (c Su); hyperplane rows have lam_a = -mu.
    """
    steps, n_x = u.shape[0], x.shape[1]
    n_u, n_c = u.shape[1], lam_h.shape[1]
    stage = n_u + n_x
    travel_m = state_scale[0]
    z = np.empty(steps * stage)
    lam_x = np.zeros(steps * stage)
    lam_a = np.empty(steps * n_x + n_c * steps)
    objective = 0.0
    for k in range(steps):
        for i in range(n_u):
            z[k * stage + i] = u[k, i] * control_scale[i]
            lam_x[k * stage + i] = (lam_hi[k, i] - lam_lo[k, i]) / (cost_scale * control_scale[i])
            objective += 0.5 * r_diag[i] * u[k, i] ** 2
        for i in range(n_x):
            z[k * stage + n_u + i] = x[k + 1, i] * state_scale[i]
            lam_a[k * n_x + i] = y[k + 1, i] / (state_scale[i] * cost_scale)
    for k in range(steps + 1):  # the k = 0 goal term of running costs is the QP's constant
        for i in range(n_x):
            objective += 0.5 * q_diag[k, i] * x[k, i] ** 2
    for c in range(n_c):
        for k in range(steps):
            lam_a[steps * n_x + c * steps + k] = -lam_h[k + 1, c] / (travel_m * cost_scale)
    return z, lam_a, lam_x, objective / cost_scale


def _kernel(shape: GameShape):
    # Two planar robots (the paper's game, and every forward solve of a learn on it) have a kernel of
    # their own, with the fleet's size compiled in: its loops over the 8 states and 4 thrusts unroll
    # (0.75x the time of the general kernel at K = 2000, answers identical to the bit).
    if shape.dims == 2:
        return solve_planar_pair if shape.n_robots == 2 else solve_planar
    return solve_spatial


def compile_kernels() -> int:
    """Compile (or load from numba's on-disk cache) the three kernels (planar, planar pair, spatial) and
    the code that prepares and unpacks their data, by solving a 2-step game with each; returns how many
    this call compiled."""
    compiled_before = kernels.signatures_compiled(*_KERNELS)
    for dims, n_robots in ((2, 2), (2, 3), (3, 2)):
        nxr = 2 * dims
        shape = GameShape(n_robots=n_robots, couples=((0, 1),), steps=2, dims=dims, goal_cost="terminal")
        initial = np.zeros((n_robots, nxr))
        initial[:, 0] = np.linspace(-50.0, 50.0, n_robots)
        params = GameParameters(
            initial_states=initial, goals=-initial[:, :dims].copy(), goal_weight=np.ones(n_robots),
            control_weight=np.full(n_robots, 1e-4), max_thrust=np.ones(n_robots), state_matrix=np.eye(nxr),
            input_matrices=np.tile(np.eye(nxr, dims), (n_robots, 1, 1)),
            rotation_rate=np.array([0.01]), koz_radius=np.array([10.0]), dt_s=1.0,
        )
        _solve_compiled(shape, params, True)
    return kernels.signatures_compiled(*_KERNELS) - compiled_before


_KERNELS = (solve_planar, solve_planar_pair, solve_spatial, _stage_problem, _template_layout)
