"""The inverse game job: demonstrations in, hyperplane parameters (with 95% intervals) out.

Methods:
- ``adam``: the paper's Algorithm 1 (core.optimizers.adam) from the scenario's guess.
- ``auto``: a contact-curve scan (core.contact_scan) for a start in the right basin, then
  Levenberg–Marquardt on the implicit Jacobian (core.optimizers.levenberg_marquardt) to the
  least-squares fit; unless the fit is exact, the answer is the flat-prior posterior mean around it
  (core.posterior), with the posterior's equal-tailed 95% intervals.

Why the posterior mean: with noise, the valley's alias minima (a different step of closest approach
binds) are as likely as the truth's, so the least-squares fit jumps between them (median |d omega|
7.1e-4 at sigma 5 on the paper scenario, against 4.4-4.5e-4 for the posterior mean), and its local
curvature misses them (coverage 0.55). An exact fit (noiseless data) is reported as it is.

Otherwise (``adam``, or no posterior), intervals are Gauss–Newton: with J = dr/dtheta at the
answer, m observed components and n learned parameters, cov = s^2 (J'J)^-1 with
s^2 = ||r||^2 / (m - n), and the 95% interval is theta +- 1.96 sqrt(diag cov).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from core.errors import ForwardSolveError, InvalidModelError
from core.forward.solve import solve
from core.inverse.global_phase import scan_start
from core.inverse.optimizers import ADAM_GRADIENT_TOLERANCE, ADAM_LEARNING_RATES, Trace, adam, levenberg_marquardt
from core.inverse.posterior import valley_posterior
from core.inverse.problem import Evaluation, InverseProblem
from schemas import LearnDiagnostics, LearnedHyperplane, LearnRequest, LearnResult

NORMAL_QUANTILE_95 = 1.959963984540054
CONFIDENCE_LEVEL = 0.95
# `auto`: how many of the best scanned points start a short LM heat, and how long each heat is.
RACE_STARTS = 3
RACE_ITERATIONS = 3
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
    settings = request.learn
    problem = InverseProblem(request.all_demonstrations(), settings)
    try:
        start = problem.evaluate(problem.theta0)
    except ForwardSolveError as error:
        raise InvalidModelError(f"the game at the initial guess cannot be solved, so there is no gradient: {error}") from error

    if settings.method == "adam":
        rates = {**ADAM_LEARNING_RATES, **(settings.learning_rates or {})}
        # The contract's default tolerance (1e-6) is for `auto`; Adam keeps the reference's stop
        # unless the request sets a tolerance explicitly.
        tolerance = settings.tolerance if "tolerance" in settings.model_fields_set else ADAM_GRADIENT_TOLERANCE
        trace = adam(problem, start, max_iterations=settings.max_iterations, gradient_tolerance=tolerance,
                     learning_rates=rates, progress=progress, cancel=cancel)
        intervals = None
    else:
        trace = _auto(problem, start, settings.max_iterations, settings.tolerance, progress, cancel)
        intervals = _posterior_answer(problem, trace, progress)
    _qualify_inexact_fit(problem, trace)
    return _result(request, problem, trace, started, intervals)


def _qualify_inexact_fit(problem: InverseProblem, trace: Trace) -> None:
    """A stop that is not an exact fit says its fit RMS; on noiseless-looking data it is not 'converged'.

    Data that obey the dynamics exactly (dynamics_misfit ~ 0) are an equilibrium's, so the truth
    fits them exactly: an inexact fit there is a local minimum, not the answer.
    """
    if trace.status == "failed" or _exact_fit(problem, trace.best):
        return
    rms = np.sqrt(trace.best.loss / max(trace.best.residual.size, 1))
    misfit = dynamics_misfit(problem)
    trace.message += f"; the fit is not exact (RMS residual {rms:.3g})"
    if trace.status == "converged" and misfit is not None and misfit <= EXACT_FIT_RMS:
        trace.status = "max_iterations"
        trace.message += (f", yet the observation obeys the dynamics to {misfit:.1e} (noiseless-looking), so this is "
                          "a local minimum, not the equilibrium that produced the data")


def dynamics_misfit(problem: InverseProblem) -> float | None:
    """RMS of the part of x~_{k+1} - A x~_k outside range(B), over consecutive fully observed states.

    ~0 for an equilibrium's trajectory (noiseless data), ~sigma for noisy data; None without such pairs.
    """
    parts = []
    for demo in problem.demos:
        a = demo.base.state_matrix
        for i, b in enumerate(demo.base.input_matrices):
            outside = np.eye(a.shape[0]) - b @ np.linalg.pinv(b)
            x = demo.observed[i]
            full = demo.mask[i].all(axis=1)
            pairs = full[:-1] & full[1:]
            if pairs.any():
                jump = x[1:][pairs] - x[:-1][pairs] @ a.T
                parts.append((jump @ outside.T).ravel())
    if not parts:
        return None
    values = np.concatenate(parts)
    return float(np.sqrt(np.mean(values**2)))


def _auto(problem, start: Evaluation, max_iterations, tolerance, progress, cancel) -> Trace:
    """Contact-curve scan, a short LM race from the best few candidates, and LM to convergence.

    Along the omega-rho valley the loss has local minima at kinks (a different step of closest
    approach binds) within the statistical uncertainty of each other. Which of them the race ends
    in matters little for an inexact fit: the posterior (_posterior_answer) integrates the whole
    valley around it. (Exploring the valley for the lowest of them first, by LM heats along the
    principal axis, doubled the forward solves and did not move the posterior mean: median
    |d omega| 4.4e-4 with it, 4.5e-4 without, at sigma 5 over 20 seeds.) An exact fit (loss ~ 0)
    is globally optimal, since the loss is a sum of squares.
    """
    if progress is not None:
        progress(0.0, "scanning the contact curve")
    scored = scan_start(problem, start.theta, start.loss)
    entrants = []
    for _, theta in scored[:RACE_STARTS]:
        try:
            entrants.append(start if np.array_equal(theta, start.theta) else problem.evaluate(theta))
        except ForwardSolveError:
            continue
    if progress is not None:
        progress(0.1, f"racing {len(entrants)} starts")
    final = _race(problem, entrants, max_iterations, tolerance, progress, cancel)
    if final.best is not start:
        final.loss_history = [start.loss] + final.loss_history
    return final


def _posterior_answer(problem: InverseProblem, trace: Trace, progress) -> np.ndarray | None:
    """Replace an inexact least-squares fit by the posterior mean; return the posterior's 95% intervals.

    None (the fit and its Gauss–Newton intervals stand) for a failed or exact fit, when the
    posterior cannot be formed, or when the game at the posterior mean cannot be solved.
    """
    fit = trace.best
    if trace.status == "failed" or fit.jacobian is None or _exact_fit(problem, fit):
        return None
    if progress is not None:
        progress(0.9, "integrating the posterior along the valley")
    posterior = valley_posterior(problem, fit)
    if posterior is None or not np.all(np.isfinite(posterior.mean)):
        return None
    try:
        answer = problem.evaluate(problem.project(posterior.mean))
    except ForwardSolveError:
        return None
    trace.best = answer
    trace.loss_history.append(answer.loss)
    trace.message += (f"; reporting the posterior mean over {len(posterior.weights)} slices of the confidence "
                      f"region's long axis (least-squares fit loss {fit.loss:.6g}, at the mean {answer.loss:.6g})")
    return posterior.intervals(CONFIDENCE_LEVEL)


def _race(problem, entrants: list[Evaluation], max_iterations, tolerance, progress, cancel) -> Trace:
    """A few LM iterations from every entrant, then the leader continued to convergence."""
    heats = []
    for entrant in entrants:  # best scanned first: an exact fit ends the race, nothing can beat it
        heats.append(levenberg_marquardt(problem, entrant, max_iterations=RACE_ITERATIONS, tolerance=tolerance, cancel=cancel))
        if heats[-1].status == "failed" or _exact_fit(problem, heats[-1].best):
            break
    leader = min(heats, key=lambda heat: heat.best.loss)
    if leader.status != "max_iterations":
        return leader
    final = levenberg_marquardt(problem, leader.best, max_iterations=max(max_iterations - leader.iterations, 1),
                                tolerance=tolerance, progress=_within(progress, 0.1, 0.9), cancel=cancel)
    final.iterations += leader.iterations
    final.loss_history = leader.loss_history + final.loss_history[1:]
    return final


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


def _covariance(evaluation: Evaluation, free: np.ndarray | None = None) -> np.ndarray | None:
    """s^2 (J'J)^-1 with s^2 = ||r||^2 / (m - n) over the ``free`` columns (default all; the others are
    NaN); None when too few observations or J'J is singular."""
    jac, res = evaluation.jacobian, evaluation.residual
    if jac is None:
        return None
    m, n = jac.shape
    free = np.ones(n, dtype=bool) if free is None else free
    k = int(free.sum())
    if m <= k or k == 0:
        return None
    sub = jac[:, free]
    try:
        inner = float(res @ res) / (m - k) * np.linalg.inv(sub.T @ sub)
    except np.linalg.LinAlgError:
        return None
    covariance = np.full((n, n), np.nan)
    covariance[np.ix_(free, free)] = inner
    return covariance


def confidence_intervals(problem: InverseProblem, evaluation: Evaluation) -> np.ndarray | None:
    """(n, 2) Gauss–Newton 95% intervals theta +- 1.96 sqrt(diag cov), or None (see _covariance).

    Rows of undetermined parameters (see `undetermined`) are NaN: no interval.
    """
    covariance = _covariance(evaluation, ~undetermined(problem, evaluation))
    if covariance is None:
        return None
    half = NORMAL_QUANTILE_95 * np.sqrt(np.maximum(np.diag(covariance), 0.0))
    half[np.isnan(np.diag(covariance))] = np.nan
    return np.stack([evaluation.theta - half, evaluation.theta + half], axis=1)


def _describe(entry) -> str:
    if entry.kind == "initial_state":
        return f"initial_state of {entry.robot} (demonstration {entry.demonstration}, component {entry.component})"
    return f"{entry.kind} of {entry.couple}" if entry.couple else f"shared {entry.kind}"


def _ms(started: float) -> float:
    return (time.perf_counter() - started) * 1e3


def _result(request: LearnRequest, problem: InverseProblem, trace: Trace, started: float,
            intervals: np.ndarray | None = None) -> LearnResult:
    """The contract's result at trace.best; `intervals` (n, 2) if given, else Gauss–Newton ones there."""
    best = trace.best
    theta = best.theta
    if intervals is None and best.jacobian is not None:
        intervals = confidence_intervals(problem, best)
    message = trace.message
    if intervals is not None and best.jacobian is not None:
        intervals = np.array(intervals, dtype=float)
        intervals[undetermined(problem, best) | _one_sided(problem, best)] = np.nan
        blind = [_describe(e) for e, row in zip(problem.entries, intervals, strict=True) if not np.all(np.isfinite(row))]
        if blind:
            message += (f"; no interval for {', '.join(blind)}: the data do not determine "
                        f"{'it' if len(blind) == 1 else 'them'} (e.g. a couple whose plane never binds)")
    index = {(e.kind, e.couple): j for j, e in enumerate(problem.entries) if e.kind != "initial_state"}

    def ci(kind: str, couple: tuple[str, str]) -> list[float] | None:
        j = index.get((kind, couple), index.get((kind, None)))
        if j is None or intervals is None or not np.all(np.isfinite(intervals[j])):
            return None
        return intervals[j].tolist()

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
        status=trace.status,
        message=message,
        hyperplanes=hyperplanes,
        initial_state=initial_state,
        loss_history=trace.loss_history,
        iterations=trace.iterations,
        fit_rms_m=fit_rms,
        trajectory=trajectory,
        diagnostics=LearnDiagnostics(
            learn_ms=_ms(started), forward_solves=problem.forward_solves, degenerate_rows=best.degenerate_rows
        ),
    )

