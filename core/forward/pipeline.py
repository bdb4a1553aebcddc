"""The order of the forward solve's paths, and the one place an answer is accepted.

Each path's answer becomes an Equilibrium only when the independent KKT check
(core/forward/acceptance.py) passes at ACCEPTANCE_TOLERANCE; otherwise the next path runs, and
the phase-1 certificate decides between 'infeasible' and the IPOPT fallback. An answer that fails
the check only where rounding leaves it unable to judge (core/forward/confirmation.py) is accepted
once a solver of another family, started on its own, gives the same plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.errors import SolverFaultError
from core.forward.acceptance import ACCEPTANCE_TOLERANCE, KKTReport, kkt_report
from core.forward.certificate import PhaseOneResult, phase_one
from core.forward.confirmation import agreement, solver_family
from core.forward.solution import QPSolution
from core.forward.solvers.shape_solvers import solvers_for
from core.model.game import GameParameters, GameShape, ParameterLayout
from core.model.indices import indices_for
from schemas import SolverPath


@dataclass
class Equilibrium:
    """A solved game in arrays: what learning differentiates and what results are made from."""

    shape: GameShape
    params: GameParameters
    states: np.ndarray  # (N, K+1, 2*dims), unshifted
    controls: np.ndarray  # (N, K, dims)
    hyperplane_multipliers: np.ndarray  # (C, K), >= 0
    thrust_multipliers: np.ndarray  # (N, K, dims), signed (positive = upper bound)
    solution: QPSolution
    kkt: KKTReport


def states_from_z(shape: GameShape, params: GameParameters, z: np.ndarray) -> np.ndarray:
    """(N, K+1, 2*dims) unshifted states: x_0 from the parameters, x_k = d_k + [goal; 0] from z."""
    states = np.empty((shape.n_robots, shape.steps + 1, shape.state_dim))
    goal_states = np.concatenate([params.goals, np.zeros_like(params.goals)], axis=1)
    states[:, 0] = params.initial_states
    states[:, 1:] = z[indices_for(shape).states] + goal_states[:, None, :]
    return states


def unpack(shape: GameShape, params: GameParameters, solution: QPSolution) -> Equilibrium:
    n, steps = shape.n_robots, shape.steps
    states = states_from_z(shape, params, solution.z)
    index = indices_for(shape)
    controls = solution.z[index.controls]
    thrust_multipliers = solution.lam_x[index.controls]
    n_dyn = steps * n * shape.state_dim
    mu = -solution.lam_a[n_dyn:].reshape(shape.n_couples, steps) if shape.n_couples else np.zeros((0, steps))
    report = kkt_report(shape, params, states, controls, mu, thrust_multipliers)
    return Equilibrium(shape, params, states, controls, mu, thrust_multipliers, solution, report)


@dataclass
class Outcome:
    """What the solve pipeline found: an equilibrium, or the phase-1 certificate that there is none."""

    equilibrium: Equilibrium | None  # None: ``certificate`` proves the game infeasible
    certificate: PhaseOneResult | None
    path: SolverPath  # the path that answered ('highs-phase1' when the certificate did)
    notes: list[str] = field(default_factory=list)  # what each earlier path said, in order
    confirmed_by: SolverPath | None = None  # the second solver that agreed, where the check alone could not judge


def solve_game(shape: GameShape, params: GameParameters, *, for_sensitivities: bool = True) -> Outcome:
    """The Riccati interior point (``for_sensitivities``: with the complementarity they need, see
    riccati_ipm.solve_riccati); if it does not give an accepted answer, the phase-1 certificate
    decides whether the game is infeasible; if it is feasible, PIQP (scaled, then raw) and IPOPT
    answer in turn. Every answer is accepted only when the independent KKT check agrees. Raises
    SolverFaultError when no path gives an answer.

    The certificate runs before the fallbacks because it is one sparse LP, while they need the
    symbolic template, whose building grows with the horizon and the number of couples.
    """
    solvers = solvers_for(shape)
    notes: list[str] = []
    warm_start = None
    unjudged: list[tuple[Equilibrium, SolverPath]] = []  # answers the check alone could not judge, in order

    def accepted(solution: QPSolution, path: SolverPath, *, own_start: bool = True) -> Outcome | None:
        nonlocal warm_start
        if not solution.success:
            notes.append(f"{path} stopped with '{solution.verdict}'")
            return None
        equilibrium = unpack(shape, params, solution)
        if equilibrium.kkt.is_optimal():
            return Outcome(equilibrium, certificate, path, notes)
        notes.append(f"{path} answered with KKT residual {equilibrium.kkt.residual:.2e}")
        warm_start = solution.z
        if not equilibrium.kkt.is_optimal_but_unresolvable():
            return None
        if own_start:
            for earlier, earlier_path in unjudged:
                if solver_family(earlier_path) == solver_family(path):
                    continue
                match = agreement(earlier.states, earlier.controls, equilibrium.states, equilibrium.controls)
                notes.append(f"{path}, started on its own, {'gives' if match.holds else 'does not give'} {earlier_path}'s plan:"
                             f" positions, velocities and thrusts within {match.position_difference:.1e},"
                             f" {match.velocity_difference:.1e} and {match.thrust_difference:.1e} of the largest")
                if match.holds:
                    return Outcome(earlier, certificate, earlier_path, notes, confirmed_by=path)
        unjudged.append((equilibrium, path))
        return None

    certificate: PhaseOneResult | None = None
    outcome = accepted(solvers.solve_riccati(params, for_sensitivities=for_sensitivities), "riccati-ipm")
    if outcome is not None:
        return outcome
    certificate = phase_one(shape, params)
    if not certificate.success:
        notes.append(f"the phase-1 feasibility LP stopped: {certificate.detail}")
        raise SolverFaultError("no solver path answered and the feasibility certificate did not decide", notes)
    if certificate.total_violation_m > ACCEPTANCE_TOLERANCE:
        return Outcome(None, certificate, "highs-phase1", notes)
    p = params.pack(ParameterLayout.for_shape(shape))
    # PIQP scaled, then raw: badly conditioned weights (goal_weight 1e3, control_weight 1e-8 on the
    # paper) stall the scaled problem but not the raw one, and vice versa for the velocity sweep.
    fallbacks: tuple[SolverPath, ...] = ("piqp", "piqp-unscaled")
    for path in fallbacks:
        outcome = accepted(solvers.solve_piqp(p, params, scaled=path == "piqp"), path)
        if outcome is not None:
            return outcome
    # Not from the phase-1 point: a vertex of the LP sits on many bounds at once and IPOPT stopped
    # short of the KKT tolerance from there (paper, goal_weight 1e3); from zero it does not.
    starts = [warm_start, None] if warm_start is not None else [None]
    for z_start in starts:
        fallback = solvers.solve_ipopt(p, z_start)
        fallback.solver = "ipopt-fallback"
        outcome = accepted(fallback, "ipopt-fallback", own_start=z_start is None)
        if outcome is not None:
            return outcome
        label = f"ipopt ({'warm' if z_start is not None else 'cold'})"
        notes[:] = [note.replace("ipopt-fallback", label, 1) if note.startswith("ipopt-fallback") else note for note in notes]
    raise SolverFaultError(
        f"no solver path answered although phase 1 finds the game feasible (least violation "
        f"{certificate.total_violation_m:.1e} m)", notes)
