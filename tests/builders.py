"""Builders shared by the tests: the experiments' set-ups (core/experiments/scenarios.py) and small edits of them."""

from __future__ import annotations

import copy

from core.experiments.scenarios import (  # noqa: F401  (re-exported for the tests)
    EXAMPLES,
    example,
    observation_of,
    paper_scenario,
    reference_scenario,
    with_hyperplanes,
)


def modified(scenario: dict, **changes) -> dict:
    result = copy.deepcopy(scenario)
    result.update(changes)
    return result
