"""The paper's noise experiment as an experiment job: learn (omega, rho) from noisy equilibria at each
noise level, and draw the 'bands' figure (learned omega and rho against sigma), the reconstruction
error D against sigma, and the median omega error against the Cramér–Rao line when it is known.

Each level draws fresh noise (core/experiments/trials.py), unlike a study that reuses seeds 0..n-1
at every sigma and so scales one noise sample.
"""

from __future__ import annotations

import functools
import time

import numpy as np

from core.experiments import figures
from core.experiments.artifacts import ExperimentRun, csv_bytes, json_bytes
from core.experiments.noise_study import reconstruction_error_m2
from core.experiments.setups import PAPER_GUESS, observation_of, paper_scenario, reference_scenario, with_hyperplanes
from core.experiments.trials import Progress, ShouldStop, Trial, TrialRunner, run_trials, trials_of

TRIAL_COLUMNS = ["sigma_m", "trial", "seed", "status", "rotation_rate_rad_s", "koz_radius_m", "rotation_rate_ci95_low",
                 "rotation_rate_ci95_high", "koz_radius_ci95_low", "koz_radius_ci95_high", "rotation_rate_crb_sd_rad_s",
                 "koz_radius_crb_sd_m", "reconstruction_error_m2", "fit_rms_m", "iterations"]
SUMMARY_COLUMNS = ["sigma_m", "trials", "median_rotation_rate_rad_s", "iqr_rotation_rate_rad_s", "median_koz_radius_m", "iqr_koz_radius_m",
                   "median_abs_rotation_rate_error_rad_s", "median_abs_koz_radius_error_m", "median_reconstruction_error_m2",
                   "rotation_rate_coverage95", "koz_radius_coverage95", "median_learn_ms", "efficient_median_abs_rotation_rate_error_rad_s"]


def truth_scenario(setup: str) -> dict:
    """Table I's two robots ('paper') or the reference code's two robots ('reference', truth rho 20 m)."""
    return paper_scenario() if setup == "paper" else reference_scenario(2)


def _truth(setup: str) -> tuple[float, float]:
    plane = truth_scenario(setup)["hyperplanes"][0]
    return plane["rotation_rate_rad_s"], plane["koz_radius_m"]


@functools.cache
def _truth_equilibrium(setup: str):
    """The truth's equilibrium, solved once per process: every trial's D is measured against it."""
    import core

    return core.solve(truth_scenario(setup))


def _trial(config, trial: Trial) -> dict:
    import core

    sigma = float(config.noise_levels_m[trial.level])
    truth = truth_scenario(config.setup)
    observation = observation_of(truth, noise_m=sigma, seed=trial.seed)
    parameters = ["rotation_rate", "koz_radius"] + (["initial_state"] if config.learn_initial_state else [])
    settings: dict = {"method": config.method, "parameters": parameters}
    if config.method == "adam":
        settings["max_iterations"] = config.adam_steps
        if config.learn_initial_state:  # the reference code's Monte Carlo rates for x_0
            settings["learning_rates"] = {"initial_position": 10.0, "initial_velocity": 1e-2}
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation, "learn": settings})
    row: dict = {"sigma_m": sigma, "trial": trial.repetition, "seed": trial.seed, "status": result.status,
                 "iterations": result.iterations, "fit_rms_m": result.fit_rms_m, "learn_ms": result.diagnostics.learn_ms}
    if result.hyperplanes:
        plane = result.hyperplanes[0]
        row.update(rotation_rate_rad_s=plane.rotation_rate_rad_s, koz_radius_m=plane.koz_radius_m,
                   rotation_rate_crb_sd_rad_s=plane.rotation_rate_crb_sd_rad_s, koz_radius_crb_sd_m=plane.koz_radius_crb_sd_m)
        for name, interval in (("rotation_rate", plane.rotation_rate_ci95), ("koz_radius", plane.koz_radius_ci95)):
            if interval:
                row[f"{name}_ci95_low"], row[f"{name}_ci95_high"] = interval
    row["reconstruction_error_m2"] = reconstruction_error_m2(_truth_equilibrium(config.setup), result.trajectory)
    return row


def run(config, *, workers: int = 1, progress: Progress | None = None, should_stop: ShouldStop | None = None,
        trial_runner: TrialRunner = run_trials) -> ExperimentRun:
    """``config`` is a schemas.experiment.NoiseExperiment."""
    started = time.perf_counter()
    trials = trials_of(config.seed, len(config.noise_levels_m), config.trials_per_level)
    rows, stopped = trial_runner(_trial, config, trials, workers=workers, progress=progress, should_stop=should_stop)
    omega_true, rho_true = _truth(config.setup)
    summary_rows, sigmas, omegas, rhos, errors = [], [], [], [], []
    for sigma in dict.fromkeys(float(s) for s in config.noise_levels_m):
        mine = [r for r in rows if r["sigma_m"] == sigma]
        if not mine:
            continue
        omega = np.array([r.get("rotation_rate_rad_s", np.nan) for r in mine], float)
        rho = np.array([r.get("koz_radius_m", np.nan) for r in mine], float)
        error = np.array([r["reconstruction_error_m2"] for r in mine], float)
        sigmas.append(sigma)
        omegas.append(omega)
        rhos.append(rho)
        errors.append(error)
        summary_rows.append({
            "sigma_m": sigma, "trials": len(mine),
            "median_rotation_rate_rad_s": _median(omega), "iqr_rotation_rate_rad_s": _iqr(omega),
            "median_koz_radius_m": _median(rho), "iqr_koz_radius_m": _iqr(rho),
            "median_abs_rotation_rate_error_rad_s": _median(np.abs(omega - omega_true)),
            "median_abs_koz_radius_error_m": _median(np.abs(rho - rho_true)),
            "median_reconstruction_error_m2": _median(error),
            "rotation_rate_coverage95": _coverage(mine, "rotation_rate", omega_true),
            "koz_radius_coverage95": _coverage(mine, "koz_radius", rho_true),
            "median_learn_ms": _median(np.array([r["learn_ms"] for r in mine], float)),
            # An efficient estimator's median |error| is 0.674 sd: the reported Cramér–Rao sd, at each estimate.
            "efficient_median_abs_rotation_rate_error_rad_s": 0.674 * _median(
                np.array([np.nan if r.get("rotation_rate_crb_sd_rad_s") is None else r["rotation_rate_crb_sd_rad_s"] for r in mine], float)),
        })
    label = f"{config.setup} set-up, method {config.method}{f' ({config.adam_steps} steps)' if config.method == 'adam' else ''}, " \
            f"{config.trials_per_level} trials per σ"
    files = {
        "trials.csv": csv_bytes(rows, TRIAL_COLUMNS),
        "timings.csv": csv_bytes(rows, ["sigma_m", "trial", "learn_ms"]),
        "summary.csv": csv_bytes(summary_rows, SUMMARY_COLUMNS),
    }
    if summary_rows:
        files["bands.png"] = figures.parameter_bands(sigmas, omegas, rhos, (omega_true, rho_true), f"Learned parameters, {label}")
        files["reconstruction.png"] = figures.reconstruction_errors(sigmas, errors, f"Reconstruction error, {label}")
        bound = [r["efficient_median_abs_rotation_rate_error_rad_s"] for r in summary_rows]
        files["omega_error.png"] = figures.error_against_bound(
            sigmas, [r["median_abs_rotation_rate_error_rad_s"] for r in summary_rows],
            bound if np.isfinite(bound).any() else None, f"ω error, {label}")
    summary = {"setup": config.setup, "method": config.method, "truth": {"rotation_rate_rad_s": omega_true, "koz_radius_m": rho_true},
               "guess": {"rotation_rate_rad_s": PAPER_GUESS[0], "koz_radius_m": PAPER_GUESS[1]}, "levels": summary_rows}
    files["summary.json"] = json_bytes(summary)
    return ExperimentRun(kind="noise", summary=summary, trials_done=len(rows), trials_total=len(trials), cancelled=stopped,
                         elapsed_s=time.perf_counter() - started, files=files)


def _median(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if finite.size else float("nan")


def _iqr(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.subtract(*np.percentile(finite, [75, 25]))) if finite.size else float("nan")


def _coverage(rows: list[dict], name: str, truth: float) -> float:
    """Share of the trials with an interval whose interval holds the truth (NaN when no trial reported one)."""
    intervals = [(r[f"{name}_ci95_low"], r[f"{name}_ci95_high"]) for r in rows if f"{name}_ci95_low" in r]
    return float(np.mean([low <= truth <= high for low, high in intervals])) if intervals else float("nan")
