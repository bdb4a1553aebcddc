"""Export benchmark: each export format of a plan, against the plan's own JSON in the same run.

    python -m benchmarks.export_benchmark [--rounds 5]

For plans of 2 robots x 44 steps (the paper), 10 x 2000 and 64 x 2000 (the largest the default limits
allow), it times `service.exports.export` for oem, oem-inertial, czml and csv, interleaved round by round
with the baseline, `SolveResult.model_dump_json` (what GET .../result already serves), and reports the
median and min-max of each, the ratio of medians to the baseline, and the file's size. The plans are
synthetic (random states in a valid result): exporting does not depend on how the plan was found.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from schemas import Scenario, ScenarioLimits, SolveResult
from service.exports import EXPORT_FORMATS, Plan, export

SIZES = ((2, 44), (10, 2000), (64, 2000))
LIMITS = ScenarioLimits(max_steps=2000, max_robots=64, max_robot_steps=64 * 2000)


def synthetic_plan(robots: int, steps: int) -> Plan:
    rng = np.random.default_rng(2026)
    scenario = Scenario.model_validate({
        "dims": 3, "dt_s": 0.5, "steps": steps, "epoch_utc": "2026-03-01T12:00:00Z",
        "chief": {"name": "ISS", "inclination_deg": 51.64, "raan_deg": 120.0, "arg_latitude_deg": 35.0},
        "robots": [{"id": f"r{i}", "position_m": [0, 0, 0], "velocity_m_s": [0, 0, 0], "goal_m": [1, 1, 1]} for i in range(robots)],
    }, context={"limits": LIMITS})
    result = SolveResult.model_validate({
        "status": "solved", "message": "synthetic", "times_s": [0.5 * k for k in range(steps + 1)],
        "robots": [{"id": f"r{i}", "positions_m": rng.normal(0, 100, (steps + 1, 3)).tolist(),
                    "velocities_m_s": rng.normal(0, 1, (steps + 1, 3)).tolist(),
                    "thrust_n": rng.uniform(-1, 1, (steps, 3)).tolist()} for i in range(robots)],
        "diagnostics": {"solver": "piqp", "solve_ms": 1.0}})
    return Plan(scenario, result, "", "bench")


def _timed(action) -> tuple[float, int]:
    started = time.perf_counter()
    size = action()
    return 1000 * (time.perf_counter() - started), size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    print(f"{'plan':>10} {'what':>13} {'median ms':>10} {'min-max ms':>15} {'x JSON':>7} {'MB':>7}")
    for robots, steps in SIZES:
        times: dict[str, list[float]] = {name: [] for name in ("json", *EXPORT_FORMATS)}
        sizes: dict[str, int] = {}
        for _ in range(args.rounds):
            for name in times:
                plan = synthetic_plan(robots, steps)  # fresh each time: no epochs cached from the last format
                if name == "json":
                    elapsed, size = _timed(lambda: len(plan.result.model_dump_json()))
                else:
                    elapsed, size = _timed(lambda: len(export(plan, name).content))
                times[name].append(elapsed)
                sizes[name] = size
        baseline = statistics.median(times["json"])
        for name, samples in times.items():
            median = statistics.median(samples)
            print(f"{robots:>4} x {steps:<4} {name:>13} {median:10.1f} {min(samples):7.1f}-{max(samples):<7.1f} "
                  f"{median / baseline:7.1f} {sizes[name] / 1e6:7.2f}")


if __name__ == "__main__":
    main()
