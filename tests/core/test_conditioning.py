"""The rounding floor of stationarity (core/forward/conditioning.py), checked against the exact condition
number of a robot's cost in its thrusts, and the answers it lets through (by the check, or above its cap
by a second solver's agreement, core/forward/confirmation.py) against the closed-form optimum."""

import dataclasses

import numpy as np
import pytest

import core
from benchmarks.naive_opti import solve_with_opti
from core.errors import ForwardSolveError, SolverFaultError
from core.forward.acceptance import ACCEPTANCE_TOLERANCE, KKTReport
from core.forward.conditioning import FLOOR_SPREAD, MAX_STATIONARITY_FLOOR, goal_conditioning, rounding_floors
from core.forward.confirmation import AGREEMENT_TOLERANCE, agreement
from core.forward.pipeline import solve_game
from core.forward.solution import QPSolution, QPStatus
from core.inverse.sensitivity import equilibrium_sensitivity
from core.model.scenario import as_scenario, game_parameters, game_shape
from tests.builders import opposite_goals_scenario, paper_scenario, reference_scenario


def _free_paper(**changes) -> dict:
    """The paper scenario without its hyperplane: each robot's own box-constrained LQ problem."""
    scenario = paper_scenario()
    scenario.update(changes)
    scenario["hyperplanes"] = []
    return scenario


def _condensed(scenario: dict, robot: int):
    """Robot's cost in its thrusts u (stacked by step): Phi maps u to the positions its goal cost reads,
    built column by column from unit thrusts pushed through the dynamics; the cost's Hessian is
    2 control_weight I + 2 goal_weight Phi'Phi, with b the positions' miss when it coasts."""
    checked = as_scenario(scenario)
    shape, params = game_shape(checked), game_parameters(checked)
    a, b, d, steps = params.state_matrix, params.input_matrices[robot], shape.dims, shape.steps
    read = range(1, steps + 1) if shape.goal_cost == "running" else [steps]
    phi = np.zeros((len(read) * d, steps * d))
    for column in range(steps * d):
        u = np.zeros(steps * d)
        u[column] = 1.0
        x, row = np.zeros(2 * d), 0
        for k in range(steps):
            x = a @ x + b @ u[k * d:(k + 1) * d]
            if k + 1 in read:
                phi[row:row + d, column] = x[:d]
                row += d
    x, coast = params.initial_states[robot].copy(), []
    for k in range(steps):
        x = a @ x
        if k + 1 in read:
            coast.append(x[:d] - params.goals[robot])
    return shape, params, phi, np.concatenate(coast)


@pytest.mark.parametrize("scenario", [paper_scenario(), _free_paper(dt_s=100.0), _free_paper(steps=300),
                                      reference_scenario(6)], ids=["paper", "dt-100", "K-300", "reference-running"])
def test_the_bound_holds_the_exact_curvature_ratio_within_the_rank(scenario):
    shape, params, phi, _ = _condensed(scenario, 0)
    weight, thrust = params.goal_weight[0], params.control_weight[0]
    hessian = 2 * thrust * np.eye(phi.shape[1]) + 2 * weight * phi.T @ phi
    exact = np.linalg.eigvalsh(hessian).max() / (2 * thrust)
    bound = goal_conditioning(shape, params)[0]
    # The Frobenius norm bounds the largest singular value from above by at most the rank.
    assert exact * (1 - 1e-6) <= bound <= np.linalg.matrix_rank(phi) * exact
    if shape.goal_cost == "terminal":  # Phi'Phi is singular: the ratio is the condition number itself
        # (to 1%: at a ratio of 4e13 numpy reads the smallest singular value only that closely)
        assert np.linalg.cond(hessian) == pytest.approx(exact, rel=1e-2)


def test_a_long_step_plan_is_accepted_at_its_floor_and_is_the_closed_form_optimum():
    """dt 100 s without a plane: the goal is met to ~1e-10 m, and rounding alone reads robot r1's
    stationarity at ~4e-3 of its terms (the paper's set-up: 4e-9). The answer passes by that floor,
    says so, and is the optimum of the unconstrained LQ problem (no thrust saturates)."""
    scenario = _free_paper(dt_s=100.0)
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.kkt_residual > ACCEPTANCE_TOLERANCE  # the floor, not the tolerance, passed it
    assert any("robot r1: stationarity" in note and "rounding floor" in note for note in result.diagnostics.notes)
    for robot, answer in enumerate(result.robots):
        _, params, phi, coast = _condensed(scenario, robot)
        assert np.abs(answer.thrust_n).max() < 0.5 * params.max_thrust[robot]
        weight, thrust = params.goal_weight[robot], params.control_weight[robot]
        optimum = _closed_form_thrusts(scenario, robot)
        thrusts = np.asarray(answer.thrust_n).ravel()
        assert np.abs(thrusts - optimum).max() <= 1e-6 * np.abs(optimum).max()
        cost = weight * np.sum((phi @ thrusts + coast) ** 2) + thrust * np.sum(thrusts**2)
        best = weight * np.sum((phi @ optimum + coast) ** 2) + thrust * np.sum(optimum**2)
        assert cost == pytest.approx(best, rel=1e-9)


def _closed_form_thrusts(scenario: dict, robot: int) -> np.ndarray:
    """min w |Phi u + coast|^2 + r |u|^2 as a least-squares problem, solved by SVD (backward stable)."""
    _, params, phi, coast = _condensed(scenario, robot)
    weight, thrust = params.goal_weight[robot], params.control_weight[robot]
    stacked = np.vstack([np.sqrt(weight) * phi, np.sqrt(thrust) * np.eye(phi.shape[1])])
    target = np.concatenate([-np.sqrt(weight) * coast, np.zeros(phi.shape[1])])
    return np.linalg.lstsq(stacked, target, rcond=None)[0]


def test_a_floor_beyond_the_cap_is_accepted_only_where_a_second_solver_family_gives_the_same_plan():
    """dt 400 s: rounding alone reads stationarity ~0.7 of its terms, far above the 1e-3 the check alone
    accepts, so the check cannot tell the optimum from a plan near it (PIQP's answer there passes every
    other residual and is 760 m off). The Riccati answer is accepted because IPOPT, from zero, gives the
    same plan; it says so, and it is the closed-form optimum."""
    scenario = _free_paper(dt_s=400.0)
    checked = as_scenario(scenario)
    kappa = goal_conditioning(game_shape(checked), game_parameters(checked))
    assert kappa.max() * np.finfo(float).eps / 2 > MAX_STATIONARITY_FLOOR
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm"
    assert "confirmed by ipopt-fallback" in result.message
    assert result.diagnostics.kkt_residual > MAX_STATIONARITY_FLOOR  # neither the tolerance nor the capped floor passed it
    assert any(note.startswith("robot r1:") and "accepted because ipopt-fallback gives the same plan" in note
               for note in result.diagnostics.notes)
    for robot, answer in enumerate(result.robots):
        optimum = _closed_form_thrusts(scenario, robot)
        assert np.abs(np.asarray(answer.thrust_n).ravel() - optimum).max() <= 1e-6 * np.abs(optimum).max()


def test_a_long_step_plan_with_its_plane_is_confirmed_by_ipopt_held_to_complementarity():
    """dt 600 s with the plane turning the paper's 0.075 rad a step: its multipliers are ~1e-9, where
    IPOPT's unscaled complementarity default (1e-4) stopped it 1.4 m from the Riccati plan, so nothing
    confirmed it. Held to its scaled tolerance, IPOPT gives the Riccati plan."""
    scenario = paper_scenario()
    scenario.update(dt_s=600.0)
    scenario["hyperplanes"][0]["rotation_rate_rad_s"] = 0.075 / 600.0
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm" and "confirmed by ipopt-fallback" in result.message
    assert result.hyperplanes[0].min_margin_m >= -ACCEPTANCE_TOLERANCE and result.hyperplanes[0].active_steps


def _single_step_game() -> dict:
    """Found by random scenarios: three robots, one 215 s step, a terminal cost 1e8 times the thrusts'
    weight. Rounding reads stationarity at ~1.2e-3 of its terms, just above the cap; the Riccati interior
    point, stuck at that floor, used to run out of iterations and leave IPOPT's answer unconfirmed."""
    return opposite_goals_scenario(
        "single-step", 215.20334857143982, 1, "terminal", 748.6265365106614, 7.266133831034442e-06,
        [(4.707630184334306, [251.0648213368681, -40.23761938626278]),
         (3.920605745777749, [-41.537345122768066, 69.95669303925699]),
         (2.4550747090228384, [-47.937212425202546, -58.96740815233247])],
        [(0, 1, -0.03208841291778589, 15.24204793581897), (0, 2, -0.038461813920096205, 36.522384258087925),
         (1, 2, -0.002516723177197998, 35.71703009230879)])


def _extended_precision_plan(scenario: dict, active: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """A single-step game's thrusts (N, d) and row multipliers with ``active`` rows binding, from its KKT
    system solved in extended precision (long double): min sum_r w |p_r - g_r|^2 + c |u_r|^2 subject to
    n_c.(p_ego - p_obs) = rho_c on the active rows, p_r = (A x0_r + B_r u_r) positions."""
    checked = as_scenario(scenario)
    shape, params = game_shape(checked), game_parameters(checked)
    wide = np.longdouble
    n, d = shape.n_robots, shape.dims
    a, b = params.state_matrix.astype(wide), params.input_matrices.astype(wide)
    coast = np.stack([(a @ params.initial_states[r].astype(wide))[:d] for r in range(n)])
    hessian = np.zeros((n * d, n * d), dtype=wide)
    gradient = np.zeros(n * d, dtype=wide)
    for r in range(n):
        push = b[r, :d, :]  # thrust to position over the step
        block = slice(r * d, (r + 1) * d)
        hessian[block, block] = 2 * wide(params.control_weight[r]) * np.eye(d, dtype=wide) + 2 * wide(params.goal_weight[r]) * push.T @ push
        gradient[block] = 2 * wide(params.goal_weight[r]) * push.T @ (coast[r] - params.goals[r].astype(wide))
    rows = np.zeros((len(active), n * d), dtype=wide)
    levels = np.zeros(len(active), dtype=wide)
    angles = params.initial_angles(shape) + params.rotation_rate * params.dt_s
    for i, c in enumerate(active):
        ego, obstacle = shape.couples[c]
        normal = np.array([np.cos(angles[c]), np.sin(angles[c])]).astype(wide)
        rows[i, ego * d:(ego + 1) * d] = normal @ b[ego, :d, :]
        rows[i, obstacle * d:(obstacle + 1) * d] = -normal @ b[obstacle, :d, :]
        levels[i] = wide(params.koz_radius[c]) - normal @ (coast[ego] - coast[obstacle])
    size = n * d + len(active)
    system = np.zeros((size, size), dtype=wide)
    system[:n * d, :n * d], system[:n * d, n * d:], system[n * d:, :n * d] = hessian, -rows.T, rows
    solution = _gauss_solve(system, np.concatenate([-gradient, levels]))
    return solution[:n * d].reshape(n, d), solution[n * d:]


def _gauss_solve(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Gaussian elimination with partial pivoting in the arrays' own precision (numpy's solver is double only)."""
    m, v = matrix.copy(), rhs.copy()
    size = v.size
    for col in range(size):
        pivot = col + int(np.argmax(np.abs(m[col:, col])))
        m[[col, pivot]], v[[col, pivot]] = m[[pivot, col]], v[[pivot, col]]
        for row in range(col + 1, size):
            factor = m[row, col] / m[col, col]
            m[row, col:] -= factor * m[col, col:]
            v[row] -= factor * v[col]
    x = np.zeros_like(v)
    for row in range(size - 1, -1, -1):
        x[row] = (v[row] - m[row, row + 1:] @ x[row + 1:]) / m[row, row]
    return x


def test_a_plan_stuck_at_its_floor_is_answered_and_confirmed():
    """The single-step game above: the Riccati kernel, whose stationarity cannot fall below its floor,
    answers its best iterate once it stops improving, and IPOPT from zero confirms it. The plan is the
    game's optimum solved in extended precision on the answer's active rows (multipliers positive, the
    other row and every thrust bound slack)."""
    scenario = _single_step_game()
    checked = as_scenario(scenario)
    floors = rounding_floors(game_shape(checked), game_parameters(checked))
    assert MAX_STATIONARITY_FLOOR < floors.max() < 2 * MAX_STATIONARITY_FLOOR
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm" and "confirmed by ipopt-fallback" in result.message
    active = [c for c, plane in enumerate(result.hyperplanes) if plane.active_steps]
    assert len(active) == 2
    thrusts, multipliers = _extended_precision_plan(scenario, active)
    assert (multipliers > 0).all()
    answer = np.array([robot.thrust_n[0] for robot in result.robots])
    assert np.abs(answer - thrusts.astype(float)).max() <= 1e-6 * np.abs(thrusts).max().astype(float)
    limits = np.array([robot["max_thrust_n"] for robot in scenario["robots"]])
    assert (np.abs(answer).max(axis=1) < limits).all()
    inactive = [c for c in range(3) if c not in active]
    assert all(result.hyperplanes[c].min_margin_m > 1e-3 for c in inactive)


def test_a_confirmed_plan_gives_no_gradient():
    """Learning differentiates through the KKT conditions, which rounding keeps from being checked on a
    confirmed plan: its sensitivities are refused, saying why, rather than computed from them."""
    scenario = paper_scenario()
    scenario.update(dt_s=600.0)
    scenario["hyperplanes"][0]["rotation_rate_rad_s"] = 0.075 / 600.0
    checked = as_scenario(scenario)
    shape, params = game_shape(checked), game_parameters(checked)
    outcome = solve_game(shape, params)
    assert outcome.confirmed_by == "ipopt-fallback" and outcome.equilibrium is not None
    with pytest.raises(ForwardSolveError, match="confirmed by a second solver"):
        equilibrium_sensitivity(outcome.equilibrium, slice(None))


def test_a_long_step_plan_with_the_papers_rotation_is_answered_by_the_square_root_sweep():
    """The same horizon with the paper's rotation rate (6 rad a step, sampled as -0.28): there a row's
    barrier weight reached 1.6e10 against a value Hessian of ~1e-5, rounding left M - g'g negative, and
    the classical sweep's gains blew up; the square-root sweep keeps P positive semidefinite and answers.
    Its objective is IPOPT's (the Opti formulation, exact bounds) to 1e-8."""
    scenario = paper_scenario()
    scenario.update(dt_s=400.0)
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm"
    objective, _, success = solve_with_opti(as_scenario(scenario), ipopt_options={"tol": 1e-12, "bound_relax_factor": 0.0})
    assert success and result.diagnostics.objective == pytest.approx(objective, rel=1e-8)
    # 6.0 rad a step is what the steps see as -0.28: the note says so.
    assert "couple r1-r2: its hyperplane turns rotation_rate_rad_s * dt_s = 6.00 rad a step, which the steps sample as -0.28" \
        in " ".join(result.diagnostics.notes)


def _beyond_double_precision() -> dict:
    """Found by random scenarios: two robots, 182 steps of 31 s, goal_weight / control_weight 2.7e8. Robot r1's
    goal curvature in its thrusts is 6e17 times the thrusts' own: rounding alone reads 66 times its thrust terms."""
    return opposite_goals_scenario(
        "beyond-double", 30.68272167646096, 182, "terminal", 291.1216736890401, 1.0702701391603932e-06,
        [(0.7047115302421932, [144.9397890091203, 9.08463480635339]),
         (1.4080645620066752, [-57.17343494512849, 7.85178106420402])],
        [(0, 1, -0.012654213954372343, 13.541189421058018)])


def test_a_plan_the_check_cannot_judge_is_refused_when_no_second_family_agrees():
    """Above: the Riccati interior point runs out of iterations, and IPOPT's answer from zero has no second
    opinion that agrees: 'failed', naming the robot, the floor and the remedy."""
    scenario = _beyond_double_precision()
    checked = as_scenario(scenario)
    kappa = goal_conditioning(game_shape(checked), game_parameters(checked))
    result = core.solve(scenario)
    assert result.status == "failed"
    assert "ipopt (cold) answered with KKT residual" in result.message
    assert f"robot r1's goal curvature in its thrusts is {kappa[0]:.1e}" in result.message
    assert "no second solver family confirmed a plan" in result.message
    assert "lower goal_weight or raise control_weight" in result.message
    assert len(result.message.encode()) <= 2048


class _Scripted:
    """A shape's solvers with each path's answer fixed: a real answer, or a stop."""

    def __init__(self, riccati, piqp, piqp_unscaled, ipopt_warm, ipopt_cold):
        self.answers = {"riccati": riccati, "piqp": piqp, "piqp-unscaled": piqp_unscaled,
                        "ipopt-warm": ipopt_warm, "ipopt-cold": ipopt_cold}
        self.asked: list[str] = []

    def _answer(self, path):
        self.asked.append(path)
        answer = self.answers[path]
        return dataclasses.replace(answer) if answer is not None else QPSolution(
            z=np.zeros(0), lam_a=np.zeros(0), lam_x=np.zeros(0), objective=float("nan"),
            status=QPStatus.MAX_ITERATIONS, solver=path, iterations=None, solve_ms=0.0)

    def solve_riccati(self, params, *, for_sensitivities=True):
        return self._answer("riccati")

    def solve_piqp(self, p, params, *, scaled=True):
        return self._answer("piqp" if scaled else "piqp-unscaled")

    def solve_ipopt(self, p, z_start=None):
        return self._answer("ipopt-warm" if z_start is not None else "ipopt-cold")


def test_only_an_independent_second_solver_confirms(monkeypatch):
    """dt 400 s without the plane, where the check alone cannot judge the Riccati plan: the same plan
    from PIQP scaled and raw (one family), or from IPOPT warm-started (at that plan), confirms nothing;
    from IPOPT started at zero it does."""
    import core.forward.pipeline as pipeline

    scenario = as_scenario(_free_paper(dt_s=400.0))
    shape, params = game_shape(scenario), game_parameters(scenario)
    plan = pipeline.solvers_for(shape).solve_riccati(params, for_sensitivities=False)
    assert pipeline.unpack(shape, params, plan).kkt.is_optimal_but_unresolvable()

    def run(**answers):
        scripted = _Scripted(**{"riccati": None, "piqp": None, "piqp_unscaled": None, "ipopt_warm": None,
                                "ipopt_cold": None, **answers})
        monkeypatch.setattr(pipeline, "solvers_for", lambda _shape: scripted)
        try:
            return pipeline.solve_game(shape, params, for_sensitivities=False), scripted.asked
        except SolverFaultError as fault:
            return fault, scripted.asked

    one_family, asked = run(piqp=plan, piqp_unscaled=plan)
    assert isinstance(one_family, SolverFaultError) and "piqp-unscaled, started on its own" not in " ".join(one_family.notes)
    warm, asked = run(riccati=plan, ipopt_warm=plan)
    assert isinstance(warm, SolverFaultError) and "ipopt-warm" in asked
    confirmed, _ = run(riccati=plan, ipopt_cold=plan)
    assert isinstance(confirmed, pipeline.Outcome)
    assert confirmed.path == "riccati-ipm" and confirmed.confirmed_by == "ipopt-fallback"


def test_two_plans_agree_only_within_the_tolerance():
    """Each kind (positions' motion from the start, velocities, thrusts) relative to the largest of its kind."""
    states, controls = np.zeros((2, 5, 4)), np.full((2, 4, 2), 0.02)
    states[..., :2] = 1e4 + np.linspace(0.0, 300.0, 5)[None, :, None]  # 10 km out, moving 300 m
    states[..., 2:] = 0.5
    assert agreement(states, controls, states, controls).holds
    for column, size in ((0, 300.0), (3, 0.5)):  # the tolerance scales with the motion, not with 10 km
        for fraction, holds in ((0.9 * AGREEMENT_TOLERANCE, True), (2 * AGREEMENT_TOLERANCE, False)):
            moved = states.copy()
            moved[1, 2, column] += fraction * size
            assert agreement(states, controls, moved, controls).holds is holds
    nudged = controls.copy()
    nudged[1, 3, 0] *= 1 + 2 * AGREEMENT_TOLERANCE
    match = agreement(states, controls, states, nudged)
    assert not match.holds and match.thrust_difference == pytest.approx(2 * AGREEMENT_TOLERANCE, rel=1e-3)
    broken = controls.copy()
    broken[0, 0, 0] = np.nan
    assert not agreement(states, controls, states, broken).holds


def _report(stationarity_by_robot, rounding_floors, primal=0.0, complementarity=0.0) -> KKTReport:
    by_robot = np.asarray(stationarity_by_robot, dtype=float)
    return KKTReport(stationarity=float(np.max(by_robot)), primal_infeasibility_m=primal, dual_infeasibility=0.0,
                     complementarity=complementarity, stationarity_by_robot=by_robot,
                     rounding_floors=np.asarray(rounding_floors, dtype=float))


def test_the_check_alone_accepts_up_to_the_capped_floor_and_leaves_the_rest_to_a_second_solver():
    tolerance = ACCEPTANCE_TOLERANCE
    assert _report([1e-7, 1e-7], [1e-9, 1e-9]).is_optimal()
    assert _report([4e-4, 1e-7], [4e-3, 4e-3]).is_optimal()  # within the cap of a floor above it
    assert not _report([4e-4, 1e-7], [1e-4, 1e-4]).is_optimal()  # beyond its own floor
    beyond = _report([5e-2, 1e-7], [0.7, 0.7])  # above the cap, within the floor
    assert not beyond.is_optimal() and beyond.is_optimal_but_unresolvable() and beyond.unresolvable_robots() == [0]
    # Within the floor's spread (a small multiple: rounding of many components), still a second solver's;
    # beyond it, nobody's.
    assert _report([0.9, 1e-7], [0.7, 0.7]).is_optimal_but_unresolvable()
    assert _report([1.2e-3, 1e-7], [5e-4, 5e-4]).is_optimal_but_unresolvable()  # a floor below the cap, a reading above
    assert not _report([FLOOR_SPREAD * 0.7 * 1.01, 1e-7], [0.7, 0.7]).is_optimal_but_unresolvable()
    assert not _report([4e-4, 1e-7], [1e-5, 1e-5]).is_optimal_but_unresolvable()  # the cap is not reached by the spread
    # Every other residual must hold, for the check alone and for a second solver.
    assert not _report([5e-2, 1e-7], [0.7, 0.7], primal=10 * tolerance).is_optimal_but_unresolvable()
    assert not _report([5e-2, 1e-7], [0.7, 0.7], complementarity=10 * tolerance).is_optimal_but_unresolvable()
    # A NaN passes nothing.
    for broken in (_report([np.nan, 1e-7], [0.7, 0.7]), _report([1e-7, 1e-7], [0.7, 0.7], primal=np.nan),
                   _report([5e-2, 1e-7], [np.nan, 0.7])):
        assert not broken.is_optimal() and not broken.is_optimal_but_unresolvable()


def test_well_conditioned_games_keep_the_plain_tolerance():
    """The paper's set-up is ~1e5 below any floor: its check is the plain 1e-6, and no note is added."""
    result = core.solve(paper_scenario())
    assert result.status == "solved" and result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE
    assert not any("rounding floor" in note for note in result.diagnostics.notes)
