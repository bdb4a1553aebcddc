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


def _step_ratio(problem: InverseProblem, step: np.ndarray, theta: np.ndarray) -> float:
    scale = np.maximum(np.abs(theta), problem.scales)
    return float(np.max(np.abs(step) / scale, initial=0.0))


def levenberg_marquardt(
    problem: InverseProblem,
    start: Evaluation,
    *,
    max_iterations: int,
    tolerance: float,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> Trace:
    """Minimize ||r(theta)||^2 with Marquardt-scaled LM steps on the implicit Jacobian.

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
            if _step_ratio(problem, trial_theta - current.theta, current.theta) < tolerance:
                break  # the step that would help is already below the resolution asked for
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
    rates = np.array([learning_rates[entry.kind] for entry in problem.entries])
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
