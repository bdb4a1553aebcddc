"""The phase-1 certificate: the least total hyperplane violation of any plan the dynamics and thrust allow.

    min  sum_{c,k} s_{c,k}
    s.t. x^i_{k+1} = A x^i_k + B_i u^i_k                    k = 0..K-1, x^i_0 given
         n_{c,k}.(p^ego_k - p^obs_k) + s_{c,k} >= rho_c      k = 1..K, every couple c
         -u_max^i <= u^i_k <= u_max^i,   s >= 0

Any thrust sequence with large enough slacks is feasible, so this LP always has an optimum; it is
zero exactly when the game is feasible, and otherwise its slacks name the rows that conflict and by
how many metres. It is built straight from GameParameters as a sparse LP (no symbolic template,
so a 2,000-step horizon costs milliseconds to set up).

PIQP solves it first: its sparse LDL of the stage-wise KKT system decides a 2,000-step or a
190-couple LP in about a second, where HiGHS's simplex and interior point (IPX) took over 20 s on
the long horizons. If PIQP stops without an answer, HiGHS decides under a time limit, its interior
point (without presolve) and then its dual simplex, each on an even share of the time left; the
result says which one answered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp
from scipy.optimize import linprog

from core.model.game import GameParameters, GameShape

# Bounds: PIQP takes 10-40 iterations on these LPs (on 300 random ones of 2-6 robots: median 11, 90% 40,
# 7 of 280 over 150), and where it stalls, more never helped (20 stalls at 500; other settings of its
# regularization, preconditioner and duality-gap check rescued one of 25): past this many, HiGHS decides
# (a 16-robot stall cost 19 s at 500). HiGHS, the second opinion, gets TIME_LIMIT_S. A bound that is hit
# makes the answer a 'failed' that names it.
PIQP_MAX_ITERATIONS = 150
PIQP_TOLERANCE = 1e-9  # the verdict compares a sum of slacks (metres) with ACCEPTANCE_TOLERANCE = 1e-6
TIME_LIMIT_S = 30.0
# (method, name, presolve). HiGHS's presolve never finished on a 3-robot LP of 274 steps (60 s, both methods;
# without it the interior point took 1.9 s), and on 18 other LPs where PIQP stalled it saved the interior
# point nothing (times within 10%); the dual simplex, second, keeps it (with or without, it failed on 3
# of those 18, not the same 3).
HIGHS_METHODS = (("highs-ipm", "interior point", False), ("highs-ds", "dual simplex", True))


@dataclass
class PhaseOneResult:
    total_violation_m: float
    slacks_m: np.ndarray  # one per hyperplane row, ordered by couple then step k = 1..K
    success: bool
    detail: str  # the deciding solver's own status message
    solve_ms: float
    solver: str = "piqp"  # which LP solver decided: 'piqp', or 'highs' when PIQP did not


def phase_one(shape: GameShape, params: GameParameters, *, time_limit_s: float = TIME_LIMIT_S) -> PhaseOneResult:
    """Solve the phase-1 LP above; ``success`` is False when neither PIQP nor HiGHS (within ``time_limit_s``) decides."""
    started = time.perf_counter()
    n_rows = shape.n_hyperplane_rows
    if n_rows == 0:
        return PhaseOneResult(0.0, np.zeros(0), True, "no hyperplane rows", 0.0)
    lp = _lp(shape, params)
    slacks, detail = _piqp(*lp)
    solver = "piqp"
    if slacks is None:
        slacks, highs_detail = _highs(*lp, time_limit_s=time_limit_s)
        detail, solver = f"PIQP stopped with '{detail}'; HiGHS: {highs_detail}", "highs"
    elapsed = (time.perf_counter() - started) * 1e3
    if slacks is None:
        return PhaseOneResult(float("nan"), np.full(n_rows, np.nan), False, detail, elapsed, solver)
    slacks = np.maximum(slacks[-n_rows:], 0.0)
    return PhaseOneResult(float(slacks.sum()), slacks, True, detail, elapsed, solver)


def _piqp(cost, equalities, rhs_eq, rows, rhs_ub, bounds) -> tuple[np.ndarray | None, str]:
    solver = piqp.SparseSolver()
    solver.settings.eps_abs = solver.settings.eps_rel = PIQP_TOLERANCE
    solver.settings.max_iter = PIQP_MAX_ITERATIONS
    solver.settings.num_threads = 1
    n = cost.size
    solver.setup(P=sp.csc_matrix((n, n)), c=cost, A=equalities.tocsc(), b=rhs_eq, G=rows.tocsc(), h_u=rhs_ub,
                 h_l=np.full(rhs_ub.size, -np.inf), x_l=bounds[:, 0], x_u=bounds[:, 1])
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        return None, status.name.lower()
    return np.asarray(solver.result.x), "solved"


def _highs(cost, equalities, rhs_eq, rows, rhs_ub, bounds, *, time_limit_s: float) -> tuple[np.ndarray | None, str]:
    """HiGHS's methods in turn, each on an even share of the time left: on LPs where PIQP stalls, one of
    them may stall too (simplex hit 30 s on 5 robots at K = 215, where the interior point took 1.2 s;
    the interior point took 15.7 s on 6 robots at K = 287, where simplex took 3.0 s; presolve held both
    past 60 s on 3 robots at K = 274)."""
    deadline = time.perf_counter() + time_limit_s
    said = []
    for tried, (method, name, presolve) in enumerate(HIGHS_METHODS):
        budget = (deadline - time.perf_counter()) / (len(HIGHS_METHODS) - tried)
        if budget <= 0.0:
            said.append(f"{name}: no time left")
            continue
        result = linprog(cost, A_ub=rows, b_ub=rhs_ub, A_eq=equalities, b_eq=rhs_eq, bounds=bounds, method=method,
                         options={"time_limit": budget, "presolve": presolve})
        if result.status == 0 and result.x is not None:
            return result.x, f"{name}: {result.message}"
        said.append(f"{name}: {result.message}")
    detail = "; ".join(said)
    if any("time limit" in part.lower() or "no time left" in part for part in said):
        detail = f"time limit of {time_limit_s:g} s reached ({detail})"
    return None, detail


def _lp(shape: GameShape, params: GameParameters):
    """(c, A_eq, b_eq, A_ub, b_ub, bounds) over the variables [u (N,K,d), x (N,K,2d) for k=1..K, s (C,K)]."""
    n, steps, d, nx, n_c = shape.n_robots, shape.steps, shape.dims, shape.state_dim, shape.n_couples
    n_u, n_x = n * steps * d, n * steps * nx

    def u_col(robot, k, j):
        return (robot * steps + k) * d + j

    def x_col(robot, k, a):  # k = 1..K
        return n_u + (robot * steps + k - 1) * nx + a

    robot, k, a = (g.ravel() for g in np.meshgrid(np.arange(n), np.arange(steps), np.arange(nx), indexing="ij"))
    eq_row = (robot * steps + k) * nx + a
    entries = [(eq_row, x_col(robot, k + 1, a), np.ones(eq_row.size))]  # + x_{k+1}
    a_matrix = params.state_matrix
    for b in range(nx):  # - A x_k, for k >= 1 (x_0 goes to the right-hand side)
        later = k >= 1
        entries.append((eq_row[later], x_col(robot[later], k[later], b), -a_matrix[a[later], b]))
    for j in range(d):  # - B_i u_k
        entries.append((eq_row, u_col(robot, k, j), -params.input_matrices[robot, a, j]))
    equalities = _coo(entries, n * steps * nx, n_u + n_x + n_c * steps)
    rhs_eq = np.zeros(n * steps * nx)
    first = (np.arange(n)[:, None] * steps) * nx + np.arange(nx)[None, :]
    rhs_eq[first.ravel()] = (params.initial_states @ a_matrix.T).ravel()

    # n_k.(p_ego - p_obs) + s >= rho, written as -n.(p_ego - p_obs) - s <= -rho.
    alphas = params.initial_angles(shape)
    couple, step = (g.ravel() for g in np.meshgrid(np.arange(n_c), np.arange(1, steps + 1), indexing="ij"))
    row = couple * steps + step - 1
    angle = alphas[couple] + params.rotation_rate[couple] * step * params.dt_s
    normal = (np.cos(angle), np.sin(angle))
    ego = np.array([c[0] for c in shape.couples], dtype=int)[couple] if n_c else np.zeros(0, int)
    obstacle = np.array([c[1] for c in shape.couples], dtype=int)[couple] if n_c else np.zeros(0, int)
    entries = [(row, n_u + n_x + row, -np.ones(row.size))]
    for axis in range(2):
        entries.append((row, x_col(ego, step, axis), -normal[axis]))
        entries.append((row, x_col(obstacle, step, axis), normal[axis]))
    rows = _coo(entries, n_c * steps, n_u + n_x + n_c * steps)
    rhs_ub = -params.koz_radius[couple]

    thrust = np.repeat(params.max_thrust, steps * d)
    bounds = np.empty((n_u + n_x + n_c * steps, 2))
    bounds[:n_u, 0], bounds[:n_u, 1] = -thrust, thrust
    bounds[n_u:n_u + n_x] = (-np.inf, np.inf)
    bounds[n_u + n_x:] = (0.0, np.inf)
    cost = np.concatenate([np.zeros(n_u + n_x), np.ones(n_c * steps)])
    return cost, equalities, rhs_eq, rows, rhs_ub, bounds


def _coo(entries, n_rows: int, n_cols: int) -> sp.csr_matrix:
    rows = np.concatenate([e[0] for e in entries])
    cols = np.concatenate([e[1] for e in entries])
    values = np.concatenate([np.broadcast_to(e[2], e[0].shape) for e in entries])
    return sp.csr_matrix((values, (rows, cols)), shape=(n_rows, n_cols))
