"""Forward-solve benchmark: core.solve against the naive formulation, in the same process.

    python -m benchmarks.forward_benchmark [--repeats 50]

Baseline ("naive"): the same model written directly in CasADi Opti and solved by IPOPT with its
defaults, built and solved per call (core/reference.py). Ratios are baseline median / ours.
"""

from __future__ import annotations

import argparse
import statistics
import time

import core
from core.reference import solve_with_opti
from core.solve import as_scenario
from core.experiments.scenarios import paper_scenario, reference_scenario

SCENARIOS = {
    "paper 2-robot (K=44)": paper_scenario,
    "reference 6-robot (K=15, 15 couples)": lambda: reference_scenario(6),
}


def median_ms(function, repeats: int) -> float:
    function()  # warm-up: builds and caches the symbolic template
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--baseline-repeats", type=int, default=10)
    args = parser.parse_args()
    rows = []
    for name, build in SCENARIOS.items():
        data = build()
        scenario = as_scenario(data)
        result = core.solve(scenario)
        ours = median_ms(lambda: core.solve(scenario), args.repeats)
        naive = median_ms(lambda: solve_with_opti(scenario), args.baseline_repeats)
        rows.append((name, result.status, result.diagnostics.solver, ours, naive, naive / ours))
    header = f"| {'scenario':38s} | status | path | keepout median (ms) | naive Opti+IPOPT median (ms) | speed-up |"
    print(header)
    print("|" + "|".join("-" * (len(part)) for part in header.split("|")[1:-1]) + "|")
    for name, status, path, ours, naive, ratio in rows:
        print(f"| {name:38s} | {status} | {path} | {ours:19.2f} | {naive:28.1f} | {ratio:7.1f}x |")


if __name__ == "__main__":
    main()
