"""Forward-solve benchmark: core.solve against the naive formulation, in the same process.

    python -m benchmarks.forward_benchmark [--repeats 300]

Baseline ("naive"): the same model written directly in CasADi Opti and solved by IPOPT with its
defaults, built and solved per call (benchmarks/naive_opti.py). Ratios are baseline median / ours.
A second table times the QP solve alone on both fast paths, the Riccati interior point
(core/forward/solvers/riccati_ipm.py) and PIQP on the CasADi template (core/forward/solvers/piqp_workspace.py), interleaved call
by call so both see the same machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import core
from core.experiments.setups import paper_scenario, reference_scenario
from core.forward.template import build_template
from core.forward.solvers.shape_solvers import solvers_for
from benchmarks.naive_opti import solve_with_opti
from core.model.scenario import game_parameters, game_shape
from core.model.scenario import as_scenario

SCENARIOS = {
    "paper 2-robot (K=44)": paper_scenario,
    "reference 6-robot (K=15, 15 couples)": lambda: reference_scenario(6),
}


def once_ms(function) -> float:
    start = time.perf_counter()
    function()
    return (time.perf_counter() - start) * 1e3


def samples_ms(function, repeats: int) -> list[float]:
    function()  # warm-up: builds and caches the symbolic template, loads the compiled kernels
    return [once_ms(function) for _ in range(repeats)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--baseline-repeats", type=int, default=10)
    args = parser.parse_args()
    rows, qp_rows = [], []
    for name, build in SCENARIOS.items():
        scenario = as_scenario(build())
        result = core.solve(scenario)
        ours = samples_ms(lambda: core.solve(scenario), args.repeats)
        naive = statistics.median(samples_ms(lambda: solve_with_opti(scenario), args.baseline_repeats))
        median, p10, p90 = statistics.median(ours), *np.percentile(ours, [10, 90])
        rows.append((name, result.status, result.diagnostics.solver, median, p10, p90, naive, naive / median))

        shape, params = game_shape(scenario), game_parameters(scenario)
        solvers = solvers_for(shape)
        p = params.pack(build_template(shape).layout)
        solve_riccati, solve_piqp = lambda: solvers.solve_riccati(params), lambda: solvers.solve_piqp(p, params)
        solve_riccati(), solve_piqp()  # warm-up
        riccati, piqp = [], []
        for _ in range(args.repeats):  # interleaved
            riccati.append(once_ms(solve_riccati))
            piqp.append(once_ms(solve_piqp))
        r_med, p_med = statistics.median(riccati), statistics.median(piqp)
        qp_rows.append((name, solvers.solve_riccati(params).iterations, r_med, solvers.solve_piqp(p, params).iterations,
                        p_med, p_med / r_med))

    header = (f"| {'scenario':38s} | status | path | keepout median (ms) | p10-p90 (ms) | "
              "naive Opti+IPOPT median (ms) | speed-up |")
    print(header)
    print("|" + "|".join("-" * len(part) for part in header.split("|")[1:-1]) + "|")
    for name, status, path, median, p10, p90, naive, ratio in rows:
        print(f"| {name:38s} | {status} | {path} | {median:19.2f} | {p10:5.2f}-{p90:5.2f} | {naive:28.1f} | {ratio:7.1f}x |")
    print()
    header = f"| {'QP solve alone':38s} | riccati-ipm iterations | median (ms) | piqp iterations | median (ms) | speed-up |"
    print(header)
    print("|" + "|".join("-" * len(part) for part in header.split("|")[1:-1]) + "|")
    for name, r_iter, r_med, p_iter, p_med, ratio in qp_rows:
        print(f"| {name:38s} | {r_iter:22d} | {r_med:11.2f} | {p_iter:15d} | {p_med:11.2f} | {ratio:7.1f}x |")


if __name__ == "__main__":
    main()
