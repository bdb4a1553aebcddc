"""The forward job: a scenario in, its equilibrium (or a certified 'infeasible') out."""

from __future__ import annotations

import time
from functools import lru_cache
from typing import Any

import numpy as np

from core.errors import SolverFaultError
from core.forward.acceptance import ACCEPTANCE_TOLERANCE, hyperplane_margins
from core.forward.conditioning import MAX_STATIONARITY_FLOOR, ROUNDING, goal_conditioning
from core.forward.diagnosis import goal_misses, infeasibility_message, likely_causes, violations_from_slacks
from core.forward.pipeline import Equilibrium, solve_game, unpack
from core.forward.solvers.shape_solvers import solvers_for
from core.forward.template import build_template
from core.model.game import GameParameters, GameShape
from core.model.scenario import as_scenario, game_parameters, game_shape
from schemas import Diagnostics, HyperplaneReport, RobotTrajectory, Scenario, SolveResult, SolverPath


def solve(scenario: Scenario | dict[str, Any], *, soft: bool = False) -> SolveResult:
    """Solve the game of ``scenario``: the equilibrium, a certified 'infeasible', or a 'failed' with its cause.

    ``soft=True`` turns an infeasible scenario into its least-violating plan (L1-penalized slacks on
    the hyperplane rows, with a penalty large enough to reach phase 1's least total violation),
    with the violations listed.
    """
    scenario = as_scenario(scenario)
    started = time.perf_counter()
    shape, params = game_shape(scenario), game_parameters(scenario)
    try:
        outcome = solve_game(shape, params, for_sensitivities=False)  # nothing here is differentiated
    except SolverFaultError as fault:
        return SolveResult(
            status="failed",
            message=f"Solver fault: {fault}: {'; '.join(fault.notes)}.{_conditioning_hint(scenario, shape, params)}",
            diagnostics=Diagnostics(solver=None, notes=fault.notes + _aliasing_notes(scenario),
                                    solve_ms=(time.perf_counter() - started) * 1e3),
        )
    if outcome.equilibrium is not None:
        return _solved_result(scenario, outcome.equilibrium, outcome.path, outcome.notes, started, outcome.confirmed_by)
    elapsed = (time.perf_counter() - started) * 1e3
    certificate = outcome.certificate
    assert certificate is not None  # an Outcome without an equilibrium carries its certificate
    violations = violations_from_slacks(scenario, shape, certificate.slacks_m)
    causes = likely_causes(scenario, params, violations)
    message = infeasibility_message(violations, causes)
    if not soft:
        return SolveResult(
            status="infeasible",
            message=message,
            times_s=_times(scenario),
            diagnostics=Diagnostics(solver="highs-phase1", notes=outcome.notes, solve_ms=elapsed),
            violations=violations,
        )
    plan = solvers_for(shape).solve_soft(params.pack(build_template(shape).layout), certificate.total_violation_m)
    if plan is None:
        return SolveResult(
            status="infeasible",
            message=message + " The least-violating plan could not be computed.",
            times_s=_times(scenario),
            diagnostics=Diagnostics(solver="highs-phase1", notes=outcome.notes, solve_ms=elapsed),
            violations=violations,
        )
    softened = unpack(shape, params, plan)
    margins = hyperplane_margins(shape, params, softened.states)
    slacks = np.maximum(-margins, 0.0).ravel()
    path: SolverPath = "piqp-soft" if plan.solver == "piqp-soft" else "ipopt-soft"
    result = _solved_result(scenario, softened, path, outcome.notes, started)
    result.status = "infeasible"
    result.message = message + (f" Returning the least-violating plan (total violation {slacks.sum():.4g} m, "
                                f"phase-1 minimum {certificate.total_violation_m:.4g} m).")
    result.violations = violations_from_slacks(scenario, shape, slacks)
    # The per-robot KKT system of the hard game does not hold for a plan that violates it.
    result.diagnostics.kkt_residual = None
    return result


def _conditioning_hint(scenario: Scenario, shape: GameShape, params: GameParameters) -> str:
    """Name the likely cause when a robot's goal and thrust curvatures differ by so much that rounding
    alone reads its stationarity above the acceptance tolerance (core/forward/conditioning.py)."""
    kappa = goal_conditioning(shape, params)
    worst = int(np.argmax(kappa))
    floor = ROUNDING * kappa[worst]
    if floor <= ACCEPTANCE_TOLERANCE:
        return ""
    verdict = (f"above the {MAX_STATIONARITY_FLOOR:.0e} the check alone accepts, and no second solver family confirmed a plan"
               if floor > MAX_STATIONARITY_FLOOR else "an answer is accepted at that floor, but none reached it")
    return (f" The weights are badly conditioned for this horizon: robot {scenario.robots[worst].id}'s goal curvature in its"
            f" thrusts is {kappa[worst]:.1e} times the thrusts' own (goal_weight / control_weight, growing with dt_s and"
            f" steps), so rounding alone reads its stationarity at {floor:.1e} of its terms and {verdict};"
            f" lower goal_weight or raise control_weight by about {floor / ACCEPTANCE_TOLERANCE:.0e}, or shorten dt_s.")


def _aliasing_notes(scenario: Scenario) -> list[str]:
    """A note for each couple whose hyperplane turns by more than pi between steps: the line is imposed
    only at the steps, where a turn of x is the turn x - 2 pi m nearest zero, so such a plan holds the
    plane that the steps sample, not the one the rate describes."""
    notes = []
    for plane in scenario.hyperplanes:
        turn = plane.rotation_rate_rad_s * scenario.dt_s
        if abs(turn) > np.pi:
            sampled = (turn + np.pi) % (2 * np.pi) - np.pi
            notes.append(f"couple {plane.ego}-{plane.obstacle}: its hyperplane turns rotation_rate_rad_s * dt_s = {turn:.2f} rad"
                         f" a step, which the steps sample as {sampled:.2f} rad a step (it is imposed only at the steps)")
    return notes


def _floor_note(scenario: Scenario, eq: Equilibrium, confirmed_by: SolverPath | None) -> list[str]:
    """A note for each robot whose stationarity passed by its rounding floor rather than the tolerance."""
    at_floor, unresolvable = eq.kkt.robots_at_floor(), set(eq.kkt.unresolvable_robots())
    if not at_floor:
        return []
    floors, capped, stationarity = eq.kkt.rounding_floors, eq.kkt.stationarity_floors, eq.kkt.stationarity_by_robot
    assert floors is not None and capped is not None and stationarity is not None
    kappa = floors / ROUNDING  # the report's floors are kappa * ROUNDING, a power of two: exact
    notes = []
    for r in at_floor:
        if r in unresolvable:
            how = (f"within its rounding floor {floors[r]:.1e}, which is above the {MAX_STATIONARITY_FLOOR:.0e} the check"
                   " alone accepts" + (f": accepted because {confirmed_by} gives the same plan" if confirmed_by else ""))
        elif floors[r] <= capped[r]:
            how = f"accepted within its rounding floor {floors[r]:.1e}"
        else:
            how = f"accepted within the {MAX_STATIONARITY_FLOOR:.0e} the check alone accepts (its rounding floor {floors[r]:.1e})"
        notes.append(f"robot {scenario.robots[r].id}: stationarity {stationarity[r]:.1e} {how} (its goal curvature"
                     f" in its thrusts is {kappa[r]:.1e} times the thrusts' own)")
    return notes


def _times(scenario: Scenario) -> list[float]:
    return [k * scenario.dt_s for k in range(scenario.steps + 1)]


def min_separation_m(states: np.ndarray, dims: int) -> float | None:
    """Smallest distance between any two robots over k=0..K: in 3D the true distance, planar in 2D."""
    return _min_distance(states, dims)


def min_planar_separation_m(states: np.ndarray) -> float | None:
    """Smallest distance between any two robots in the x-y plane, the plane the keep-out zones bind."""
    return _min_distance(states, 2)


def _min_distance(states: np.ndarray, axes: int) -> float | None:
    n = states.shape[0]
    if n < 2:
        return None
    first, second = _pairs(n)
    offsets = states[first, :, :axes] - states[second, :, :axes]
    return float(np.sqrt((offsets * offsets).sum(axis=2).min()))


@lru_cache(maxsize=64)
def _pairs(n_robots: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n_robots, 1)


def _solved_result(scenario: Scenario, eq: Equilibrium, path: SolverPath, notes: list[str], started: float,
                   confirmed_by: SolverPath | None = None) -> SolveResult:
    d = scenario.dims
    margins = eq.kkt.margins if eq.kkt.margins is not None else hyperplane_margins(eq.shape, eq.params, eq.states)
    alphas = eq.params.initial_angles(eq.shape)
    minimum = margins.min(axis=1) if eq.shape.n_couples else np.zeros(0)
    planes = []
    for c, plane in enumerate(scenario.hyperplanes):
        active = (np.flatnonzero(margins[c] <= ACCEPTANCE_TOLERANCE) + 1).tolist()
        planes.append(HyperplaneReport(
            ego=plane.ego, obstacle=plane.obstacle,
            rotation_rate_rad_s=plane.rotation_rate_rad_s, koz_radius_m=plane.koz_radius_m,
            alpha_rad=float(alphas[c]), min_margin_m=float(minimum[c]), active_steps=active,
        ))
    # Built without re-validation: the rows come straight from float arrays of the right shapes, and
    # validating ~6(K+1) floats per robot costs ~17 us each (4% of the paper's solve for two robots).
    misses = np.linalg.norm(eq.states[:, -1, :d] - eq.params.goals, axis=1)
    robots = [
        RobotTrajectory.model_construct(
            id=robot.id,
            positions_m=eq.states[i, :, :d].tolist(),
            velocities_m_s=eq.states[i, :, d:].tolist(),
            thrust_n=eq.controls[i].tolist(),
            goal_miss_m=float(misses[i]),
        )
        for i, robot in enumerate(scenario.robots)
    ]
    n_active = sum(len(p.active_steps) for p in planes)
    unjudged = ", ".join(scenario.robots[r].id for r in eq.kkt.unresolvable_robots())
    confirmed = (f", confirmed by {confirmed_by} (rounding keeps the KKT check alone from judging the stationarity of"
                 f" {unjudged}; see diagnostics.notes)" if confirmed_by is not None else "")
    return SolveResult(
        status="solved",
        message=f"Equilibrium found by {path}{confirmed}; {n_active} hyperplane row(s) active."
                + goal_misses(scenario, eq.params, misses),
        times_s=_times(scenario),
        robots=robots,
        hyperplanes=planes,
        diagnostics=Diagnostics(
            objective=eq.solution.objective,
            kkt_residual=eq.kkt.residual,
            min_separation_m=min_separation_m(eq.states, d),
            min_planar_separation_m=min_planar_separation_m(eq.states) if d == 3 else None,
            solver=path,
            notes=notes + _floor_note(scenario, eq, confirmed_by) + _aliasing_notes(scenario),
            iterations=eq.solution.iterations,
            solve_ms=(time.perf_counter() - started) * 1e3,
        ),
    )
