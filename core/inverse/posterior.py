"""The valley along omega-rho, sliced: the flat-prior posterior, and the likelihood-ratio intervals `auto` reports.

With Gaussian noise on the whitened residual (core.inverse.problem) of variance s^2, the likelihood
is exp(-||r(theta)||^2 / (2 s^2)), so under a flat prior the posterior is

    pi(theta) ∝ exp(-||r(theta)||^2 / (2 s^2)),    s^2 = 1 (sds given) or ||r(theta_hat)||^2 / (m - n).

Why not the Gauss–Newton interval at the fit: on the paper scenario the valley has alias minima,
where the plane binds at two consecutive steps instead of one. Their noiseless loss is only 14.5 and
21.5 m^2 above the truth's (omega 0.0160 and 0.0141 against 0.0150), within a few local sds of it, so
the local curvature at the fit misses probability that is really there (Gauss–Newton intervals
covered 64-83% at sigma 2-20 in the calibration study).

The integral is a profile quadrature. The slices fix one parameter theta_j (a rotation rate, see
_slicing_coordinate) at equal steps t_i = theta_hat_j + i h, h = SLICE_SPACING_SD marginal sds,
marched outwards from the fit until the posterior is negligible; in each, the loss is minimized over
the other parameters (the complement, columns B of the identity) by Gauss–Newton, and the complement
is integrated by Laplace:

    w_i ∝ exp(-L*_i / (2 s^2)) det(B'J'JB)^(-1/2),    theta | t_i ~ N(theta*_i, s^2 B (B'J'JB)^-1 B').

The posterior is the mixture sum_i w_i N(theta*_i, C_i), whose mean, covariance and equal-tailed
credible intervals are returned.

Intervals. The credible intervals are not what `auto` reports: at sigma = 2 on the paper scenario
they covered the truth in 88% / 87% (omega / rho) of 300 trials. Noise that moves the fit towards an
alias also makes that alias fit better, so the alias takes posterior mass and the interval's other
end closes in on the fit, past the truth. Posterior.intervals are confidence intervals instead: the
values of a parameter that a profile likelihood-ratio test at level 95% does not reject. The test's
statistic, (min L with the parameter held - min L) / s^2, is chi-square(1) in one regular well, but
with an alias within reach its 95% point is higher (a second well can undercut the truth's), and
where, depends on the aliases' place. So each candidate's critical value is simulated at the
candidate itself (a parametric bootstrap: data drawn around the fit constrained to it), through the
slices' own linear models of the residual, with no forward solve (_LikelihoodRatioSet). With one
sharp minimum this is the Gauss–Newton interval.
"""

from __future__ import annotations

import hashlib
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
# A slicing whose march was cut short by MAX_SLICES_EACH_WAY is redone at twice the step, at most this many times.
MAX_STEP_DOUBLINGS = 3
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
# Cells per slice spacing of the refined mixture that the quantiles are read from (Posterior.credible_intervals).
REFINE = 8
# The likelihood-ratio intervals (Posterior.intervals): cells per slice spacing of the interpolated
# models (the minimum over cells half a spacing apart is within 1/16 s^2 of a quadratic well's floor),
# noise draws per candidate's critical value (its 95% point to ~0.3 of a chi-square's 3.84: ~0.1 sd
# of noise in an end inside a well; an alias whose statistic lies within that of its cut gets more, see
# NEAR_CUT_Z, since the end moves by whole sds with its decision), and candidates per non-slicing parameter
# over the range where the profile is within PROFILE_REACH s^2 of the minimum (PROFILE_CRITICAL_POINTS
# of them simulated, the critical value interpolated between, then simulated at the cut's crossings).
CELLS_PER_SPACING = 2
DRAWS = 500
# A candidate whose statistic lies within NEAR_CUT_Z binomial sds of the rank its critical value is read
# at (at 500 draws: within the 466th to 485th of the simulated statistics) is undecided by the draws: its
# critical value is read from DRAWS_NEAR_CUT[0] more as well, and if still undecided from DRAWS_NEAR_CUT[1]
# more again (2500 in all narrow the band 2.2x). Such candidates are few (the ends, and an alias about as
# likely as the cut: ~4 a learn at sigma = 5), yet the extra draws take the intervals' time from 12 to
# 21 ms at sigma = 5 (a learn's median moved by less than the machine's noise, ~2 ms in 140).
NEAR_CUT_Z = 2.0
DRAWS_NEAR_CUT = (500, 1500)
PROFILE_POINTS = 41
PROFILE_CRITICAL_POINTS = 11
PROFILE_REACH = 25.0
# Rounds of simulating at the candidates either side of the cut's crossings (each round only those not yet simulated).
MAX_CROSSING_ROUNDS = 4
# The set is built in an orthonormal basis of the slices' residuals and Jacobian columns (data x
# slices x (parameters + 1) doubles); beyond this many entries (~400 MB) the intervals are Gauss–Newton's.
MAX_BASIS_ENTRIES = 50_000_000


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
    residuals: np.ndarray  # (S, m): each slice's whitened residual at its minimizer (its linear model's value)
    jacobians: np.ndarray  # (S, m, n): ... and its whitened Jacobian
    s2: float  # the noise variance of the whitened residual the slices were weighed with

    @property
    def significant_slices(self) -> int:
        """The slices within exp(-STOP_LOG_WEIGHT) of the heaviest: a likelihood-ratio set needs two."""
        return int(np.sum(self.weights >= np.exp(-STOP_LOG_WEIGHT) * self.weights.max()))

    @property
    def mean(self) -> np.ndarray:
        return self.weights @ self.means

    @property
    def covariance(self) -> np.ndarray:
        spread = self.means - self.mean
        return np.einsum("s,sij->ij", self.weights, self.covariances) + (self.weights[:, None] * spread).T @ spread

    def intervals(self, level: float = 0.95, wanted: Sequence[int] | None = None) -> np.ndarray | None:
        """(n, 2) confidence intervals: per parameter, the hull of the values that a level-``level``
        profile likelihood-ratio test does not reject, its critical value simulated at each candidate
        value (module docstring, "Intervals"; _LikelihoodRatioSet). No forward solves: the slices'
        Gauss–Newton models stand in for the forward map. Only the ``wanted`` parameters' (default
        all; NaN rows for the others): each costs a profile, whose simulation grows with n. None when
        the set cannot be built (fewer than two slices of weight, or too large: _LikelihoodRatioSet.of)."""
        found = _LikelihoodRatioSet.of(self)
        return None if found is None else found.intervals(level, wanted)

    def credible_intervals(self, level: float = 0.95) -> np.ndarray:
        """(n, 2) equal-tailed credible intervals of each marginal: its (1-level)/2 and (1+level)/2 quantiles.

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


class _LikelihoodRatioSet:
    """The Neyman construction behind Posterior.intervals, on the valley's slices.

    Each slice i carries a linear model of the whitened residual, r(theta) ~ r_i + J_i (theta - theta_i),
    exact in the complement on a piece and good over a slice spacing in theta_j. CELLS_PER_SPACING
    cells per spacing interpolate the models between neighbouring slices (linearly in theta_j); a cell
    c's loss at theta_j = t_c is then its model minimized over the complement, L_c = ||P_c r_c||^2, P_c
    the projection off the span of J_c B. Everything is in units of s^2.

    For theta_j: the statistic at cell c is Lambda_c = L_c - min L (the profile likelihood ratio; the
    minimum over the cells, each free to move within its own half spacing along theta_j, _Projected),
    and the critical value at a slice k is the LEVEL quantile of the same statistic on data simulated
    at slice k's fit, y = x(theta_k) + s e: the cells' losses are quadratic in e, so a draw costs dot
    products. Between slices the critical value is interpolated. For another parameter p: the
    statistic at p = v is the loss minimized over the cells and the rest of the complement with p
    fixed, less the minimum; the data are simulated at that constrained fit. A candidate is kept when
    its statistic is at most its critical value; the interval is the kept candidates' hull, its ends
    interpolated linearly.

    The draws are of e projected onto the span W of the slices' residuals and Jacobian columns (no
    loss differs outside it), so a draw is dim W normals; the same draws serve every candidate, seeded
    by the data (_seed_of), and a candidate they leave undecided gets more (NEAR_CUT_Z).
    """

    def __init__(self, posterior: Posterior, keep: np.ndarray) -> None:
        j, step = posterior.coordinate, posterior.step
        s = np.sqrt(posterior.s2)
        order = np.flatnonzero(keep)[np.argsort(posterior.means[keep, j])]
        theta, residual, jacobian = posterior.means[order], posterior.residuals[order] / s, posterior.jacobians[order] / s
        m, n = jacobian.shape[1:]
        # Cells: every slice, and CELLS_PER_SPACING - 1 between neighbours one spacing apart (one march's ground).
        pieces, is_slice = [], []
        for i in range(len(order)):
            pieces.append((i, i, 0.0))
            is_slice.append(True)
            if i + 1 < len(order) and theta[i + 1, j] - theta[i, j] <= step * (1 + 1e-6):
                for f in np.arange(1, CELLS_PER_SPACING) / CELLS_PER_SPACING:
                    pieces.append((i, i + 1, float(f)))
                    is_slice.append(False)
        lo, hi, f = (np.array(column) for column in zip(*pieces, strict=True))
        mix = lambda a: (1 - f).reshape(-1, *[1] * (a.ndim - 1)) * a[lo] + f.reshape(-1, *[1] * (a.ndim - 1)) * a[hi]
        # Coordinates in an orthonormal basis W of every residual and Jacobian column: the losses' dependence
        # on the noise is through W'e alone.
        stack = np.concatenate([residual.T, jacobian.transpose(1, 0, 2).reshape(m, -1)], axis=1)
        basis = np.linalg.qr(stack)[0]
        self.j, self.n, self.step = j, n, step
        self.theta = mix(theta)
        self.residual = mix(residual @ basis)
        self.jacobian = mix(basis.T @ jacobian)  # a batched BLAS product (einsum's loop took 9x as long at m = 10^4)
        self.is_slice = np.array(is_slice)
        self.spacing = step / CELLS_PER_SPACING
        rng = np.random.default_rng(_seed_of(residual))
        self.draws = rng.standard_normal((basis.shape[1], DRAWS))
        self._rng = rng
        self._near_cut: list[np.ndarray] = []  # each stage's extra draws, from the same stream when first needed
        self._global_near_cut: list[_Projected] = []
        self.refined = 0  # extra stages simulated, over all candidates
        self.complement = [k for k in range(n) if k != j]
        self.global_fit = _Projected(self.residual, self._orthonormal(self.complement), self.jacobian[:, :, j],
                                     self.spacing / 2, self.draws)
        self.minimum = float(self.global_fit.observed().min())

    @classmethod
    def of(cls, posterior: Posterior) -> _LikelihoodRatioSet | None:
        """The set on the slices of positive weight (a singular slice has none); None with fewer than two
        within exp(-STOP_LOG_WEIGHT) of the heaviest, or when the basis of their residuals and Jacobian
        columns would exceed MAX_BASIS_ENTRIES."""
        keep = posterior.weights > 0
        m, n = posterior.jacobians.shape[1:]
        # Two slices at least must carry weight: a set on one (its neighbours negligible, or failed) knows the
        # valley no wider than that slice's models reach. A sigma = 20 fit whose local sd was 9x the truth's
        # had slices so far apart that one held all the weight, and the set's interval was 1/50 of the local
        # bound's width, without the estimate.
        if posterior.significant_slices < 2 or m * keep.sum() * (n + 1) > MAX_BASIS_ENTRIES:
            return None
        return cls(posterior, keep)

    def _orthonormal(self, columns: list[int]) -> np.ndarray:
        """(C, d, len(columns)): per cell, an orthonormal basis of the span of those Jacobian columns."""
        if not columns:
            return np.zeros(self.jacobian.shape[:2] + (0,))
        return np.linalg.qr(self.jacobian[:, :, columns])[0]

    def intervals(self, level: float, wanted: Sequence[int] | None = None) -> np.ndarray:
        asked = set(range(self.n) if wanted is None else wanted)
        out = np.full((self.n, 2), np.nan)
        if self.j in asked:
            out[self.j] = self._slicing_interval(level)
        for p in self.complement:
            if p in asked:
                out[p] = self._profile_interval(p, level)
        return out

    @staticmethod
    def _critical(statistic: np.ndarray, level: float) -> float:
        """The level quantile of the simulated statistic (an order statistic: no interpolation needed at this
        many draws)."""
        rank = min(int(np.ceil(level * len(statistic))) - 1, len(statistic) - 1)
        return float(np.partition(statistic, rank)[rank])

    @staticmethod
    def _band(simulated: np.ndarray, level: float) -> tuple[float, float]:
        """The simulated statistics NEAR_CUT_Z binomial sds either side of the rank the critical value is read at:
        a statistic between them is undecided by these draws."""
        n = len(simulated)
        spread = NEAR_CUT_Z * np.sqrt(n * level * (1 - level))
        low, high = (min(max(int(np.ceil(level * n + z * spread)) - 1, 0), n - 1) for z in (-1, 1))
        ordered = np.partition(simulated, (low, high))
        return float(ordered[low]), float(ordered[high])

    @classmethod
    def _undecided(cls, observed: float, simulated: np.ndarray, level: float) -> bool:
        low, high = cls._band(simulated, level)
        return low <= observed <= high

    def _at_stage(self, models: list[_Projected], stage: int, build) -> _Projected:
        """``models[stage]``: a model on that stage's extra draws, ``build(draws)``, each built when first
        needed (the draws too, from the data-seeded stream, stage by stage)."""
        while len(self._near_cut) <= stage:
            self._near_cut.append(self._rng.standard_normal((self.draws.shape[0], DRAWS_NEAR_CUT[len(self._near_cut)])))
        while len(models) <= stage:
            models.append(build(self._near_cut[len(models)]))
        return models[stage]

    def _critical_value(self, observed: float, simulate, level: float) -> tuple[float, tuple[float, float]]:
        """The critical value from ``simulate(stage)`` (the statistic per draw; stage None: the set's draws,
        else that stage's extra ones), with each further stage while the draws so far leave it undecided;
        and the band of the draws it was read from."""
        simulated = simulate(None)
        for stage in range(len(DRAWS_NEAR_CUT)):
            if not self._undecided(observed, simulated, level):
                break
            self.refined += 1
            simulated = np.concatenate([simulated, simulate(stage)])
        return self._critical(simulated, level), self._band(simulated, level)

    def _slicing_interval(self, level: float) -> tuple[float, float]:
        slices = np.flatnonzero(self.is_slice)
        statistic = self.global_fit.observed(offset=False) - self.minimum
        t = self.theta[:, self.j]

        def simulate(k: int, stage: int | None) -> np.ndarray:
            null = self.global_fit.fitted(k, offset=False)  # the candidate is theta_j = t_k itself
            fit = self.global_fit if stage is None else self._global_fit_at(stage)
            # At its own fit the cell's residual is in its span, so its loss is -||U_k'e||^2 (less ||e||^2).
            own = -np.einsum("kN,kN->N", fit.span_draws[k], fit.span_draws[k], dtype=np.float64)
            return own - fit.simulated(null).min(axis=0)

        simulated = [simulate(int(k), None) for k in slices]
        # Cells between slices take their cut, and its band, interpolated from the two slices': where such a
        # cell is undecided (an alias's floor can lie between slices), both slices get the extra draws.
        for stage in range(len(DRAWS_NEAR_CUT)):
            bands = np.array([self._band(values, level) for values in simulated])
            low, high = (np.interp(t, t[slices], bands[:, side]) for side in (0, 1))
            wanted = _bracketing(slices, np.flatnonzero((low <= statistic) & (statistic <= high)))
            if not wanted:
                break
            for i in wanted:
                self.refined += 1
                simulated[i] = np.concatenate([simulated[i], simulate(int(slices[i]), stage)])
        cut = np.interp(t, t[slices], [self._critical(values, level) for values in simulated])
        return _kept_hull(t, statistic - cut, self.spacing)

    def _global_fit_at(self, stage: int) -> _Projected:
        """The global fit's model on a stage's extra draws."""
        return self._at_stage(self._global_near_cut, stage, lambda draws: _Projected(
            self.residual, self.global_fit.span, self.jacobian[:, :, self.j], self.spacing / 2, draws))

    def _profile_interval(self, p: int, level: float) -> tuple[float, float]:
        rest = [k for k in self.complement if k != p]
        held = _Projected(self.residual, self._orthonormal(rest), self.jacobian[:, :, self.j], self.spacing / 2, self.draws,
                          direction=self.jacobian[:, :, p],
                          origin=self.theta[:, p])
        # The candidates: PROFILE_POINTS values of p over the range where some cell's profile is within
        # PROFILE_REACH of the minimum. Beyond it nothing is kept: a critical value that high would be the
        # 1 - 1e-6 point of a chi-square with one degree of freedom.
        low, high = held.reach(self.minimum + PROFILE_REACH)
        values = np.linspace(low, high, PROFILE_POINTS)
        observed = [held.observed(v) for v in values]  # (C,) per candidate: the statistic, and where its null lies
        statistic = np.array([cells.min() for cells in observed]) - self.minimum
        # The critical value moves with the null's place in the valley, not with the data's noise: simulated at
        # PROFILE_CRITICAL_POINTS of the candidates and interpolated between them, then at both candidates
        # of every crossing of the cut (it jumps where an alias comes into reach, and a straight line
        # between points a sd apart misplaced an end by 0.8 sd), until every crossing's are simulated.
        critical: dict[int, float] = {}
        bands: dict[int, tuple[float, float]] = {}
        wanted = {int(np.argmin(statistic))} | {
            int(i) for i in np.linspace(0, PROFILE_POINTS - 1, PROFILE_CRITICAL_POINTS).round() if statistic[int(i)] <= PROFILE_REACH}
        held_near_cut: list[_Projected] = []

        def on(stage):
            if stage is None:
                return held, self.global_fit
            constrained = self._at_stage(held_near_cut, stage, lambda draws: _Projected(
                self.residual, held.span, self.jacobian[:, :, self.j], self.spacing / 2, draws,
                direction=self.jacobian[:, :, p], origin=self.theta[:, p]))
            return constrained, self._global_fit_at(stage)

        for _ in range(MAX_CROSSING_ROUNDS):
            for i in sorted(wanted - critical.keys()):
                null = held.fitted(int(np.argmin(observed[i])), values[i])

                def simulate(stage, null=null, v=values[i]):
                    constrained, free = on(stage)
                    return constrained.simulated(null, v).min(axis=0) - free.simulated(null).min(axis=0)

                critical[i], bands[i] = self._critical_value(float(statistic[i]), simulate, level)
            at = sorted(critical)
            excess = statistic - np.interp(values, values[at], [critical[i] for i in at])
            crossings = np.flatnonzero((excess[:-1] <= 0) != (excess[1:] <= 0))
            # ... and at every candidate undecided by the band interpolated to it (an alias just past an
            # interpolated cut crosses nothing), which is then simulated, with more draws if still undecided.
            band_low, band_high = (np.interp(values, values[at], [bands[i][side] for i in at]) for side in (0, 1))
            wanted = {int(i) for c in crossings for i in (c, c + 1)} | {
                int(i) for i in np.flatnonzero((band_low <= statistic) & (statistic <= band_high))}
            if wanted <= critical.keys():
                break
        return _kept_hull(values, excess, values[1] - values[0])


class _Projected:
    """The cells' losses with parameters minimized out by their linear models, as quadratics in the
    simulated noise. At cell c, for data residual b + e (e the noise; b = 0, e = 0: the observed data):

        min over delta, |tau| <= half  of  ||a_c + U_c delta + tau u_c - b - e||^2 - ||e||^2,

    a_c = r_c (+ g_c (v - origin_c) with a held parameter at v along ``direction`` g), U_c an orthonormal
    basis of the free complement's columns, and tau the slicing coordinate's offset from the cell's,
    within the cell (the linear model's reach). The offset matters with a parameter held: across a
    tilted valley the loss at a fixed value of it rises much faster in theta_j than along the floor,
    so cells half a marginal sd apart would miss its minimum by several s^2."""

    def __init__(self, residual: np.ndarray, span: np.ndarray, along: np.ndarray, half: float, draws: np.ndarray, *,
                 direction: np.ndarray | None = None, origin: np.ndarray | None = None) -> None:
        self.residual, self.span, self.draws, self.half = residual, span, draws, half
        self.direction = np.zeros_like(residual) if direction is None else direction
        self.origin = np.zeros(len(residual)) if origin is None else origin
        # Everything a candidate needs is a few numbers per cell: the loss is quadratic in the held value v.
        dot = lambda x, y: np.einsum("cd,cd->c", x, y)
        self.rr, self.rg, self.gg = dot(residual, residual), dot(residual, self.direction), dot(self.direction, self.direction)
        self.r_span, self.g_span = self._on_span(residual), self._on_span(self.direction)
        self.along = along - np.matmul(self.span, self._on_span(along)[..., None])[..., 0]
        self.along2 = dot(self.along, self.along)
        self.ur, self.ug = dot(self.along, residual), dot(self.along, self.direction)
        # The draws' terms in single precision (the losses' differences are tens of s^2: 1e-5 of them is
        # far below the quantiles' sampling error), which halves the simulation's time.
        self.residual_draws = (residual @ draws).astype(np.float32)
        self.direction_draws = (self.direction @ draws).astype(np.float32)
        self.along_draws = (self.along @ draws).astype(np.float32)
        self.span_draws = np.matmul(self.span.transpose(0, 2, 1), draws).astype(np.float32)
        self.along2_single = self.along2.astype(np.float32)

    def _on_span(self, x: np.ndarray) -> np.ndarray:
        """U_c'x per cell: x one vector (d,) for all cells, or one per cell (C, d); (C, k)."""
        transposed = self.span.transpose(0, 2, 1)
        return np.matmul(transposed, x) if x.ndim == 1 else np.matmul(transposed, x[..., None])[..., 0]

    def _with_offset(self, loss: np.ndarray, slope: np.ndarray) -> np.ndarray:
        """loss + min over |tau| <= half of (2 tau slope + tau^2 ||u||^2), per cell (rows)."""
        curvature = (self.along2 if slope.ndim == 1 else self.along2_single[:, None])
        tau = np.clip(-slope / np.maximum(curvature, np.finfo(np.float32).tiny), -self.half, self.half)
        return loss + tau * (2 * slope + tau * curvature)

    def _shift(self, v: float) -> np.ndarray:
        return v - self.origin

    def observed(self, v: float = 0.0, *, offset: bool = True) -> np.ndarray:
        """(C,) each cell's minimized loss on the observed data (at the cell's own theta_j unless ``offset``)."""
        shift = self._shift(v)
        projected = self.r_span + shift[:, None] * self.g_span
        loss = self.rr + shift * (2 * self.rg + shift * self.gg) - np.einsum("ck,ck->c", projected, projected)
        return self._with_offset(loss, self.ur + shift * self.ug) if offset else loss

    def fitted(self, cell: int, v: float = 0.0, *, offset: bool = True) -> np.ndarray:
        """The residual of the cell's constrained fit to the observed data (at the cell's own theta_j
        unless ``offset``): where data are simulated."""
        a = self.residual[cell] + self._shift(v)[cell] * self.direction[cell]
        span = self.span[cell]
        off = a - span @ (span.T @ a)
        if not offset:
            return off
        u = self.along[cell]
        tau = float(np.clip(-(u @ a) / max(self.along2[cell], np.finfo(float).tiny), -self.half, self.half))
        return off + tau * u

    def reach(self, loss: float) -> tuple[float, float]:
        """The range of the held parameter over which some cell's loss, at its own theta_j, is at most ``loss``."""
        aa = self.rr - np.einsum("ck,ck->c", self.r_span, self.r_span)
        ag = self.rg - np.einsum("ck,ck->c", self.r_span, self.g_span)
        gg = np.maximum(self.gg - np.einsum("ck,ck->c", self.g_span, self.g_span), np.finfo(float).tiny)
        centre = self.origin - ag / gg
        floor = aa - ag**2 / gg
        half = np.sqrt(np.maximum(loss - floor, 0.0) / gg)
        near = floor <= loss
        return float((centre - half)[near].min()), float((centre + half)[near].max())

    def simulated(self, null: np.ndarray, v: float = 0.0, *, offset: bool = True) -> np.ndarray:
        """(C, DRAWS) each cell's minimized loss (less ||e||^2) on data y = x(null) + e (at the cell's own
        theta_j unless ``offset``): with a = r_c + g_c (v - origin_c) - null,
        ||a||^2 - 2 a.e - ||U'a - U'e||^2, then the offset along theta_j."""
        single = lambda x: x.astype(np.float32)
        shift = self._shift(v)
        aa = (self.rr + shift * (2 * self.rg + shift * self.gg) - 2 * (self.residual @ null + shift * (self.direction @ null))
              + null @ null)
        a_span = self.r_span + shift[:, None] * self.g_span - self._on_span(null)
        a_draws = self.residual_draws + single(shift)[:, None] * self.direction_draws - single(null @ self.draws)[None]
        projected = single(a_span)[:, :, None] - self.span_draws
        loss = single(aa)[:, None] - 2 * a_draws - np.einsum("ckN,ckN->cN", projected, projected)
        if not offset:
            return loss
        slope = self.ur + shift * self.ug - self.along @ null
        return self._with_offset(loss, single(slope)[:, None] - self.along_draws)


def _bracketing(slices: np.ndarray, cells: np.ndarray) -> list[int]:
    """The positions in ``slices`` (sorted cell indices) of the slices each of ``cells`` is, or lies between."""
    positions: set[int] = set()
    for cell, after in zip(cells, np.searchsorted(slices, cells), strict=True):
        on_slice = after < len(slices) and slices[after] == cell
        positions.update(int(p) for p in ((after,) if on_slice else (after - 1, after)) if 0 <= p < len(slices))
    return sorted(positions)


def _seed_of(residuals: np.ndarray) -> int:
    """The draws' seed, from the data: the same data give the same intervals, while the draws' sampling
    error is independent from one data set to the next (one seed for all would shift every interval
    the same way: on 300 trials at sigma = 1, 500 draws from one seed narrowed them all by 6%)."""
    # Hashed in single precision, so that rounding in the last bits of a double (another machine's BLAS,
    # another thread count) does not change the draws.
    single = np.ascontiguousarray(residuals, dtype=np.float32)
    return int.from_bytes(hashlib.blake2b(single.tobytes(), digest_size=8).digest(), "little")


def _kept_hull(x: np.ndarray, excess: np.ndarray, spacing: float) -> tuple[float, float]:
    """The hull of {x : excess <= 0} over sorted candidates x, each end interpolated linearly to the
    crossing when its outer neighbour is adjacent (within ``spacing``), else the last kept candidate."""
    kept = np.flatnonzero(excess <= 0)
    if len(kept) == 0:  # nothing kept (the test rejects even the best cell): the best alone
        best = x[int(np.argmin(excess))]
        return float(best), float(best)
    first, last = kept[0], kept[-1]
    low, high = x[first], x[last]
    if first > 0 and x[first] - x[first - 1] <= spacing * (1 + 1e-6):
        low = x[first - 1] + (x[first] - x[first - 1]) * excess[first - 1] / (excess[first - 1] - excess[first])
    if last + 1 < len(x) and x[last + 1] - x[last] <= spacing * (1 + 1e-6):
        high = x[last] + (x[last + 1] - x[last]) * excess[last] / (excess[last] - excess[last + 1])
    return float(low), float(high)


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
    residual: np.ndarray  # the whitened residual at theta, by the Gauss–Newton model where theta is the model's
    jacobian: np.ndarray  # the whitened Jacobian it was modelled with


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
    fit; then the nearest beyond the new ground, and so on, until one is negligible (a flat sigma = 20
    valley can hold several marches' worth of weight). Nearest, not lowest: a candidate sits at its
    piece's midpoint with the radius at contact, so its loss says little of its well's floor (on one sigma = 1 trial the truth's piece scanned 72 s^2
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
    # A march that ran its MAX_SLICES_EACH_WAY slices and still saw weight (a sharp well at the fit in a long flat
    # valley: a sigma = 20 fit's steps were 1/15 of the truth's sd) would leave the rest of the valley out. The
    # slicing is then done again at twice the step, up to MAX_STEP_DOUBLINGS times.
    for _ in range(MAX_STEP_DOUBLINGS + 1):
        march = _March(problem, complement, s2, j, fit.theta[j], step)
        march.out_from(_slice(problem, fit, complement, s2, COMPLEMENT_STEPS))
        for side in (1.0, -1.0):
            march.out_to_wells(wells, side)
        if not march.truncated:
            break
        step *= 2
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
        step=march.step,
        evaluations=problem.forward_solves - solves_before,
        lowest=(lowest.loss, lowest.theta),
        residuals=np.array([s.residual for s in slices]),
        jacobians=np.array([s.jacobian for s in slices]),
        s2=s2,
    )


class _March:
    """Slices at theta_j = origin + i * step, marched out both ways from a start until negligible."""

    def __init__(self, problem: InverseProblem, complement: np.ndarray, s2: float, j: int, origin: float, step: float):
        self.problem, self.complement, self.s2, self.j, self.origin, self.step = problem, complement, s2, j, origin, step
        self.slices: list[_Slice] = []
        self.covered: set[int] = set()
        self.truncated = False  # some direction ran MAX_SLICES_EACH_WAY slices with the posterior not yet negligible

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

    def out_to_wells(self, wells: Sequence[np.ndarray], side: float) -> None:
        """On one side (+1 or -1 in theta_j), the wells beyond the ground covered, nearest the origin first,
        each sliced on the grid and marched out from, until one is negligible (valley_posterior)."""
        j = self.j
        tried: set[int] = set()
        while True:
            edge = max(self.covered) if side > 0 else min(self.covered)
            beyond = [w for w in wells if side * (self.index(w[j]) - edge) > 1 and self.index(w[j]) not in tried]
            if not beyond:
                return
            well = min(beyond, key=lambda w: abs(w[j] - self.origin))
            tried.add(self.index(well[j]))
            guess = np.array(well, dtype=float)
            guess[j] = self.origin + self.index(well[j]) * self.step
            try:
                found = self.slice_at(guess, COMPLEMENT_STEPS)
                if found.log_weight < self.best_log_weight - FAR_WELL_LOG_WEIGHT:
                    return
                if not found.trusted:
                    found = self.slice_at(found.theta, STOPPING_STEPS)
            except ForwardSolveError:
                continue
            if found.log_weight < self.best_log_weight - STOP_LOG_WEIGHT:
                return
            self.out_from(found)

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
            else:
                self.truncated = True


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
    assert current.jacobian is not None  # problem.evaluate computes it unless told not to
    if complement.shape[1] == 0:
        return _Slice(-current.loss / (2 * s2), current.theta, np.zeros((n, n)), current.loss, np.zeros(n), True,
                      current.residual, current.jacobian)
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
    jac = current.jacobian
    assert jac is not None
    if model is None:
        return _Slice(-np.inf, current.theta, np.zeros((n, n)), current.loss, np.zeros(n), False, current.residual, jac)
    inverse, delta, decrease = model
    theta, loss = current.theta, current.loss
    trusted = decrease <= TRUSTED_DECREASE * s2
    if trusted:
        theta, loss = problem.project(current.theta + complement @ delta), max(loss - decrease, 0.0)
    sign, logdet = np.linalg.slogdet(inverse)
    log_weight = -loss / (2 * s2) + 0.5 * logdet if sign > 0 else -np.inf
    # Along the slices, the complement's minimizer moves by -(B'J'JB)^-1 B'J'J e_j per unit of theta_j.
    axis = np.ones(n)
    axis[complement.any(axis=1)] = 0.0
    tangent = axis - complement @ (inverse @ ((jac @ complement).T @ (jac @ axis)))
    residual = current.residual + jac @ (theta - current.theta)
    return _Slice(log_weight, theta, s2 * complement @ inverse @ complement.T, loss, tangent, trusted, residual, jac)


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
