"""A job's cost estimate, from its validated request: what decides its lane and its timeout.

The unit is the robot-couple-step: robots x couples x steps of one forward solve (a game without
couples counts as one couple). A learn job costs the sum over its demonstrations times the forward
solves it may run. These are counts, not seconds: measured solve times grow faster than linearly
in the robots (the stacked state), so settings convert them generously (``Settings.timeout_s``).
"""

from __future__ import annotations

from schemas import LearnRequest, Scenario

# Forward solves of a learn job beyond its iterations: ``auto`` scans the contact curve, races a few
# short Levenberg-Marquardt heats and integrates the posterior (24 solves in all for the paper's
# noiseless request, which converged in 4 iterations); Adam evaluates the start once.
_AUTO_EXTRA_SOLVES = 40
_ADAM_EXTRA_SOLVES = 1


def solve_cost(scenario: Scenario) -> int:
    return len(scenario.robots) * max(1, len(scenario.hyperplanes)) * scenario.steps


def expected_forward_solves(request: LearnRequest) -> int:
    """An upper estimate: every iteration is assumed to run (one forward solve per demonstration each)."""
    settings = request.learn
    extra = _ADAM_EXTRA_SOLVES if settings.method == "adam" else _AUTO_EXTRA_SOLVES
    return settings.max_iterations + extra


def learn_cost(request: LearnRequest) -> int:
    per_evaluation = sum(solve_cost(demonstration.scenario) for demonstration in request.all_demonstrations())
    return per_evaluation * expected_forward_solves(request)


def estimate(model: Scenario | LearnRequest) -> int:
    return solve_cost(model) if isinstance(model, Scenario) else learn_cost(model)
