"""Learning benchmark: one `auto` learn on the paper scenario (target <= 150 ms median) beside `adam`.

    python -m benchmarks.learn_benchmark [--repeats 20]

Noiseless data from the truth (0.015, 30), learned from the paper's guess (0.008, 10). Both
methods run in the same process on the same request; the ratio is adam median / auto median.
"""

from __future__ import annotations

import argparse
import statistics
import time

import core
from core.experiments.setups import observation_of, paper_scenario, with_hyperplanes

TARGET_MS = 150.0


def timed(request: dict, repeats: int):
    core.learn(request)  # warm-up: builds and caches the symbolic templates
    samples, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = core.learn(request)
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--adam-repeats", type=int, default=5)
    args = parser.parse_args()
    truth = paper_scenario()
    base = {"scenario": with_hyperplanes(truth, 0.008, 10.0), "observation": observation_of(truth)}
    rows = []
    for method, repeats in (("auto", args.repeats), ("adam", args.adam_repeats)):
        median, result = timed({**base, "learn": {"method": method}}, repeats)
        plane = result.hyperplanes[0]
        rows.append((method, median, result.diagnostics.forward_solves, result.iterations,
                     plane.rotation_rate_rad_s - 0.015, plane.koz_radius_m - 30.0, result.loss_history[-1]))
    auto_ms = rows[0][1]
    print("| method | median ms | forward solves | iterations | omega error (rad/s) | rho error (m) | final loss | time / auto |")
    print("|---|---|---|---|---|---|---|---|")
    for method, median, solves, iterations, d_omega, d_rho, loss in rows:
        print(f"| {method} | {median:.1f} | {solves} | {iterations} | {d_omega:.1e} | {d_rho:.2e} | {loss:.3g} | {median / auto_ms:.2f}x |")
    verdict = "meets" if auto_ms <= TARGET_MS else "misses"
    print(f"\nauto {verdict} the {TARGET_MS:.0f} ms target ({auto_ms:.1f} ms median).")


if __name__ == "__main__":
    main()
