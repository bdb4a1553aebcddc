"""The forward game: exact equilibria, checked against independent facts."""

import numpy as np
import pytest

import core
from benchmarks.naive_opti import solve_with_opti
from schemas import Scenario
from tests.builders import example, modified, paper_scenario, reference_scenario

KKT_TOLERANCE = 1e-6
OBJECTIVE_RTOL = 1e-6
GOAL_TOLERANCE_M = 1.0


@pytest.fixture(scope="module")
def paper_result():
    return core.solve(paper_scenario())


def test_paper_scenario_is_solved(paper_result):
    assert paper_result.status == "solved", paper_result.message
    assert paper_result.diagnostics.kkt_residual <= KKT_TOLERANCE


def test_paper_scenario_keeps_out_of_the_zone(paper_result):
    radius = paper_scenario()["hyperplanes"][0]["koz_radius_m"]
    r1, r2 = (np.array(r.positions_m) for r in paper_result.robots)
    distances = np.linalg.norm(r1 - r2, axis=1)
    assert distances[1:].min() >= radius - 1e-6
    assert paper_result.diagnostics.min_separation_m == pytest.approx(distances.min(), abs=1e-9)
    assert paper_result.hyperplanes[0].min_margin_m >= -1e-6
    # The plane binds somewhere, otherwise this scenario would not test the constraint at all.
    assert paper_result.hyperplanes[0].active_steps


def test_paper_scenario_reaches_both_goals(paper_result):
    for robot, spec in zip(paper_result.robots, paper_scenario()["robots"], strict=True):
        assert np.linalg.norm(np.array(robot.positions_m[-1]) - spec["goal_m"]) <= GOAL_TOLERANCE_M


def test_paper_objective_matches_ipopt_on_an_independent_formulation(paper_result):
    objective, positions, success = solve_with_opti(Scenario.model_validate(paper_scenario()), ipopt_options={"tol": 1e-12})
    assert success
    assert paper_result.diagnostics.objective == pytest.approx(objective, rel=OBJECTIVE_RTOL)
    ours = np.stack([np.array(r.positions_m) for r in paper_result.robots])
    np.testing.assert_allclose(ours, positions, atol=1e-3)


def test_result_shapes_follow_the_contract(paper_result):
    steps = paper_scenario()["steps"]
    assert len(paper_result.times_s) == steps + 1 and paper_result.times_s[1] == 5.0
    for robot in paper_result.robots:
        assert np.array(robot.positions_m).shape == (steps + 1, 2)
        assert np.array(robot.velocities_m_s).shape == (steps + 1, 2)
        assert np.array(robot.thrust_n).shape == (steps, 2)
        assert np.abs(robot.thrust_n).max() <= 1.0 + 1e-9
    assert paper_result.hyperplanes[0].alpha_rad == pytest.approx(np.arctan2(100, 100))


def test_3d_cross_track_motion_is_decoupled_from_the_plane():
    scenario = example("3d_2robot")
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    planar = modified(scenario, dims=2)
    planar["robots"] = [
        {**r, "position_m": r["position_m"][:2], "velocity_m_s": r["velocity_m_s"][:2], "goal_m": r["goal_m"][:2]}
        for r in scenario["robots"]
    ]
    flat = core.solve(planar)
    for robot3, robot2 in zip(result.robots, flat.robots, strict=True):
        np.testing.assert_allclose(np.array(robot3.positions_m)[:, :2], robot2.positions_m, atol=1e-5)
    # The cross-track axis is a separate oscillator driven only by its own thrust: its goal is reached too.
    for robot, spec in zip(result.robots, scenario["robots"], strict=True):
        assert abs(robot.positions_m[-1][2] - spec["goal_m"][2]) <= GOAL_TOLERANCE_M
    assert result.diagnostics.kkt_residual <= KKT_TOLERANCE


def test_reference_six_robot_setup_is_solved():
    scenario = reference_scenario(6)
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.kkt_residual <= KKT_TOLERANCE
    assert len(result.hyperplanes) == 15
    assert min(h.min_margin_m for h in result.hyperplanes) >= -1e-6
    objective, _, success = solve_with_opti(Scenario.model_validate(scenario), ipopt_options={"tol": 1e-12})
    assert success and result.diagnostics.objective == pytest.approx(objective, rel=OBJECTIVE_RTOL)


def test_no_hyperplanes_means_straight_to_goal():
    scenario = modified(paper_scenario(), hyperplanes=[])
    result = core.solve(scenario)
    assert result.status == "solved" and result.hyperplanes == []
    assert result.diagnostics.kkt_residual <= KKT_TOLERANCE
    for robot, spec in zip(result.robots, scenario["robots"], strict=True):
        assert np.linalg.norm(np.array(robot.positions_m[-1]) - spec["goal_m"]) <= GOAL_TOLERANCE_M
    # Unhindered, each robot's plan is cheaper than the paper's, where r1 must go around r2.
    assert result.diagnostics.objective < core.solve(paper_scenario()).diagnostics.objective


def test_running_cost_matches_ipopt():
    scenario = modified(paper_scenario(), cost={"goal_cost": "running", "goal_weight": 1.0})
    result = core.solve(scenario)
    assert result.status == "solved"
    objective, _, success = solve_with_opti(Scenario.model_validate(scenario), ipopt_options={"tol": 1e-12})
    assert success and result.diagnostics.objective == pytest.approx(objective, rel=OBJECTIVE_RTOL)


def test_goal_miss_is_the_distance_from_the_last_position_to_the_goal():
    for scenario in (paper_scenario(), reference_scenario(6)):
        result = core.solve(scenario)
        for robot, spec in zip(result.robots, scenario["robots"], strict=True):
            expected = float(np.linalg.norm(np.subtract(robot.positions_m[-1], spec["goal_m"])))
            assert robot.goal_miss_m == pytest.approx(expected, abs=1e-9)


def test_the_reference_six_robot_game_reports_its_thrust_limited_misses():
    import re

    paper = core.solve(paper_scenario())
    assert max(robot.goal_miss_m for robot in paper.robots) < 1e-3 and "Goals missed" not in paper.message
    result = core.solve(reference_scenario(6))  # 1 N on 100 kg cannot cover 200 m in 150 s
    assert result.status == "solved" and "Goals missed by more than 1 m" in result.message
    misses = {robot.id: robot.goal_miss_m for robot in result.robots}
    named = re.findall(r"(r\d) ends ([\d.]+) m from its goal \(thrust-limited: .*? closer than ([\d.]+) m", result.message)
    assert len(named) == 3 and "and 3 more robot(s)" in result.message
    for robot_id, ends, bound in named:
        assert float(ends) == pytest.approx(misses[robot_id], rel=5e-3)
        assert 1.0 < float(bound) <= misses[robot_id], "a lower bound on the miss, and above the tolerance"


def test_the_miss_bound_s_matrix_powers_are_the_powers():
    from core.forward.diagnosis import _matrix_powers

    a = np.random.default_rng(3).normal(size=(4, 4)) / 2
    for count in (1, 2, 7, 300):
        powers = _matrix_powers(a, count)
        assert powers.shape == (count, 4, 4)
        for m in {0, min(1, count - 1), count // 2, count - 1}:
            expected = np.linalg.matrix_power(a, m)
            assert np.allclose(powers[m], expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())


def test_min_separation_is_the_true_distance_in_3d_and_the_planar_one_has_its_own_name():
    scenario = example("3d_2robot")
    result = core.solve(scenario)
    first, second = (np.array(robot.positions_m) for robot in result.robots)
    assert result.diagnostics.min_separation_m == pytest.approx(np.linalg.norm(first - second, axis=1).min(), abs=1e-9)
    planar = np.linalg.norm(first[:, :2] - second[:, :2], axis=1).min()
    assert result.diagnostics.min_planar_separation_m == pytest.approx(planar, abs=1e-9)
    assert result.diagnostics.min_planar_separation_m < result.diagnostics.min_separation_m
    assert core.solve(paper_scenario()).diagnostics.min_planar_separation_m is None


# Run in a fresh interpreter (this one has compiled everything already): after core.warm_up(), a
# planar and a 3D solve and a noisy learn add no compiled specialization to any numba function of
# core, so none compiles nor loads anything on its first call.
_WARM_UP_THEN_SOLVE = """
import json, sys
import numba.core.registry
import core
core.warm_up()
def specializations():
    return {(m.__name__, name): len(f.overloads) for m in list(sys.modules.values())
            if getattr(m, '__name__', '').startswith('core.')
            for name, f in vars(m).items() if isinstance(f, numba.core.registry.CPUDispatcher)}
before = specializations()
paths = [core.solve(json.load(open(f'examples/{name}.json'))).diagnostics.solver for name in ('paper_2robot', '3d_2robot')]
learned = core.learn(json.load(open('examples/learn_paper_noisy.json'))).status
print(json.dumps({'paths': paths, 'learned': learned, 'before': sum(before.values()),
                  'added': sorted(str(key) for key, n in specializations().items() if n != before.get(key, 0))}))
"""


def test_warm_up_compiles_everything_a_first_solve_or_learn_runs_compiled():
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    completed = subprocess.run([sys.executable, "-c", _WARM_UP_THEN_SOLVE], cwd=root, capture_output=True,
                               text=True, timeout=600, check=True)
    report = json.loads(completed.stdout.strip().splitlines()[-1])
    assert report["paths"] == ["riccati-ipm", "riccati-ipm"], report
    assert report["learned"] == "converged", report
    assert report["before"] >= 7, report  # the KKT check, both kernels and their data preparation, the banded LU
    assert report["added"] == [], report
