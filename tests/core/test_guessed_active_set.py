"""The active-set guess's give-up rule (core/inverse/sensitivity.py, MAX_FIRST_CORRECTION)."""

from __future__ import annotations

import core.inverse.sensitivity as sensitivity_module
from core.inverse.sensitivity import sensitivity_from_active_set, solve_with_sensitivity
from core.model.game import ParameterLayout
from core.model.scenario import as_scenario, game_parameters, game_shape
from tests.builders import paper_scenario


def _paper_game(rotation_rate: float, koz_radius: float):
    scenario = as_scenario(paper_scenario())
    shape, params = game_shape(scenario), game_parameters(scenario)
    params.rotation_rate[:] = rotation_rate
    params.koz_radius[:] = koz_radius
    return shape, params


def test_a_far_guess_is_given_up_after_its_first_solve(monkeypatch):
    """A guess whose first correction changes MAX_FIRST_CORRECTION rows or more costs one active-set
    solve, not MAX_GUESSED_ROUNDS more: such guesses nearly never settle (the interior point answers)."""
    shape, params = _paper_game(0.015, 30.0)
    slices = ParameterLayout.for_shape(shape).slices
    columns = [slices["rotation_rate"].start, slices["koz_radius"].start]
    _, start = solve_with_sensitivity(shape, params, columns)
    _, far = _paper_game(0.018, 20.0)
    solves: list[int] = []
    solve_on_active_set = sensitivity_module._solve_on_active_set

    def counted(*args):
        solves.append(1)
        return solve_on_active_set(*args)
    monkeypatch.setattr(sensitivity_module, "_solve_on_active_set", counted)
    assert sensitivity_from_active_set(shape, far, columns, start) is None
    assert len(solves) == 1
    solves.clear()
    monkeypatch.setattr(sensitivity_module, "MAX_FIRST_CORRECTION", 10**6)
    sensitivity_from_active_set(shape, far, columns, start)
    assert len(solves) > 1  # without the rule the same guess goes on correcting
