"""Local optimizers of the inverse problem: the paper's Adam and our Levenberg–Marquardt.

Both consume r(theta) and J = dr/dtheta from core.inverse_problem and return a Trace. Neither
ever steps from an unsolved forward problem: a failed trial is a rejected step (LM) or the end (Adam).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.errors import ForwardSolveError
from core.inverse.problem import Evaluation, InverseProblem

# Reference code (InverseHyperplanes.jl, Optimisers.jl): Adam(eta, (0.8, 0.999), 1e-8) per parameter.
ADAM_LEARNING_RATES = {"rotation_rate": 5e-4, "koz_radius": 1.0, "initial_state": 0.1}  # initial_state: ours
ADAM_BETAS = (0.8, 0.999)
ADAM_EPSILON = 1e-8
# The reference stops when ||grad loss|| < 1e-1; used unless the request sets a tolerance itself.
ADAM_GRADIENT_TOLERANCE = 1e-1

# Levenberg–Marquardt damping: start, growth on a rejected step, shrink on an accepted one.
LM_INITIAL_DAMPING = 1e-3
LM_GROW, LM_SHRINK = 4.0, 1 / 3
LM_MAX_DAMPING = 1e10

Progress = Callable[[float, str], None]
Cancel = Callable[[], bool]


@dataclass
class Trace:
    best: Evaluation
    loss_history: list[float] = field(default_factory=list)
    iterations: int = 0
    status: str = "max_iterations"  # "converged" | "max_iterations" | "failed"
    message: str = ""
    # What a global phase scanned, as (loss, theta) best first: other wells the posterior looks into.
    scanned: list[tuple[float, np.ndarray]] = field(default_factory=list)


def _step_ratio(problem: InverseProblem, step: np.ndarray, theta: np.ndarray) -> float:
    scale = np.maximum(np.abs(theta), problem.scales)
    return float(np.max(np.abs(step) / scale, initial=0.0))


def levenberg_marquardt(
    problem: InverseProblem,
    start: Evaluation,
    *,
    max_iterations: int,
    tolerance: float,
    noise_resolution: float | None = None,
    at_noise_floor: Callable[[Evaluation], bool] | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> Trace:
    """Minimize ||r(theta)||^2 with Marquardt-scaled LM steps on the implicit Jacobian.

    ``noise_resolution`` (a fraction, e.g. 1e-3): also stop once the undamped Gauss-Newton step
    predicts a decrease below that fraction of the noise variance s^2 = ||r||^2 / (m - n), i.e. once
    the fit is within sqrt(fraction) standard deviations of the minimum: closer is below what the
    noise lets the data say. The same resolution ends the shrinking of rejected steps, but only
    where ``at_noise_floor`` says the fit is as good as the noise allows (a poor fit's residual is
    not noise: there a slow descent must go on). Noiseless data (s^2 ~ 0) keep the relative-step
    tolerance.

    Step: (J'J + lambda D) delta = -J'r with D = diag(J'J) (floored so that a parameter that is
    momentarily insensitive, e.g. rho while no row binds, still gets a finite step). r(theta) is
    piecewise smooth: J jumps where the active set changes. The accept/reject rule makes LM robust
    to that: a step across a kink is kept only if it lowers the loss, else the damping grows and
    the step shortens until it stays on a piece where the linear model holds.
    """
    trace = Trace(best=start, loss_history=[start.loss])
    current, damping = start, LM_INITIAL_DAMPING
    for iteration in range(1, max_iterations + 1):
        if cancel is not None and cancel():
            trace.status, trace.message = "failed", f"cancelled after {iteration - 1} iterations"
            return trace
        jac, res = current.jacobian, current.residual
        assert jac is not None, "the optimizers evaluate with the Jacobian"
        gradient = jac.T @ res
        normal = jac.T @ jac
        resolution = None  # per parameter: a step this small is below what the noise resolves
        if noise_resolution is not None and jac.shape[0] > jac.shape[1]:
            s2 = current.loss / (jac.shape[0] - jac.shape[1])
            predicted = _gauss_newton_decrease(normal, gradient)
            if predicted is not None and predicted < noise_resolution * s2:
                trace.iterations = iteration - 1
                trace.status = "converged"
                trace.message = f"predicted decrease {predicted:.2g} below {noise_resolution:g} of the noise variance {s2:.3g}"
                break
            if at_noise_floor is None or at_noise_floor(current):
                try:
                    resolution = np.sqrt(noise_resolution * s2 * np.maximum(np.diag(np.linalg.inv(normal)), 0.0))
                except np.linalg.LinAlgError:
                    resolution = None
        diag = np.diag(normal).copy()
        floor = 1e-12 * max(float(diag.max(initial=0.0)), 1e-300)
        diag = np.maximum(diag, floor)
        accepted = False
        while damping <= LM_MAX_DAMPING:
            try:
                step = np.linalg.solve(normal + damping * np.diag(diag), -gradient)
            except np.linalg.LinAlgError:
                damping *= LM_GROW
                continue
            trial_theta = problem.project(current.theta + step)
            try:
                trial = problem.evaluate(trial_theta)
            except ForwardSolveError:
                damping *= LM_GROW
                continue
            if trial.loss < current.loss:
                accepted = True
                break
            damping *= LM_GROW
            if _step_ratio(problem, trial_theta - current.theta, current.theta) < tolerance or _resolved(trial_theta - current.theta, resolution):
                break  # the step that would help is already below the resolution asked for, or the noise's
        trace.iterations = iteration
        if not accepted:
            trace.status = "converged"
            trace.message = f"no step lowers the loss ({current.loss:.6g}) beyond relative size {tolerance:g}"
            break
        change = _step_ratio(problem, trial.theta - current.theta, current.theta)
        reduction = (current.loss - trial.loss) / max(current.loss, 1e-300)
        current, damping = trial, max(damping * LM_SHRINK, 1e-12)
        trace.best = current
        trace.loss_history.append(current.loss)
        if progress is not None:
            progress(iteration / max_iterations, f"LM iteration {iteration}: loss {current.loss:.6g}")
        if change < tolerance:
            trace.status = "converged"
            trace.message = f"relative step {change:.1e} below tolerance {tolerance:g}"
            break
        if reduction < tolerance**2:
            trace.status = "converged"
            trace.message = f"relative loss reduction {reduction:.1e} below tolerance^2 {tolerance**2:g}"
            break
    else:
        trace.message = f"stopped after {max_iterations} iterations"
    return trace


def _resolved(step: np.ndarray, resolution: np.ndarray | None) -> bool:
    return resolution is not None and bool(np.all(np.abs(step) <= resolution))


def _gauss_newton_decrease(normal: np.ndarray, gradient: np.ndarray) -> float | None:
    """g'(J'J)^-1 g: the loss decrease the undamped Gauss-Newton step predicts."""
    try:
        return float(gradient @ np.linalg.solve(normal, gradient))
    except np.linalg.LinAlgError:
        return None


def adam(
    problem: InverseProblem,
    start: Evaluation,
    *,
    max_iterations: int,
    gradient_tolerance: float,
    learning_rates: dict[str, float],
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> Trace:
    """The paper's Algorithm 1: Adam on the loss gradient 2 J'r, one forward solve per step.

    Stops when ||grad loss|| < gradient_tolerance or after max_iterations; returns the last iterate
    (as the paper does), and fails if a forward problem is unsolved.
    """
    rates = np.array([_rate_of(entry, learning_rates, problem) for entry in problem.entries])
    beta1, beta2 = ADAM_BETAS
    first, second = np.zeros_like(start.theta), np.zeros_like(start.theta)
    trace = Trace(best=start, loss_history=[start.loss])
    current = start
    for iteration in range(1, max_iterations + 1):
        if cancel is not None and cancel():
            trace.status, trace.message = "failed", f"cancelled after {iteration - 1} iterations"
            return trace
        assert current.jacobian is not None, "the optimizers evaluate with the Jacobian"
        gradient = 2.0 * current.jacobian.T @ current.residual
        if np.linalg.norm(gradient) < gradient_tolerance:
            trace.status = "converged"
            trace.message = f"gradient norm {np.linalg.norm(gradient):.3g} below {gradient_tolerance:g}"
            return trace
        first = beta1 * first + (1 - beta1) * gradient
        second = beta2 * second + (1 - beta2) * gradient**2
        corrected_first = first / (1 - beta1**iteration)
        corrected_second = second / (1 - beta2**iteration)
        theta = problem.project(current.theta - rates * corrected_first / (np.sqrt(corrected_second) + ADAM_EPSILON))
        try:
            current = problem.evaluate(theta)
        except ForwardSolveError as error:
            trace.status, trace.message = "failed", f"Adam step {iteration} reached an unsolved game: {error}"
            return trace
        trace.best, trace.iterations = current, iteration
        trace.loss_history.append(current.loss)
        if progress is not None:
            progress(iteration / max_iterations, f"Adam step {iteration}: loss {current.loss:.6g}")
    trace.message = f"stopped after {max_iterations} steps"
    return trace


def _rate_of(entry, learning_rates: dict[str, float], problem: InverseProblem) -> float:
    """An entry's Adam rate: an initial state's position and velocity components may have rates of their own."""
    if entry.kind != "initial_state":
        return learning_rates[entry.kind]
    dims = problem.demos[entry.demonstration].shape.dims
    part = "initial_position" if entry.component < dims else "initial_velocity"
    return learning_rates.get(part, learning_rates["initial_state"])

