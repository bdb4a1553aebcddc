"""The noise floor the data imply on their own: the best fit the dynamics allow, with no game at all.

Every equilibrium obeys each robot's dynamics from its x_0 with thrusts inside their boxes, so the
trajectories the game can produce, for any (omega, rho), are a subset of

    x_k = A^k x_0 + sum_{j<k} A^(k-1-j) B u_j,    |u_j| <= u_max per axis,

and the weighted least-squares fit over the thrusts (a bounded linear least-squares problem per
robot: no forward solve) is never worse than any game fit. Its residual is noise only, whatever the
hyperplanes: it says how well *any* answer could fit. The game fit is then tested against it:

- sd given: chi-square, loss ~ chi2(m - p) at the truth;
- sd unknown: the nested-model F test, F = ((L_game - L_free) / (q - p)) / (L_free / (m - q)), with q
  the free fit's thrusts (and the learned initial states), ~ F(q - p, m - q) at the truth when no
  bound binds, and below it otherwise (a binding bound only removes freedom): a conservative test.

A fit that fails its test at FIT_TEST_LEVEL is far above the floor: a wrong basin or a wrong model,
never an answer to give an interval for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
from scipy.special import chdtrc, fdtrc

from core.inverse.problem import InverseProblem

# A fit is poor when a fit at least as bad has less than this probability under the model.
FIT_TEST_LEVEL = 1e-3
# Residuals below this RMS (whitened units, i.e. m and m/s at unit weights) are the forward solver's
# accuracy (~1e-5), not noise: the floor is never taken below it, so noiseless data stay testable.
SOLVER_ACCURACY_RMS = 1e-4
# PIQP's tolerance on the small dense fit: far below any noise the floor must resolve.
BOX_FIT_TOLERANCE = 1e-10


@dataclass(frozen=True)
class FreeFit:
    """The dynamics-only fit: its loss in the problem's whitened units, and its free parameters."""

    loss: float
    free_parameters: int  # thrust entries, plus learned initial-state entries
    observations: int


@dataclass(frozen=True)
class FitTest:
    test: str  # "chi_square" | "f_against_dynamics_fit"
    p_value: float

    @property
    def poor(self) -> bool:
        return self.p_value < FIT_TEST_LEVEL


def free_fit(problem: InverseProblem) -> FreeFit:
    """Bounded least squares of every robot's observed, weighted states over its own thrusts (and x_0 if learned)."""
    loss, free, observations = 0.0, 0, 0
    learns_x0 = any(e.kind == "initial_state" for e in problem.entries)
    for demo in problem.demos:
        for i in range(demo.shape.n_robots):
            mask = demo.mask[i]
            if not mask.any():
                continue
            design, offset = _design(demo.base.state_matrix, demo.base.input_matrices[i], demo.shape.steps)
            weights = demo.weights[i][mask]
            rows = design[mask] * weights[:, None]
            target = demo.observed[i][mask] * weights
            n_thrusts = design.shape[-1]
            u_max = float(demo.base.max_thrust[i])
            if learns_x0:
                rows = np.hstack([rows, offset[mask] * weights[:, None]])
            else:
                target = target - offset[mask] * weights[:, None] @ demo.base.initial_states[i]
            fit = _box_least_squares(rows, target, n_thrusts, u_max)
            loss += float(np.sum((np.einsum("ki,i->k", rows, fit) - target) ** 2))
            # Every thrust counts as free, saturated or not: a bound that binds in the free fit may
            # not in the game's, so fewer degrees of freedom would make the F test too eager.
            free += rows.shape[1]
            observations += int(mask.sum())
    return FreeFit(loss, free, observations)


def _design(a: np.ndarray, b: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(K+1, nx, K*nu) map of the thrusts to the states, and (K+1, nx, nx) A^k, the map of x_0."""
    nx, nu = b.shape
    powers = [np.eye(nx)]
    for _ in range(steps):
        powers.append(a @ powers[-1])
    pushed = [p @ b for p in powers]  # A^j B
    design = np.zeros((steps + 1, nx, steps * nu))
    for k in range(1, steps + 1):
        for j in range(k):
            design[k, :, j * nu:(j + 1) * nu] = pushed[k - 1 - j]
    return design, np.array(powers)


def _box_least_squares(rows: np.ndarray, target: np.ndarray, n_boxed: int, bound: float) -> np.ndarray:
    """min ||rows x - target||^2 with |x_j| <= bound for the first n_boxed entries (PIQP, dense)."""
    n = rows.shape[1]
    lower = np.r_[np.full(n_boxed, -bound), np.full(n - n_boxed, -np.inf)]
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = solver.settings.eps_rel = BOX_FIT_TOLERANCE
    solver.settings.num_threads = 1
    # The products in numpy's own loops (einsum), not BLAS: a robot's thrusts by its observed states
    # are just enough for OpenBLAS to wake its threads, which then spin for milliseconds beside the
    # learn on a shared machine (a sigma-5 learn of the paper scenario took a third more CPU so).
    gram = np.einsum("ki,kj->ij", rows, rows, order="F")
    solver.setup(gram, -np.einsum("ki,k->i", rows, target), x_l=lower, x_u=-lower)
    solver.solve()
    return np.asarray(solver.result.x)


def fit_test(problem: InverseProblem, game_loss: float, sd_given: bool, floor: FreeFit | None = None) -> FitTest | None:
    """The game fit's test against the noise floor (module docstring); None when the data allow none."""
    m, p = problem.n_observations, len(problem.entries)
    if sd_given:
        if m <= p:
            return None
        # scipy.special's survival functions: what scipy.stats' chi2.sf and f.sf call, without
        # their argument checks (~0.1 ms a call, and LM tests the fit every iteration).
        return FitTest("chi_square", float(chdtrc(m - p, game_loss)))
    floor = floor if floor is not None else free_fit(problem)
    q = floor.free_parameters
    if m - q <= 0 or q - p <= 0:
        return None
    free_loss = max(floor.loss, m * SOLVER_ACCURACY_RMS**2)
    statistic = max(game_loss - free_loss, 0.0) / (q - p) / (free_loss / (m - q))
    return FitTest("f_against_dynamics_fit", float(fdtrc(q - p, m - q, statistic)))
