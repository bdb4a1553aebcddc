"""The inverse game: recovering (omega, rho) from observed equilibria, with the paper's Adam and with `auto`."""

import copy

import pytest
from pydantic import ValidationError

import core
from tests.builders import observation_of, paper_scenario, reference_scenario, with_hyperplanes

PAPER_TRUTH = (0.015, 30.0)
PAPER_GUESS = (0.008, 10.0)
REFERENCE_TRUTH = (0.015, 20.0)
# Issue 3's acceptance thresholds.
OMEGA_TOLERANCE = 1e-4  # rad/s
RHO_TOLERANCE_M = 0.5
REFERENCE_OMEGA_TOLERANCE = 1e-2
REFERENCE_RHO_TOLERANCE_M = 5.0
# A sigma-5 fit: about the median |d omega| of `auto` at that noise (noise study), half the alias's.
NOISY_OMEGA_TOLERANCE = 5e-4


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
    assert paper_auto.diagnostics.forward_solves >= paper_auto.iterations
    assert paper_auto.diagnostics.degenerate_rows >= 0
    assert paper_auto.initial_state is None


def test_auto_averages_the_alias_fits_of_noisy_data():
    """sigma 5, noise-study seed 10: the least-squares fit is an alias (omega 0.0160, rho 24.7, where
    the plane binds at two steps), whose Gauss–Newton interval excludes the truth. `auto` reports the
    flat-prior posterior mean instead: nearer the truth, with intervals that hold it."""
    result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=5.0, seed=10)))
    omega, rho = learned(result)
    plane = result.hyperplanes[0]
    assert abs(omega - PAPER_TRUTH[0]) < NOISY_OMEGA_TOLERANCE, (omega, rho, result.message)
    assert plane.rotation_rate_ci95[0] <= PAPER_TRUTH[0] <= plane.rotation_rate_ci95[1]
    assert plane.koz_radius_ci95[0] <= PAPER_TRUTH[1] <= plane.koz_radius_ci95[1]
    assert result.loss_history[-1] > min(result.loss_history)  # the mean, not the least-squares fit
    assert "posterior mean" in result.message


def test_adam_runs_the_papers_algorithm_and_lowers_the_loss():
    result = core.learn(paper_request(method="adam", max_iterations=30))  # the paper's 30 gradient steps
    assert result.status in ("max_iterations", "converged"), result.message
    assert result.iterations == 30 and len(result.loss_history) == 31
    assert result.loss_history[-1] < 0.5 * result.loss_history[0]
    assert learned(result) != PAPER_GUESS


@pytest.mark.parametrize("method", ["adam", "auto"])
def test_reference_codes_experiment(method):
    """InverseHyperplanes.jl's test: K=15, dt=10 s, running cost w=10, truth (0.015, 20), guess (0.008, 10)."""
    truth = reference_scenario(2)
    request = {"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth),
               "learn": {"method": method}}
    assert_recovers(core.learn(request), REFERENCE_TRUTH, REFERENCE_OMEGA_TOLERANCE, REFERENCE_RHO_TOLERANCE_M)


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
    """Noisy data (sigma 3, full state): the joint fit is nearer the truth than each single fit,
    in the Mahalanobis-like error (d omega / 1e-3)^2 + (d rho / 1 m)^2, and its intervals are tighter."""
    first, second = paper_scenario(), _shifted_starts(paper_scenario())
    demo = lambda truth, seed: {"scenario": with_hyperplanes(truth, *PAPER_GUESS),
                                "observation": observation_of(truth, noise_m=3.0, seed=seed)}
    a, b = demo(first, 1), demo(second, 101)
    alone = [core.learn(a), core.learn(b)]
    joint = core.learn({"demonstrations": [a, b]})
    error = lambda r: ((learned(r)[0] - PAPER_TRUTH[0]) / 1e-3) ** 2 + (learned(r)[1] - PAPER_TRUTH[1]) ** 2
    width = lambda r: r.hyperplanes[0].rotation_rate_ci95[1] - r.hyperplanes[0].rotation_rate_ci95[0]
    assert error(joint) < min(error(r) for r in alone)
    assert width(joint) < min(width(r) for r in alone)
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
    result = core.learn(request)
    assert result.status == "failed" and "no gradient" in result.message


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
