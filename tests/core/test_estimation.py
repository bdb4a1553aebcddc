"""The estimator at the physical limit: its bound report, calibration, noise model and fit test,
and exact recovery whatever steps are missing (issue 15)."""

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.optimize import lsq_linear

import core
from core.experiments.trials import trials_of
from core.inverse.noise_floor import free_fit
from core.inverse.problem import MIN_KOZ_RADIUS_M, InverseProblem
from schemas import LearnRequest
from tests.builders import observation_of, paper_scenario, with_hyperplanes

PAPER_TRUTH = (0.015, 30.0)
PAPER_GUESS = (0.008, 10.0)
# Central differences of the forward solver's states (accurate to ~1e-5 m): steps that swamp that
# noise and stay on the truth's piece (the active set holds within them), and the agreement they give.
OMEGA_STEP = 2e-6  # rad/s
RHO_STEP = 2e-3  # m
FISHER_RTOL = 2e-2
# Noiseless recovery: an exact fit's accuracy, with a wide margin.
EXACT_OMEGA = 1e-6  # rad/s
EXACT_RHO_M = 1e-4
# 40 seeds at sigma 5: a 95% interval method with coverage 0.95 gives >= 34 hits with probability 0.99.
COVERAGE_SEEDS = 40
COVERAGE_FLOOR = 0.85


def paper_request(observation: dict, **learn) -> dict:
    return {"scenario": with_hyperplanes(paper_scenario(), *PAPER_GUESS), "observation": observation, "learn": learn}


def _states(omega: float, rho: float) -> np.ndarray:
    """The equilibrium's positions and velocities (N, K+1, 4) at (omega, rho), from the forward solve alone."""
    result = core.solve(with_hyperplanes(paper_scenario(), omega, rho))
    assert result.status == "solved"
    return np.array([np.concatenate([r.positions_m, r.velocities_m_s], axis=1) for r in result.robots])


def test_the_bound_report_matches_a_finite_difference_fisher_information():
    """With the sd given (2 m, 2 m/s) and noiseless data, the estimate is the truth and its reported
    Cramér–Rao sds are sqrt(diag(F^-1)), F = J'J / sd^2, with J here from central differences of the
    forward solve (no implicit derivative involved)."""
    sd = 2.0
    result = core.learn(paper_request(observation_of(paper_scenario()), noise={"position_sd_m": sd, "velocity_sd_m_s": sd}))
    plane = result.hyperplanes[0]
    assert abs(plane.rotation_rate_rad_s - PAPER_TRUTH[0]) < EXACT_OMEGA
    d_omega = (_states(PAPER_TRUTH[0] + OMEGA_STEP, PAPER_TRUTH[1]) - _states(PAPER_TRUTH[0] - OMEGA_STEP, PAPER_TRUTH[1])) / (2 * OMEGA_STEP)
    d_rho = (_states(PAPER_TRUTH[0], PAPER_TRUTH[1] + RHO_STEP) - _states(PAPER_TRUTH[0], PAPER_TRUTH[1] - RHO_STEP)) / (2 * RHO_STEP)
    jacobian = np.stack([d_omega.ravel(), d_rho.ravel()], axis=1) / sd
    bound = np.sqrt(np.diag(np.linalg.inv(jacobian.T @ jacobian)))
    assert plane.rotation_rate_crb_sd_rad_s == pytest.approx(bound[0], rel=FISHER_RTOL)
    assert plane.koz_radius_crb_sd_m == pytest.approx(bound[1], rel=FISHER_RTOL)
    assert result.diagnostics.noise.source == "given" and result.diagnostics.noise.position_sd_m == [sd, sd]
    # The figures for this set-up: sd(omega) ~ 8.7e-5 sigma, sd(rho) ~ 0.31 sigma.
    assert bound[0] / sd == pytest.approx(8.7e-5, rel=0.02) and bound[1] / sd == pytest.approx(0.31, rel=0.02)


@pytest.mark.reliability  # 40 noisy learns: tens of seconds on the shared machine
def test_intervals_cover_the_truth_on_40_fresh_seeds_at_sigma_5():
    """Full-state noise, sigma 5, seeds of their own: both 95% intervals hold the truth in >= 85% of trials."""
    hits = np.zeros(2)
    for trial in trials_of(2015, 1, COVERAGE_SEEDS):
        result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=5.0, seed=trial.seed)))
        plane = result.hyperplanes[0]
        assert result.status != "poor_fit", result.message
        hits += [plane.rotation_rate_ci95[0] <= PAPER_TRUTH[0] <= plane.rotation_rate_ci95[1],
                 plane.koz_radius_ci95[0] <= PAPER_TRUTH[1] <= plane.koz_radius_ci95[1]]
    coverage = hits / COVERAGE_SEEDS
    assert np.all(coverage >= COVERAGE_FLOOR), coverage


def _without(observation: dict, robot: int, steps: range) -> dict:
    for k in steps:
        observation["robots"][robot]["positions_m"][k] = None
        observation["robots"][robot]["velocities_m_s"][k] = None
    return observation


@pytest.mark.parametrize(("robot", "steps"), [(1, range(35, 45)), (0, range(35, 45)), (1, range(15, 30)), (0, range(15, 30))],
                         ids=["r2-tail", "r1-tail", "r2-middle", "r1-middle"])
def test_noiseless_recovery_is_exact_whatever_steps_are_missing(robot, steps):
    """The issue's case (the last 10 steps of r2 missing, auto from (0.008, 10)) ended at (0.015969, 24.82)
    with an interval excluding the truth; the middles hide the binding step (k = 26) itself, which
    the contact-curve scan cannot see, so the search must widen."""
    result = core.learn(paper_request(_without(observation_of(paper_scenario()), robot, steps)))
    plane = result.hyperplanes[0]
    assert abs(plane.rotation_rate_rad_s - PAPER_TRUTH[0]) < EXACT_OMEGA, (plane, result.message)
    assert abs(plane.koz_radius_m - PAPER_TRUTH[1]) < EXACT_RHO_M, (plane, result.message)
    assert result.status == "converged" and result.fit_rms_m < 1e-4


def test_a_fit_far_above_the_given_noise_is_a_poor_fit_without_intervals():
    """sigma 1 data, but the request claims 0.2 m and 0.2 m/s: the chi-square test refuses the fit."""
    result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=1.0, seed=3),
                                      noise={"position_sd_m": 0.2, "velocity_sd_m_s": 0.2}))
    assert result.status == "poor_fit"
    assert result.diagnostics.noise.fit_test == "chi_square" and result.diagnostics.noise.fit_p_value < 1e-3
    assert result.hyperplanes[0].rotation_rate_ci95 is None and "far above the noise floor" in result.message
    honest = core.learn(paper_request(observation_of(paper_scenario(), noise_m=1.0, seed=3),
                                      noise={"position_sd_m": 1.0, "velocity_sd_m_s": 1.0}))
    assert honest.status == "converged" and honest.diagnostics.noise.fit_p_value > 1e-3


@pytest.mark.parametrize("seed, method", [(349058842, "likelihood_ratio"), (2179225778, "gauss_newton")])
def test_rho_s_interval_stays_inside_its_domain_at_high_noise(seed, method):
    """Two of the calibration study's sigma = 20 trials whose rho interval reached below zero, one by each
    method (Gauss-Newton where the valley's slices cannot carry a likelihood-ratio set): the interval is
    cut at the domain's edge and still holds the truth."""
    result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=20.0, seed=seed)))
    assert result.status == "converged" and result.diagnostics.interval_method == method
    low, high = result.hyperplanes[0].koz_radius_ci95
    assert low == MIN_KOZ_RADIUS_M and low <= PAPER_TRUTH[1] <= high


def test_positions_only_ignores_the_velocities():
    """Noiseless positions with velocities off by tens of m/s: positions_only recovers the truth exactly."""
    observation = observation_of(paper_scenario())
    for robot in observation["robots"]:
        robot["velocities_m_s"] = (np.array(robot["velocities_m_s"]) + 30.0).tolist()
    result = core.learn(paper_request(observation, noise={"kind": "positions_only"}))
    plane = result.hyperplanes[0]
    assert abs(plane.rotation_rate_rad_s - PAPER_TRUTH[0]) < EXACT_OMEGA and abs(plane.koz_radius_m - PAPER_TRUTH[1]) < EXACT_RHO_M
    assert result.diagnostics.noise.kind == "positions_only" and result.diagnostics.noise.velocity_sd_m_s is None


@pytest.mark.parametrize(("noise", "where"), [
    ({"kind": "positions_only", "velocity_sd_m_s": 1.0}, ("learn", "noise", "velocity_sd_m_s")),
    ({"position_sd_m": 1.0}, ("learn", "noise", "velocity_sd_m_s")),
    ({"position_sd_m": [1.0, 2.0, 3.0], "velocity_sd_m_s": 1.0}, ("learn", "noise", "position_sd_m")),
    ({"position_sd_m": -1.0, "velocity_sd_m_s": 1.0}, ("learn", "noise", "position_sd_m")),
])
def test_a_bad_noise_model_names_its_field(noise, where):
    with pytest.raises(ValidationError) as caught:
        LearnRequest.model_validate(paper_request(observation_of(paper_scenario()), noise=noise))
    assert any(error["loc"][:len(where)] == where for error in caught.value.errors()), caught.value.errors()


def test_the_dynamics_only_fit_is_the_bounded_least_squares_optimum_and_estimates_sigma():
    """The noise floor: PIQP's box-bounded fit against scipy's BVLS on the same rows, its residual
    brackets sigma (sigma 2 data), and it never exceeds the game's fit at the truth (the game is nested in it)."""
    request = LearnRequest.model_validate(paper_request(observation_of(paper_scenario(), noise_m=2.0, seed=4)))
    problem = InverseProblem(request.all_demonstrations(), request.learn)
    floor = free_fit(problem)
    demo = problem.demos[0]
    a, steps = demo.base.state_matrix, demo.shape.steps
    reference = 0.0
    for i, b in enumerate(demo.base.input_matrices):
        powers = [np.linalg.matrix_power(a, k) for k in range(steps + 1)]
        design = np.zeros((steps + 1, 4, steps * 2))
        for k in range(1, steps + 1):
            for j in range(k):
                design[k, :, 2 * j:2 * j + 2] = powers[k - 1 - j] @ b
        mask = demo.mask[i]
        target = demo.observed[i][mask] - np.array([p @ demo.base.initial_states[i] for p in powers])[mask]
        solution = lsq_linear(design[mask], target, bounds=(-demo.base.max_thrust[i], demo.base.max_thrust[i]), method="bvls")
        reference += float(np.sum((design[mask] @ solution.x - target) ** 2))
    assert floor.loss == pytest.approx(reference, rel=1e-6)
    # Counting every thrust as free (conservative: some bind) brackets sigma between the residual per
    # observation and the residual per observation left over.
    assert np.sqrt(floor.loss / floor.observations) < 2.0 < np.sqrt(floor.loss / (floor.observations - floor.free_parameters))
    assert floor.loss <= problem.evaluate(np.array(PAPER_TRUTH), jacobian=False).loss


@pytest.mark.parametrize(("seed", "what"), [
    (4214376376, "a fit whose local sd of omega is 9x the truth's: slices that far apart stepped over every well"),
    (3739250336, "a sharp well by the guess in a long flat valley: the march ran out of slices short of the minimum"),
    (1195441133, "an alias fit whose likelihood-ratio set, built before a polish, had no width"),
])
def test_no_interval_misses_its_own_estimate_or_claims_more_than_the_data_hold(seed, what):
    """Calibration-study trials at sigma = 10 and 20 (the seeds of the study's root) whose intervals
    excluded their own estimate (one of no width) or were 12 to 50 times narrower than the local bound
    at the truth, which itself is about the least an interval of these data can be (docs/estimation.md,
    section 4)."""
    sigma = 20.0 if seed != 1195441133 else 10.0
    result = core.learn(paper_request(observation_of(paper_scenario(), noise_m=sigma, seed=seed)))
    assert result.status == "converged", what
    plane = result.hyperplanes[0]
    for value, (low, high), local_sd in ((plane.rotation_rate_rad_s, plane.rotation_rate_ci95, 8.71e-5 * sigma),
                                         (plane.koz_radius_m, plane.koz_radius_ci95, 0.309 * sigma)):
        assert low <= value <= high, what
        assert high - low > 0.5 * 2 * 1.96 * local_sd, what
