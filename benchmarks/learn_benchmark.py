"""Learning benchmark: `auto` on the paper scenario, noiseless and noisy (target <= 150 ms median), beside `adam`.

    python -m benchmarks.learn_benchmark [--repeats 20] [--adam-repeats 5] [--sigma 5]

Learned from the paper's guess (0.008, 10): noiseless data from the truth (0.015, 30), and noisy
data (N(0, sigma^2) on every state component) with a fresh seed per repeat. The requests are run
interleaved, round after round in one process, so the machine's load falls on all of them alike;
each row gives the median and p10-p90 of wall time, the median CPU time (less sensitive to other
processes on a shared machine), forward solves, and the ratio of its median to the noiseless one.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import core
from core.experiments.setups import PAPER_GUESS, PAPER_TRUTH, observation_of, paper_scenario, with_hyperplanes
from core.experiments.trials import trials_of

TARGET_MS = 150.0
ROOT_SEED = 20_150


def _timed(request: dict) -> tuple[float, float, object]:
    wall, cpu = time.perf_counter(), time.process_time()
    result = core.learn(request)
    return (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3, result


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--adam-repeats", type=int, default=5)
    parser.add_argument("--sigma", type=float, default=5.0)
    args = parser.parse_args()
    truth = paper_scenario()
    guess = with_hyperplanes(truth, *PAPER_GUESS)
    clean = {"scenario": guess, "observation": observation_of(truth)}
    noisy = [{"scenario": guess, "observation": observation_of(truth, noise_m=args.sigma, seed=t.seed)}
             for t in trials_of(ROOT_SEED, 1, args.repeats)]
    core.learn(clean)  # warm-up: builds and caches the symbolic templates, loads the kernels
    rows: dict[str, list[tuple[float, float, object]]] = {"auto, noiseless": [], f"auto, sigma {args.sigma:g}": [], "adam, noiseless": []}
    for repeat in range(args.repeats):
        rows["auto, noiseless"].append(_timed({**clean, "learn": {"method": "auto"}}))
        rows[f"auto, sigma {args.sigma:g}"].append(_timed({**noisy[repeat], "learn": {"method": "auto"}}))
        if repeat < args.adam_repeats:
            rows["adam, noiseless"].append(_timed({**clean, "learn": {"method": "adam"}}))
    baseline = statistics.median(wall for wall, _, _ in rows["auto, noiseless"])
    print("| request | runs | median ms | p10-p90 ms | median CPU ms | forward solves | omega error (rad/s) | rho error (m) | time / noiseless auto |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, samples in rows.items():
        if not samples:
            continue
        walls = np.array([wall for wall, _, _ in samples])
        cpus = [cpu for _, cpu, _ in samples]
        results = [result for _, _, result in samples]
        plane_errors = np.array([(r.hyperplanes[0].rotation_rate_rad_s - PAPER_TRUTH[0], r.hyperplanes[0].koz_radius_m - PAPER_TRUTH[1])
                                 for r in results])
        solves = statistics.median(r.diagnostics.forward_solves for r in results)
        median = float(np.median(walls))
        print(f"| {name} | {len(samples)} | {median:.1f} | {np.percentile(walls, 10):.0f}-{np.percentile(walls, 90):.0f} | "
              f"{statistics.median(cpus):.1f} | {solves:.0f} | {np.median(np.abs(plane_errors[:, 0])):.1e} | "
              f"{np.median(np.abs(plane_errors[:, 1])):.2e} | {median / baseline:.2f}x |")
    noisy_ms = statistics.median(wall for wall, _, _ in rows[f"auto, sigma {args.sigma:g}"])
    verdict = "meets" if noisy_ms <= TARGET_MS else "misses"
    print(f"\nnoisy auto {verdict} the {TARGET_MS:.0f} ms target ({noisy_ms:.1f} ms median wall).")


if __name__ == "__main__":
    main()
