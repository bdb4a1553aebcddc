"""Keepout's maths: HCW dynamics, the rotating-hyperplane game, its QP, and learning from demonstrations.

    core.solve(scenario)  -> schemas.SolveResult      (core/forward/solve.py)
    core.learn(request)   -> schemas.LearnResult      (core/inverse/learn.py)
    core.warm_up()        compiles or loads the solver's and the learn's kernels and the KKT check  (core/kernel_warm_up.py)

The three are imported on first use, so ``import core.model`` (plain data) loads no solver library.
"""

from __future__ import annotations

import importlib
from typing import Any

_ENTRY_POINTS = {
    "solve": "core.forward.solve",
    "learn": "core.inverse.learn",
    "warm_up": "core.kernel_warm_up",
}

__all__ = sorted(_ENTRY_POINTS)


def __getattr__(name: str) -> Any:
    if name in _ENTRY_POINTS:
        return getattr(importlib.import_module(_ENTRY_POINTS[name]), name)
    raise AttributeError(f"module 'core' has no attribute {name!r}")
