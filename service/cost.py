"""A job's cost estimate, from its validated request: what decides its lane and its timeout.

The unit is the robot-couple-step: robots x couples x steps of one forward solve (a game without
couples counts as one couple). A learn job costs the sum over its demonstrations times the forward
solves it may run; an experiment, the sum over its trials. These are counts, not seconds: measured solve times grow faster than linearly
in the robots (the stacked state), so settings convert them generously (``Settings.timeout_s``).
"""

from __future__ import annotations

from typing import Any

from schemas import LearnRequest, Scenario
from schemas.experiment import GeneralizeExperiment, NoiseExperiment, ThreeDExperiment, VelocityExperiment
from schemas.learn import LearnSettings

Experiment = NoiseExperiment | VelocityExperiment | GeneralizeExperiment | ThreeDExperiment

# Forward solves of a learn job beyond its iterations: ``auto`` scans the contact curve, races a few
# short Levenberg-Marquardt heats and integrates the posterior (24 solves in all for the paper's
# noiseless request, which converged in 4 iterations); Adam evaluates the start once.
_AUTO_EXTRA_SOLVES = 40
_ADAM_EXTRA_SOLVES = 1


def solve_cost(scenario: Scenario) -> int:
    return len(scenario.robots) * max(1, len(scenario.hyperplanes)) * scenario.steps


def expected_forward_solves(request: LearnRequest) -> int:
    """An upper estimate: every iteration is assumed to run (one forward solve per demonstration each)."""
    return _learn_solves(request.learn.method, request.learn.max_iterations)


def _learn_solves(method: str, max_iterations: int) -> int:
    return max_iterations + (_ADAM_EXTRA_SOLVES if method == "adam" else _AUTO_EXTRA_SOLVES)


def learn_cost(request: LearnRequest) -> int:
    per_evaluation = sum(solve_cost(demonstration.scenario) for demonstration in request.all_demonstrations())
    return per_evaluation * expected_forward_solves(request)


def _size(scenario: dict[str, Any]) -> int:
    """solve_cost of a set-up built as a dict (core.experiments.setups), without validating it."""
    return len(scenario["robots"]) * max(1, len(scenario["hyperplanes"])) * scenario["steps"]


def experiment_cost(request: Experiment) -> int:
    """The sum over its trials of each trial's solve or learn cost on the experiment's set-up."""
    # Lazily: the set-ups bring numpy, which the API needs for nothing else.
    from core.experiments.setups import fleet_scenario, paper_scenario, reference_scenario

    default_learn = _learn_solves("auto", LearnSettings().max_iterations)
    if isinstance(request, NoiseExperiment):
        truth = paper_scenario() if request.setup == "paper" else reference_scenario(2)
        iterations = request.adam_steps if request.method == "adam" else LearnSettings().max_iterations
        # Each trial: the learn, plus the truth's equilibrium solved for the observation and for D.
        per_trial = _size(truth) * (_learn_solves(request.method, iterations) + 2)
        return per_trial * len(request.noise_levels_m) * request.trials_per_level
    if isinstance(request, VelocityExperiment):
        per_level = sum(_size(fleet_scenario(n, request.setup)) for n in request.robot_counts)
        return per_level * len(request.velocity_sigmas_m_s) * request.trials_per_level
    if isinstance(request, GeneralizeExperiment):
        # The 2-robot learn, then the fleet planned with the learned and with the true values.
        return _size(paper_scenario()) * default_learn + 2 * _size(fleet_scenario(request.robots, "paper"))
    # 3d: Table I's crossing with out-of-plane offsets (the same size), learned, then solved with the truth.
    return _size(paper_scenario()) * (default_learn + 1)


def estimate(model: Scenario | LearnRequest | Experiment) -> int:
    if isinstance(model, Scenario):
        return solve_cost(model)
    if isinstance(model, LearnRequest):
        return learn_cost(model)
    return experiment_cost(model)
