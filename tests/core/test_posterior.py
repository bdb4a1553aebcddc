"""The valley posterior: against closed-form Gaussians and a numerically integrated double well."""

import numpy as np
import pytest
from scipy.special import ndtri

from core.inverse.posterior import valley_posterior
from core.inverse.problem import Evaluation

# The slices are a quadrature of the posterior along its long axis: mean and spread to ~1%.
QUADRATURE_RTOL = 2e-2
# Interval ends, in standard deviations: spreading each slice over its bin widens them by ~2%.
QUANTILE_TOLERANCE_SD = 0.06


class ResidualProblem:
    """The part of core.inverse_problem.InverseProblem the posterior uses, for a closed-form r(theta)."""

    def __init__(self, residual, jacobian, scales):
        self._residual, self._jacobian = residual, jacobian
        self.scales = np.asarray(scales, dtype=float)
        self.forward_solves = 0

    def project(self, theta):
        return np.array(theta, dtype=float)

    def evaluate(self, theta, *, jacobian=True):
        self.forward_solves += 1
        theta = np.asarray(theta, dtype=float)
        return Evaluation(theta, self._residual(theta), self._jacobian(theta) if jacobian else None, states=[])


def _noise(m, seed=0):
    return np.random.default_rng(seed).standard_normal(m)


def linear_problem():
    """r = A theta - b: the posterior is exactly N(theta_ls, s^2 (A'A)^-1), strongly correlated."""
    rng = np.random.default_rng(3)
    base = rng.standard_normal((40, 2))
    a = base @ np.array([[1.0, 0.97], [0.0, 0.05]]) * np.array([100.0, 0.1])  # a long, tilted valley
    b = a @ np.array([0.015, 30.0]) + _noise(40)
    return ResidualProblem(lambda t: a @ t - b, lambda t: a, scales=[1e-2, 10.0]), a, b


def test_linear_least_squares_posterior_is_the_gaussian():
    problem, a, b = linear_problem()
    fit_theta = np.linalg.lstsq(a, b, rcond=None)[0]
    fit = problem.evaluate(fit_theta)
    s2 = fit.loss / (a.shape[0] - 2)
    covariance = s2 * np.linalg.inv(a.T @ a)

    posterior = valley_posterior(problem, fit)

    sd = np.sqrt(np.diag(covariance))
    np.testing.assert_allclose(posterior.mean, fit_theta, atol=QUADRATURE_RTOL * sd.min())
    np.testing.assert_allclose(posterior.covariance, covariance, rtol=QUADRATURE_RTOL, atol=QUADRATURE_RTOL * np.outer(sd, sd).min())
    standard = (posterior.intervals(0.95) - fit_theta[:, None]) / sd[:, None]
    np.testing.assert_allclose(standard, np.tile([ndtri(0.025), ndtri(0.975)], (2, 1)), atol=QUANTILE_TOLERANCE_SD)


def _double_well(k: float, points: int):
    """r = [noise; k (x^2 - 1); c (y - x/2)] fitted at x = 1: the problem, the fit, s^2, and the exact
    x-marginal on a grid: y integrates out (a Gaussian of constant width), so p(x) ∝ exp(-k^2 (x^2-1)^2 / 2 s^2)."""
    noise, c = _noise(30), 10.0
    residual = lambda t: np.concatenate([noise, [k * (t[0] ** 2 - 1), c * (t[1] - t[0] / 2)]])
    jacobian = lambda t: np.vstack([np.zeros((30, 2)), [[2 * k * t[0], 0.0], [-c / 2, c]]])
    problem = ResidualProblem(residual, jacobian, scales=[1.0, 1.0])
    fit = problem.evaluate(np.array([1.0, 0.5]))
    s2 = fit.loss / (32 - 2)
    x = np.linspace(-3, 3, points)
    density = np.exp(-(k * (x**2 - 1)) ** 2 / (2 * s2))
    return problem, fit, s2, x, density / density.sum()


def test_equal_aliases_are_averaged_and_covered():
    """r = [noise; k (x^2 - 1); c (y - x/2)]: a valley y = x/2 with two equally good fits x = +-1 on it.
    The least-squares fit is one of them; the posterior mean is the integral of the double well,
    near x = 0, and its interval holds both."""
    k = 1.2
    problem, fit, s2, x, density = _double_well(k, points=60001)
    exact_sd = np.sqrt(density @ x**2)

    posterior = valley_posterior(problem, fit)

    assert abs(posterior.mean[0]) < 0.1 * exact_sd  # not the fit's x = 1
    assert np.sqrt(posterior.covariance[0, 0]) == pytest.approx(exact_sd, rel=0.1)
    low, high = posterior.intervals(0.95)[0]
    cdf = np.cumsum(density)
    assert low == pytest.approx(np.interp(0.025, cdf, x), abs=0.1)
    assert high == pytest.approx(np.interp(0.975, cdf, x), abs=0.1)
    assert low < -1 and high > 1


def test_a_well_beyond_a_barrier_is_found_from_a_scanned_point_in_it():
    """The double well of the test above with a barrier 18 s^2 high between the fits x = +-1: the march
    from x = 1 stops before it, so the posterior holds one well unless told of a point in the other
    (a global phase's candidate, off its floor); told, its interval is the exact one."""
    k = 6.0
    problem, fit, s2, x, density = _double_well(k, points=600001)
    cdf = np.cumsum(density)
    assert k**2 / (2 * s2) > 9  # the barrier stops the march: below exp(-9) of a well's weight

    alone = valley_posterior(problem, fit)
    low, high = alone.intervals(0.95)[0]
    assert 0 < low < 1 < high  # one well

    told = valley_posterior(problem, fit, wells=[np.array([-0.9, -0.42])])
    low, high = told.intervals(0.95)[0]
    assert low == pytest.approx(np.interp(0.025, cdf, x), abs=0.02)
    assert high == pytest.approx(np.interp(0.975, cdf, x), abs=0.02)
    assert abs(told.mean[0]) < 0.05
    # No weight is invented between the wells, where no slice was.
    assert told.intervals(0.5)[0][0] < -0.8 and told.intervals(0.5)[0][1] > 0.8


def test_no_posterior_without_enough_observations():
    residual = lambda t: np.array([t[0] - 1.0, t[1] + 2.0])
    problem = ResidualProblem(residual, lambda t: np.eye(2), scales=[1.0, 1.0])
    assert valley_posterior(problem, problem.evaluate(np.array([1.0, -2.0]))) is None  # m = n: no s^2


def test_laplace_weight_counts_the_width_across_the_valley():
    """r = [noise; a x; c e^(x/2) y]: y integrates out to a factor e^(-x/2) (the valley is wider at
    small x), so the x-marginal is N(-s^2 / (2 a^2), s^2 / a^2), while the profile loss alone is centred at 0."""
    noise = _noise(30, seed=1)
    a, c = 1.0, 10.0
    residual = lambda t: np.concatenate([noise, [a * t[0], c * np.exp(t[0] / 2) * t[1]]])
    jacobian = lambda t: np.vstack([np.zeros((30, 2)), [[a, 0.0], [c / 2 * np.exp(t[0] / 2) * t[1], c * np.exp(t[0] / 2)]]])
    problem = ResidualProblem(residual, jacobian, scales=[1.0, 1.0])
    fit = problem.evaluate(np.zeros(2))
    s2 = fit.loss / (32 - 2)

    posterior = valley_posterior(problem, fit)

    assert posterior.mean[0] == pytest.approx(-s2 / (2 * a**2), abs=QUADRATURE_RTOL * np.sqrt(s2) / a)
    assert posterior.covariance[0, 0] == pytest.approx(s2 / a**2, rel=QUADRATURE_RTOL)
