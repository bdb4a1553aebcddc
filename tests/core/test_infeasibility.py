"""Infeasibility is certified, explained, and agrees with an independent LP feasibility check."""

import numpy as np
import pytest
from scipy.optimize import linprog

import core
from core.model.dynamics import discrete_hcw, mean_motion_rad_s
from tests.builders import opposite_goals_scenario, paper_scenario, reference_scenario


def lp_feasible(scenario: dict) -> bool:
    """Independent check with scipy's HiGHS: is there any thrust sequence satisfying every hyperplane row?

    States are eliminated (x_k = A^k x_0 + sum_j A^(k-1-j) B u_j), so the LP has only the thrusts.
    """
    steps, dims, dt = scenario["steps"], scenario["dims"], scenario["dt_s"]
    robots = scenario["robots"]
    index = {r["id"]: i for i, r in enumerate(robots)}
    a, b_unit = discrete_hcw(mean_motion_rad_s(400.0), dt, 1.0, dims)
    n_u = len(robots) * steps * dims
    powers = [np.linalg.matrix_power(a, k) for k in range(steps + 1)]

    def position_map(i: int, k: int):
        """Planar position of robot i at step k as (constant, row block over all thrusts)."""
        robot = robots[i]
        x0 = np.array(robot["position_m"] + robot["velocity_m_s"], float)
        b = b_unit / robot.get("mass_kg", 100.0)
        linear = np.zeros((2, n_u))
        for j in range(k):
            column = (i * steps + j) * dims
            linear[:, column : column + dims] = (powers[k - 1 - j] @ b)[:2]
        return (powers[k] @ x0)[:2], linear

    rows, bounds_rhs = [], []
    for plane in scenario["hyperplanes"]:
        i, j = index[plane["ego"]], index[plane["obstacle"]]
        start = np.array(robots[i]["position_m"][:2]) - np.array(robots[j]["position_m"][:2])
        alpha = np.arctan2(start[1], start[0])
        for k in range(1, steps + 1):
            normal = np.array([np.cos(alpha + plane["rotation_rate_rad_s"] * k * dt), np.sin(alpha + plane["rotation_rate_rad_s"] * k * dt)])
            ci, li = position_map(i, k)
            cj, lj = position_map(j, k)
            # n.(p_i - p_j) >= rho  <=>  -n.(L_i - L_j) u <= n.(c_i - c_j) - rho
            rows.append(-normal @ (li - lj))
            bounds_rhs.append(normal @ (ci - cj) - plane["koz_radius_m"])
    limits = [(-r.get("max_thrust_n", 1.0), r.get("max_thrust_n", 1.0)) for r in robots for _ in range(steps * dims)]
    result = linprog(np.zeros(n_u), A_ub=np.array(rows), b_ub=np.array(bounds_rhs), bounds=limits, method="highs")
    assert result.status in (0, 2), result.message
    return result.status == 0


def perturbed(n_robots: int, sigma: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    scenario = reference_scenario(n_robots)
    for robot in scenario["robots"]:
        robot["velocity_m_s"] = rng.normal(0.0, sigma, 2).tolist()
    return scenario


@pytest.mark.parametrize("n_robots,sigma", [(2, 0.5), (4, 0.5), (6, 0.3), (6, 0.5)])
def test_velocity_sweep_solves_exactly_the_feasible_cases(n_robots, sigma):
    seeds = range(8)
    statuses, feasible = [], []
    for seed in seeds:
        scenario = perturbed(n_robots, sigma, seed)
        statuses.append(core.solve(scenario).status)
        feasible.append(lp_feasible(scenario))
    assert "failed" not in statuses
    assert [s == "solved" for s in statuses] == feasible
    # The sweep must contain both kinds of case to mean anything.
    if (n_robots, sigma) == (6, 0.5):
        assert 0 < sum(feasible) < len(feasible)


def test_initial_separation_inside_the_zone_is_explained():
    scenario = paper_scenario()
    scenario["hyperplanes"][0]["koz_radius_m"] = 150.0  # they start 141.4 m apart
    result = core.solve(scenario)
    assert result.status == "infeasible"
    assert "starts 141.42 m from r2, inside koz_radius_m 150" in result.message
    assert result.violations and result.violations[0].step == 1
    assert all(v.ego == "r1" and v.obstacle == "r2" and v.violation_m > 0 for v in result.violations)
    assert result.robots == []


def test_rotation_too_fast_for_the_thrust_is_explained():
    scenario = paper_scenario()
    scenario["hyperplanes"][0]["rotation_rate_rad_s"] = 0.5
    result = core.solve(scenario)
    assert result.status == "infeasible"
    assert "needs 7.5 m/s^2 of relative acceleration" in result.message


def test_soft_mode_returns_the_least_violating_plan():
    scenario = paper_scenario()
    scenario["hyperplanes"][0]["koz_radius_m"] = 150.0
    hard = core.solve(scenario)
    soft = core.solve(scenario, soft=True)
    assert soft.status == "infeasible" and len(soft.robots) == 2
    least = sum(v.violation_m for v in hard.violations)
    got = sum(v.violation_m for v in soft.violations)
    assert got == pytest.approx(least, rel=1e-4)
    # The plan still respects the thrust limits and the dynamics' start.
    assert np.abs(np.array(soft.robots[0].thrust_n)).max() <= 1.0 + 1e-6
    assert soft.robots[0].positions_m[0] == [0.0, 100.0]


def test_soft_mode_on_a_feasible_scenario_is_the_hard_solution():
    hard = core.solve(paper_scenario())
    soft = core.solve(paper_scenario(), soft=True)
    assert soft.status == "solved" and soft.violations == []
    assert soft.diagnostics.objective == pytest.approx(hard.diagnostics.objective, rel=1e-9)


def table_one_layout(n_robots: int, sigma: float, seed: int) -> dict:
    """The reference layout with Table I's values (dt 5 s, K 44, rho 30, terminal cost) and N(0, sigma^2) initial velocities."""
    rng = np.random.default_rng(seed)
    scenario = reference_scenario(n_robots, koz_radius=30.0)
    scenario.update(dt_s=5.0, steps=44, cost={"goal_cost": "terminal", "goal_weight": 1.0})
    for robot in scenario["robots"]:
        robot["velocity_m_s"] = rng.normal(0.0, sigma, 2).tolist()
    return scenario


# Seeds whose phase-1 LP, solved by HiGHS's interior point through CasADi, came back "Infeasible":
# a slack LP is feasible by construction, so the game was reported 'failed' instead of 'infeasible'.
@pytest.mark.parametrize("sigma,seed", [(0.8, 0), (0.9, 0), (0.9, 8)])
def test_table_one_velocity_games_are_certified_infeasible_not_failed(sigma, seed):
    scenario = table_one_layout(4, sigma, seed)
    result = core.solve(scenario)
    assert result.status == "infeasible", result.message
    assert result.violations and sum(v.violation_m for v in result.violations) > 1.0
    assert not lp_feasible(scenario)


def test_a_large_infeasible_fleet_gets_a_short_message_naming_the_cause():
    scenario = reference_scenario(20)  # neighbours on the half circle start 15.7 m apart, rho 20
    result = core.solve(scenario)
    assert result.status == "infeasible"
    assert len(result.message) <= 2048
    assert "r1 starts 15.69 m from r2, inside koz_radius_m 20" in result.message
    couples = {(v.ego, v.obstacle) for v in result.violations}
    assert f"of {len(couples)} couple(s)" in result.message and f"{len(result.violations)} hyperplane row(s)" in result.message
    worst = max(result.violations, key=lambda v: v.violation_m)
    assert f"{worst.ego} cannot stay outside {worst.obstacle}'s" in result.message


def test_the_certificate_agrees_with_its_second_solver_and_names_a_bound_that_is_hit(monkeypatch):
    from core.forward import certificate
    from core.model.scenario import as_scenario, game_parameters, game_shape

    scenario = table_one_layout(6, 0.3, 14)  # 6 robots, 15 couples, 44 steps: 660 rows
    model = as_scenario(scenario)
    shape, params = game_shape(model), game_parameters(model)
    by_piqp = certificate.phase_one(shape, params)
    assert by_piqp.success and by_piqp.solver == "piqp" and by_piqp.total_violation_m > 1.0
    monkeypatch.setattr(certificate, "_piqp", lambda *lp: (None, "max_iter_reached"))
    by_highs = certificate.phase_one(shape, params)
    assert by_highs.success and by_highs.solver == "highs"
    assert by_highs.total_violation_m == pytest.approx(by_piqp.total_violation_m, rel=1e-6)
    stopped = certificate.phase_one(shape, params, time_limit_s=1e-4)
    assert not stopped.success and "time limit of 0.0001 s reached" in stopped.detail
    monkeypatch.setattr(certificate, "TIME_LIMIT_S", 1e-4)
    monkeypatch.setattr(certificate.phase_one, "__kwdefaults__", {"time_limit_s": 1e-4})
    result = core.solve(scenario)
    assert result.status == "failed" and "time limit of 0.0001 s reached" in result.message


def _stalling_lp_scenario(n_robots: int, dt_s: float, steps: int, rate: float, radius: float, goal_cost: str,
                          goal_weight: float, control_weight: float, max_thrust: float) -> dict:
    """Random scenarios on which PIQP stalled on the phase-1 LP and HiGHS's automatic choice (simplex)
    did too: 30 s to its time limit, or a 'Not Set' status."""
    scenario = reference_scenario(n_robots)
    scenario.update(dt_s=dt_s, steps=steps, cost={"goal_cost": goal_cost, "goal_weight": goal_weight})
    for robot in scenario["robots"]:
        robot.update(control_weight=control_weight, max_thrust_n=max_thrust)
    for plane in scenario["hyperplanes"]:
        plane.update(rotation_rate_rad_s=rate, koz_radius_m=radius)
    return scenario


def _presolve_holding_scenario() -> dict:
    """A random scenario whose phase-1 LP (3 robots, 274 steps) stalls PIQP and held HiGHS's presolve past
    60 s with either method; without presolve its interior point decides in about 2 s."""
    return opposite_goals_scenario(
        "presolve-holds", 3.262307509782273, 274, "running", 71.33466400180235, 1.084707158487665e-05,
        [(1.5966606345724692, [76.84301689611242, -5.546989597702697]),
         (2.934100884838565, [-150.10836204959273, 186.10050954432586]),
         (3.104026628787251, [-65.82961909553113, -79.05225142716647])],
        [(0, 1, -0.017155080017509296, 23.18435898082403), (0, 2, 0.0041522902957109795, 11.247576555239146),
         (1, 2, -0.03503930558568713, 22.544791550103565)])


@pytest.mark.parametrize("scenario", [
    _stalling_lp_scenario(5, 6.0, 215, 0.0291, 38.2, "terminal", 2.885, 6.336, 3.9),
    _stalling_lp_scenario(3, 2.81, 236, -0.0401, 23.1, "running", 0.00474, 1.378e-6, 4.18),
    _presolve_holding_scenario(),
], ids=["simplex-times-out", "simplex-not-set", "presolve-holds"])
def test_a_phase_one_lp_that_stalls_piqp_and_simplex_is_decided_by_the_interior_point(scenario):
    """Before, each ended 'failed' ("the feasibility certificate did not decide"). HiGHS's interior point
    decides them in seconds; HiGHS's dual simplex, without presolve, from its own start, agrees."""
    from scipy.optimize import linprog

    from core.forward import certificate
    from core.model.scenario import as_scenario, game_parameters, game_shape

    model = as_scenario(scenario)
    shape, params = game_shape(model), game_parameters(model)
    decided = certificate.phase_one(shape, params)
    assert decided.success and decided.solver == "highs" and decided.detail.startswith("PIQP stopped")
    assert "interior point: Optimization terminated successfully" in decided.detail
    cost, equalities, rhs_eq, rows, rhs_ub, bounds = certificate._lp(shape, params)
    simplex = linprog(cost, A_ub=rows, b_ub=rhs_ub, A_eq=equalities, b_eq=rhs_eq, bounds=bounds, method="highs-ds",
                      options={"presolve": False, "time_limit": 60.0})
    assert simplex.status == 0
    assert decided.total_violation_m == pytest.approx(simplex.fun, abs=1e-5)
    result = core.solve(scenario)
    assert result.status == "infeasible" and result.violations
