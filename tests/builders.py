"""Builders shared by the tests: the example files, the experiments' set-ups, and small edits of them."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from core.experiments.setups import (  # noqa: F401  (re-exported for the tests)
    observation_of,
    paper_scenario,
    reference_scenario,
    with_hyperplanes,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def example(name: str) -> dict:
    """An example file of the repository (examples/NAME.json)."""
    return json.loads((EXAMPLES / f"{name}.json").read_text())


def modified(scenario: dict, **changes) -> dict:
    result = copy.deepcopy(scenario)
    result.update(changes)
    return result


def stopping_at_max_iterations(method):
    """A solver path's method whose answer is replaced by an iteration-limit stop, to exercise the fallbacks."""
    from core.forward.solution import QPStatus

    def stopped(*args, **kwargs):
        solution = method(*args, **kwargs)
        solution.status, solution.detail = QPStatus.MAX_ITERATIONS, ""
        return solution
    return stopped
