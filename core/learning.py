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
from typing import Any, Callable

import numpy as np

from core.contact_scan import scan_start
from core.errors import ForwardSolveError
from core.inverse_problem import Evaluation, InverseProblem
from core.optimizers import ADAM_GRADIENT_TOLERANCE, ADAM_LEARNING_RATES, Trace, adam, levenberg_marquardt
from core.posterior import valley_posterior
from core.solve import solve
from schemas import LearnDiagnostics, LearnedHyperplane, LearnRequest, LearnResult

NORMAL_QUANTILE_95 = 1.959963984540054
CONFIDENCE_LEVEL = 0.95
# `auto`: how many of the best scanned points start a short LM heat, and how long each heat is.
RACE_STARTS = 3
RACE_ITERATIONS = 3
# A fit whose RMS residual (m, m/s) is below this is exact to the forward solver's accuracy (~1e-5).
EXACT_FIT_RMS = 1e-4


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

    Raises pydantic.ValidationError for bad input (naming the field). A forward problem that
    cannot be solved at the scenario's own guess gives a 'failed' result rather than a gradient.
    """
    request = _as_request(request)
    started = time.perf_counter()
    settings = request.learn
    problem = InverseProblem(request.all_demonstrations(), settings)
    try:
        start = problem.evaluate(problem.theta0)
    except ForwardSolveError as error:
        return LearnResult(
            status="failed",
            message=f"The game at the initial guess cannot be solved, so there is no gradient: {error}",
            diagnostics=LearnDiagnostics(learn_ms=_ms(started), forward_solves=problem.forward_solves, degenerate_rows=0),
        )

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
    return _result(request, problem, trace, started, intervals)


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
    if posterior is None:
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


def _covariance(evaluation: Evaluation) -> np.ndarray | None:
    """s^2 (J'J)^-1 with s^2 = ||r||^2 / (m - n); None when too few observations or J'J is singular."""
    jac, res = evaluation.jacobian, evaluation.residual
    m, n = jac.shape
    if m <= n:
        return None
    try:
        return float(res @ res) / (m - n) * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None


def confidence_intervals(problem: InverseProblem, evaluation: Evaluation) -> np.ndarray | None:
    """(n, 2) Gauss–Newton 95% intervals theta +- 1.96 sqrt(diag cov), or None (see _covariance)."""
    covariance = _covariance(evaluation)
    if covariance is None:
        return None
    half = NORMAL_QUANTILE_95 * np.sqrt(np.maximum(np.diag(covariance), 0.0))
    return np.stack([evaluation.theta - half, evaluation.theta + half], axis=1)


def _ms(started: float) -> float:
    return (time.perf_counter() - started) * 1e3


def _result(request: LearnRequest, problem: InverseProblem, trace: Trace, started: float,
            intervals: np.ndarray | None = None) -> LearnResult:
    """The contract's result at trace.best; `intervals` (n, 2) if given, else Gauss–Newton ones there."""
    best = trace.best
    theta = best.theta
    if intervals is None and best.jacobian is not None:
        intervals = confidence_intervals(problem, best)
    index = {(e.kind, e.couple): j for j, e in enumerate(problem.entries) if e.kind != "initial_state"}

    def ci(kind: str, couple: tuple[str, str]) -> list[float] | None:
        j = index.get((kind, couple), index.get((kind, None)))
        return None if j is None or intervals is None else intervals[j].tolist()

    hyperplanes, seen = [], set()
    for d, demo in enumerate(problem.demos):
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
        (states - demo.observed)[demo.positions_mask()] for demo, states in zip(problem.demos, best.states)
    ])
    fit_rms = float(np.sqrt(np.mean(positions**2))) if positions.size else None
    trajectory = solve(problem.scenario_at(0, theta))
    return LearnResult(
        status=trace.status,
        message=trace.message,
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

