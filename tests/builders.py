"""Builders shared by the tests: the example files, the experiments' set-ups, and small edits of them."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from core.experiments.setups import (  # noqa: F401  (re-exported for the tests)
    observation_of,
    paper_scenario,
    reference_scenario,
    with_hyperplanes,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def example(name: str) -> dict:
    """An example file of the repository (examples/NAME.json)."""
    return json.loads((EXAMPLES / f"{name}.json").read_text())


def modified(scenario: dict, **changes) -> dict:
    result = copy.deepcopy(scenario)
    result.update(changes)
    return result


def stopping_at_max_iterations(method):
    """A solver path's method whose answer is replaced by an iteration-limit stop, to exercise the fallbacks."""
    from core.forward.solution import QPStatus

    def stopped(*args, **kwargs):
        solution = method(*args, **kwargs)
        solution.status, solution.detail = QPStatus.MAX_ITERATIONS, ""
        return solution
    return stopped


def opposite_goals_scenario(name: str, dt_s: float, steps: int, goal_cost: str, goal_weight: float, control_weight: float,
                            robots: list[tuple[float, list[float]]], planes: list[tuple[int, int, float, float]]) -> dict:
    """The random scenarios' layout, from their numbers: planar robots r1, r2, ... of 100 kg at rest, each
    (max thrust N, start m) with its goal opposite its start through the origin, and planes (ego index,
    obstacle index, rotation rate rad/s, keep-out radius m)."""
    return {"name": name, "dims": 2, "dt_s": dt_s, "steps": steps,
            "cost": {"goal_cost": goal_cost, "goal_weight": goal_weight},
            "robots": [{"id": f"r{i + 1}", "mass_kg": 100.0, "max_thrust_n": thrust, "control_weight": control_weight,
                        "position_m": start, "velocity_m_s": [0.0, 0.0], "goal_m": [-start[0], -start[1]]}
                       for i, (thrust, start) in enumerate(robots)],
            "hyperplanes": [{"ego": f"r{ego + 1}", "obstacle": f"r{obstacle + 1}", "rotation_rate_rad_s": rate,
                             "koz_radius_m": radius} for ego, obstacle, rate, radius in planes]}
