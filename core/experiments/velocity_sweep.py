"""The reference code's velocity study: how often is the forward game solved when every initial
velocity component is perturbed by N(0, sigma_v^2)?

Every trial ends 'solved', 'infeasible' (certified by phase 1) or 'failed'. Beside ours, the figure
draws the rates at which PATH converged in the reference code's own run of the same study.
"""

from __future__ import annotations

import time

import numpy as np

from core.experiments import figures
from core.experiments.artifacts import ExperimentRun, csv_bytes, json_bytes
from core.experiments.setups import fleet_scenario
from core.experiments.trials import Progress, ShouldStop, Trial, TrialRunner, run_trials, trials_of

# CLeARoboticsLab/InverseHyperplanes.jl, plot_convergence.txt ("20 trials convergence rates"): one row
# per fleet size N = 2..6, one column per sigma_v = 0:0.1:1.0 m/s, on the reference set-up.
PATH_SIGMAS_M_S = tuple(round(0.1 * i, 1) for i in range(11))
PATH_SOLVED_FRACTIONS = {
    2: (1.0, 1.0, 1.0, 1.0, 0.9, 0.7, 0.75, 0.85, 0.65, 0.75, 0.65),
    3: (1.0, 1.0, 1.0, 0.9, 0.85, 0.55, 0.6, 0.3, 0.1, 0.3, 0.35),
    4: (1.0, 1.0, 1.0, 0.75, 0.55, 0.2, 0.15, 0.25, 0.05, 0.1, 0.0),
    5: (1.0, 1.0, 0.9, 0.35, 0.1, 0.2, 0.05, 0.0, 0.1, 0.0, 0.05),
    6: (1.0, 1.0, 0.7, 0.3, 0.2, 0.05, 0.0, 0.05, 0.0, 0.0, 0.0),
}

TRIAL_COLUMNS = ["n_robots", "velocity_sigma_m_s", "trial", "seed", "status", "solver", "min_separation_m"]
SUMMARY_COLUMNS = ["n_robots", "velocity_sigma_m_s", "trials", "solved_fraction", "infeasible_fraction", "failed_fraction",
                   "path_solved_fraction", "median_solve_ms"]


def path_fraction(n_robots: int, sigma_m_s: float) -> float | None:
    """PATH's solved fraction on the reference set-up, where the reference run measured this (N, sigma_v)."""
    rates = PATH_SOLVED_FRACTIONS.get(n_robots)
    for index, sigma in enumerate(PATH_SIGMAS_M_S):
        if rates is not None and abs(sigma - sigma_m_s) < 1e-9:
            return rates[index]
    return None


def perturbed_scenario(n_robots: int, setup: str, sigma_m_s: float, seed: int) -> dict:
    scenario = fleet_scenario(n_robots, setup)
    rng = np.random.default_rng(seed)
    for robot in scenario["robots"]:
        robot["velocity_m_s"] = (sigma_m_s * rng.standard_normal(2)).tolist()
    return scenario


def _levels(config) -> list[tuple[int, float]]:
    return [(n, float(sigma)) for n in config.robot_counts for sigma in config.velocity_sigmas_m_s]


def _trial(config, trial: Trial) -> dict:
    import core

    n_robots, sigma = _levels(config)[trial.level]
    result = core.solve(perturbed_scenario(n_robots, config.setup, sigma, trial.seed))
    return {
        "n_robots": n_robots, "velocity_sigma_m_s": sigma, "trial": trial.repetition, "seed": trial.seed,
        "status": result.status, "solver": result.diagnostics.solver or "",
        "min_separation_m": None if result.diagnostics.min_separation_m is None else round(result.diagnostics.min_separation_m, 6),
        "solve_ms": result.diagnostics.solve_ms,
    }


def run(config, *, workers: int = 1, progress: Progress | None = None, should_stop: ShouldStop | None = None,
        trial_runner: TrialRunner = run_trials) -> ExperimentRun:
    """``config`` is a schemas.experiment.VelocityExperiment."""
    started = time.perf_counter()
    levels = _levels(config)
    trials = trials_of(config.seed, len(levels), config.trials_per_level)
    rows, stopped = trial_runner(_trial, config, trials, workers=workers, progress=progress, should_stop=should_stop)
    summary_rows = []
    for n_robots, sigma in levels:
        mine = [r for r in rows if r["n_robots"] == n_robots and r["velocity_sigma_m_s"] == sigma]
        if not mine:
            continue
        count = len(mine)
        summary_rows.append({
            "n_robots": n_robots, "velocity_sigma_m_s": sigma, "trials": count,
            "solved_fraction": sum(r["status"] == "solved" for r in mine) / count,
            "infeasible_fraction": sum(r["status"] == "infeasible" for r in mine) / count,
            "failed_fraction": sum(r["status"] == "failed" for r in mine) / count,
            "path_solved_fraction": path_fraction(n_robots, sigma) if config.setup == "reference" else None,
            "median_solve_ms": float(np.median([r["solve_ms"] for r in mine])),
        })
    files = {
        "trials.csv": csv_bytes(rows, TRIAL_COLUMNS),  # no timings: the same seed gives the same file
        "timings.csv": csv_bytes(rows, ["n_robots", "velocity_sigma_m_s", "trial", "solve_ms"]),
        "summary.csv": csv_bytes(summary_rows, SUMMARY_COLUMNS),
    }
    if summary_rows:
        files.update(_figures(config, summary_rows))
    summary = {
        "setup": config.setup, "levels": summary_rows,
        "failed_trials": sum(r["status"] == "failed" for r in rows),
    }
    files["summary.json"] = json_bytes(summary)
    return ExperimentRun(kind="velocity", summary=summary, trials_done=len(rows), trials_total=len(trials), cancelled=stopped,
                         elapsed_s=time.perf_counter() - started, files=files)


def _figures(config, summary_rows: list[dict]) -> dict[str, bytes]:
    sigmas = sorted({r["velocity_sigma_m_s"] for r in summary_rows})
    by_n: dict[int, dict[float, dict]] = {}
    for row in summary_rows:
        by_n.setdefault(row["n_robots"], {})[row["velocity_sigma_m_s"]] = row

    def series(column: str) -> dict[int, list[float]]:
        return {n: [cells[s][column] if s in cells else np.nan for s in sigmas] for n, cells in by_n.items()}

    path = {}
    if config.setup == "reference":
        for n in by_n:
            fractions = [path_fraction(n, s) for s in sigmas]
            if any(f is not None for f in fractions):
                path[n] = [np.nan if f is None else f for f in fractions]
    trials = config.trials_per_level
    solved = figures.solved_fractions(
        sigmas, series("solved_fraction"), path,
        f"Forward game solved, {config.setup} set-up, {trials} trials per point (dashed: PATH in the reference code's run)")
    split = figures.feasible_and_solved(
        sigmas, series("solved_fraction"), series("infeasible_fraction"),
        f"Solved vs certified infeasible, {config.setup} set-up ({trials} trials per point)")
    return {"solved_fraction.png": solved, "outcomes.png": split}
