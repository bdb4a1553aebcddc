"""Does a learned (omega, rho) carry over? Learn it from the 2-robot demonstration (Table I), then plan
a larger fleet (the reference layout, new starts and goals, every pair coupled) with it, and compare
that plan with the one the true parameters give.
"""

from __future__ import annotations

import time

import numpy as np

from core.experiments import figures
from core.experiments.artifacts import ExperimentRun, csv_bytes, json_bytes
from core.experiments.setups import PAPER_GUESS, PAPER_TRUTH, fleet_scenario, observation_of, paper_scenario, with_hyperplanes
from core.experiments.trials import Progress, ShouldStop, TrialRunner, run_trials


def learned_from(demonstration_truth: dict, noise_m: float, seed: int):
    import core

    observation = observation_of(demonstration_truth, noise_m=noise_m, seed=seed)
    return core.learn({"scenario": with_hyperplanes(demonstration_truth, *PAPER_GUESS), "observation": observation})


def plan_rows(result) -> list[dict]:
    """The plan as CSV rows: one per robot per step, positions and thrusts with their units."""
    rows = []
    for robot in result.robots:
        for step, (t, position) in enumerate(zip(result.times_s, robot.positions_m, strict=True)):
            thrust = robot.thrust_n[step] if step < len(robot.thrust_n) else [None] * len(position)
            row = {"robot_id": robot.id, "step": step, "t_s": t}
            row.update({f"{axis}_m": value for axis, value in zip("xyz", position, strict=False)})
            row.update({f"f{axis}_n": value for axis, value in zip("xyz", thrust, strict=False)})
            rows.append(row)
    return rows


def run(config, *, workers: int = 1, progress: Progress | None = None, should_stop: ShouldStop | None = None,
        trial_runner: TrialRunner = run_trials) -> ExperimentRun:
    """``config`` is a schemas.experiment.GeneralizeExperiment. Two steps (learn, then plan), reported as trials."""
    import core

    started = time.perf_counter()
    learned = learned_from(paper_scenario(), config.noise_m, config.seed)
    if progress is not None:
        progress(1, 2)
    omega, rho = ((learned.hyperplanes[0].rotation_rate_rad_s, learned.hyperplanes[0].koz_radius_m)
                  if learned.hyperplanes else (float("nan"), float("nan")))
    fleet = fleet_scenario(config.robots, "paper")
    summary: dict = {"learned": {"status": learned.status, "rotation_rate_rad_s": omega, "koz_radius_m": rho, "message": learned.message},
                     "truth": {"rotation_rate_rad_s": PAPER_TRUTH[0], "koz_radius_m": PAPER_TRUTH[1]}, "robots": config.robots}
    files: dict[str, bytes] = {}
    recordings = {}
    if (should_stop is None or not should_stop()) and np.isfinite(omega):
        planned_scenario = with_hyperplanes(fleet, omega, rho)
        plan = core.solve(planned_scenario)
        reference = core.solve(with_hyperplanes(fleet, *PAPER_TRUTH))
        summary["plan"] = {"status": plan.status, "message": plan.message, "min_separation_m": plan.diagnostics.min_separation_m}
        summary["plan_with_truth"] = {"status": reference.status, "min_separation_m": reference.diagnostics.min_separation_m}
        if plan.status == "solved" and reference.status == "solved":
            ours = np.array([r.positions_m for r in plan.robots])
            true = np.array([r.positions_m for r in reference.robots])
            summary["reconstruction_error_m2"] = float(np.mean(np.sum((ours - true) ** 2, axis=-1)))
        if plan.robots:
            files["plan.csv"] = csv_bytes(plan_rows(plan), ["robot_id", "step", "t_s", "x_m", "y_m", "fx_n", "fy_n"])
            paths = {r.id: np.array(r.positions_m) for r in plan.robots}
            goals = {r["id"]: np.array(r["goal_m"]) for r in fleet["robots"]}
            files["trajectories.png"] = figures.top_down(
                paths, _closest_zones(plan, rho), goals,
                f"{config.robots} robots planned with ω {omega:.5g} rad/s, ρ {rho:.4g} m learned from 2 robots (σ {config.noise_m:g})")
            recordings["plan"] = (planned_scenario, plan)
        if progress is not None:
            progress(2, 2)
    files["summary.json"] = json_bytes(summary)
    done = 2 if "plan" in summary else 1
    return ExperimentRun(kind="generalize", summary=summary, trials_done=done, trials_total=2, cancelled=done < 2 and np.isfinite(omega),
                         elapsed_s=time.perf_counter() - started, files=files, recordings=recordings)


def _closest_zones(result, koz_radius_m: float) -> dict[str, tuple[np.ndarray, float, np.ndarray, str]]:
    """For each obstacle robot, its zone where it is at its closest approach by an ego, with that ego's
    position at the same step: one circle per obstacle (the constraint holds step by step, so only
    same-step positions are comparable)."""
    positions = {r.id: np.array(r.positions_m) for r in result.robots}
    zones: dict[str, tuple[np.ndarray, float, np.ndarray, str, float]] = {}
    for plane in result.hyperplanes:
        gaps = np.linalg.norm(positions[plane.ego][:, :2] - positions[plane.obstacle][:, :2], axis=1)
        step = int(np.argmin(gaps))
        if plane.obstacle not in zones or gaps[step] < zones[plane.obstacle][4]:
            label = f"{plane.ego} at t = {result.times_s[step]:.0f} s"
            zones[plane.obstacle] = (positions[plane.obstacle][step], koz_radius_m, positions[plane.ego][step], label, float(gaps[step]))
    return {robot: zone[:4] for robot, zone in zones.items()}
