"""Bad scenarios are refused with the offending field named."""

import math

import pytest
from pydantic import ValidationError

from schemas import Scenario, ScenarioLimits
from tests.builders import paper_scenario


def error_paths(data: dict, **context) -> dict[str, str]:
    with pytest.raises(ValidationError) as caught:
        Scenario.model_validate(data, context=context or None)
    return {".".join(str(p) for p in e["loc"]): e["msg"] for e in caught.value.errors()}


def test_the_paper_scenario_is_valid_and_defaults_apply():
    data = paper_scenario()
    for robot in data["robots"]:
        for field in ("mass_kg", "max_thrust_n", "control_weight"):
            robot.pop(field)
    data.pop("orbit")
    data.pop("cost")
    scenario = Scenario.model_validate(data)
    assert scenario.robots[0].mass_kg == 100 and scenario.robots[0].max_thrust_n == 1
    assert scenario.robots[0].control_weight == 1e-4
    assert scenario.orbit.altitude_km == 400 and scenario.cost.goal_cost == "terminal"
    assert Scenario.model_validate({k: v for k, v in data.items() if k != "hyperplanes"}).hyperplanes == []


def test_unknown_robot_in_hyperplane():
    data = paper_scenario()
    data["hyperplanes"][0]["obstacle"] = "r9"
    paths = error_paths(data)
    assert "hyperplanes.0.obstacle" in paths and "r9" in paths["hyperplanes.0.obstacle"]


def test_ego_equal_to_obstacle():
    data = paper_scenario()
    data["hyperplanes"][0]["obstacle"] = "r1"
    assert "ego and obstacle must differ" in error_paths(data)["hyperplanes.0.obstacle"]


def test_duplicate_robot_ids():
    data = paper_scenario()
    data["robots"][1]["id"] = "r1"
    assert "already used by robots[0]" in error_paths(data)["robots.1.id"]


def test_duplicate_couples():
    data = paper_scenario()
    data["hyperplanes"].append(dict(data["hyperplanes"][0]))
    assert "already given by hyperplanes[0]" in error_paths(data)["hyperplanes.1"]


@pytest.mark.parametrize("field", ["position_m", "velocity_m_s", "goal_m"])
def test_vectors_of_the_wrong_length(field):
    data = paper_scenario()
    data["robots"][1][field] = [0.0, 1.0, 2.0]
    assert "expected 2 components for dims=2, got 3" in error_paths(data)[f"robots.1.{field}"]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_are_refused(value):
    data = paper_scenario()
    data["robots"][0]["position_m"] = [value, 100.0]
    assert "robots.0.position_m.0" in error_paths(data)
    data = paper_scenario()
    data["hyperplanes"][0]["rotation_rate_rad_s"] = value
    assert "hyperplanes.0.rotation_rate_rad_s" in error_paths(data)


@pytest.mark.parametrize(
    "path,value",
    [
        (("dt_s",), 0.0),
        (("dt_s",), -5.0),
        (("robots", 0, "mass_kg"), 0.0),
        (("robots", 1, "max_thrust_n"), -1.0),
        (("hyperplanes", 0, "koz_radius_m"), 0.0),
        (("robots", 0, "control_weight"), 0.0),
    ],
)
def test_non_positive_quantities(path, value):
    data = paper_scenario()
    target = data
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    paths = error_paths(data)
    assert ".".join(map(str, path)) in paths and "greater than 0" in paths[".".join(map(str, path))]


def test_steps_limits():
    data = paper_scenario()
    data["steps"] = 0
    assert "steps" in error_paths(data)
    data["steps"] = 2001
    assert "at most 2000" in error_paths(data)["steps"]
    data["steps"] = 50
    assert "at most 40" in error_paths(data, limits=ScenarioLimits(max_steps=40))["steps"]


def test_robot_count_limit():
    data = paper_scenario()
    data["robots"] = [
        {"id": f"r{i}", "position_m": [i * 10.0, 0.0], "velocity_m_s": [0, 0], "goal_m": [0, 0]} for i in range(65)
    ]
    data["hyperplanes"] = []
    assert "at most 64 robots, got 65" in error_paths(data)["robots"]
    data["robots"] = data["robots"][:5]
    assert "at most 4 robots" in error_paths(data, limits=ScenarioLimits(max_robots=4))["robots"]


def test_unknown_fields_and_dims():
    data = paper_scenario()
    data["hyperplanes"][0]["koz_radius"] = 30.0
    assert "hyperplanes.0.koz_radius" in error_paths(data)
    data = paper_scenario()
    data["dims"] = 4
    assert "dims" in error_paths(data)


def test_huge_finite_values_are_refused_with_the_field_named():
    data = paper_scenario()
    data["robots"][0]["position_m"] = [1e200, 100.0]
    data["robots"][1]["velocity_m_s"] = [0.0, 1e9]
    data["cost"]["goal_weight"] = 1e300
    paths = error_paths(data)
    assert {"robots.0.position_m.0", "robots.1.velocity_m_s.1", "cost.goal_weight"} <= set(paths)
