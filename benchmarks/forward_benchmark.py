"""Forward-solve benchmark: core.solve against the naive formulation, in the same process.

    python -m benchmarks.forward_benchmark [--repeats 300] [--no-scaling] [--only-scaling] [--fleets 2 6 20] [--steps 44 300 1000 2000]

Baseline ("naive"): the same model written directly in CasADi Opti and solved by IPOPT with its
defaults, built and solved per call (benchmarks/naive_opti.py). Ratios are baseline median / ours.
A second table times the QP solve alone on both fast paths (as core.solve runs them: the answer's
short sharpening after convergence, not the sensitivities' full one), the Riccati interior point
(core/forward/solvers/riccati_ipm.py) and PIQP on the CasADi template (core/forward/solvers/piqp_workspace.py), interleaved call
by call so both see the same machine. A third table shows how core.solve grows with the horizon K
and the fleet N (Table I's dt 5 s throughout): the paper scenario for N = 2, the reference layout
with all pairs for N = 6 and 20 (rho 20 m, and 5 m for 20 robots, whose neighbours start 15.7 m
apart); median ms, the Riccati iterations and the path that answered.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import core
from benchmarks.naive_opti import solve_with_opti
from core.experiments.setups import paper_scenario, reference_scenario
from core.forward.solvers.shape_solvers import solvers_for
from core.forward.template import build_template
from core.model.scenario import as_scenario, game_parameters, game_shape

SCALING_STEPS = (44, 300, 1000, 2000)
SCALING_FLEETS = (2, 6, 20)
# Samples per cell: fewer where one solve takes seconds.
SCALING_SAMPLES_BUDGET_S = 6.0


def scaling_scenario(n_robots: int, steps: int) -> dict:
    scenario = paper_scenario() if n_robots == 2 else reference_scenario(n_robots, koz_radius=5.0 if n_robots > 6 else 20.0)
    scenario.update(steps=steps, dt_s=5.0, name=f"scaling-{n_robots}x{steps}")
    return scenario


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
    parser.add_argument("--no-scaling", action="store_true", help="skip the K x N scaling table")
    parser.add_argument("--only-scaling", action="store_true", help="only the K x N scaling table")
    parser.add_argument("--fleets", type=int, nargs="+", default=list(SCALING_FLEETS), choices=SCALING_FLEETS)
    parser.add_argument("--steps", type=int, nargs="+", default=list(SCALING_STEPS))
    args = parser.parse_args()
    if args.only_scaling:
        scaling_table(args.fleets, args.steps)
        return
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
        solve_riccati, solve_piqp = lambda: solvers.solve_riccati(params, for_sensitivities=False), lambda: solvers.solve_piqp(p, params)
        solve_riccati(), solve_piqp()  # warm-up
        riccati, piqp = [], []
        for _ in range(args.repeats):  # interleaved
            riccati.append(once_ms(solve_riccati))
            piqp.append(once_ms(solve_piqp))
        r_med, p_med = statistics.median(riccati), statistics.median(piqp)
        qp_rows.append((name, solvers.solve_riccati(params, for_sensitivities=False).iterations, r_med, solvers.solve_piqp(p, params).iterations,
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
    if not args.no_scaling:
        print()
        scaling_table(args.fleets, args.steps)


def scaling_table(fleets, horizons) -> None:
    print("| robots (couples) | K | status | path | riccati iterations | median (ms) | samples | ms per step |")
    print("|---|---|---|---|---|---|---|---|")
    for n_robots in fleets:
        for steps in horizons:
            scenario = as_scenario(scaling_scenario(n_robots, steps))
            first_ms = once_ms(lambda: core.solve(scenario))  # builds whatever the shape needs
            result = core.solve(scenario)
            samples = [once_ms(lambda: core.solve(scenario))
                       for _ in range(max(1, min(50, int(SCALING_SAMPLES_BUDGET_S * 1e3 / max(first_ms, 1e-3)))))]
            shape, params = game_shape(scenario), game_parameters(scenario)
            iterations = solvers_for(shape).solve_riccati(params, for_sensitivities=False).iterations
            median = statistics.median(samples)
            print(f"| {n_robots} ({len(scenario.hyperplanes)}) | {steps} | {result.status} | {result.diagnostics.solver} | "
                  f"{iterations} | {median:.1f} | {len(samples)} | {median / steps:.3f} |", flush=True)


if __name__ == "__main__":
    main()
