"""The inverse game job: demonstrations in, hyperplane parameters with 95% intervals and bounds out.

Methods:
- ``adam``: the paper's Algorithm 1 (core.inverse.optimizers.adam) from the scenario's guess.
- ``auto``: maximum likelihood. A contact-curve scan (core.inverse.global_phase) for a start in the
  right basin, a short Levenberg-Marquardt race from the best candidates on the implicit Jacobian,
  then LM to the weighted least-squares fit (the noise model's weights, core.inverse.problem).

Every fit is then tested against the noise floor the data imply (core.inverse.noise_floor). A poor
fit makes `auto` widen its search (the scan again, the data's gaps filled with the fit's equilibrium,
every piece of the curve sampled at three points); a fit still poor is reported as ``poor_fit``,
without intervals. Otherwise each learned omega and rho gets:

- its local Cramer-Rao sd at the estimate, sqrt(diag(s^2 (J'J)^-1)), s^2 = 1 when the request gives
  the noise sds (the residual is whitened) and ||r||^2 / (m - n) otherwise;
- a 95% interval: for an inexact `auto` fit, the values a 95% profile likelihood-ratio test does not
  reject, each candidate's critical value simulated at it on the slices of the omega-rho valley
  (core.inverse.posterior; interval_method "likelihood_ratio"), because the valley's alias minima
  (the plane binding at two steps) lie within a few sd of the truth and the local curvature knows
  nothing of them (Gauss-Newton intervals covered 78% at sigma 2); otherwise (an exact fit with the
  sd estimated, or `adam`) the Gauss-Newton interval theta +- t_{0.975, m-n} sqrt(diag cov), with the
  normal quantile when the sd is given.

docs/estimation.md says why this estimator, and what the calibration study measured.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import t as student_t

from core.errors import ForwardSolveError, InvalidModelError
from core.forward.solve import solve
from core.inverse.global_phase import scan_start
from core.inverse.noise_floor import FitTest, FreeFit, fit_test, free_fit
from core.inverse.optimizers import ADAM_GRADIENT_TOLERANCE, ADAM_LEARNING_RATES, Trace, adam, levenberg_marquardt
from core.inverse.posterior import valley_posterior
from core.inverse.problem import Evaluation, InverseProblem
from schemas import LearnDiagnostics, LearnedHyperplane, LearnRequest, LearnResult, NoiseReport

NORMAL_QUANTILE_95 = 1.959963984540054
CONFIDENCE_LEVEL = 0.95
# `auto`: how many times a poor fit widens the search (each: one scan and one race).
WIDENINGS = 2
# `auto`: how many of the best scanned points start a short LM heat, and how long each heat is.
RACE_STARTS = 3
RACE_ITERATIONS = 2
# LM stops within sqrt(this) noise sds of the minimum (optimizers.levenberg_marquardt).
NOISE_RESOLUTION = 1e-3
# A posterior slice this many noise variances below the answer's loss is polished (and wins if lower): small, since
# the slices are 1 sd apart and may miss an alias well's floor by a few tenths of s^2 (a grid search found
# lower minima for 23% of sigma-5 fits at 0.5, 10% at 0.05).
POLISH_GAIN = 0.05
POLISH_ITERATIONS = 10
# Slicings of the valley at most: one whose lowest slice polishes into an answer its intervals miss is done again from it.
VALLEY_ROUNDS = 3
# A fit whose RMS residual (m, m/s) is below this is exact to the forward solver's accuracy (~1e-5).
EXACT_FIT_RMS = 1e-4
# A parameter whose scaled Jacobian column, or whose null direction, is below this fraction of the
# largest singular value is undetermined by the data: it gets no interval.
UNDETERMINED_RELATIVE = 1e-6
NULL_DIRECTION_SHARE = 0.1
# The probe of one-sided parameters at an exact fit: step (in typical scales) and the share of the
# predicted loss rise below which a side counts as flat (a real kink side rose by ~1e-2 of it, a flat
# side by ~1e-13: solver noise).
ONE_SIDED_STEP = 1e-3
ONE_SIDED_SHARE = 1e-4


def _as_request(request: LearnRequest | dict[str, Any]) -> LearnRequest:
    """Validate a dict (pydantic.ValidationError names the field) or pass a LearnRequest through."""
    return request if isinstance(request, LearnRequest) else LearnRequest.model_validate(request)


def learn(
    request: LearnRequest | dict[str, Any],
    *,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> LearnResult:
    """Learn (omega, rho) per couple, and optionally initial states, from observed trajectories.

    Raises pydantic.ValidationError for bad input (naming the field), and InvalidModelError when
    the game at the request's own initial guess has no solved equilibrium (no gradient exists there).
    """
    request = _as_request(request)
    started = time.perf_counter()
    progress = _monotone(progress)
    settings = request.learn
    problem = InverseProblem(request.all_demonstrations(), settings)
    try:
        start = problem.evaluate(problem.theta0)
    except ForwardSolveError as error:
        raise InvalidModelError(f"the game at the initial guess cannot be solved, so there is no gradient: {error}") from error
    floor = _Floor(problem, settings.noise.known)

    if settings.method == "adam":
        rates = {**ADAM_LEARNING_RATES, **(settings.learning_rates or {})}
        # The contract's default tolerance (1e-6) is for `auto`; Adam keeps the reference's stop
        # unless the request sets a tolerance explicitly.
        tolerance = settings.tolerance if "tolerance" in settings.model_fields_set else ADAM_GRADIENT_TOLERANCE
        trace = adam(problem, start, max_iterations=settings.max_iterations, gradient_tolerance=tolerance,
                     learning_rates=rates, progress=progress, cancel=cancel)
    else:
        trace = _auto(problem, start, settings.max_iterations, settings.tolerance, floor, progress, cancel)
    report = _uncertainty(problem, trace, floor, posterior=settings.method == "auto", progress=progress)
    return _result(request, problem, trace, started, report)


class _Floor:
    """The fit test of one request, with the dynamics-only fit computed once, on first use."""

    def __init__(self, problem: InverseProblem, sd_given: bool) -> None:
        self.problem, self.sd_given = problem, sd_given
        self._free: FreeFit | None = None

    def at_floor(self, evaluation: Evaluation) -> bool:
        """Whether the fit is as good as the noise allows (not poor): where noise-level stops make sense."""
        test = self.test(evaluation)
        return test is None or not test.poor

    def test(self, evaluation: Evaluation) -> FitTest | None:
        if _exact_fit(self.problem, evaluation):
            return None  # at the solver's accuracy: nothing fits better
        if not self.sd_given and self._free is None:
            self._free = free_fit(self.problem)
        return fit_test(self.problem, evaluation.loss, self.sd_given, self._free)


def _auto(problem, start: Evaluation, max_iterations, tolerance, floor: _Floor, progress, cancel) -> Trace:
    """Contact-curve scan, a short LM race from the best few candidates, LM to convergence; widened
    (the scan again, gaps filled with the fit's equilibrium, more points per piece) while the fit is poor.

    An exact fit (loss ~ 0) is globally optimal, since the loss is a sum of squares; a fit that
    passes its test against the noise floor is as good as the data can tell (the valley's aliases
    fit as well as the truth, and the intervals account for them).
    """
    if progress is not None:
        progress(0.0, "scanning the contact curve")
    scored = scan_start(problem, start.theta, start.loss)
    trace = _race(problem, _entrants(problem, start, scored), max_iterations, tolerance, floor, progress, cancel)
    trace.scanned = scored
    for widening in range(WIDENINGS):
        test = floor.test(trace.best) if trace.status != "failed" else None
        if test is None or not test.poor:
            break
        if progress is not None:
            progress(0.85, f"the fit is poor (p = {test.p_value:.1g}): widening the search")
        scored = scan_start(problem, start.theta, start.loss, fill=trace.best.states, wide=True)
        rival = _race(problem, _entrants(problem, start, scored), max_iterations, tolerance, floor, None, cancel)
        if rival.status == "failed" or rival.best.loss >= trace.best.loss:
            break
        rival.iterations += trace.iterations
        rival.message += f" (after widening the search {widening + 1}x)"
        rival.scanned = scored
        trace = rival
    if trace.best is not start and (not trace.loss_history or trace.loss_history[0] != start.loss):
        trace.loss_history = [start.loss] + trace.loss_history
    return trace


def _entrants(problem: InverseProblem, start: Evaluation, scored: list[tuple[float, np.ndarray]]) -> list[Evaluation]:
    """The best RACE_STARTS scanned points, and, when initial states are learned, the request's own
    guess: the scan moves only omega and rho, so a guess that is right in them but not in an initial
    state ranks low, yet LM from it is what finds that state."""
    entrants = []
    for _, theta in scored[:RACE_STARTS]:
        try:
            entrants.append(start if np.array_equal(theta, start.theta) else problem.evaluate(theta))
        except ForwardSolveError:
            continue
    learns_states = any(entry.kind == "initial_state" for entry in problem.entries)
    if (learns_states or not entrants) and all(entrant is not start for entrant in entrants):
        entrants.append(start)
    return entrants


@dataclass
class _Uncertainty:
    """What a result says about the answer's precision (rows follow problem.entries)."""

    intervals: np.ndarray | None  # (n, 2), NaN rows: none
    crb_sd: np.ndarray | None  # (n,)
    method: str | None  # "gauss_newton" | "likelihood_ratio"
    noise: NoiseReport | None
    poor: bool
    note: str


def _uncertainty(problem: InverseProblem, trace: Trace, floor: _Floor, *, posterior: bool, progress) -> _Uncertainty:
    """Noise level, fit test, Cramer-Rao sds and intervals at trace.best (module docstring).

    The posterior's march along the valley also sees every slice's best fit: one lower than the
    answer (an alias the race did not reach) is polished by LM and becomes the answer.
    """
    if trace.status == "failed" or trace.best.jacobian is None:
        return _Uncertainty(None, None, None, None, False, "")
    m, n = problem.n_observations, len(trace.best.theta)
    sd_given = floor.sd_given
    if not sd_given and m <= n:
        return _Uncertainty(None, None, None, None, False, "")
    variance = lambda evaluation: 1.0 if sd_given else evaluation.loss / (m - n)
    test = floor.test(trace.best)
    if test is not None and test.poor:
        best = trace.best
        rms = np.sqrt(best.loss / max(m, 1))
        note = (f"; the fit is far above the noise floor the data imply ({_describe_test(test)}; weighted RMS residual "
                f"{rms:.3g}): a wrong basin or a wrong model, so no interval is given")
        return _Uncertainty(None, _crb(problem, best, variance(best)), None,
                            _noise_report(problem, variance(best), test), True, note)
    intervals, method, note = None, None, ""
    if posterior and (sd_given or not _exact_fit(problem, trace.best)):
        if progress is not None:
            progress(0.9, "slicing the omega-rho valley for the intervals")
        # A slice lower than the answer is polished into it. The intervals stay those of the slices
        # unless they miss the new answer, or no set can be built on them (the set's minimum and its
        # models were the old answer's, and an answer polished into another well can fall outside them):
        # the valley is then sliced again from it, at most VALLEY_ROUNDS times in all.
        reported = [j for j, entry in enumerate(problem.entries) if entry.kind != "initial_state"]
        for round_ in range(VALLEY_ROUNDS):
            found = valley_posterior(problem, trace.best, variance(trace.best), wells=[theta for _, theta in trace.scanned])
            if found is None or not np.all(np.isfinite(found.mean)):
                note += "; Gauss-Newton intervals: the omega-rho valley could not be sliced from the answer"
                break
            polished = _polish(problem, trace, found.lowest, variance(trace.best), floor)
            note += polished
            # An initial state's interval is never reported: its profile would only cost time (it grows with n^2).
            intervals = found.intervals(CONFIDENCE_LEVEL, reported)
            holds = _holds(intervals, trace.best.theta, reported)
            if polished and round_ + 1 < VALLEY_ROUNDS and not holds:
                intervals = None
                continue
            if holds:
                method = "likelihood_ratio"
                note += f"; 95% likelihood-ratio intervals along the omega-rho valley ({len(found.weights)} slices)"
            elif intervals is not None:
                intervals = None
                note += ("; Gauss-Newton intervals: the likelihood-ratio set on the valley's slices does not contain "
                         f"the answer ({round_ + 1} slicing(s))")
            else:
                note += (f"; Gauss-Newton intervals: the omega-rho valley's {found.significant_slices} slice(s) of weight "
                         "could not carry a likelihood-ratio set (fewer than two, or beyond its size budget)")
            break
    best = trace.best
    s2 = variance(best)
    test = floor.test(best)
    crb = _crb(problem, best, s2)
    if intervals is None and crb is not None:
        quantile = NORMAL_QUANTILE_95 if sd_given else float(student_t.ppf(0.5 + CONFIDENCE_LEVEL / 2, m - n))
        intervals, method = np.stack([best.theta - quantile * crb, best.theta + quantile * crb], axis=1), "gauss_newton"
    if intervals is not None:
        # Cut to the parameters' domain (rho >= MIN_KOZ_RADIUS_M, where the learner projects every step): at high
        # noise both methods reach below it (the calibration study's sigma = 20: 23 of 100 rho intervals, down to
        # -9544 m). A confidence set keeps its coverage when cut so, since the truth always lies inside.
        low, high = problem.project(intervals[:, 0]), problem.project(intervals[:, 1])
        outside = intervals[:, 1] < low  # wholly outside the domain: no interval, rather than a point at its edge
        intervals = np.stack([low, high], axis=1)
        intervals[outside] = np.nan
    return _Uncertainty(intervals, crb, method, _noise_report(problem, s2, test), False, note)


def _holds(intervals: np.ndarray | None, theta: np.ndarray, reported: list[int]) -> bool:
    """Whether every reported interval contains the answer (an interval that misses its own estimate was built elsewhere)."""
    if intervals is None:
        return False
    rows = intervals[reported]
    return bool(np.all((rows[:, 0] <= theta[reported]) & (theta[reported] <= rows[:, 1])))


def _polish(problem: InverseProblem, trace: Trace, lowest: tuple[float, np.ndarray], s2: float, floor: _Floor) -> str:
    """LM from the posterior's lowest slice when it beats the answer by POLISH_GAIN s^2; a note if it won."""
    loss, theta = lowest
    if loss >= trace.best.loss - POLISH_GAIN * s2:
        return ""
    try:
        polished = levenberg_marquardt(problem, problem.evaluate(theta), max_iterations=POLISH_ITERATIONS, tolerance=1e-6,
                                       noise_resolution=NOISE_RESOLUTION, at_noise_floor=floor.at_floor)
    except ForwardSolveError:
        return ""
    if polished.best.loss >= trace.best.loss:
        return ""
    before = trace.best.loss
    trace.best = polished.best
    trace.loss_history.append(polished.best.loss)
    trace.iterations += polished.iterations
    return f"; a lower fit found along the valley (loss {polished.best.loss:.6g}, was {before:.6g}) is the answer"


def _crb(problem: InverseProblem, evaluation: Evaluation, s2: float) -> np.ndarray | None:
    """Cramer-Rao sds at the fit, sqrt(diag(s^2 (J'J)^-1)) over the determined parameters (NaN for the others)."""
    covariance = _covariance(evaluation, s2, ~undetermined(problem, evaluation))
    return None if covariance is None else np.sqrt(np.diag(covariance))


def _describe_test(test: FitTest) -> str:
    name = "chi-square test against the given sd" if test.test == "chi_square" else "F test against the best fit the dynamics allow"
    return f"{name}: p = {test.p_value:.1e}"


def _noise_report(problem: InverseProblem, s2: float, test: FitTest | None) -> NoiseReport:
    """The sds used, per axis: the request's (s2 = 1) or the relative weights scaled by the estimate."""
    noise = problem.settings.noise
    dims = problem.demos[0].shape.dims
    weights = problem.demos[0].weights[0, 0]
    scale = float(np.sqrt(s2))
    positions = (scale / weights[:dims]).tolist()
    velocities = (scale / weights[dims:]).tolist() if noise.kind == "full_state" else None
    return NoiseReport(kind=noise.kind, source="given" if noise.known else "estimated", position_sd_m=positions,
                       velocity_sd_m_s=velocities, fit_test=test.test if test else None,
                       fit_p_value=test.p_value if test else None)


def _race(problem, entrants: list[Evaluation], max_iterations, tolerance, floor: _Floor, progress, cancel) -> Trace:
    """A few LM iterations from every entrant, then the leader continued to convergence."""
    heats = []
    for entrant in entrants:  # best scanned first: an exact fit ends the race, nothing can beat it
        heats.append(levenberg_marquardt(problem, entrant, max_iterations=RACE_ITERATIONS, tolerance=tolerance,
                                         noise_resolution=NOISE_RESOLUTION, at_noise_floor=floor.at_floor, cancel=cancel))
        if heats[-1].status == "failed" or _exact_fit(problem, heats[-1].best):
            break
    leader = min(heats, key=lambda heat: heat.best.loss)
    if leader.status != "max_iterations":
        return leader
    final = levenberg_marquardt(problem, leader.best, max_iterations=max(max_iterations - leader.iterations, 1),
                                tolerance=tolerance, noise_resolution=NOISE_RESOLUTION, at_noise_floor=floor.at_floor,
                                progress=_within(progress, 0.1, 0.9), cancel=cancel)
    final.iterations += leader.iterations
    final.loss_history = leader.loss_history + final.loss_history[1:]
    return final


def _monotone(progress):
    """Progress that never goes back, whichever phase reports it."""
    if progress is None:
        return None
    furthest = [0.0]

    def report(fraction: float, message: str) -> None:
        furthest[0] = max(furthest[0], fraction)
        progress(furthest[0], message)
    return report


def _within(progress, start: float, end: float):
    """The optimizer's own 0..1 progress mapped into [start, end] of the whole learn, so it never goes back."""
    if progress is None:
        return None
    return lambda fraction, message: progress(start + (end - start) * min(max(fraction, 0.0), 1.0), message)


def _exact_fit(problem: InverseProblem, evaluation: Evaluation) -> bool:
    rms = np.sqrt(evaluation.loss / max(evaluation.residual.size, 1))
    return rms <= EXACT_FIT_RMS


def undetermined(problem: InverseProblem, evaluation: Evaluation) -> np.ndarray:
    """Which parameters the data cannot determine at this fit (bool per theta entry).

    In the parameters' typical scales (J_s = J diag(scale)), a column of J_s that is near zero
    relative to the largest (e.g. rho of a couple that never binds: the equilibrium does not move
    with it), or a parameter that carries a near-null right singular vector of J_s (a direction
    the data do not see), is undetermined.
    """
    jac = evaluation.jacobian
    n = len(evaluation.theta)
    if jac is None or n == 0:
        return np.zeros(n, dtype=bool)
    scaled = jac * problem.scales[None, :]
    norms = np.linalg.norm(scaled, axis=0)
    top = float(norms.max(initial=0.0))
    if top == 0.0:
        return np.ones(n, dtype=bool)
    weak = norms <= UNDETERMINED_RELATIVE * top
    if evaluation.unbound_couples:
        # A plane parameter all of whose couples are unbound (no row binds with a nonzero multiplier)
        # moves the equilibrium at most one way: its column may be nonzero, yet it is not determined.
        touched: dict[int, bool] = {}
        for demo, unbound in zip(problem.demos, evaluation.unbound_couples, strict=True):
            for of in (demo.omega_of, demo.rho_of):
                for c, t in of.items():
                    touched[t] = touched.get(t, True) and c in unbound
        for t, free in touched.items():
            weak[t] |= free
    keep = np.flatnonzero(~weak)
    _, singular, vt = np.linalg.svd(scaled[:, keep], full_matrices=False)
    for value, vector in zip(singular, vt, strict=True):
        if value <= UNDETERMINED_RELATIVE * singular[0]:
            weak[keep[np.abs(vector) > NULL_DIRECTION_SHARE]] = True
    return weak


def _one_sided(problem: InverseProblem, evaluation: Evaluation) -> np.ndarray:
    """At an exact fit, plane parameters that the data bound from one side only (bool per entry).

    A plane that touches the data (its contact radius) with rows in the active set has a nonzero
    column of J, yet moving it the other way changes nothing: the data only bound it. Probe each
    omega/rho a small step both ways (2 solves each, no derivative): a side whose loss rises by less
    than ONE_SIDED_SHARE of the Gauss–Newton prediction ||J_j delta||^2 marks it undetermined.
    Only exact fits are probed: elsewhere the reported point is not a minimum and the posterior's
    intervals stand.
    """
    flags = np.zeros(len(evaluation.theta), dtype=bool)
    if evaluation.jacobian is None or not _exact_fit(problem, evaluation):
        return flags
    for j, entry in enumerate(problem.entries):
        if entry.kind == "initial_state":
            continue
        delta = ONE_SIDED_STEP * entry.typical_scale
        predicted = float(np.sum((evaluation.jacobian[:, j] * delta) ** 2))
        if predicted <= 0.0:
            continue
        for sign in (1.0, -1.0):
            theta = np.array(evaluation.theta)
            theta[j] += sign * delta
            loss, _ = problem.loss_or_inf(problem.project(theta))
            if np.isfinite(loss) and loss - evaluation.loss < ONE_SIDED_SHARE * predicted:
                flags[j] = True
    return flags


def _covariance(evaluation: Evaluation, s2: float, free: np.ndarray) -> np.ndarray | None:
    """s^2 (J'J)^-1 over the ``free`` columns (the others are NaN); None when J'J is singular there."""
    jac = evaluation.jacobian
    if jac is None:
        return None
    n = jac.shape[1]
    if not free.any():
        return None
    sub = jac[:, free]
    try:
        inner = s2 * np.linalg.inv(sub.T @ sub)
    except np.linalg.LinAlgError:
        return None
    covariance = np.full((n, n), np.nan)
    covariance[np.ix_(free, free)] = inner
    return covariance


def _describe(entry) -> str:
    if entry.kind == "initial_state":
        return f"initial_state of {entry.robot} (demonstration {entry.demonstration}, component {entry.component})"
    return f"{entry.kind} of {entry.couple}" if entry.couple else f"shared {entry.kind}"


def _ms(started: float) -> float:
    return (time.perf_counter() - started) * 1e3


def _result(request: LearnRequest, problem: InverseProblem, trace: Trace, started: float, report: _Uncertainty) -> LearnResult:
    """The contract's result at trace.best, with the report's intervals and bounds."""
    best = trace.best
    theta = best.theta
    intervals = report.intervals
    message = trace.message + report.note
    if intervals is not None and best.jacobian is not None:
        intervals = np.array(intervals, dtype=float)
        unknown = undetermined(problem, best) | _one_sided(problem, best)
        intervals[unknown] = np.nan
        # Initial states get no interval in the result (and none is computed for them), so only an
        # undetermined one is named.
        blind = [_describe(e) for e, row, no in zip(problem.entries, intervals, unknown, strict=True)
                 if (no if e.kind == "initial_state" else not np.all(np.isfinite(row)))]
        if blind:
            message += (f"; no interval for {', '.join(blind)}: the data do not determine "
                        f"{'it' if len(blind) == 1 else 'them'} (e.g. a couple whose plane never binds)")
    index = {(e.kind, e.couple): j for j, e in enumerate(problem.entries) if e.kind != "initial_state"}

    def entry_of(kind: str, couple: tuple[str, str]) -> int | None:
        return index.get((kind, couple), index.get((kind, None)))

    def ci(kind: str, couple: tuple[str, str]) -> list[float] | None:
        j = entry_of(kind, couple)
        if j is None or intervals is None or not np.all(np.isfinite(intervals[j])):
            return None
        return intervals[j].tolist()

    def crb(kind: str, couple: tuple[str, str]) -> float | None:
        j = entry_of(kind, couple)
        if j is None or report.crb_sd is None or not np.isfinite(report.crb_sd[j]):
            return None
        return float(report.crb_sd[j])

    hyperplanes, seen = [], set()
    for demo in problem.demos:
        params = demo.params_at(theta)
        for c, plane in enumerate(demo.scenario.hyperplanes):
            couple = (plane.ego, plane.obstacle)
            if couple in seen:
                continue
            seen.add(couple)
            hyperplanes.append(LearnedHyperplane(
                ego=plane.ego, obstacle=plane.obstacle,
                rotation_rate_rad_s=float(params.rotation_rate[c]), koz_radius_m=float(params.koz_radius[c]),
                rotation_rate_ci95=ci("rotation_rate", couple) if c in demo.omega_of else None,
                koz_radius_ci95=ci("koz_radius", couple) if c in demo.rho_of else None,
                rotation_rate_crb_sd_rad_s=crb("rotation_rate", couple) if c in demo.omega_of else None,
                koz_radius_crb_sd_m=crb("koz_radius", couple) if c in demo.rho_of else None,
            ))

    initial_state = None
    if "initial_state" in request.learn.parameters:
        initial_state = {}
        several = len(problem.demos) > 1
        for d, demo in enumerate(problem.demos):
            x0 = demo.params_at(theta).initial_states
            dims = demo.shape.dims
            for i, robot in enumerate(demo.scenario.robots):
                key = f"{d}/{robot.id}" if several else robot.id
                initial_state[key] = {"position_m": x0[i, :dims].tolist(), "velocity_m_s": x0[i, dims:].tolist()}

    positions = np.concatenate([
        (states - demo.observed)[demo.positions_mask()] for demo, states in zip(problem.demos, best.states, strict=True)
    ])
    fit_rms = float(np.sqrt(np.mean(positions**2))) if positions.size else None
    trajectory = solve(problem.scenario_at(0, theta))
    return LearnResult(
        status="poor_fit" if report.poor else trace.status,
        message=message,
        hyperplanes=hyperplanes,
        initial_state=initial_state,
        loss_history=trace.loss_history,
        iterations=trace.iterations,
        fit_rms_m=fit_rms,
        trajectory=trajectory,
        diagnostics=LearnDiagnostics(
            learn_ms=_ms(started), forward_solves=problem.forward_solves, degenerate_rows=best.degenerate_rows,
            interval_method=report.method if intervals is not None else None, noise=report.noise,
        ),
    )
