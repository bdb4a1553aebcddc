"""Turning a validated Scenario into the game's shape and numbers (and back into named results)."""

from __future__ import annotations

from typing import Any

import numpy as np

from core.model.dynamics import discrete_hcw, mean_motion_rad_s
from core.model.game import GameParameters, GameShape
from schemas import Scenario


def game_shape(scenario: Scenario) -> GameShape:
    index = {robot.id: i for i, robot in enumerate(scenario.robots)}
    couples = tuple((index[h.ego], index[h.obstacle]) for h in scenario.hyperplanes)
    return GameShape(
        n_robots=len(scenario.robots),
        couples=couples,
        steps=scenario.steps,
        dims=scenario.dims,
        goal_cost=scenario.cost.goal_cost,
    )


def game_parameters(scenario: Scenario) -> GameParameters:
    dims = scenario.dims
    n = mean_motion_rad_s(scenario.orbit.altitude_km)
    unit_a, unit_b = discrete_hcw(n, scenario.dt_s, 1.0, dims)
    robots = scenario.robots
    return GameParameters(
        initial_states=np.array([[*r.position_m, *r.velocity_m_s] for r in robots], dtype=float),
        goals=np.array([r.goal_m for r in robots], dtype=float),
        goal_weight=np.full(len(robots), scenario.cost.goal_weight),
        control_weight=np.array([r.control_weight for r in robots]),
        max_thrust=np.array([r.max_thrust_n for r in robots]),
        state_matrix=unit_a,
        input_matrices=np.stack([unit_b / r.mass_kg for r in robots]),
        rotation_rate=np.array([h.rotation_rate_rad_s for h in scenario.hyperplanes]),
        koz_radius=np.array([h.koz_radius_m for h in scenario.hyperplanes]),
        dt_s=scenario.dt_s,
    )


def as_scenario(scenario: Scenario | dict[str, Any]) -> Scenario:
    """Validate a dict (raises pydantic.ValidationError naming the field) or pass a Scenario through."""
    return scenario if isinstance(scenario, Scenario) else Scenario.model_validate(scenario)
