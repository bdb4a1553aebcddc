"""Implicit differentiation of the game's equilibrium with respect to its packed parameters p.

At a solved equilibrium the QP's KKT conditions, restricted to the active set, are a square
system of equations F(w*, p) = 0 in w = (z, lambda_active):

    grad_z f(z; p) + C(z; p)' lambda_active = 0        (stationarity, CasADi's sign convention)
    c_active(z; p) - bound_active(p)        = 0        (dynamics, binding hyperplanes, binding thrust boxes)

Differentiating it gives dw/dp = -(dF/dw)^{-1} dF/dp, where dF/dw = [[H_L, C'], [C, 0]] is the
KKT matrix (H_L the Hessian of the Lagrangian in z). One sparse LU factorization of that matrix
serves every parameter column. The map z*(p) is only piecewise smooth: at a row that is binding
with a (near-)zero multiplier the derivative is one-sided, and those rows are reported as degenerate.

Multiplier signs follow CasADi (see core/qp.py): the Lagrangian is f + lam_g'g + lam_x'z.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from core.errors import ForwardSolveError
from core.game import GameParameters, GameShape, QPTemplate, build_template
from core.solve import KKT_TOLERANCE, Equilibrium, solve_game

# Complementarity is decided on normalized quantities: a margin over the problem's length (or thrust)
# scale and a multiplier over the largest multiplier / cost-gradient entry. A row is binding when its
# normalized multiplier exceeds its normalized margin; it is degenerate (weakly active) when both are
# below this level, where the solver cannot tell the two branches apart.
DEGENERACY_LEVEL = 1e-6
# Tikhonov shift of the multiplier block, relative to the KKT matrix's largest entry, used only when
# the binding rows are linearly dependent (LICQ fails) and the plain factorization is singular.
DUAL_REGULARIZATION = 1e-10


@dataclass(frozen=True)
class ActiveSet:
    """Which inequality rows bind at a solution, decided with scale-aware tolerances."""

    hyperplane_rows: np.ndarray  # indices into the hyperplane rows (couple-major, k=1..K) that bind
    box_entries: np.ndarray  # indices into z whose thrust bound binds
    degenerate_hyperplane_rows: np.ndarray  # binding with a negligible multiplier: one-sided derivative
    degenerate_box_entries: np.ndarray

    @property
    def n_degenerate(self) -> int:
        return len(self.degenerate_hyperplane_rows) + len(self.degenerate_box_entries)


@dataclass
class Sensitivity:
    """Derivatives of one equilibrium with respect to the selected columns of p."""

    columns: np.ndarray  # indices into p
    dz_dp: np.ndarray  # (n_variables, n_columns)
    dstates_dp: np.ndarray  # (N, K+1, 2*dims, n_columns), unshifted states including x_0
    active_set: ActiveSet
    regularized: bool  # True when LICQ failed and the dual-regularized system was solved


class SensitivityTemplate:
    """Symbolic derivatives of the KKT conditions of one game shape, built once (see sensitivity_for)."""

    def __init__(self, template: QPTemplate) -> None:
        self.template = template

    @cached_property
    def derivatives(self) -> ca.Function:
        """(z, p, lam_g, lam_x) -> (H_L, dgradL/dp, dc/dz, dc/dp, d ubx/dp, grad f), all sparse."""
        t = self.template
        lam_g = ca.SX.sym("lam_g", t.constraints.shape[0])
        lam_x = ca.SX.sym("lam_x", t.z.shape[0])
        lagrangian = t.cost + ca.dot(lam_g, t.constraints) + ca.dot(lam_x, t.z)
        grad_lagrangian = ca.gradient(lagrangian, t.z)
        return ca.Function(
            "kkt_derivatives",
            [t.z, t.p, lam_g, lam_x],
            [
                ca.jacobian(grad_lagrangian, t.z),
                ca.jacobian(grad_lagrangian, t.p),
                ca.jacobian(t.constraints, t.z),
                ca.jacobian(t.constraints, t.p),
                ca.jacobian(t.upper_bounds, t.p),
                ca.gradient(t.cost, t.z),
            ],
        )

    @cached_property
    def bounds(self) -> ca.Function:
        return ca.Function("box_bounds", [self.template.p], [self.template.lower_bounds, self.template.upper_bounds])


@lru_cache(maxsize=64)
def sensitivity_for(shape: GameShape) -> SensitivityTemplate:
    return SensitivityTemplate(build_template(shape))


def _scipy(matrix: ca.DM) -> sp.csc_matrix:
    sparsity = matrix.sparsity()
    rows, cols = sparsity.get_triplet()
    return sp.csc_matrix((np.asarray(matrix.nonzeros()), (rows, cols)), shape=matrix.shape)


def _complementarity(gaps: np.ndarray, multipliers: np.ndarray, gap_scale: float, multiplier_scale: float):
    """(binding mask, degenerate mask) from normalized gap and |multiplier|."""
    gap = np.maximum(gaps, 0.0) / gap_scale
    mult = np.abs(multipliers) / multiplier_scale
    binding = mult > gap
    degenerate = np.maximum(gap, mult) < DEGENERACY_LEVEL
    return binding | degenerate, degenerate


def active_set(equilibrium: Equilibrium) -> ActiveSet:
    """Binding hyperplane rows and thrust bounds, with tolerances relative to the problem's scales.

    A fixed multiplier threshold (ParametricMCPs uses 1e-3) misreads problems whose costs are small:
    on the paper scenario the one binding hyperplane has mu ~ 3e-4 and thrust-box multipliers go down
    to ~5e-6, while the costates reach ~4e-2. So margins are measured against the length scale of the
    solution (max |z|, >= 1 m) or the thrust limit, and multipliers against max(|grad f|, |lambda|).
    """
    shape, sol = equilibrium.shape, equilibrium.solution
    template = build_template(shape)
    p = equilibrium.params.pack(template.layout)
    sens = sensitivity_for(shape)
    grad_f = np.asarray(sens.derivatives(sol.z, p, sol.lam_a, sol.lam_x)[5]).ravel()
    multiplier_scale = max(float(np.abs(grad_f).max(initial=0.0)), float(np.abs(sol.lam_a).max(initial=0.0)),
                           float(np.abs(sol.lam_x).max(initial=0.0)), 1e-300)
    length_scale = max(float(np.abs(sol.z).max(initial=0.0)), 1.0)

    n_dyn = template.n_dynamics_rows
    margins = np.asarray(template.hyperplane_function(sol.z, p)).ravel()
    binding, degenerate = _complementarity(margins, sol.lam_a[n_dyn:], length_scale, multiplier_scale)

    lower, upper = (np.asarray(b).ravel() for b in sens.bounds(p))
    boxed = np.flatnonzero(np.isfinite(upper))
    thrust_scale = max(float(np.abs(upper[boxed]).max(initial=0.0)), 1e-300)
    # The nearer bound of each entry is the only candidate; its gap and the multiplier's magnitude decide.
    gap = np.minimum(upper[boxed] - sol.z[boxed], sol.z[boxed] - lower[boxed])
    box_binding, box_degenerate = _complementarity(gap, sol.lam_x[boxed], thrust_scale, multiplier_scale)
    return ActiveSet(
        hyperplane_rows=np.flatnonzero(binding),
        box_entries=boxed[box_binding],
        degenerate_hyperplane_rows=np.flatnonzero(degenerate),
        degenerate_box_entries=boxed[box_degenerate],
    )


def equilibrium_sensitivity(equilibrium: Equilibrium, columns: np.ndarray | slice) -> Sensitivity:
    """d(equilibrium)/dp[columns] by implicit differentiation of the active-set KKT system.

    Invariant: F(z*, lambda*; p) = 0 for the binding rows (module docstring).
    Solved:    [[H_L, C'], [C, 0]] [dz; dlambda] = -[d(grad_z L)/dp; dc_active/dp]   (one sparse LU)
    Returned:  dz/dp, and the unshifted states' derivative (x_0 = p[initial_state], x_k = d_k + goal).
    """
    shape, sol = equilibrium.shape, equilibrium.solution
    if not sol.success or not equilibrium.kkt.is_optimal(KKT_TOLERANCE):
        raise ForwardSolveError(
            f"no gradient at an unsolved equilibrium ({sol.solver}: '{sol.status_text}', "
            f"KKT residual {equilibrium.kkt.residual:.2e} > {KKT_TOLERANCE:.0e})"
        )
    template = build_template(shape)
    layout = template.layout
    columns = np.arange(layout.size)[columns] if isinstance(columns, slice) else np.asarray(columns, dtype=int)
    p = equilibrium.params.pack(layout)
    active = active_set(equilibrium)

    n_dyn = template.n_dynamics_rows
    rows = np.concatenate([np.arange(n_dyn), n_dyn + active.hyperplane_rows])
    # Inactive rows carry no multiplier in the reduced system; zero them so that H_L and dgradL/dp match it.
    lam_g = np.zeros_like(sol.lam_a)
    lam_g[rows] = sol.lam_a[rows]
    lam_x = np.zeros_like(sol.lam_x)
    lam_x[active.box_entries] = sol.lam_x[active.box_entries]
    h_l, dgrad_dp, dc_dz, dc_dp, dub_dp, _ = (_scipy(m) for m in sensitivity_for(shape).derivatives(sol.z, p, lam_g, lam_x))

    n = shape.n_variables
    box_rows = sp.csc_matrix(
        (np.ones(len(active.box_entries)), (np.arange(len(active.box_entries)), active.box_entries)),
        shape=(len(active.box_entries), n),
    )
    constraint_jacobian = sp.vstack([dc_dz[rows], box_rows]).tocsc()
    m = constraint_jacobian.shape[0]
    kkt = sp.bmat([[h_l, constraint_jacobian.T], [constraint_jacobian, None]], format="csc")
    # Thrust bound rows z_i = +-u_max(p): the sign follows the side that binds.
    side = np.sign(sol.z[active.box_entries])
    rhs = -sp.vstack([
        dgrad_dp[:, columns],
        dc_dp[rows][:, columns],
        -sp.diags(side) @ dub_dp[active.box_entries][:, columns],
    ]).toarray()

    solution, regularized = _solve_kkt(kkt, rhs, n, m)
    dz_dp = solution[:n]
    return Sensitivity(columns, dz_dp, _state_derivative(shape, template, columns, dz_dp), active, regularized)


def _solve_kkt(kkt: sp.csc_matrix, rhs: np.ndarray, n: int, m: int) -> tuple[np.ndarray, bool]:
    try:
        solution = spla.splu(kkt).solve(rhs)
        if np.all(np.isfinite(solution)):
            return solution, False
    except RuntimeError:  # "Factor is exactly singular": the binding rows are dependent
        pass
    # A quasi-definite shift -delta*I on the multiplier block gives the minimum-norm multiplier
    # update and leaves dz exact in the limit delta -> 0 when the active rows are consistent.
    delta = DUAL_REGULARIZATION * max(float(abs(kkt).max()), 1.0)
    shift = sp.block_diag([sp.csc_matrix((n, n)), -delta * sp.identity(m)], format="csc")
    return spla.splu((kkt + shift).tocsc()).solve(rhs), True


def _state_derivative(shape: GameShape, template: QPTemplate, columns: np.ndarray, dz_dp: np.ndarray) -> np.ndarray:
    """Map dz/dp onto the unshifted states: x_0 = p[initial_state], x_k = d_k + [goal; 0]."""
    layout = template.layout
    n, nx, d = shape.n_robots, shape.state_dim, shape.dims
    out = np.zeros((n, shape.steps + 1, nx, len(columns)))
    position = {int(c): j for j, c in enumerate(columns)}
    x0_start = layout.slices["initial_state"].start
    goal_start = layout.slices["goal"].start
    for i in range(n):
        for a in range(nx):
            j = position.get(x0_start + i * nx + a)
            if j is not None:
                out[i, 0, a, j] = 1.0
        for k in range(1, shape.steps + 1):
            out[i, k] = dz_dp[shape.state_index(k, i)]
        for a in range(d):
            j = position.get(goal_start + i * d + a)
            if j is not None:
                out[i, 1:, a, j] += 1.0
    return out


def solve_with_sensitivity(
    shape: GameShape, params: GameParameters, columns: np.ndarray | slice
) -> tuple[Equilibrium, Sensitivity]:
    """Forward solve, then its derivative; raises ForwardSolveError instead of differentiating a failure."""
    outcome = solve_game(shape, params)
    if outcome.equilibrium is None:
        raise ForwardSolveError(f"forward solve failed: {outcome.note}")
    return outcome.equilibrium, equilibrium_sensitivity(outcome.equilibrium, columns)
