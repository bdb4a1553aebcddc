"""The calibration study's arithmetic: its bounds and binomial ranges against closed forms, and a
one-trial run read back with the csv module."""

import csv
import math

import numpy as np
import pytest

from core.experiments import calibration_study as study
from core.experiments import estimation_bounds as bounds
from core.experiments.trials import Trial

SD_PER_SIGMA = 8.7e-5


def test_the_hcr_bound_of_a_quadratic_profile_is_the_cramer_rao_bound():
    """For l0(d) = d^2 / sd^2 (a linear model), sup_d d^2 / (exp(l0/sigma^2) - 1) -> sigma^2 sd^2 as d -> 0."""
    offsets = np.linspace(-1e-3, 1e-3, 2001)
    for sigma in (1.0, 5.0):
        profile = offsets**2 / SD_PER_SIGMA**2
        assert bounds.hcr_sd(sigma, offsets, profile) == pytest.approx(SD_PER_SIGMA * sigma, rel=1e-2)


def test_an_alias_raises_the_hcr_bound_above_the_local_one():
    """A second zero of the profile at d = 1e-3 rad/s (an alias that fits as well as the truth): the
    bound is at least that distance, since exp(0) - 1 = 0 there, whatever sigma."""
    offsets = np.linspace(-2e-3, 2e-3, 4001)
    profile = np.minimum(offsets**2, (offsets - 1e-3) ** 2 + 1e-12) / SD_PER_SIGMA**2
    assert bounds.hcr_sd(1.0, offsets, profile) > 1e-2


def test_the_ziv_zakai_median_of_a_quadratic_profile_is_the_cramer_rao_median():
    """A linear model, l0(h) = h^2 / sd^2: Pr(|error| >= h/2) >= 2 Q(h / (2 sd sigma)), which falls
    through 1/2 at h / (2 sd sigma) = 0.6745, so the median bound is 0.6745 sd sigma, the median of an
    efficient estimator's |error|."""
    offsets = np.linspace(-1e-3, 1e-3, 2001)
    profile = offsets**2 / SD_PER_SIGMA**2
    for sigma in (1.0, 2.0):
        expected = bounds.HALF_NORMAL_MEDIAN * SD_PER_SIGMA * sigma
        assert bounds.ziv_zakai_median(sigma, offsets, profile) == pytest.approx(expected, rel=1e-4)


def test_an_alias_raises_the_ziv_zakai_median_to_half_its_distance():
    """Aliases at h = +-a that fit almost as well as the truth (l0(+-a) = 1e-6; a valley whose shape
    moves with the truth has them on both sides): the pairs (truth, truth + a) and (truth - a, truth)
    can hardly be told apart, so Pr(|error| >= a/2) >= 2 Q(1e-3 / (2 sigma)) > 1/2, and, by valley
    filling, so is every Pr(|error| >= h/2) for h < a. The median bound is then at least a/2, far above
    the local 0.6745 sd sigma, and at most a/2 plus a local width."""
    a, sigma = 1e-3, 1.0
    offsets = np.linspace(-3e-3, 3e-3, 6001)
    near = (1e-3 * SD_PER_SIGMA) ** 2
    profile = np.minimum.reduce([offsets**2, (offsets - a) ** 2 + near, (offsets + a) ** 2 + near]) / SD_PER_SIGMA**2
    found = bounds.ziv_zakai_median(sigma, offsets, profile)
    local = bounds.HALF_NORMAL_MEDIAN * SD_PER_SIGMA * sigma
    assert a / 2 <= found <= a / 2 + 2 * local
    # Without the alias the same grid gives the local value back.
    assert bounds.ziv_zakai_median(sigma, offsets, offsets**2 / SD_PER_SIGMA**2) == pytest.approx(local, rel=1e-3)


def test_an_alias_on_one_side_counts_once_in_the_ziv_zakai_median():
    """The two pairs a shift makes, (truth, truth + h) and (truth - h, truth), each count their own
    side: an alias at +a that a test tells from the truth with error rate 0.4 (sqrt(l0(a)) / (2 sigma) =
    0.2533) leaves the rate at +-a at 0.4 + Q(a / (2 sd sigma)) < 1/2, so the median bound stays the
    local one; the same alias on both sides makes it 0.8 > 1/2, and the bound at least a/2."""
    a, sigma = 1e-3, 1.0
    offsets = np.linspace(-3e-3, 3e-3, 6001)
    near = (2 * sigma * 0.2533471031357997) ** 2 * SD_PER_SIGMA**2
    one_side = np.minimum(offsets**2, (offsets - a) ** 2 + near) / SD_PER_SIGMA**2
    both_sides = np.minimum(one_side, ((offsets + a) ** 2 + near) / SD_PER_SIGMA**2)
    local = bounds.HALF_NORMAL_MEDIAN * SD_PER_SIGMA * sigma
    assert bounds.ziv_zakai_median(sigma, offsets, one_side) == pytest.approx(local, rel=1e-3)
    assert bounds.ziv_zakai_median(sigma, offsets, both_sides) >= a / 2


def test_least_squares_on_a_linear_model_meets_the_ziv_zakai_median():
    """Least squares on a scalar linear model, y = x * theta + noise, is efficient: its median |error|
    over many draws is the bound. (At sigma = 0.3 a bound read off l0 instead of its square root would
    be 1.6 times off.)"""
    rng = np.random.default_rng(11)
    design = rng.normal(size=40)
    sd = 1.0 / np.linalg.norm(design)
    offsets = np.linspace(-10 * sd, 10 * sd, 4001)
    profile = (offsets / sd) ** 2
    sigma = 0.3
    errors = np.abs((rng.normal(scale=sigma, size=(20000, design.size)) @ design) / (design @ design))
    assert np.median(errors) == pytest.approx(bounds.ziv_zakai_median(sigma, offsets, profile), rel=0.03)


def test_wilson_range_matches_its_closed_form():
    low, high = study.wilson(95, 100)
    assert (low, high) == pytest.approx((0.8882, 0.9785), abs=5e-4)
    assert study.wilson(0, 10)[0] == pytest.approx(0.0, abs=1e-12)


def test_a_trial_row_and_its_summary_read_back(tmp_path):
    import core

    truth = core.solve(study.paper_scenario())
    row = study.run_trial(2.0, Trial(level=0, repetition=0, seed=7), truth)
    assert row["status"] in ("converged", "max_iterations") and row["interval_method"] == "likelihood_ratio"
    offsets = np.linspace(-1e-3, 1e-3, 201)
    quadratic = (offsets, offsets**2 / SD_PER_SIGMA**2)
    summary = study.summarize([row], (SD_PER_SIGMA, 0.31), (quadratic, quadratic))
    study.write_csv(tmp_path / "trials.csv", study.TRIAL_COLUMNS, [row])
    with (tmp_path / "trials.csv").open() as handle:
        (read,) = list(csv.DictReader(handle))
    assert float(read["rotation_rate_rad_s"]) == pytest.approx(row["rotation_rate_rad_s"], rel=1e-12)
    covered = row["rotation_rate_ci95_low"] <= 0.015 <= row["rotation_rate_ci95_high"]
    assert summary[0]["omega_coverage95"] == float(covered)
    assert summary[0]["domega_over_crb"] == pytest.approx(abs(row["rotation_rate_rad_s"] - 0.015) / (study.HALF_NORMAL_MEDIAN * SD_PER_SIGMA * 2.0))
    assert not math.isnan(summary[0]["median_reconstruction_error_m2"])
