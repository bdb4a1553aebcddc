"""The inverse game: recovering (omega, rho) from observed equilibria, with the paper's Adam and with `auto`."""

import copy
import dataclasses

import numpy as np
import pytest
from pydantic import ValidationError

import core
import core.inverse.learn
import core.inverse.problem
from core.errors import ForwardSolveError, InvalidModelError
from core.forward.pipeline import solve_game
from core.inverse.optimizers import levenberg_marquardt
from core.inverse.problem import Evaluation, InverseProblem
from core.inverse.sensitivity import DEGENERACY_LEVEL
from core.model.scenario import as_scenario, game_parameters, game_shape
from schemas import LearnRequest
from tests.builders import observation_of, paper_scenario, reference_scenario, with_hyperplanes

PAPER_TRUTH = (0.015, 30.0)
PAPER_GUESS = (0.008, 10.0)
REFERENCE_TRUTH = (0.015, 20.0)
# Issue 3's acceptance thresholds.
OMEGA_TOLERANCE = 1e-4  # rad/s
RHO_TOLERANCE_M = 0.5
# The reference code's experiment (K=15, dt=10 s): what each method reaches from the guess there.
# `auto` fits the noiseless data exactly (measured |d omega| ~1e-11 rad/s, |d rho| ~6e-8 m): held to an
# exact fit's accuracy with a wide margin. Adam, the paper's Algorithm 1 with the reference learning
# rates, stops after its 100 steps at (0.014895, 20.64) (README: (0.01490, 20.6)), errors 1.05e-4 and
# 0.64 m: held to about twice those. The guess is 0.007 rad/s and 10 m from the truth, so neither
# bound can pass if the parameters do not move.
REFERENCE_TOLERANCES = {"auto": (1e-6, 1e-3), "adam": (2.5e-4, 1.5)}


def paper_request(observation: dict | None = None, **learn) -> dict:
    truth = paper_scenario()
    return {
        "scenario": with_hyperplanes(truth, *PAPER_GUESS),
        "observation": observation if observation is not None else observation_of(truth),
        "learn": learn,
    }


def learned(result) -> tuple[float, float]:
    plane = result.hyperplanes[0]
    return plane.rotation_rate_rad_s, plane.koz_radius_m


def assert_recovers(result, truth=PAPER_TRUTH, omega_tol=OMEGA_TOLERANCE, rho_tol=RHO_TOLERANCE_M):
    omega, rho = learned(result)
    assert abs(omega - truth[0]) <= omega_tol, (omega, rho, result.message)
    assert abs(rho - truth[1]) <= rho_tol, (omega, rho, result.message)


@pytest.fixture(scope="module")
def paper_auto():
    return core.learn(paper_request())


def test_auto_recovers_the_paper_parameters_from_the_papers_guess(paper_auto):
    assert paper_auto.status == "converged", paper_auto.message
    assert_recovers(paper_auto)
    assert paper_auto.fit_rms_m < 1e-3
    assert paper_auto.loss_history[-1] < 1e-6 * paper_auto.loss_history[0]


def test_auto_result_carries_intervals_trajectory_and_diagnostics(paper_auto):
    plane = paper_auto.hyperplanes[0]
    omega, rho = learned(paper_auto)
    assert plane.rotation_rate_ci95[0] <= omega <= plane.rotation_rate_ci95[1]
    assert plane.koz_radius_ci95[0] <= rho <= plane.koz_radius_ci95[1]
    assert paper_auto.trajectory.status == "solved"
    assert paper_auto.trajectory.hyperplanes[0].koz_radius_m == pytest.approx(rho)
    # An exact fit at the truth: every binding row has a clearly nonzero multiplier.
    assert paper_auto.diagnostics.degenerate_rows == 0
    assert paper_auto.initial_state is None


def test_auto_reports_the_fit_with_likelihood_ratio_intervals_that_hold_the_aliases():
    """sigma 5, noise-study seed 10: the least-squares fit is an alias (omega 0.0160, rho 24.7, where
    the plane binds at two steps). `auto` reports the fit itself (maximum likelihood), with
    likelihood-ratio intervals along the valley, which reach over its other minima and so hold the truth too."""
    result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=5.0, seed=10)))
    omega, rho = learned(result)
    plane = result.hyperplanes[0]
    assert result.loss_history[-1] == min(result.loss_history)  # the fit, not a mean away from it
    assert abs(omega - 0.016) < 2e-4, (omega, rho, result.message)
    assert result.diagnostics.interval_method == "likelihood_ratio"
    assert plane.rotation_rate_ci95[0] <= PAPER_TRUTH[0] <= plane.rotation_rate_ci95[1]
    assert plane.koz_radius_ci95[0] <= PAPER_TRUTH[1] <= plane.koz_radius_ci95[1]
    assert plane.rotation_rate_ci95[0] <= omega <= plane.rotation_rate_ci95[1]


def test_adam_runs_the_papers_algorithm_and_lowers_the_loss():
    result = core.learn(paper_request(method="adam", max_iterations=30))  # the paper's 30 gradient steps
    # 30 steps from the guess do not fit noiseless data: far above their noise floor, so no interval.
    assert result.status == "poor_fit", result.message
    assert result.hyperplanes[0].rotation_rate_ci95 is None
    assert result.iterations == 30 and len(result.loss_history) == 31
    assert result.loss_history[-1] < 0.5 * result.loss_history[0]
    assert learned(result) != PAPER_GUESS


@pytest.mark.parametrize("method", ["adam", "auto"])
def test_reference_codes_experiment(method):
    """InverseHyperplanes.jl's test: K=15, dt=10 s, running cost w=10, truth (0.015, 20), guess (0.008, 10)."""
    truth = reference_scenario(2)
    request = {"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth),
               "learn": {"method": method}}
    result = core.learn(request)
    omega, rho = learned(result)
    # It moved: most of the way from the guess towards the truth, in both parameters.
    for value, guess, true in ((omega, PAPER_GUESS[0], REFERENCE_TRUTH[0]), (rho, PAPER_GUESS[1], REFERENCE_TRUTH[1])):
        assert (value - guess) / (true - guess) > 0.9, (method, omega, rho, result.message)
    assert_recovers(result, REFERENCE_TRUTH, *REFERENCE_TOLERANCES[method])
    if method == "auto":
        assert result.status == "converged" and result.fit_rms_m < 1e-3, (result.status, result.fit_rms_m, result.message)


def test_positions_only_observations_recover():
    result = core.learn(paper_request(observation_of(paper_scenario(), velocities=False)))
    assert_recovers(result)


def test_masked_steps_recover():
    observation = observation_of(paper_scenario(), missing_steps=tuple(range(0, 45, 3)))
    observation["robots"][1]["velocities_m_s"] = None  # and one robot without any velocity
    result = core.learn(paper_request(observation))
    assert_recovers(result)


def _shifted_starts(scenario: dict) -> dict:
    second = copy.deepcopy(scenario)
    second["robots"][0]["position_m"] = [20.0, 100.0]
    second["robots"][1]["position_m"] = [-100.0, -20.0]
    return second


def test_two_demonstrations_share_parameters_better_than_either_alone():
    """Noisy data (sigma 3, full state): the joint fit's Cramér–Rao sds and intervals are tighter than
    either single fit's (the Fisher informations add), and the joint estimate is within its intervals."""
    first, second = paper_scenario(), _shifted_starts(paper_scenario())
    demo = lambda truth, seed: {"scenario": with_hyperplanes(truth, *PAPER_GUESS),
                                "observation": observation_of(truth, noise_m=3.0, seed=seed)}
    a, b = demo(first, 1), demo(second, 101)
    alone = [core.learn(a), core.learn(b)]
    joint = core.learn({"demonstrations": [a, b]})
    width = lambda r: r.hyperplanes[0].rotation_rate_ci95[1] - r.hyperplanes[0].rotation_rate_ci95[0]
    bound = lambda r: r.hyperplanes[0].rotation_rate_crb_sd_rad_s
    assert bound(joint) < min(bound(r) for r in alone)
    assert width(joint) < min(width(r) for r in alone)
    plane = joint.hyperplanes[0]
    assert plane.rotation_rate_ci95[0] <= PAPER_TRUTH[0] <= plane.rotation_rate_ci95[1]
    assert len(joint.hyperplanes) == 1  # the couple (r1, r2) is matched by ids across demonstrations


def test_shared_learns_one_pair_for_every_couple():
    truth = reference_scenario(3)
    request = {"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth),
               "learn": {"shared": True}}
    result = core.learn(request)
    assert len(result.hyperplanes) == 3
    assert len({(p.rotation_rate_rad_s, p.koz_radius_m) for p in result.hyperplanes}) == 1
    assert_recovers(result, REFERENCE_TRUTH)


def test_initial_state_is_learnable():
    """x_0 is hidden (step 0 missing) and the scenario's x_0 is wrong by metres: it is learned with omega, rho."""
    truth = paper_scenario()
    guess = with_hyperplanes(truth, *PAPER_TRUTH)
    guess["robots"][0]["position_m"] = [3.0, 97.0]
    observation = observation_of(truth, missing_steps=(0,))
    result = core.learn({"scenario": guess, "observation": observation,
                         "learn": {"parameters": ["rotation_rate", "koz_radius", "initial_state"]}})
    assert result.initial_state["r1"]["position_m"] == pytest.approx([0.0, 100.0], abs=1e-2)
    assert result.initial_state["r2"]["velocity_m_s"] == pytest.approx([0.0, 0.0], abs=1e-4)
    assert_recovers(result)


def test_a_noisy_learn_of_the_initial_state_gives_omega_and_rho_their_intervals_and_names_no_blind_state():
    truth = paper_scenario()
    observation = observation_of(truth, noise_m=1.0, seed=31)
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_TRUTH), "observation": observation,
                         "learn": {"parameters": ["rotation_rate", "koz_radius", "initial_state"]}})
    assert result.diagnostics.interval_method == "likelihood_ratio"
    plane = result.hyperplanes[0]
    assert plane.rotation_rate_ci95 is not None and plane.koz_radius_ci95 is not None
    assert plane.rotation_rate_ci95[0] < plane.rotation_rate_rad_s < plane.rotation_rate_ci95[1]
    assert "no interval for" not in result.message


def test_progress_is_reported_and_cancel_stops():
    seen = []
    core.learn(paper_request(), progress=lambda fraction, message: seen.append((fraction, message)))
    assert seen and all(0.0 <= f <= 1.0 for f, _ in seen)
    noisy = []
    core.learn(paper_request(observation_of(paper_scenario(), noise_m=5.0, seed=10)),
               progress=lambda fraction, message: noisy.append(fraction))
    assert len(noisy) >= 3 and noisy == sorted(noisy), "progress never goes backwards"
    cancelled = core.learn(paper_request(), cancel=lambda: True)
    assert cancelled.status == "failed" and "cancelled" in cancelled.message


def test_an_unsolvable_initial_guess_fails_without_a_gradient():
    request = paper_request()
    request["scenario"]["hyperplanes"][0]["koz_radius_m"] = 500.0
    with pytest.raises(InvalidModelError, match="initial guess cannot be solved, so there is no gradient"):
        core.learn(request)


def _error_locations(request: dict) -> list[tuple]:
    with pytest.raises(ValidationError) as caught:
        core.learn(request)
    return [error["loc"] for error in caught.value.errors()]


def test_bad_input_names_the_field():
    grid = paper_request()
    grid["observation"]["times_s"] = grid["observation"]["times_s"][:-1]
    assert ("observation", "times_s") in _error_locations(grid)

    unknown = paper_request()
    unknown["observation"]["robots"][1]["id"] = "r9"
    assert ("observation", "robots", 1, "id") in _error_locations(unknown)

    empty = paper_request()
    for robot in empty["observation"]["robots"]:
        robot["positions_m"] = [None] * len(robot["positions_m"])
        robot["velocities_m_s"] = None
    assert ("observation", "robots") in _error_locations(empty)

    couple = paper_request(couples=[["r2", "r1"]])
    assert ("learn", "couples", 0) in _error_locations(couple)

    rate = paper_request(method="adam", learning_rates={"omega": 1e-3})
    assert ("learn", "learning_rates", "omega") in _error_locations(rate)


def test_forward_solves_counts_every_forward_solve(monkeypatch):
    """diagnostics.forward_solves is the number of games actually solved (by the interior point, or
    from an active set guessed from a nearby solution), and `auto` stays cheap."""
    calls = []
    for name in ("solve_with_sensitivity", "solved_equilibrium"):
        real = getattr(core.inverse.problem, name)
        monkeypatch.setattr(core.inverse.problem, name,
                            lambda *a, _real=real, **k: calls.append(1) or _real(*a, **k))
    guessed = core.inverse.problem.sensitivity_from_active_set
    monkeypatch.setattr(core.inverse.problem, "sensitivity_from_active_set",
                        lambda *a, **k: (found := guessed(*a, **k)) is not None and calls.append(1) or found)
    result = core.learn(paper_request())
    assert result.diagnostics.forward_solves == len(calls)
    assert result.iterations + 1 <= result.diagnostics.forward_solves <= 60


DISTINCT_RATES = (0.01, 0.02, 0.012)  # per couple (r1,r2), (r1,r3), (r2,r3)


def _distinct_rates_truth() -> dict:
    truth = reference_scenario(3)
    for plane, rate in zip(truth["hyperplanes"], DISTINCT_RATES, strict=True):
        plane["rotation_rate_rad_s"] = rate
    return truth


def test_auto_recovers_a_distinct_rate_per_couple():
    """Three couples with different omegas: the global phase scans each couple's own contact curve.
    (r1, r2) never binds at the truth (checked), so its (omega, rho) are not determined: no interval."""
    truth = _distinct_rates_truth()
    binding = {(h.ego, h.obstacle): h.active_steps for h in core.solve(truth).hyperplanes}
    assert binding[("r1", "r2")] == [] and binding[("r1", "r3")] and binding[("r2", "r3")]
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth)})
    assert result.status == "converged", result.message
    assert result.fit_rms_m < 1e-3
    planes = {(p.ego, p.obstacle): p for p in result.hyperplanes}
    for couple, rate in ((("r1", "r3"), 0.02), (("r2", "r3"), 0.012)):
        assert abs(planes[couple].rotation_rate_rad_s - rate) < 1e-5, (couple, planes[couple], result.message)
        assert abs(planes[couple].koz_radius_m - 20.0) < 1e-2, (couple, planes[couple])
    assert planes[("r1", "r2")].rotation_rate_ci95 is None and planes[("r1", "r2")].koz_radius_ci95 is None


def test_an_inexact_fit_of_noiseless_data_is_not_reported_converged(monkeypatch):
    """Without the global phase, LM from the guess stalls in a local minimum of noiseless data."""
    monkeypatch.setattr(core.inverse.learn, "scan_start", lambda problem, theta, loss, **widened: [(loss, theta)])
    truth = _distinct_rates_truth()
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth)})
    assert result.fit_rms_m > 0.1  # the stall this test is about
    assert result.status == "poor_fit", result.message
    assert "far above the noise floor" in result.message and "RMS" in result.message
    assert result.diagnostics.noise.fit_p_value < 1e-3
    assert all(p.rotation_rate_ci95 is None and p.koz_radius_ci95 is None for p in result.hyperplanes)


def test_a_radius_the_data_cannot_determine_gets_no_interval():
    """Learning only rho on the 3-robot reference set-up: (r1, r2) never binds, so its rho has no interval."""
    truth = reference_scenario(3)
    binding = {(h.ego, h.obstacle): h.active_steps for h in core.solve(truth).hyperplanes}
    assert binding[("r1", "r2")] == [] and binding[("r1", "r3")] and binding[("r2", "r3")]
    result = core.learn({"scenario": with_hyperplanes(truth, 0.015, 10.0), "observation": observation_of(truth),
                         "learn": {"parameters": ["koz_radius"]}})
    planes = {(p.ego, p.obstacle): p for p in result.hyperplanes}
    assert planes[("r1", "r2")].koz_radius_ci95 is None
    assert "no interval for koz_radius of ('r1', 'r2')" in result.message
    for couple in (("r1", "r3"), ("r2", "r3")):
        low, high = planes[couple].koz_radius_ci95
        assert low <= 20.0 + 1e-3 and high >= 20.0 - 1e-3 and high > low
    # The (r1, r2) plane sits on its contact radius: rho is as large as the data allow, so the plane
    # touches the trajectory without pushing it (a zero multiplier). Such rows are what
    # degenerate_rows counts; recount them from the learned equilibrium's own margins and multipliers.
    learned_scenario = with_hyperplanes(truth, 0.015, 10.0)
    for plane in learned_scenario["hyperplanes"]:
        plane["koz_radius_m"] = planes[(plane["ego"], plane["obstacle"])].koz_radius_m
    degenerate = weakly_active_rows(learned_scenario)
    assert result.diagnostics.degenerate_rows == len(degenerate), degenerate
    assert degenerate and {row[:2] for row in degenerate} == {("hyperplane", ("r1", "r2"))}, degenerate
    contact = contact_radius(observation_of(truth), truth, ("r1", "r2"))
    assert planes[("r1", "r2")].koz_radius_m == pytest.approx(contact, abs=1e-4)


def _normals(scenario: dict, ego: str, obstacle: str) -> np.ndarray:
    """(K, 2) n_k for k = 1..K: angle alpha + omega k dt, alpha from the initial planar offset ego - obstacle."""
    start = {r["id"]: np.array(r["position_m"][:2], dtype=float) for r in scenario["robots"]}
    plane = next(h for h in scenario["hyperplanes"] if (h["ego"], h["obstacle"]) == (ego, obstacle))
    offset = start[ego] - start[obstacle]
    angles = np.arctan2(offset[1], offset[0]) + plane["rotation_rate_rad_s"] * scenario["dt_s"] * np.arange(1, scenario["steps"] + 1)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def contact_radius(observation: dict, scenario: dict, couple: tuple[str, str]) -> float:
    """The largest rho the observed trajectory satisfies for `couple`: min over k of n_k . (p_ego - p_obs)."""
    track = {r["id"]: np.array(r["positions_m"], dtype=float)[1:, :2] for r in observation["robots"]}
    return float(np.min(np.sum(_normals(scenario, *couple) * (track[couple[0]] - track[couple[1]]), axis=1)))


def weakly_active_rows(scenario: dict, level: float = DEGENERACY_LEVEL, clearance: float = 5.0) -> list[tuple]:
    """Inequality rows of the scenario's equilibrium that bind with a near-zero multiplier.

    sensitivity.py's definition: a row is degenerate when its gap, over the problem's length (or
    thrust) scale, and its multiplier, over the largest multiplier, are both below DEGENERACY_LEVEL.
    Recomputed here from the trajectory (margins from n_k, thrust gaps from u_max) and the
    equilibrium's multipliers. No row may sit within a factor `clearance` of the level, so the count
    does not depend on which interior-point iterate or which scale convention was used.
    """
    parsed = as_scenario(scenario)
    shape, params = game_shape(parsed), game_parameters(parsed)
    equilibrium = solve_game(shape, params).equilibrium
    assert equilibrium is not None
    ids = [r["id"] for r in scenario["robots"]]
    states, controls, d = equilibrium.states, equilibrium.controls, shape.dims
    goals = np.concatenate([params.goals, np.zeros_like(params.goals)], axis=1)
    length = max(float(np.abs(states[:, 1:] - goals[:, None]).max()), float(np.abs(controls).max()), 1.0)
    multiplier = max(float(equilibrium.hyperplane_multipliers.max(initial=0.0)),
                     float(np.abs(equilibrium.thrust_multipliers).max(initial=0.0)))
    rows = []  # (kind, which, step, normalized max(gap, multiplier))
    for c, plane in enumerate(scenario["hyperplanes"]):
        ego, obstacle = ids.index(plane["ego"]), ids.index(plane["obstacle"])
        margins = np.sum(_normals(scenario, plane["ego"], plane["obstacle"]) * (states[ego, 1:, :2] - states[obstacle, 1:, :2]), axis=1) - plane["koz_radius_m"]
        for k in range(shape.steps):
            weight = max(abs(margins[k]) / length, equilibrium.hyperplane_multipliers[c, k] / multiplier)
            rows.append(("hyperplane", (plane["ego"], plane["obstacle"]), k + 1, weight))
    for i, robot in enumerate(ids):
        gaps = params.max_thrust[i] - np.abs(controls[i])
        for k in range(shape.steps):
            for axis in range(d):
                weight = max(gaps[k, axis] / float(params.max_thrust.max()), abs(equilibrium.thrust_multipliers[i, k, axis]) / multiplier)
                rows.append(("thrust", robot, (k, axis), weight))
    ambiguous = [row for row in rows if level / clearance <= row[3] <= level * clearance]
    assert not ambiguous, f"rows too close to the degeneracy level to classify: {ambiguous}"
    return [row for row in rows if row[3] < level]


def test_an_unsettled_active_set_is_a_failed_forward_solve(monkeypatch):
    real = core.inverse.problem.solve_with_sensitivity

    def unsettled(*args, **kwargs):
        equilibrium, sens = real(*args, **kwargs)
        return equilibrium, dataclasses.replace(sens, confirmed=False)

    monkeypatch.setattr(core.inverse.problem, "solve_with_sensitivity", unsettled)
    request = LearnRequest.model_validate(paper_request())
    problem = InverseProblem(request.all_demonstrations(), request.learn)
    with pytest.raises(ForwardSolveError, match="did not settle"):
        problem.evaluate(problem.theta0)
    with pytest.raises(InvalidModelError, match="did not settle"):
        core.learn(paper_request())


class _LinearProblem:
    """r(theta) = [theta - 1, offset]: a one-parameter least-squares problem for the optimizer alone."""

    scales = np.array([1.0])

    def __init__(self, offset: float) -> None:
        self.offset = offset

    def project(self, theta):
        return np.array(theta, dtype=float)

    def evaluate(self, theta):
        theta = np.array(theta, dtype=float)
        return Evaluation(theta=theta, residual=np.array([theta[0] - 1.0, self.offset]),
                          jacobian=np.array([[1.0], [0.0]]), states=[])


def test_lm_names_the_stop_test_that_fired():
    # A big constant residual: the first step is whole (relative size 1) but cuts the loss by ~1e-14.
    problem = _LinearProblem(offset=1e7)
    trace = levenberg_marquardt(problem, problem.evaluate([0.0]), max_iterations=10, tolerance=1e-6)
    assert trace.status == "converged"
    assert "loss reduction" in trace.message and "relative step" not in trace.message, trace.message
    # No constant residual: the loss keeps falling by large factors until the step is tiny.
    problem = _LinearProblem(offset=0.0)
    trace = levenberg_marquardt(problem, problem.evaluate([0.0]), max_iterations=50, tolerance=1e-6)
    assert "relative step" in trace.message and "loss reduction" not in trace.message, trace.message


def test_duplicate_robot_ids_in_an_observation_are_rejected():
    request = paper_request()
    robots = request["observation"]["robots"]
    robots.append(copy.deepcopy(robots[0]))  # r1 again, at index 2
    with pytest.raises(ValidationError) as caught:
        core.learn(request)
    errors = [e for e in caught.value.errors() if e["loc"] == ("observation", "robots", 2, "id")]
    assert errors and "observation.robots[0]" in errors[0]["msg"], caught.value.errors()


def test_an_observation_of_step_zero_only_is_rejected():
    request = paper_request()
    for robot in request["observation"]["robots"]:
        for field in ("positions_m", "velocities_m_s"):
            robot[field] = [robot[field][0]] + [None] * (len(robot[field]) - 1)
    assert ("observation", "robots") in _error_locations(request)


def test_adam_takes_separate_rates_for_initial_positions_and_velocities():
    """A vanishing velocity rate leaves x_0's velocities at the guess while the positions move at theirs."""
    truth = paper_scenario()
    guess = with_hyperplanes(truth, *PAPER_TRUTH)
    guess["robots"][0]["position_m"] = [2.0, 98.0]
    guess["robots"][0]["velocity_m_s"] = [0.01, -0.01]
    observation = observation_of(truth, missing_steps=(0,))
    result = core.learn({"scenario": guess, "observation": observation,
                         "learn": {"method": "adam", "max_iterations": 5, "parameters": ["initial_state"],
                                   "learning_rates": {"initial_position": 0.5, "initial_velocity": 1e-12}}})
    r1 = result.initial_state["r1"]
    assert r1["velocity_m_s"] == pytest.approx([0.01, -0.01], abs=1e-9)
    assert abs(r1["position_m"][0] - 2.0) > 0.1 and abs(r1["position_m"][1] - 98.0) > 0.1


def test_initial_state_learned_from_noisy_data_does_not_start_from_the_noisy_velocities():
    """sigma 5 on every component: the first observed row's velocities are 5 m/s off. Started from them,
    the game at the start was unsolvable and the learn failed; x_0's velocity guess is now the request's
    (here zero), and the learn ends with omega within a few of its reported sds (x_0 free costs accuracy)."""
    truth = paper_scenario()
    observation = observation_of(truth, noise_m=5.0, seed=11)
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation,
                         "learn": {"parameters": ["rotation_rate", "koz_radius", "initial_state"]}})
    assert result.status in ("converged", "max_iterations"), result.message
    plane = result.hyperplanes[0]
    assert abs(plane.rotation_rate_rad_s - PAPER_TRUTH[0]) < 5 * plane.rotation_rate_crb_sd_rad_s
    for robot in result.initial_state.values():
        assert max(abs(v) for v in robot["velocity_m_s"]) < 1.0  # not the 5 m/s noise of the first row


def test_evaluations_guessed_from_earlier_ones_equal_fresh_ones():
    """A problem predicts each equilibrium's active set from the nearest earlier one (no interior
    point when it settles); along an LM-like walk its residuals and Jacobians must be those of a
    problem that solves every point from scratch."""
    request = LearnRequest.model_validate(paper_request(observation_of(paper_scenario(), noise_m=5.0, seed=11)))
    walking = InverseProblem(request.all_demonstrations(), request.learn)
    rng = np.random.default_rng(3)
    theta = np.array(PAPER_TRUTH)
    for _ in range(12):
        theta = theta + rng.normal(0.0, [2e-4, 0.4])
        fresh = InverseProblem(request.all_demonstrations(), request.learn).evaluate(theta)
        walked = walking.evaluate(theta)
        assert walked.active_sets == fresh.active_sets
        assert np.abs(walked.residual - fresh.residual).max() <= 1e-8 * np.abs(fresh.residual).max()
        assert np.abs(walked.jacobian - fresh.jacobian).max() <= 1e-8 * np.abs(fresh.jacobian).max()
    assert walking.interior_point_solves < walking.forward_solves / 2, "the guesses should spare most interior-point solves"


def test_a_scanned_point_is_differentiated_without_a_second_solve():
    request = LearnRequest.model_validate(paper_request(observation_of(paper_scenario(), noise_m=2.0, seed=5)))
    problem = InverseProblem(request.all_demonstrations(), request.learn)
    theta = np.array([0.0132, 27.0])
    scanned = problem.evaluate(theta, jacobian=False)
    differentiated = problem.evaluate(theta)
    assert problem.interior_point_solves == problem.forward_solves == 1
    fresh = InverseProblem(request.all_demonstrations(), request.learn).evaluate(theta)
    assert np.abs(differentiated.jacobian - fresh.jacobian).max() <= 1e-8 * np.abs(fresh.jacobian).max()
    # The scan's states are the interior point's (~1e-5 m), the differentiated ones the settled active set's.
    assert np.abs(scanned.residual - differentiated.residual).max() <= 1e-3
