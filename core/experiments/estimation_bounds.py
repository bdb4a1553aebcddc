"""How well any estimator of (omega, rho) can do on the paper's set-up: the bounds the calibration
study (core.experiments.calibration_study) measures `auto` against (docs/estimation.md, section 4).

- The local Cramér–Rao bound: the well around the truth, linearized there. It ignores the valley's
  alias minima (the plane binding at another step), which lie a few metres from the truth in data
  space.
- The Hammersley–Chapman–Robbins bound: the floor of an *unbiased* estimator's sd once the aliases
  count, sup_d d^2 / (exp(l0(d) / sigma^2) - 1).
- The Ziv–Zakai bound on the *median* error, for any estimator, biased ones included. The price of
  that generality is that it is a bound on average over truths near the paper's (a locally uniform
  prior), not at one truth, where a constant guess would beat every bound. Its argument: an
  estimate within h/2 of the truth tells the truth from the truth + h, so Pr(|error| >= h/2) is at
  least the least error rate of that binary test, Q(d(h) / (2 sigma)) for each of the pairs
  (truth, truth + h) and (truth - h, truth) that a shift by h makes, with d(h)^2 = l0(h) the
  noiseless profile loss; and since Pr(|error| >= h/2) never rises with h, it is at least the
  largest such rate at any h' >= h ("valley filling"). The median error is then at least h*/2,
  where that filled rate falls through 1/2. The two pairs' sum averages 2 Q over both sides of the
  truth: a valley whose shape moved exactly with the truth would have a symmetric profile, the
  truth's is not (its aliases lie 14.5 and 21.5 m^2 above it, on opposite sides). For a linear
  model (l0 = h^2 / sd^2) this is 0.6745 sd, the Cramér–Rao median, exactly. Taking the truth's own profile for every nearby truth
  is the approximation: the valley's shape moves with the truth.

l0 is the noiseless loss (m^2 and (m/s)^2, full-state observation) minimized over the other
parameter; any point short of that minimum still gives a valid, looser bound.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.stats import norm

from core.experiments.setups import PAPER_GUESS, PAPER_TRUTH, observation_of, paper_scenario, with_hyperplanes

# For a normal error, the median of |error| is this many standard deviations.
HALF_NORMAL_MEDIAN = 0.6744897501960817
# The valley of the paper's loss falls ~5.2 m of rho per 1e-3 rad/s of omega: each profile point is
# searched around that line.
VALLEY_SLOPE_M_PER_RAD_S = -5200.0
# Offsets of each parameter from the truth where the profile is evaluated: the aliases' reach, and a
# fine grid near zero, where the median bound at sigma = 1 falls (~1e-4 rad/s, ~0.6 m).
PROFILE_OFFSETS = (
    np.union1d(np.linspace(-0.006, 0.006, 121), np.linspace(-6e-4, 6e-4, 61)),  # omega, rad/s
    np.union1d(np.linspace(-25.0, 25.0, 101), np.linspace(-3.0, 3.0, 61)),  # rho, m
)
# Each point's search window in the other parameter, about the valley's line.
PROFILE_WINDOW = (15.0, 0.003)  # rho in m when omega is fixed; omega in rad/s when rho is fixed
PROFILE_PIECES = 3


def _paper_problem():
    from core.inverse.problem import InverseProblem
    from schemas import LearnRequest

    truth = paper_scenario()
    request = LearnRequest.model_validate({"scenario": with_hyperplanes(truth, *PAPER_GUESS), "observation": observation_of(truth)})
    return InverseProblem(request.all_demonstrations(), request.learn)


def local_crb_sd_per_sigma() -> tuple[float, float]:
    """(sd of omega in rad/s, sd of rho in m) per metre of sigma: the local Cramér–Rao bound of the
    full-state observation, linearized at the truth (sqrt(diag((J'J)^-1)))."""
    jac = _paper_problem().evaluate(np.array(PAPER_TRUTH)).jacobian
    assert jac is not None
    sd = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))
    return float(sd[0]), float(sd[1])


def noiseless_profile(parameter: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets, l0): the noiseless loss at truth[parameter] + offset, minimized over the other
    parameter (parameter 0 is omega, 1 is rho)."""
    problem = _paper_problem()
    other = 1 - parameter
    profile = []
    for offset in PROFILE_OFFSETS[parameter]:
        theta = np.array(PAPER_TRUTH, dtype=float)
        theta[parameter] += offset
        along = offset * VALLEY_SLOPE_M_PER_RAD_S if parameter == 0 else offset / VALLEY_SLOPE_M_PER_RAD_S
        centre = PAPER_TRUTH[other] + along

        def loss(value: float, theta=theta) -> float:
            point = theta.copy()
            point[other] = value
            return problem.loss_or_inf(point)[0]

        # The loss along the other parameter is a washboard (one well per binding step): the least of
        # PROFILE_PIECES bounded searches over the window.
        low, high = centre - PROFILE_WINDOW[parameter], centre + PROFILE_WINDOW[parameter]
        if other == 1:
            low = max(low, 0.5)
        edges = np.linspace(low, high, PROFILE_PIECES + 1)
        tolerance = 1e-3 if other == 1 else 1e-7
        profile.append(min(float(minimize_scalar(loss, bounds=(a, b), method="bounded", options={"xatol": tolerance}).fun)
                           for a, b in zip(edges[:-1], edges[1:], strict=True)))
    return PROFILE_OFFSETS[parameter].copy(), np.array(profile)


def noiseless_profiles() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """omega's and rho's noiseless profiles (noiseless_profile), in that order."""
    return noiseless_profile(0), noiseless_profile(1)


def hcr_sd(sigma_m: float, offsets: np.ndarray, profile: np.ndarray) -> float:
    """The Hammersley–Chapman–Robbins lower bound on the sd of an unbiased estimate at sigma."""
    away = offsets != 0
    exponent = np.minimum(profile[away] / sigma_m**2, 700.0)
    return float(np.sqrt(np.max(offsets[away] ** 2 / np.expm1(exponent))))


def ziv_zakai_median(sigma_m: float, offsets: np.ndarray, profile: np.ndarray) -> float:
    """The Ziv–Zakai lower bound on the median |error| of any estimate at sigma (module docstring).

    Valley filling makes the bound h*/2 with h* the largest shift whose two-pair error rate is still at
    least 1/2, wherever the rate dips below it on the way. The crossing is interpolated linearly
    between the grid's points about it (from h = 0, where the rate is 1, if the grid's first shift is
    already below 1/2); on a convex stretch of the rate that overstates it by under 1% of the bound
    (0.1-0.6% on the study's grid). ``offsets`` must be sorted and span both signs. Where the rate is
    still at least 1/2 at the grid's last shift, that shift's half is returned: a valid bound, but one
    the grid truncates (the study's grids reach past sigma = 20's)."""
    shifts = offsets[offsets > 0]
    distance = lambda h: np.sqrt(np.maximum(np.interp(h, offsets, profile), 0.0))
    rate = norm.sf(distance(shifts) / (2 * sigma_m)) + norm.sf(distance(-shifts) / (2 * sigma_m))
    above = np.nonzero(rate >= 0.5)[0]
    if len(above) and above[-1] == len(shifts) - 1:
        return float(shifts[-1] / 2)
    h = np.concatenate([[0.0], shifts])
    r = np.concatenate([[1.0], rate])
    i = int(above[-1]) + 1 if len(above) else 0  # r[i] >= 1/2 > r[i + 1]
    t = (r[i] - 0.5) / (r[i] - r[i + 1])
    return float((h[i] + t * (h[i + 1] - h[i])) / 2)
