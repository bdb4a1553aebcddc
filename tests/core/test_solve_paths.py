"""The solve pipeline's paths: cached templates, the IPOPT fallback, and numbers as runtime parameters."""

import pytest

import core
from benchmarks.naive_opti import solve_with_opti
from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.forward.solvers import shape_solvers
from core.forward.template import build_template
from core.model.scenario import game_shape
from schemas import Scenario
from tests.builders import modified, paper_scenario, stopping_at_max_iterations

OBJECTIVE_RTOL = 1e-6


def test_one_template_serves_every_scenario_of_a_shape():
    base = Scenario.model_validate(paper_scenario())
    other = paper_scenario()
    other["dt_s"], other["orbit"] = 4.0, {"altitude_km": 700.0}
    other["robots"][0]["mass_kg"], other["robots"][1]["max_thrust_n"] = 150.0, 0.7
    other["hyperplanes"][0].update(rotation_rate_rad_s=0.012, koz_radius_m=25.0)
    other = Scenario.model_validate(other)
    assert game_shape(base) == game_shape(other)
    assert build_template(game_shape(base)) is build_template(game_shape(other))
    # ... and the numbers really are parameters: the second scenario matches its own IPOPT solve.
    result = core.solve(other)
    objective, _, success = solve_with_opti(other, ipopt_options={"tol": 1e-12})
    assert result.status == "solved" and success
    assert result.diagnostics.objective == pytest.approx(objective, rel=OBJECTIVE_RTOL)


_failing = stopping_at_max_iterations


def _sloppy(method):
    def sloppy(*args, **kwargs):
        solution = method(*args, **kwargs)
        solution.z = solution.z * (1 + 1e-3)  # claims success, but the KKT check must notice
        return solution
    return sloppy


def test_the_riccati_interior_point_answers_first():
    result = core.solve(paper_scenario())
    assert result.status == "solved" and result.diagnostics.solver == "riccati-ipm"
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE


def test_piqp_answers_when_the_riccati_path_fails(monkeypatch):
    reference = core.solve(paper_scenario())
    monkeypatch.setattr(shape_solvers.Solvers, "solve_riccati", _failing(shape_solvers.Solvers.solve_riccati))
    result = core.solve(paper_scenario())
    assert result.status == "solved"
    assert result.diagnostics.solver == "piqp"
    assert result.diagnostics.notes == ["riccati-ipm stopped with 'max iterations reached'"]
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE
    assert result.diagnostics.objective == pytest.approx(reference.diagnostics.objective, rel=OBJECTIVE_RTOL)


def test_ipopt_fallback_answers_when_the_fast_paths_fail(monkeypatch):
    reference = core.solve(paper_scenario())
    monkeypatch.setattr(shape_solvers.Solvers, "solve_riccati", _failing(shape_solvers.Solvers.solve_riccati))
    monkeypatch.setattr(shape_solvers.Solvers, "solve_piqp", _failing(shape_solvers.Solvers.solve_piqp))
    result = core.solve(paper_scenario())
    assert result.status == "solved"
    assert result.diagnostics.solver == "ipopt-fallback"
    # An iteration limit earns the raw retry, so all three fast paths speak before IPOPT answers.
    assert result.diagnostics.notes == [f"{path} stopped with 'max iterations reached'"
                                        for path in ("riccati-ipm", "piqp", "piqp-unscaled")]
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE
    assert result.diagnostics.objective == pytest.approx(reference.diagnostics.objective, rel=OBJECTIVE_RTOL)


def test_an_inaccurate_fast_answer_is_not_accepted(monkeypatch):
    monkeypatch.setattr(shape_solvers.Solvers, "solve_riccati", _sloppy(shape_solvers.Solvers.solve_riccati))
    result = core.solve(paper_scenario())
    assert result.status == "solved" and result.diagnostics.solver == "piqp"
    [note] = result.diagnostics.notes
    assert note.startswith("riccati-ipm answered with KKT residual")
    assert float(note.rsplit(" ", 1)[1]) > ACCEPTANCE_TOLERANCE
    monkeypatch.setattr(shape_solvers.Solvers, "solve_piqp", _sloppy(shape_solvers.Solvers.solve_piqp))
    result = core.solve(paper_scenario())
    assert result.status == "solved" and result.diagnostics.solver == "ipopt-fallback"
    assert [note.split(" answered")[0] for note in result.diagnostics.notes] == ["riccati-ipm", "piqp", "piqp-unscaled"]


def test_single_robot_without_couples():
    scenario = modified(paper_scenario(), robots=paper_scenario()["robots"][:1], hyperplanes=[])
    result = core.solve(scenario)
    assert result.status == "solved" and result.diagnostics.min_separation_m is None
    assert abs(result.robots[0].positions_m[-1][1] + 100) < 1.0


@pytest.mark.parametrize("goal_weight", [1e-4, 1.0, 1e3])
def test_a_range_of_goal_weights_is_solved_to_the_kkt_tolerance(goal_weight):
    scenario = paper_scenario()
    scenario["cost"]["goal_weight"] = goal_weight
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE


def badly_conditioned_scenario() -> dict:
    scenario = paper_scenario()
    for robot in scenario["robots"]:
        robot["control_weight"] = 1e-8  # goal curvature in the thrusts 3.6e11 times the thrusts' own
    return scenario


def test_weights_of_very_different_sizes_are_solved_exactly():
    result = core.solve(badly_conditioned_scenario())
    assert result.status == "solved", result.message
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE


def _every_path_failing(monkeypatch):
    for name in ("solve_riccati", "solve_piqp", "solve_ipopt"):
        monkeypatch.setattr(shape_solvers.Solvers, name, _failing(getattr(shape_solvers.Solvers, name)))


def test_when_no_path_answers_the_result_is_failed_with_every_verdict(monkeypatch):
    _every_path_failing(monkeypatch)
    result = core.solve(badly_conditioned_scenario())
    assert result.status == "failed" and result.diagnostics.solver is None
    assert "badly conditioned" in result.message and "robot r1's goal curvature in its thrusts is 3.6e+11" in result.message
    # Every path was tried and each one's verdict is kept, in order.
    assert [note.split(" ")[0] for note in result.diagnostics.notes] == ["riccati-ipm", "piqp", "piqp-unscaled", "ipopt"]
    assert all(note in result.message for note in result.diagnostics.notes)


def test_the_pipeline_raises_a_solver_fault_when_no_path_answers(monkeypatch):
    from core.errors import SolverFaultError
    from core.forward.pipeline import solve_game
    from core.model.scenario import as_scenario, game_parameters

    _every_path_failing(monkeypatch)
    scenario = as_scenario(paper_scenario())
    with pytest.raises(SolverFaultError, match="phase 1 finds the game feasible") as fault:
        solve_game(game_shape(scenario), game_parameters(scenario))
    assert len(fault.value.notes) >= 4


def test_kkt_check_catches_a_multiplier_on_a_row_far_from_its_bound():
    from core.forward.acceptance import kkt_report
    from core.forward.pipeline import solve_game
    from core.model.scenario import as_scenario, game_parameters

    scenario = as_scenario(paper_scenario())
    shape, params = game_shape(scenario), game_parameters(scenario)
    equilibrium = solve_game(shape, params).equilibrium
    assert equilibrium.kkt.is_optimal()
    margins = equilibrium.kkt.margins
    far = int(margins[0].argmax())  # tens of metres from binding
    assert margins[0, far] > 10.0
    multipliers = equilibrium.hyperplane_multipliers.copy()
    multipliers[0, far] = multipliers.max()
    report = kkt_report(shape, params, equilibrium.states, equilibrium.controls, multipliers, equilibrium.thrust_multipliers)
    assert report.complementarity > 1e-3 and not report.is_optimal()
