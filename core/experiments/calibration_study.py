"""Calibration of `auto` at the physical limit, on fresh noise at every level (docs/estimation.md).

    python -m core.experiments.calibration_study [--seeds 100] [--sigmas 1 2 5 10 20] [--out calibration-study]

The paper's set-up (Table I: K 44, dt 5 s, terminal cost), truth (0.015, 30), learned by `auto` from
the guess (0.008, 10); every state component (positions m, velocities m/s) gets N(0, sigma^2) noise,
each (sigma, trial) from a stream of its own (core.experiments.trials.trials_of), so no noise is
reused across levels. Per trial it records the estimate, its 95% intervals and Cramér–Rao sds,
the reconstruction error D (docs/model.md) and the time; per sigma it writes

- the median |d omega| and |d rho| against the efficient median 0.6745 * sd_CRB, with the local
  Cramér–Rao sd linearized at the truth (sqrt(diag((J'J)^-1)) sigma, J of the full-state observation);
- the Hammersley–Chapman–Robbins bound on omega, sup_d d^2 / (exp(l0(d) / sigma^2) - 1), where
  l0(d) is the noiseless loss profiled over rho at omega_true + d: the alias-aware floor for an
  unbiased estimator, which the local bound ignores;
- the Ziv–Zakai bound on the median error of either parameter, for any estimator, biased ones too,
  on average over truths near the paper's (core.experiments.estimation_bounds);
- the median D, the coverage of both 95% intervals (with the Wilson 95% range of a binomial rate
  over the trials), the median ms and forward solves per learn, and how many fits were poor.

Files: calibration_trials.csv (one row a trial), calibration_summary.csv (one row a sigma) and
calibration.png (matplotlib, Agg).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from core.experiments.estimation_bounds import HALF_NORMAL_MEDIAN, hcr_sd, local_crb_sd_per_sigma, noiseless_profiles, ziv_zakai_median
from core.experiments.noise_study import reconstruction_error_m2
from core.experiments.setups import PAPER_GUESS, PAPER_TRUTH, observation_of, paper_scenario, with_hyperplanes
from core.experiments.trials import Trial, trials_of

# The root of every trial's noise stream: a fixed number, so a rerun reproduces the CSV.
ROOT_SEED = 1515
SIGMAS_M = (1.0, 2.0, 5.0, 10.0, 20.0)
COVERAGE_GOAL = (0.93, 0.97)
WILSON_Z = 1.959963984540054

TRIAL_COLUMNS = ["sigma_m", "trial", "seed", "status", "rotation_rate_rad_s", "koz_radius_m", "rotation_rate_ci95_low",
                 "rotation_rate_ci95_high", "koz_radius_ci95_low", "koz_radius_ci95_high", "rotation_rate_crb_sd_rad_s",
                 "koz_radius_crb_sd_m", "reconstruction_error_m2", "interval_method", "learn_ms", "forward_solves"]
SUMMARY_COLUMNS = ["sigma_m", "trials", "median_abs_domega_rad_s", "crb_median_domega_rad_s", "domega_over_crb",
                   "hcr_median_domega_rad_s", "domega_over_hcr", "zz_median_domega_rad_s", "domega_over_zz",
                   "median_abs_drho_m", "crb_median_drho_m", "drho_over_crb", "zz_median_drho_m", "drho_over_zz",
                   "median_reconstruction_error_m2", "omega_coverage95", "omega_coverage_low", "omega_coverage_high",
                   "rho_coverage95", "rho_coverage_low", "rho_coverage_high", "median_learn_ms", "median_forward_solves",
                   "poor_fits"]


def run_trial(sigma_m: float, trial: Trial, truth_result) -> dict:
    """One learn on fresh noise; the row of calibration_trials.csv."""
    import core

    truth = paper_scenario()
    observation = observation_of(truth, noise_m=sigma_m, seed=trial.seed)
    result = core.learn({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation})
    plane = result.hyperplanes[0]
    omega_ci = plane.rotation_rate_ci95 or [math.nan, math.nan]
    rho_ci = plane.koz_radius_ci95 or [math.nan, math.nan]
    return {
        "sigma_m": sigma_m, "trial": trial.repetition, "seed": trial.seed, "status": result.status,
        "rotation_rate_rad_s": plane.rotation_rate_rad_s, "koz_radius_m": plane.koz_radius_m,
        "rotation_rate_ci95_low": omega_ci[0], "rotation_rate_ci95_high": omega_ci[1],
        "koz_radius_ci95_low": rho_ci[0], "koz_radius_ci95_high": rho_ci[1],
        "rotation_rate_crb_sd_rad_s": _or_nan(plane.rotation_rate_crb_sd_rad_s),
        "koz_radius_crb_sd_m": _or_nan(plane.koz_radius_crb_sd_m),
        "reconstruction_error_m2": reconstruction_error_m2(truth_result, result.trajectory),
        "interval_method": result.diagnostics.interval_method or "",
        "learn_ms": result.diagnostics.learn_ms, "forward_solves": result.diagnostics.forward_solves,
    }


def _or_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def wilson(successes: int, trials: int) -> tuple[float, float]:
    """The Wilson 95% range of a binomial rate."""
    if trials == 0:
        return math.nan, math.nan
    rate = successes / trials
    centre = (rate + WILSON_Z**2 / (2 * trials)) / (1 + WILSON_Z**2 / trials)
    half = WILSON_Z * math.sqrt(rate * (1 - rate) / trials + WILSON_Z**2 / (4 * trials**2)) / (1 + WILSON_Z**2 / trials)
    return centre - half, centre + half


Profile = tuple[np.ndarray, np.ndarray]  # (offsets from the truth, noiseless profile loss l0)


def summarize(rows: list[dict], bounds: tuple[float, float], profiles: tuple[Profile, Profile]) -> list[dict]:
    """One row per sigma (SUMMARY_COLUMNS); ``bounds`` are the local Cramér–Rao sds per metre of
    sigma, ``profiles`` omega's and rho's noiseless profiles (estimation_bounds.noiseless_profiles)."""
    summary = []
    for sigma in sorted({row["sigma_m"] for row in rows}):
        level = [row for row in rows if row["sigma_m"] == sigma]
        column = lambda name, level=level: np.array([row[name] for row in level], dtype=float)
        d_omega = np.abs(column("rotation_rate_rad_s") - PAPER_TRUTH[0])
        d_rho = np.abs(column("koz_radius_m") - PAPER_TRUTH[1])
        omega_hits = int(np.sum((column("rotation_rate_ci95_low") <= PAPER_TRUTH[0]) & (PAPER_TRUTH[0] <= column("rotation_rate_ci95_high"))))
        rho_hits = int(np.sum((column("koz_radius_ci95_low") <= PAPER_TRUTH[1]) & (PAPER_TRUTH[1] <= column("koz_radius_ci95_high"))))
        crb_omega = HALF_NORMAL_MEDIAN * bounds[0] * sigma
        crb_rho = HALF_NORMAL_MEDIAN * bounds[1] * sigma
        hcr_omega = HALF_NORMAL_MEDIAN * max(hcr_sd(sigma, *profiles[0]), bounds[0] * sigma)
        zz_omega, zz_rho = (ziv_zakai_median(sigma, *profile) for profile in profiles)
        n = len(level)
        summary.append({
            "sigma_m": sigma, "trials": n,
            "median_abs_domega_rad_s": float(np.median(d_omega)), "crb_median_domega_rad_s": crb_omega,
            "domega_over_crb": float(np.median(d_omega)) / crb_omega,
            "hcr_median_domega_rad_s": hcr_omega, "domega_over_hcr": float(np.median(d_omega)) / hcr_omega,
            "zz_median_domega_rad_s": zz_omega, "domega_over_zz": float(np.median(d_omega)) / zz_omega,
            "median_abs_drho_m": float(np.median(d_rho)), "crb_median_drho_m": crb_rho,
            "drho_over_crb": float(np.median(d_rho)) / crb_rho,
            "zz_median_drho_m": zz_rho, "drho_over_zz": float(np.median(d_rho)) / zz_rho,
            "median_reconstruction_error_m2": float(np.nanmedian(column("reconstruction_error_m2"))),
            "omega_coverage95": omega_hits / n, "omega_coverage_low": wilson(omega_hits, n)[0], "omega_coverage_high": wilson(omega_hits, n)[1],
            "rho_coverage95": rho_hits / n, "rho_coverage_low": wilson(rho_hits, n)[0], "rho_coverage_high": wilson(rho_hits, n)[1],
            "median_learn_ms": float(np.median(column("learn_ms"))), "median_forward_solves": float(np.median(column("forward_solves"))),
            "poor_fits": sum(row["status"] == "poor_fit" for row in level),
        })
    return summary


def write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def plot(path: Path, summary: list[dict], profiles: tuple[Profile, Profile]) -> None:
    """Four panels: |d omega| and |d rho| against their bounds, coverage against the goal band, D and ms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigma = np.array([row["sigma_m"] for row in summary])
    col = lambda name: np.array([row[name] for row in summary])
    figure, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    ax = axes[0, 0]
    ax.loglog(sigma, col("median_abs_domega_rad_s"), "o-", label="auto: median |d omega|")
    ax.loglog(sigma, col("crb_median_domega_rad_s"), "k--", label="local Cramér–Rao (0.674 sd at the truth)")
    fine = np.geomspace(sigma.min(), sigma.max(), 60)
    # The profile's grid cannot reach d -> 0, where the HCR bound meets the local one: it is never below it.
    local = summary[0]["crb_median_domega_rad_s"] / summary[0]["sigma_m"] if summary else 0.0
    ax.loglog(fine, [max(HALF_NORMAL_MEDIAN * hcr_sd(s, *profiles[0]), local * s) for s in fine], "r:",
              label="Hammersley–Chapman–Robbins (aliases, unbiased)")
    ax.loglog(fine, [ziv_zakai_median(s, *profiles[0]) for s in fine], "g-.", label="Ziv–Zakai (aliases, any estimator)")
    ax.set(xlabel="sigma (m, m/s)", ylabel="rad/s", title="omega error against its bounds")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.loglog(sigma, col("median_abs_drho_m"), "o-", label="auto: median |d rho|")
    ax.loglog(sigma, col("crb_median_drho_m"), "k--", label="local Cramér–Rao (0.674 sd at the truth)")
    ax.loglog(fine, [ziv_zakai_median(s, *profiles[1]) for s in fine], "g-.", label="Ziv–Zakai (aliases, any estimator)")
    ax.set(xlabel="sigma (m, m/s)", ylabel="m", title="rho error against its bounds")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    for name, label, marker in (("omega", "omega", "o"), ("rho", "rho", "s")):
        rate = col(f"{name}_coverage95")
        errors = np.array([rate - col(f"{name}_coverage_low"), col(f"{name}_coverage_high") - rate])
        ax.errorbar(sigma, rate, yerr=errors, fmt=marker + "-", capsize=3, label=f"{label} (Wilson 95% range)")
    ax.axhspan(*COVERAGE_GOAL, color="green", alpha=0.15, label="goal 93-97%")
    ax.axhline(0.95, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set(xlabel="sigma (m, m/s)", ylabel="coverage", ylim=(0.75, 1.0), title="coverage of the 95% intervals")
    ax.legend(fontsize=8, loc="lower left")
    ax = axes[1, 1]
    ax.loglog(sigma, col("median_reconstruction_error_m2"), "o-", color="tab:purple", label="median D (m^2)")
    ax.set(xlabel="sigma (m, m/s)", ylabel="D (m^2)", title="reconstruction error D and time per learn")
    twin = ax.twinx()
    twin.plot(sigma, col("median_learn_ms"), "s--", color="tab:gray", label="median ms per learn")
    twin.set_ylabel("ms")
    ax.legend(loc="upper left", fontsize=8)
    twin.legend(loc="lower right", fontsize=8)
    trials = int(summary[0]["trials"]) if summary else 0
    figure.suptitle(f"auto on the paper set-up, {trials} fresh seeds per sigma")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run(sigmas: tuple[float, ...] = SIGMAS_M, seeds: int = 100, out: Path = Path("calibration-study")) -> list[dict]:
    import core

    out.mkdir(parents=True, exist_ok=True)
    truth_result = core.solve(paper_scenario())
    bounds = local_crb_sd_per_sigma()
    profiles = noiseless_profiles()
    rows = []
    for trial in trials_of(ROOT_SEED, len(sigmas), seeds):
        rows.append(run_trial(sigmas[trial.level], trial, truth_result))
        if trial.repetition == seeds - 1:
            print(_line(summarize([r for r in rows if r["sigma_m"] == sigmas[trial.level]], bounds, profiles)[0]), flush=True)
    summary = summarize(rows, bounds, profiles)
    write_csv(out / "calibration_trials.csv", TRIAL_COLUMNS, rows)
    write_csv(out / "calibration_summary.csv", SUMMARY_COLUMNS, summary)
    plot(out / "calibration.png", summary, profiles)
    return summary


HEADER = ("| sigma | trials | median abs d omega (ratio to CRB; HCR; ZZ) | median abs d rho (ratio to CRB; ZZ) | median D (m^2) | "
          "coverage omega / rho | ms per learn | poor fits |")


def _line(row: dict) -> str:
    return (f"| {row['sigma_m']:g} | {row['trials']} | {row['median_abs_domega_rad_s']:.2e} ({row['domega_over_crb']:.2f}x; "
            f"{row['domega_over_hcr']:.2f}x; {row['domega_over_zz']:.2f}x) | {row['median_abs_drho_m']:.3g} "
            f"({row['drho_over_crb']:.2f}x; {row['drho_over_zz']:.2f}x) | "
            f"{row['median_reconstruction_error_m2']:.3g} | {row['omega_coverage95']:.2f} / {row['rho_coverage95']:.2f} | "
            f"{row['median_learn_ms']:.0f} | {row['poor_fits']} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="fresh trials per sigma")
    parser.add_argument("--sigmas", type=float, nargs="+", default=list(SIGMAS_M))
    parser.add_argument("--out", type=Path, default=Path("calibration-study"))
    parser.add_argument("--replot", action="store_true", help="redraw calibration.png from the summary CSV in --out (no learns)")
    args = parser.parse_args(argv)
    if args.replot:
        with (args.out / "calibration_summary.csv").open() as handle:
            summary = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(handle)]
        plot(args.out / "calibration.png", summary, noiseless_profiles())
        return
    print(HEADER)
    print("|" + "|".join("---" for _ in HEADER.split("|")[1:-1]) + "|", flush=True)
    run(tuple(args.sigmas), args.seeds, args.out)
    print(f"wrote {args.out}/calibration_trials.csv, calibration_summary.csv, calibration.png", file=sys.stderr)


if __name__ == "__main__":
    main()
