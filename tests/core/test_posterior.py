"""The valley posterior: against closed-form Gaussians and a numerically integrated double well; its
likelihood-ratio intervals against the Gauss–Newton interval and a brute-force Neyman construction."""

import dataclasses

import numpy as np
import pytest
from scipy.special import ndtri

import core.inverse.posterior as posterior_module
from core.inverse.posterior import valley_posterior
from core.inverse.problem import Evaluation

# The slices are a quadrature of the posterior along its long axis: mean and spread to ~1%.
QUADRATURE_RTOL = 2e-2
# Interval ends, in standard deviations: spreading each slice over its bin widens them by ~2%.
QUANTILE_TOLERANCE_SD = 0.06
# Likelihood-ratio interval ends, in standard deviations: the critical value from posterior.DRAWS = 500
# draws is within ~0.3 of its limit (chi-square(1)'s 3.84: ~0.08 sd at an end; 0.25 sd is three of those),
# and the slices' linear models interpolate between slices one sd apart.
LR_TOLERANCE_SD = 0.25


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
    gauss_newton = np.tile([ndtri(0.025), ndtri(0.975)], (2, 1))
    standard = (posterior.credible_intervals(0.95) - fit_theta[:, None]) / sd[:, None]
    np.testing.assert_allclose(standard, gauss_newton, atol=QUANTILE_TOLERANCE_SD)
    # One well, linear: the likelihood-ratio statistic is chi-square(1), the set the Gauss–Newton interval.
    # (Along this tilted valley rho at a fixed omega is ~20x narrower than its marginal: the profile over
    # omega must not be read off slices half a marginal sd apart.)
    standard = (posterior.intervals(0.95) - fit_theta[:, None]) / sd[:, None]
    np.testing.assert_allclose(standard, gauss_newton, atol=LR_TOLERANCE_SD)
    # With one slice of weight left there is no set to build, and no interval is made up from it.
    lone = dataclasses.replace(posterior, weights=np.where(np.arange(len(posterior.weights)) == np.argmax(posterior.weights), 1.0, 0.0))
    assert lone.intervals(0.95) is None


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
    low, high = posterior.credible_intervals(0.95)[0]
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
    low, high = alone.credible_intervals(0.95)[0]
    assert 0 < low < 1 < high  # one well

    told = valley_posterior(problem, fit, wells=[np.array([-0.9, -0.42])])
    low, high = told.credible_intervals(0.95)[0]
    assert low == pytest.approx(np.interp(0.025, cdf, x), abs=0.02)
    assert high == pytest.approx(np.interp(0.975, cdf, x), abs=0.02)
    assert abs(told.mean[0]) < 0.05
    # No weight is invented between the wells, where no slice was.
    assert told.credible_intervals(0.5)[0][0] < -0.8 and told.credible_intervals(0.5)[0][1] > 0.8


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


def _real_cubic_roots(p, q):
    """The real roots of x^3 + p x + q = 0 for arrays p, q, as (..., 3), NaN where there are fewer."""
    p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
    roots = np.full(p.shape + (3,), np.nan)
    discriminant = (q / 2) ** 2 + (p / 3) ** 3
    one = discriminant >= 0
    root = np.sqrt(np.where(one, discriminant, 0.0))
    roots[..., 0] = np.where(one, np.cbrt(-q / 2 + root) + np.cbrt(-q / 2 - root), np.nan)
    radius = np.sqrt(np.where(one, 1.0, -p / 3))
    angle = np.arccos(np.clip(np.where(one, 0.0, -q / 2 / radius**3), -1, 1))
    for m in range(3):
        roots[..., m] = np.where(one, roots[..., m], 2 * radius * np.cos((angle - 2 * np.pi * m) / 3))
    return roots


def _alias_past_the_cut():
    """Data (k x^2, eps x, c (y - x/2)) observed at x = 1: a second well at x = -1 fits worse by 4 eps^2
    = 3.9 s^2, just outside the chi-square(1) cut-off 3.84, but close enough to undercut the truth's well
    now and then, so the test's 95% point is higher (~4.9) and the alias is kept. The reference is the
    Neyman construction by brute force: at each candidate x0 (y profiled out exactly), the statistic's
    95% point over data simulated at the constrained fit, the loss minimized over x in closed form.
    Returns the posterior, the reference intervals of x and y, and x's local sd."""
    k, eps, c = 2.5, 0.8, 10.0
    noise = _noise(30)
    residual = lambda t: np.concatenate([noise, [k * (t[0] ** 2 - 1), eps * (t[0] - 1), c * (t[1] - t[0] / 2)]])
    jacobian = lambda t: np.vstack([np.zeros((30, 2)), [[2 * k * t[0], 0.0], [eps, 0.0], [-c / 2, c]]])
    problem = ResidualProblem(residual, jacobian, scales=[1.0, 1.0])
    # The fit: (k x^2 - k)^2 + (eps (x - 1))^2 is least at x = 1 exactly, y = 1/2.
    posterior = valley_posterior(problem, problem.evaluate(np.array([1.0, 0.5])))
    s2 = posterior.s2
    sd = np.sqrt(s2 / ((2 * k) ** 2 + eps**2))

    def least(a, b, held=None):
        """min over x of (k x^2 - a)^2 + (eps x - b)^2 [+ (c (v - x/2) - d)^2 with held = (v, d)]."""
        linear, constant = 2 * eps**2 - 4 * k * a, -2 * eps * b
        if held is not None:
            v, d = held
            linear, constant = linear + c**2 / 2, constant - c * (c * v - d)
        x = _real_cubic_roots(linear / (4 * k**2), constant / (4 * k**2))
        loss = (k * x**2 - a[..., None]) ** 2 + (eps * x - b[..., None]) ** 2
        if held is not None:
            loss = loss + (c * (held[0] - x / 2) - held[1][..., None]) ** 2
        return np.nanmin(loss, axis=-1), x[np.arange(len(x)), np.nanargmin(loss, axis=-1)]

    draws = np.random.default_rng(2).standard_normal((4000, 3)) * np.sqrt(s2)
    observed = lambda held=None: least(np.array([k]), np.array([eps]), held)
    floor = observed()[0][0]

    def excess_x(x0):  # y profiled out: the third datum is always fitted
        statistic = (k * (x0**2 - 1)) ** 2 + (eps * (x0 - 1)) ** 2 - floor
        simulated = (draws[:, :2] ** 2).sum(axis=1) - least(k * x0**2 + draws[:, 0], eps * x0 + draws[:, 1])[0]
        return (statistic - np.quantile(simulated, 0.95)) / s2

    def excess_y(v):
        loss, x_fit = observed((v, np.zeros(1)))
        x0 = x_fit[0]
        a, b, d = k * x0**2 + draws[:, 0], eps * x0 + draws[:, 1], c * (v - x0 / 2) + draws[:, 2]
        simulated = least(a, b, (v, d))[0] - least(a, b)[0]
        return (loss[0] - floor - np.quantile(simulated, 0.95)) / s2

    def hull(excess, grid):
        values = np.array([excess(g) for g in grid])
        kept = np.flatnonzero(values <= 0)
        cross = lambda i, o: grid[i] + (grid[o] - grid[i]) * values[i] / (values[i] - values[o])
        assert 0 < kept[0] and kept[-1] < len(grid) - 1
        return cross(kept[0] - 1, kept[0]), cross(kept[-1], kept[-1] + 1)

    reference_x = hull(excess_x, np.linspace(-1.6, 1.6, 321))
    reference_y = hull(excess_y, np.linspace(-0.8, 0.8, 321))
    assert reference_x[0] < -1  # the alias is in the set, though outside the chi-square(1) cut-off
    assert 4 * eps**2 / s2 > 3.84
    return posterior, reference_x, reference_y, sd


def test_likelihood_ratio_interval_is_the_neyman_construction_with_an_alias(monkeypatch):
    """Both the set and the reference simulate their critical values, so both ends carry Monte Carlo
    error: the set draws 32 times as many as it does by default here."""
    monkeypatch.setattr(posterior_module, "DRAWS", 32 * posterior_module.DRAWS)
    posterior, reference_x, reference_y, sd = _alias_past_the_cut()
    intervals = posterior.intervals(0.95)
    np.testing.assert_allclose(intervals[0], reference_x, atol=LR_TOLERANCE_SD * sd)
    np.testing.assert_allclose(intervals[1], reference_y, atol=LR_TOLERANCE_SD * sd / 2)
    # Asked for one parameter's interval, the set computes that one alone, the same as among all.
    for wanted in (0, 1):
        alone = posterior.intervals(0.95, [wanted])
        np.testing.assert_array_equal(alone[wanted], intervals[wanted])
        assert np.all(np.isnan(alone[1 - wanted]))


def test_extra_draws_near_the_cut_bring_the_default_draws_to_the_neyman_construction(monkeypatch):
    """At the default 500 draws, a candidate whose statistic lies within the draws' sampling band of its
    critical value is undecided: the ends, and the alias here. Those get 500, then 1500 more draws. Over
    12 draw sets (the seed varied), the sets with an end of either interval beyond tolerance (in x's
    sds) of the brute-force construction are then at most one; without the extra draws, four or more.
    The draws' Gauss-Newton models go through BLAS, whose kernels differ by CPU, so the sets' numbers
    do too: 0 against 6 of 12 on one machine (the worst 0.21 against 0.41 sd), 1 against 5 on another
    (0.33 against 0.60 sd); over 40 sets, 1 against 15 and 2 against 13."""
    posterior, reference_x, reference_y, sd = _alias_past_the_cut()
    misses, default = {}, posterior_module.NEAR_CUT_Z
    for near_cut_z in (default, -1.0):  # -1: an empty band, never more draws
        monkeypatch.setattr(posterior_module, "NEAR_CUT_Z", near_cut_z)
        worst, refined = [], 0
        for seed in range(12):
            monkeypatch.setattr(posterior_module, "_seed_of", lambda residuals, seed=seed: 1000 + seed)
            lr_set = posterior_module._LikelihoodRatioSet.of(posterior)
            intervals = lr_set.intervals(0.95)
            worst.append(max(np.abs(intervals[0] - reference_x).max() / sd, np.abs(intervals[1] - reference_y).max() / sd))
            refined += lr_set.refined
        misses[near_cut_z] = (sum(end > LR_TOLERANCE_SD for end in worst), refined)
    with_extra, without = misses[default], misses[-1.0]
    assert with_extra[0] <= 1 and with_extra[1] > 0, with_extra
    assert without[0] >= 4 and without[1] == 0, without
