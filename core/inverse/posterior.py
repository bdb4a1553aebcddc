"""The flat-prior posterior of theta, integrated along the long axis of its confidence region.

With isotropic Gaussian noise of variance s^2 on every observed component, the likelihood is
exp(-||r(theta)||^2 / (2 s^2)), so under a flat prior the posterior is

    pi(theta) ∝ exp(-||r(theta)||^2 / (2 s^2)),    s^2 = ||r(theta_hat)||^2 / (m - n).

Why not just the least-squares fit and its Gauss–Newton covariance: on the paper scenario the
omega-rho valley has alias minima, where the plane binds at two consecutive steps instead of one.
Their noiseless loss is only ~15-20 m^2 above the truth's (omega 0.0141 and 0.0160 against 0.0150),
below sigma^2 already at sigma = 5, so the data cannot tell them apart: the global least-squares
fit lands on an alias on about half the seeds, and the local curvature at a kink knows nothing of
the other minima. The posterior mean (the minimum-mean-square-error estimate) and its equal-tailed
quantiles account for all of them; with one sharp minimum they reduce to the fit and its
Gauss–Newton interval.

The integral is a profile quadrature. Let v be the principal axis of the Gauss–Newton covariance at
the fit (in the parameters' typical scales) and B an orthonormal basis of the rest. At points
t_i = i h sd along v, marched outwards from the fit until the posterior is negligible, the loss is
minimized over the complement by Gauss–Newton, and the complement is integrated by Laplace:

    w_i ∝ exp(-L*_i / (2 s^2)) det(B'J'JB)^(-1/2),    theta | t_i ~ N(theta*_i, s^2 B (B'J'JB)^-1 B').

The posterior is the mixture sum_i w_i N(theta*_i, C_i), whose mean, covariance and marginal
quantiles are returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.special import ndtr

from core.errors import ForwardSolveError
from core.inverse.problem import Evaluation, InverseProblem

# Spacing of the slices along the principal axis, in its local standard deviations, and how far
# the march may go. The alias minima sit ~2.5 local sd from the truth on the paper scenario.
SLICE_SPACING_SD = 0.5
MAX_SLICES_EACH_WAY = 16
# A direction's march stops once a slice's weight is below exp(-STOP_LOG_WEIGHT) of the best one.
STOP_LOG_WEIGHT = 9.0
# Gauss–Newton over the complement per slice: at most this many accepted steps (each one or two
# forward solves with derivative), each tried whole and then shrunk; a predicted decrease below
# CONVERGED_DECREASE s^2 needs no step, and one below TRUSTED_DECREASE s^2 is taken from the model.
COMPLEMENT_STEPS = 3
STEP_SHRINKS = (1.0, 0.25)
CONVERGED_DECREASE = 0.05
TRUSTED_DECREASE = 1.0


@dataclass
class Posterior:
    """A Gaussian mixture sum_i w_i N(means_i, covariances_i) over theta (weights sum to 1)."""

    weights: np.ndarray  # (S,)
    means: np.ndarray  # (S, n)
    covariances: np.ndarray  # (S, n, n)
    spacing: np.ndarray  # (n, n): a uniform bin of the slice spacing along the axis, for quantiles
    evaluations: int  # forward solves spent

    @property
    def mean(self) -> np.ndarray:
        return self.weights @ self.means

    @property
    def covariance(self) -> np.ndarray:
        spread = self.means - self.mean
        return np.einsum("s,sij->ij", self.weights, self.covariances) + (self.weights[:, None] * spread).T @ spread

    def intervals(self, level: float = 0.95) -> np.ndarray:
        """(n, 2) equal-tailed intervals of each marginal: its (1-level)/2 and (1+level)/2 quantiles.

        Each slice is spread over its bin along the axis here, so that the marginal CDF
        interpolates between slices instead of stepping. The moments need no such spread: equally
        spaced samples of a smooth density at <= 1 sd already carry its variance (adding the bin's
        h^2/12 overstated it by 2% on a Gaussian).
        """
        tails = ((1 - level) / 2, (1 + level) / 2)
        return np.array([[self._quantile(j, q) for q in tails] for j in range(self.means.shape[1])])

    def _quantile(self, j: int, q: float) -> float:
        centres = self.means[:, j]
        sds = np.sqrt(np.maximum(self.covariances[:, j, j] + self.spacing[j, j], 0.0))
        floor = 1e-12 * max(float(np.abs(centres).max()), 1e-300)
        sds = np.maximum(sds, floor)
        cdf = lambda x: float(self.weights @ ndtr((x - centres) / sds)) - q
        lo, hi = float((centres - 10 * sds).min()), float((centres + 10 * sds).max())
        return brentq(cdf, lo, hi, xtol=1e-12 * max(abs(lo), abs(hi), 1e-300))


@dataclass
class _Slice:
    log_weight: float
    theta: np.ndarray  # minimizer over the complement
    covariance: np.ndarray  # conditional covariance over the complement
    loss: float


def valley_posterior(problem: InverseProblem, fit: Evaluation) -> Posterior | None:
    """The posterior mixture around a least-squares fit (module docstring); None when the fit
    has no Jacobian, too few observations (m <= n) or a singular J'J."""
    jac = fit.jacobian
    if jac is None:
        return None
    m, n = jac.shape
    if m <= n:
        return None
    s2 = fit.loss / (m - n)
    scales = problem.scales
    try:
        covariance = s2 * np.linalg.inv(jac.T @ jac) / np.outer(scales, scales)
    except np.linalg.LinAlgError:
        return None
    values, vectors = np.linalg.eigh(covariance)
    if not np.all(np.isfinite(values)) or values[-1] <= 0:
        return None
    axis = vectors[:, -1] * scales  # theta units per scaled unit along v
    complement = vectors[:, :-1] * scales[:, None]  # columns: the rest, in theta units
    step = SLICE_SPACING_SD * np.sqrt(values[-1])
    width = np.outer(axis, axis) * step**2 / 12  # a slice stands for a uniform bin of width `step` along v

    solves_before = problem.forward_solves
    centre = _slice(problem, fit, complement, s2)
    slices = [centre]
    for direction in (1.0, -1.0):
        previous = centre
        for _ in range(MAX_SLICES_EACH_WAY):
            theta = problem.project(previous.theta + direction * step * axis)
            try:
                found = _slice(problem, problem.evaluate(theta), complement, s2)
            except ForwardSolveError:
                break
            slices.append(found)
            previous = found
            if found.log_weight < max(s.log_weight for s in slices) - STOP_LOG_WEIGHT:
                break
    log_weights = np.array([s.log_weight for s in slices])
    weights = np.exp(log_weights - log_weights.max())
    return Posterior(
        weights=weights / weights.sum(),
        means=np.array([s.theta for s in slices]),
        covariances=np.array([s.covariance for s in slices]),
        spacing=width,
        evaluations=problem.forward_solves - solves_before,
    )


def _slice(problem: InverseProblem, evaluation: Evaluation, complement: np.ndarray, s2: float) -> _Slice:
    """Damped Gauss–Newton over the complement from `evaluation`, then its Laplace weight.

    The loss is piecewise smooth, so the quadratic model is trusted only near its minimum: a step
    is tried whole, then at a quarter, and kept only if it lowers the loss; the slice's minimum is
    the model's prediction only once the predicted decrease is below TRUSTED_DECREASE s^2, else the
    best loss actually reached (which can only understate the slice's weight).
    """
    current = evaluation
    if complement.shape[1] == 0:
        return _Slice(-current.loss / (2 * s2), current.theta, np.zeros((len(current.theta),) * 2), current.loss)
    for _ in range(COMPLEMENT_STEPS):
        model = _complement_model(current, complement)
        if model is None or model[2] <= CONVERGED_DECREASE * s2:
            break
        for shrink in STEP_SHRINKS:
            try:
                trial = problem.evaluate(problem.project(current.theta + shrink * complement @ model[1]))
            except ForwardSolveError:
                continue
            if trial.loss < current.loss:
                current = trial
                break
        else:
            break
    model = _complement_model(current, complement)
    if model is None:
        return _Slice(-np.inf, current.theta, np.zeros((len(current.theta),) * 2), current.loss)
    inverse, delta, decrease = model
    theta, loss = current.theta, current.loss
    if decrease <= TRUSTED_DECREASE * s2:
        theta, loss = problem.project(current.theta + complement @ delta), max(loss - decrease, 0.0)
    sign, logdet = np.linalg.slogdet(inverse)
    log_weight = -loss / (2 * s2) + 0.5 * logdet if sign > 0 else -np.inf
    return _Slice(log_weight, theta, s2 * complement @ inverse @ complement.T, loss)


def _complement_model(evaluation: Evaluation, complement: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """((B'J'JB)^-1, the Gauss–Newton step over the complement, its predicted loss decrease)."""
    jb = evaluation.jacobian @ complement
    gradient = jb.T @ evaluation.residual
    try:
        inverse = np.linalg.inv(jb.T @ jb)
    except np.linalg.LinAlgError:
        return None
    delta = -inverse @ gradient
    return inverse, delta, float(-gradient @ delta)
