"""The flat-prior posterior of theta along the omega-rho valley: what `auto`'s 95% intervals are read from.

With Gaussian noise on the whitened residual (core.inverse.problem) of variance s^2, the likelihood
is exp(-||r(theta)||^2 / (2 s^2)), so under a flat prior the posterior is

    pi(theta) ∝ exp(-||r(theta)||^2 / (2 s^2)),    s^2 = 1 (sds given) or ||r(theta_hat)||^2 / (m - n).

Why not the Gauss–Newton interval at the fit: on the paper scenario the valley has alias minima,
where the plane binds at two consecutive steps instead of one. Their noiseless loss is only 14.5 and
21.5 m^2 above the truth's (omega 0.0160 and 0.0141 against 0.0150), within a few local sds of it, so
the local curvature at the fit misses probability that is really there (Gauss–Newton intervals
covered 64-83% at sigma 2-20 in the calibration study). The posterior's equal-tailed quantiles account for every minimum;
with one sharp minimum they reduce to the Gauss–Newton interval.

The integral is a profile quadrature. The slices fix one parameter theta_j (a rotation rate, see
_slicing_coordinate) at equal steps t_i = theta_hat_j + i h, h = SLICE_SPACING_SD marginal sds,
marched outwards from the fit until the posterior is negligible; in each, the loss is minimized over
the other parameters (the complement, columns B of the identity) by Gauss–Newton, and the complement
is integrated by Laplace:

    w_i ∝ exp(-L*_i / (2 s^2)) det(B'J'JB)^(-1/2),    theta | t_i ~ N(theta*_i, s^2 B (B'J'JB)^-1 B').

The posterior is the mixture sum_i w_i N(theta*_i, C_i), whose mean, covariance and marginal
quantiles are returned.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.optimize import brentq
from scipy.special import ndtr

from core.errors import ForwardSolveError
from core.inverse.problem import Evaluation, InverseProblem

# Spacing of the slices along the principal axis, in its local standard deviations, and how far
# the march may go. The alias minima sit ~2.5 local sd from the truth on the paper scenario.
SLICE_SPACING_SD = 1.0
MAX_SLICES_EACH_WAY = 16
# A direction's march stops once a slice's weight is below exp(-STOP_LOG_WEIGHT) of the best one.
STOP_LOG_WEIGHT = 9.0
# Another well whose first slice (one Gauss-Newton step from its scanned point) is below exp(-FAR_WELL_LOG_WEIGHT)
# of the best is left: one step from the radius at contact lands near the slice's floor (the loss is
# piecewise quadratic in the radius), so more steps would not lift it past STOP_LOG_WEIGHT.
FAR_WELL_LOG_WEIGHT = 2 * STOP_LOG_WEIGHT
# Gauss–Newton over the complement per slice: at most this many accepted steps (each one or two
# forward solves with derivative), each tried whole and then shrunk, taken only while the model
# predicts a decrease above TRUSTED_DECREASE s^2; below it the slice's minimum is the model's. (The
# thrust bounds that switch every ~0.25 m of rho on the paper scenario change the curvature by ~30%
# over a step, so a model decrease of s^2 is off by ~0.15 s^2: a 7% error in that slice's weight.)
COMPLEMENT_STEPS = 1
STEP_SHRINKS = (1.0, 0.5)
# ... and a slice about to stop the march, if not trusted, gets this many more.
STOPPING_STEPS = 3
TRUSTED_DECREASE = 1.0
# Cells per slice spacing of the refined mixture that the quantiles are read from (Posterior.intervals).
REFINE = 8


@dataclass
class Posterior:
    """A Gaussian mixture sum_i w_i N(means_i, covariances_i) over theta (weights sum to 1): slices
    at equal steps of theta[coordinate], each the Laplace approximation over the other parameters."""

    weights: np.ndarray  # (S,)
    means: np.ndarray  # (S, n)
    covariances: np.ndarray  # (S, n, n)
    coordinate: int  # the parameter each slice fixes
    step: float  # the slices' spacing in it
    evaluations: int  # forward solves spent
    lowest: tuple[float, np.ndarray]  # the lowest slice minimum (loss, theta): the valley's best fit seen

    @property
    def mean(self) -> np.ndarray:
        return self.weights @ self.means

    @property
    def covariance(self) -> np.ndarray:
        spread = self.means - self.mean
        return np.einsum("s,sij->ij", self.weights, self.covariances) + (self.weights[:, None] * spread).T @ spread

    def intervals(self, level: float = 0.95) -> np.ndarray:
        """(n, 2) equal-tailed intervals of each marginal: its (1-level)/2 and (1+level)/2 quantiles.

        The moments need nothing more than the slices: equally spaced samples of a smooth density
        carry its mean and variance. A marginal's CDF does: between slices the posterior is
        continuous, while the slices are a comb (each has no spread in the coordinate it fixes, and
        across a tilted valley the others' spread is narrower than the slices' spacing). So the
        mixture is refined first (_refined): REFINE cells per slice spacing, the log weight
        interpolated monotonically (PCHIP, exact enough for a Gaussian's parabola, no overshoot at a
        kink), the means and variances linearly. Spreading each slice over a uniform bin instead
        widened the 95% interval of a Gaussian by 4% at 0.7 sd spacing.
        """
        tails = ((1 - level) / 2, (1 + level) / 2)
        weights, means, variances = self._refined()
        return np.array([[_mixture_quantile(weights, means[:, j], variances[:, j], q) for q in tails]
                         for j in range(self.means.shape[1])])

    def _refined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights, means, marginal variances) of the mixture on REFINE cells per slice spacing."""
        variances = np.array([np.diag(c) for c in self.covariances])
        j, width = self.coordinate, self.step / REFINE
        if len(self.weights) < 2:
            variances[:, j] += self.step**2 / 12
            return self.weights, self.means, variances
        order = np.argsort(self.means[:, j])
        t = self.means[order, j]
        edges = np.arange(t[0] - self.step / 2, t[-1] + self.step / 2 + width / 2, width)
        cells = (edges[:-1] + edges[1:]) / 2
        log_weights = np.log(np.maximum(self.weights[order], np.finfo(float).tiny))
        fine = PchipInterpolator(t, log_weights, extrapolate=True)(cells)
        fine = np.exp(fine - fine.max())
        # Between two marches (another well's, past a barrier) lies ground no slice saw: negligible by
        # the march's stopping rule, so no weight rather than the interpolation's.
        nearest = np.abs(cells[:, None] - t[None, :]).min(axis=1)
        fine[nearest > self.step * (1 + 1e-9)] = 0.0
        means = np.column_stack([np.interp(cells, t, self.means[order, k]) for k in range(self.means.shape[1])])
        means[:, j] = cells
        spread = np.column_stack([np.interp(cells, t, variances[order, k]) for k in range(variances.shape[1])])
        spread[:, j] = width**2 / 12
        return fine / fine.sum(), means, spread


def _mixture_quantile(weights: np.ndarray, centres: np.ndarray, variances: np.ndarray, q: float) -> float:
    sds = np.sqrt(np.maximum(variances, 0.0))
    floor = 1e-12 * max(float(np.abs(centres).max()), 1e-300)
    sds = np.maximum(sds, floor)
    cdf = lambda x: float(weights @ ndtr((x - centres) / sds)) - q
    lo, hi = float((centres - 10 * sds).min()), float((centres + 10 * sds).max())
    return brentq(cdf, lo, hi, xtol=1e-12 * max(abs(lo), abs(hi), 1e-300))


@dataclass
class _Slice:
    log_weight: float
    theta: np.ndarray  # minimizer over the complement
    covariance: np.ndarray  # conditional covariance over the complement
    loss: float
    tangent: np.ndarray  # d theta*/d theta_j: how the complement's minimizer moves along the slices
    trusted: bool  # the minimum is the model's near its minimum, not an understated best reached


def valley_posterior(problem: InverseProblem, fit: Evaluation, s2: float | None = None, *,
                     wells: Sequence[np.ndarray] = ()) -> Posterior | None:
    """The posterior mixture around a least-squares fit (module docstring), at the noise variance s2
    of the whitened residual (default: its estimate at the fit); None when the fit has no Jacobian,
    too few observations (m <= n) or a singular J'J.

    ``wells`` are other points of the valley (a global phase's candidates): the march from the fit
    stops at the first barrier, where the loss between two wells rises ~30 s^2 on the paper scenario
    at sigma = 1, so a well beyond it that fits as well as the fit's (the truth's, when noise made an
    alias fit better) would get no weight. On each side, the well nearest the fit in theta_j beyond
    the ground covered is sliced on the same grid and, unless negligible, marched out from like the
    fit. Nearest, not lowest: a candidate sits at its piece's midpoint with the radius at contact, so
    its loss says little of its well's floor (on one sigma = 1 trial the truth's piece scanned 72 s^2
    above the fit, and its well's floor lies 3.4 s^2 above it).
    """
    jac = fit.jacobian
    if jac is None:
        return None
    m, n = jac.shape
    if m <= n:
        return None
    s2 = fit.loss / (m - n) if s2 is None else s2
    try:
        covariance = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(covariance)) or np.any(np.diag(covariance) <= 0):
        return None
    j = _slicing_coordinate(problem, covariance)
    complement = np.eye(n)[:, [k for k in range(n) if k != j]]
    step = SLICE_SPACING_SD * np.sqrt(covariance[j, j])
    solves_before = problem.forward_solves
    march = _March(problem, complement, s2, j, fit.theta[j], step)
    march.out_from(_slice(problem, fit, complement, s2, COMPLEMENT_STEPS))
    for side in (1.0, -1.0):
        edge = max(march.covered) if side > 0 else min(march.covered)
        beyond = [w for w in wells if side * (march.index(w[j]) - edge) > 1]
        if not beyond:
            continue
        well = min(beyond, key=lambda w: abs(w[j] - fit.theta[j]))
        guess = np.array(well, dtype=float)
        guess[j] = fit.theta[j] + march.index(well[j]) * step
        try:
            found = march.slice_at(guess, COMPLEMENT_STEPS)
            if found.log_weight < march.best_log_weight - FAR_WELL_LOG_WEIGHT:
                continue
            if not found.trusted:
                found = march.slice_at(found.theta, STOPPING_STEPS)
        except ForwardSolveError:
            continue
        if found.log_weight >= march.best_log_weight - STOP_LOG_WEIGHT:
            march.out_from(found)
    slices = march.slices
    log_weights = np.array([s.log_weight for s in slices])
    weights = np.exp(log_weights - log_weights.max())
    lowest = min(slices, key=lambda s: s.loss)
    means = np.array([s.theta for s in slices])
    return Posterior(
        weights=weights / weights.sum(),
        means=means,
        covariances=np.array([s.covariance for s in slices]),
        coordinate=j,
        step=step,
        evaluations=problem.forward_solves - solves_before,
        lowest=(lowest.loss, lowest.theta),
    )


class _March:
    """Slices at theta_j = origin + i * step, marched out both ways from a start until negligible."""

    def __init__(self, problem: InverseProblem, complement: np.ndarray, s2: float, j: int, origin: float, step: float):
        self.problem, self.complement, self.s2, self.j, self.origin, self.step = problem, complement, s2, j, origin, step
        self.slices: list[_Slice] = []
        self.covered: set[int] = set()

    @property
    def best_log_weight(self) -> float:
        return max(s.log_weight for s in self.slices)

    def index(self, value: float) -> int:
        return int(round((value - self.origin) / self.step))

    def _add(self, found: _Slice) -> None:
        self.slices.append(found)
        self.covered.add(self.index(found.theta[self.j]))

    def slice_at(self, theta: np.ndarray, steps: int) -> _Slice:
        """The slice through theta (projected onto the bounds), minimized over the complement in ``steps`` steps."""
        return _slice(self.problem, self.problem.evaluate(self.problem.project(theta)), self.complement, self.s2, steps)

    def out_from(self, start: _Slice) -> None:
        self._add(start)
        for direction in (1.0, -1.0):
            previous, before = start, None
            for _ in range(MAX_SLICES_EACH_WAY):
                # The valley floor bends: the first slice starts along the floor's tangent at the start, the
                # next ones on the line through the last two minimizers (their position along theta_j is
                # exact either way: the complement moves only the other parameters).
                guess = previous.theta + direction * self.step * previous.tangent if before is None else 2 * previous.theta - before.theta
                if self.index(guess[self.j]) in self.covered:
                    break  # another march's ground
                try:
                    found = self.slice_at(guess, COMPLEMENT_STEPS)
                    if found.log_weight < self.best_log_weight - STOP_LOG_WEIGHT and not found.trusted:
                        # About to stop the march on a slice whose weight may only be understated: minimize it properly.
                        found = self.slice_at(found.theta, STOPPING_STEPS)
                except ForwardSolveError:
                    break
                if self.index(found.theta[self.j]) in self.covered:
                    break  # projected onto a slice already taken (a bound of theta_j)
                self._add(found)
                previous, before = found, previous
                if found.log_weight < self.best_log_weight - STOP_LOG_WEIGHT:
                    break


def _slicing_coordinate(problem: InverseProblem, covariance: np.ndarray) -> int:
    """The parameter the slices fix: of the rotation rates (all parameters if none), the one the long
    axis of the confidence region (in typical scales) moves most.

    Why a rotation rate: the radii and initial states enter the QP's right-hand side only, so at a
    fixed rate the equilibrium is piecewise affine in them (affine while the active set holds), each
    slice's loss piecewise quadratic, and one Gauss-Newton step over them is exact on a piece.
    """
    scales = problem.scales
    _, vectors = np.linalg.eigh(covariance / np.outer(scales, scales))
    share = np.abs(vectors[:, -1])
    rates = [k for k, entry in enumerate(getattr(problem, "entries", [])) if entry.kind == "rotation_rate"]
    candidates = rates or list(range(len(share)))
    return int(max(candidates, key=lambda k: share[k]))


def _slice(problem: InverseProblem, evaluation: Evaluation, complement: np.ndarray, s2: float, steps: int) -> _Slice:
    """Damped Gauss–Newton over the complement from `evaluation` (at most ``steps`` steps), then its
    Laplace weight.

    The loss is piecewise smooth, so the quadratic model is trusted only near its minimum: a step
    is tried whole, then at half, and kept only if it lowers the loss; the slice's minimum is
    the model's prediction once the predicted decrease is below TRUSTED_DECREASE s^2, else the
    best loss actually reached (which can only understate the slice's weight).
    """
    current = evaluation
    n = len(current.theta)
    if complement.shape[1] == 0:
        return _Slice(-current.loss / (2 * s2), current.theta, np.zeros((n, n)), current.loss, np.zeros(n), True)
    for _ in range(steps):
        model = _complement_model(current, complement)
        if model is None or model[2] <= TRUSTED_DECREASE * s2:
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
        return _Slice(-np.inf, current.theta, np.zeros((n, n)), current.loss, np.zeros(n), False)
    inverse, delta, decrease = model
    theta, loss = current.theta, current.loss
    trusted = decrease <= TRUSTED_DECREASE * s2
    if trusted:
        theta, loss = problem.project(current.theta + complement @ delta), max(loss - decrease, 0.0)
    sign, logdet = np.linalg.slogdet(inverse)
    log_weight = -loss / (2 * s2) + 0.5 * logdet if sign > 0 else -np.inf
    # Along the slices, the complement's minimizer moves by -(B'J'JB)^-1 B'J'J e_j per unit of theta_j.
    jac = current.jacobian
    assert jac is not None  # _complement_model used it
    axis = np.ones(n)
    axis[complement.any(axis=1)] = 0.0
    tangent = axis - complement @ (inverse @ ((jac @ complement).T @ (jac @ axis)))
    return _Slice(log_weight, theta, s2 * complement @ inverse @ complement.T, loss, tangent, trusted)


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
