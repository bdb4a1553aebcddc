"""The learn-then-plan loop in 3D: a demonstration with out-of-plane motion (the keep-out zone is a
cylinder along z, docs/model.md), learned from the guess, then re-solved with the learned values.
"""

from __future__ import annotations

import time

import numpy as np

from core.experiments import figures
from core.experiments.artifacts import ExperimentRun, csv_bytes, json_bytes
from core.experiments.generalize import plan_rows
from core.experiments.setups import PAPER_GUESS, PAPER_TRUTH, observation_of, paper_scenario, with_hyperplanes
from core.experiments.trials import Progress, ShouldStop, TrialRunner, run_trials


def spatial_scenario() -> dict:
    """Table I's crossing with out-of-plane offsets and a cross-track drift on r2."""
    scenario = paper_scenario()
    scenario.update(name="paper-3d-2robot", dims=3)
    r1, r2 = scenario["robots"]
    r1.update(position_m=[0.0, 100.0, 20.0], velocity_m_s=[0.0, 0.0, 0.0], goal_m=[0.0, -100.0, -20.0])
    r2.update(position_m=[-100.0, 0.0, -10.0], velocity_m_s=[0.0, 0.0, 0.05], goal_m=[100.0, 0.0, 10.0])
    return scenario


def run(config, *, workers: int = 1, progress: Progress | None = None, should_stop: ShouldStop | None = None,
        trial_runner: TrialRunner = run_trials) -> ExperimentRun:
    """``config`` is a schemas.experiment.ThreeDExperiment."""
    import core

    started = time.perf_counter()
    truth = spatial_scenario()
    observation = observation_of(truth, noise_m=config.noise_m, seed=config.seed)
    learned = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation})
    if progress is not None:
        progress(1, 1)
    summary: dict = {"learned": {"status": learned.status, "message": learned.message},
                     "truth": {"rotation_rate_rad_s": PAPER_TRUTH[0], "koz_radius_m": PAPER_TRUTH[1]}, "noise_m": config.noise_m}
    files: dict[str, bytes] = {}
    recordings = {}
    if learned.hyperplanes:
        plane = learned.hyperplanes[0]
        summary["learned"].update(rotation_rate_rad_s=plane.rotation_rate_rad_s, koz_radius_m=plane.koz_radius_m,
                                  rotation_rate_ci95=plane.rotation_rate_ci95, koz_radius_ci95=plane.koz_radius_ci95)
    plan = learned.trajectory
    if plan is not None and plan.robots:
        reference = core.solve(truth)
        ours = np.array([r.positions_m for r in plan.robots])
        true = np.array([r.positions_m for r in reference.robots])
        summary["plan"] = {"status": plan.status, "min_separation_m": plan.diagnostics.min_separation_m,
                           "min_planar_separation_m": plan.diagnostics.min_planar_separation_m}
        summary["reconstruction_error_m2"] = float(np.mean(np.sum((ours - true) ** 2, axis=-1)))
        files["plan.csv"] = csv_bytes(plan_rows(plan), ["robot_id", "step", "t_s", "x_m", "y_m", "z_m", "fx_n", "fy_n", "fz_n"])
        files["trajectories_3d.png"] = figures.three_d(
            {r.id: np.array(r.positions_m) for r in plan.robots}, {r["id"]: np.array(r["goal_m"]) for r in truth["robots"]},
            f"3D plan with the learned ω, ρ (demonstration noise σ {config.noise_m:g})")
        planned = with_hyperplanes(truth, plane.rotation_rate_rad_s, plane.koz_radius_m) if learned.hyperplanes else truth
        recordings["plan"] = (planned, plan)
    files["summary.json"] = json_bytes(summary)
    return ExperimentRun(kind="3d", summary=summary, trials_done=1, trials_total=1, cancelled=False,
                         elapsed_s=time.perf_counter() - started, files=files, recordings=recordings)
