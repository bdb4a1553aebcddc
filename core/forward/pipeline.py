"""The order of the forward solve's paths, and the one place an answer is accepted.

Each path's answer becomes an Equilibrium only when the independent KKT check
(core/forward/acceptance.py) passes at ACCEPTANCE_TOLERANCE; otherwise the next path runs, and
the phase-1 certificate decides between 'infeasible' and the IPOPT fallback.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from core.forward.acceptance import ACCEPTANCE_TOLERANCE, KKTReport, kkt_report
from core.errors import SolverFaultError
from core.forward.solution import INFEASIBILITY_VERDICTS, QPSolution
from core.forward.solvers.shape_solvers import PhaseOneResult, solvers_for
from core.forward.template import build_template
from core.model.game import GameParameters, GameShape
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


def solve_game(shape: GameShape, params: GameParameters) -> Outcome:
    """The fast paths in turn, each accepted only when the independent KKT check agrees; then phase 1
    certifies infeasibility, or IPOPT answers. Raises SolverFaultError when no path gives an answer.

    Phase 1 runs before the fallback so an infeasible game costs one LP, not an IPOPT run that
    cannot succeed.
    """
    solvers = solvers_for(shape)
    # The template's parameter vector, packed only if a path beyond the Riccati one runs.
    packed = cache(lambda: params.pack(build_template(shape).layout))
    notes: list[str] = []
    warm_start = None
    # The Riccati interior point first (fastest), then PIQP scaled, then raw: badly conditioned
    # weights (goal_weight 1e3, control_weight 1e-8 on the paper) stall the scaled problem but not
    # the raw one, and vice versa for the velocity sweep.
    fast_paths: tuple[SolverPath, ...] = ("riccati-ipm", "piqp", "piqp-unscaled")
    for path in fast_paths:
        if path == "riccati-ipm":
            fast = solvers.solve_riccati(params)
        else:
            fast = solvers.solve_piqp(packed(), params, scaled=path == "piqp")
        if fast.success:
            equilibrium = unpack(shape, params, fast)
            if equilibrium.kkt.is_optimal():
                return Outcome(equilibrium, None, path, notes)
            notes.append(f"{path} answered with KKT residual {equilibrium.kkt.residual:.2e}")
            warm_start = fast.z
        else:
            notes.append(f"{path} stopped with '{fast.verdict}'")
            if fast.status in INFEASIBILITY_VERDICTS:
                break  # the certificate decides; a second PIQP run would only repeat the verdict
    p = packed()
    certificate = solvers.phase_one(p)
    if not certificate.success:
        notes.append(f"the phase-1 feasibility LP stopped with '{certificate.detail}'")
        raise SolverFaultError("no solver path answered and the feasibility certificate did not decide", notes)
    if certificate.total_violation_m > ACCEPTANCE_TOLERANCE:
        return Outcome(None, certificate, "highs-phase1", notes)
    # Not from the phase-1 point: a vertex of the LP sits on many bounds at once and IPOPT stopped
    # short of the KKT tolerance from there (paper, goal_weight 1e3); from zero it does not.
    starts = [warm_start, None] if warm_start is not None else [None]
    for z_start in starts:
        fallback = solvers.solve_ipopt(p, z_start)
        fallback.solver = "ipopt-fallback"
        start_label = "warm" if z_start is not None else "cold"
        if fallback.success:
            equilibrium = unpack(shape, params, fallback)
            if equilibrium.kkt.is_optimal():
                return Outcome(equilibrium, certificate, "ipopt-fallback", notes)
            notes.append(f"ipopt ({start_label}) answered with KKT residual {equilibrium.kkt.residual:.2e}")
        else:
            notes.append(f"ipopt ({start_label}) stopped with '{fallback.verdict}'")
    raise SolverFaultError(
        f"no solver path answered although phase 1 finds the game feasible (least violation "
        f"{certificate.total_violation_m:.1e} m)", notes)
