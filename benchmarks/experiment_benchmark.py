"""Experiment benchmark: the paper's full noise study on Table I (the text's 21 levels 0:1:20 x 20
trials = 420 learns) with `auto`, beside the same study with `adam` (the paper's Algorithm 1, 30
steps), both over the same processes in the same run. Target: the `auto` study in <= 60 s on 2 cores.

    python -m benchmarks.experiment_benchmark [--workers 2] [--trials 20] [--rounds 1]

Reports each study's wall time and its median and p10-p90 time per learn (as the learns reported
them), and the ratio adam / auto of both. With --rounds > 1 the two studies alternate, so a slow
spell of the machine hits both.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from core.experiments.run import run_experiment
from schemas.experiment import NoiseExperiment

TARGET_S = 60.0


def study(method: str, trials: int, workers: int) -> tuple[float, list[float], int]:
    config = NoiseExperiment(levels_preset="text", trials_per_level=trials, method=method, seed=2026)
    started = time.perf_counter()
    run = run_experiment(config, workers=workers)
    wall_s = time.perf_counter() - started
    timings = run.files["timings.csv"].decode().splitlines()[1:]
    per_learn_ms = [float(line.rsplit(",", 1)[1]) for line in timings]
    return wall_s, per_learn_ms, run.trials_done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--trials", type=int, default=20, help="trials per level (20 gives the paper's 420 learns)")
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    walls: dict[str, list[float]] = {"auto": [], "adam": []}
    learns: dict[str, list[float]] = {"auto": [], "adam": []}
    for _ in range(args.rounds):
        for method in ("auto", "adam"):
            wall_s, per_learn, done = study(method, args.trials, args.workers)
            walls[method].append(wall_s)
            learns[method].extend(per_learn)
            print(f"  {method}: {done} learns in {wall_s:.1f} s", flush=True)
    print(f"\nnoise study, Table I, levels 0:1:20 x {args.trials} trials, {args.workers} worker process(es), {args.rounds} round(s)")
    print("| method | study wall time (s), median | per learn (ms), median | p10-p90 (ms) |")
    print("|---|---|---|---|")
    for method in ("auto", "adam"):
        p10, p90 = np.percentile(learns[method], [10, 90])
        print(f"| {method} | {statistics.median(walls[method]):.1f} | {statistics.median(learns[method]):.0f} | {p10:.0f}-{p90:.0f} |")
    ratio_wall = statistics.median(walls["adam"]) / statistics.median(walls["auto"])
    ratio_learn = statistics.median(learns["adam"]) / statistics.median(learns["auto"])
    verdict = "met" if statistics.median(walls["auto"]) <= TARGET_S else "missed"
    print(f"\nadam / auto: {ratio_wall:.2f}x study time, {ratio_learn:.2f}x per learn; auto study target <= {TARGET_S:.0f} s: {verdict}")


if __name__ == "__main__":
    main()
