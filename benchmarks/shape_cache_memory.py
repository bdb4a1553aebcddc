"""A worker's memory across many game shapes, with the per-shape cache bounded by its budget.

    python -m benchmarks.shape_cache_memory [--budget-mb 512]

Twelve shapes (the reference layout with 2..13 robots, 300 steps), each set up as a fallback path
would (CasADi template and PIQP workspace, one PIQP solve): the resident size after each, beside the
cache's own estimate. Without a bound this took a worker from 228 MB to 1.5 GB.
"""

from __future__ import annotations

import argparse

import core
from core.experiments.setups import reference_scenario
from core.forward.shape_cache import SHAPE_CACHE
from core.forward.solvers.shape_solvers import solvers_for
from core.model.game import ParameterLayout
from core.model.scenario import as_scenario, game_parameters, game_shape


def resident_mb() -> float:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * 4096 / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-mb", type=float, default=512.0)
    args = parser.parse_args()
    SHAPE_CACHE.set_budget_mb(args.budget_mb)
    core.warm_up()
    start = resident_mb()
    print(f"budget {args.budget_mb:g} MB; resident at start {start:.0f} MB")
    print("| robots | steps | shapes cached | cache estimate (MB) | resident (MB) |")
    print("|---|---|---|---|---|")
    for n_robots in range(2, 14):
        scenario = reference_scenario(n_robots)
        scenario.update(steps=300, dt_s=0.5)
        model = as_scenario(scenario)
        shape, params = game_shape(model), game_parameters(model)
        solvers_for(shape).solve_piqp(params.pack(ParameterLayout.for_shape(shape)), params)
        print(f"| {n_robots} | 300 | {len(SHAPE_CACHE)} | {SHAPE_CACHE.used_bytes / 2**20:.0f} | {resident_mb():.0f} |", flush=True)


if __name__ == "__main__":
    main()
