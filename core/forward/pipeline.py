"""The order of the forward solve's paths, and the one place an answer is accepted.

Each path's answer becomes an Equilibrium only when the independent KKT check
(core/forward/acceptance.py) passes at ACCEPTANCE_TOLERANCE; otherwise the next path runs, and
the phase-1 certificate decides between 'infeasible' and the IPOPT fallback.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from core.forward.acceptance import ACCEPTANCE_TOLERANCE, KKTReport, kkt_report
from core.forward.solution import QPSolution
from core.forward.solvers.shape_solvers import PhaseOneResult, solvers_for
from core.forward.template import build_template
from core.model.game import GameParameters, GameShape
from core.model.indices import indices_for

# PIQP verdicts after which only the phase-1 certificate is worth running.
INFEASIBILITY_VERDICTS = ("primal infeasible", "dual infeasible")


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
    """What the solve pipeline found: an equilibrium, or the phase-1 certificate of why there is none."""

    equilibrium: Equilibrium | None
    certificate: PhaseOneResult | None
    note: str  # which path answered, and why the earlier ones did not

    @property
    def infeasible(self) -> bool:
        return self.certificate is not None and self.certificate.success and (
            self.certificate.total_violation_m > ACCEPTANCE_TOLERANCE
        )


def solve_game(shape: GameShape, params: GameParameters) -> Outcome:
    """The fast paths in turn, each accepted only when the independent KKT check agrees; then phase 1
    certifies infeasibility, or IPOPT answers.

    Phase 1 runs before the fallback so an infeasible game costs one LP, not an IPOPT run that
    cannot succeed.
    """
    solvers = solvers_for(shape)
    # The template's parameter vector, packed only if a path beyond the Riccati one runs.
    packed = cache(lambda: params.pack(build_template(shape).layout))
    notes, warm_start = [], None
    # The Riccati interior point first (fastest; core/riccati_ipm.py), then PIQP scaled, then raw:
    # badly conditioned weights (goal_weight 1e3, control_weight 1e-8 on the paper) stall the scaled
    # problem but not the raw one, and vice versa for the velocity sweep.
    for label in ("riccati-ipm", "piqp", "piqp-unscaled"):
        if label == "riccati-ipm":
            fast = solvers.solve_riccati(params)
        else:
            fast = solvers.solve_piqp(packed(), params, scaled=label == "piqp")
        if fast.success:
            equilibrium = unpack(shape, params, fast)
            if equilibrium.kkt.is_optimal():
                return Outcome(equilibrium, None, label if not notes else f"{label} ({'; '.join(notes)})")
            notes.append(f"{label} answered with KKT residual {equilibrium.kkt.residual:.2e}")
            warm_start = fast.z
        else:
            notes.append(f"{label} stopped with '{fast.status_text}'")
            if fast.status_text in INFEASIBILITY_VERDICTS:
                break  # the certificate decides; a second PIQP run would only repeat the verdict
    note = "; ".join(notes)
    p = packed()
    certificate = solvers.phase_one(p)
    outcome = Outcome(None, certificate, note)
    if not certificate.success:
        outcome.note = f"{note}; the phase-1 feasibility LP stopped with '{certificate.status_text}'"
        return outcome
    if outcome.infeasible:
        return outcome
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
                return Outcome(equilibrium, certificate, f"ipopt-fallback ({note})")
            note += f"; ipopt ({start_label}) answered with KKT residual {equilibrium.kkt.residual:.2e}"
        else:
            note += f"; ipopt ({start_label}) stopped with '{fallback.status_text}'"
    outcome.note = note
    return outcome
