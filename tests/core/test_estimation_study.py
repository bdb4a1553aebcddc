"""The calibration study's arithmetic: its bounds and binomial ranges against closed forms, and a
one-trial run read back with the csv module."""

import csv
import math

import numpy as np
import pytest

from core.experiments import calibration_study as study
from core.experiments.trials import Trial

SD_PER_SIGMA = 8.7e-5


def test_the_hcr_bound_of_a_quadratic_profile_is_the_cramer_rao_bound():
    """For l0(d) = d^2 / sd^2 (a linear model), sup_d d^2 / (exp(l0/sigma^2) - 1) -> sigma^2 sd^2 as d -> 0."""
    offsets = np.linspace(-1e-3, 1e-3, 2001)
    for sigma in (1.0, 5.0):
        profile = offsets**2 / SD_PER_SIGMA**2
        assert study.hcr_sd(sigma, offsets, profile) == pytest.approx(SD_PER_SIGMA * sigma, rel=1e-2)


def test_an_alias_raises_the_hcr_bound_above_the_local_one():
    """A second zero of the profile at d = 1e-3 rad/s (an alias that fits as well as the truth): the
    bound is at least that distance, since exp(0) - 1 = 0 there, whatever sigma."""
    offsets = np.linspace(-2e-3, 2e-3, 4001)
    profile = np.minimum(offsets**2, (offsets - 1e-3) ** 2 + 1e-12) / SD_PER_SIGMA**2
    assert study.hcr_sd(1.0, offsets, profile) > 1e-2


def test_wilson_range_matches_its_closed_form():
    low, high = study.wilson(95, 100)
    assert (low, high) == pytest.approx((0.8882, 0.9785), abs=5e-4)
    assert study.wilson(0, 10)[0] == pytest.approx(0.0, abs=1e-12)


def test_a_trial_row_and_its_summary_read_back(tmp_path):
    import core

    truth = core.solve(study.paper_scenario())
    row = study.run_trial(2.0, Trial(level=0, repetition=0, seed=7), truth)
    assert row["status"] in ("converged", "max_iterations") and row["interval_method"] == "likelihood_ratio"
    summary = study.summarize([row], (SD_PER_SIGMA, 0.31), np.array([-1e-3, 1e-3]), np.array([1e3, 1e3]))
    study.write_csv(tmp_path / "trials.csv", study.TRIAL_COLUMNS, [row])
    with (tmp_path / "trials.csv").open() as handle:
        (read,) = list(csv.DictReader(handle))
    assert float(read["rotation_rate_rad_s"]) == pytest.approx(row["rotation_rate_rad_s"], rel=1e-12)
    covered = row["rotation_rate_ci95_low"] <= 0.015 <= row["rotation_rate_ci95_high"]
    assert summary[0]["omega_coverage95"] == float(covered)
    assert summary[0]["domega_over_crb"] == pytest.approx(abs(row["rotation_rate_rad_s"] - 0.015) / (study.HALF_NORMAL_MEDIAN * SD_PER_SIGMA * 2.0))
    assert not math.isnan(summary[0]["median_reconstruction_error_m2"])
