"""The global phase of `auto`: a scan along the contact curve rho = rho_max(omega), read off the data.

An observed trajectory that an equilibrium reproduces is feasible for the true (omega, rho), and the
plane binds somewhere (otherwise rho would not be identifiable). So for each couple

    rho_max(omega) = min_k  n_k(omega) . (p~_ego,k - p~_obstacle,k)      (k = 1..K, observed steps)

is the largest radius the data allow, and the truth lies on, or for noisy data near, that curve.
Scanning omega along it turns the 2-D multi-modal search into a 1-D one, and it costs no forward
solve to find where the curve is positive. Only a handful of candidates are then solved.

The curve is a lower envelope: each of its pieces is one step k of closest approach, and the loss
along a piece has one well (where that step alone binds), separated from the next piece's by the
alias where two steps bind. So the candidates are the pieces themselves (their midpoints; and their
quarter points too when the search is widened), not an even spread of omega, whose spacing can
step over the truth's piece. Where the data miss a step, the curve cannot see a contact there; the
widened search fills the missing steps with a fit's equilibrium and scans again.
"""

from __future__ import annotations

import numpy as np

from core.inverse.problem import MIN_KOZ_RADIUS_M, InverseProblem

# Fine grid on which rho_max is evaluated (numpy only), and how many of its feasible points each
# per-couple sweep solves.
CURVE_POINTS = 801
CANDIDATES = 12
# The diagonal scan solves one point per piece of the curve (three when widened), for at most this
# many pieces (the paper scenario's curve has about 20).
MAX_PIECES = 40
# ... and every this many feasible grid points besides (4 points: 5.7e-4 rad/s on the paper scenario,
# half the width of the truth's well), every other one that when widened.
COMB_STRIDE = 4
# Passes of the per-couple (coordinate-wise) scans when several omegas are learned.
COORDINATE_SWEEPS = 3
# Golden-section steps that refine each couple's omega below the grid's spacing (a kink of the
# loss, where the truth of a couple binding at two steps sits, needs more than the grid).
GOLDEN_STEPS = 14
# Half width (steps) of the local quadratic smoothing of the observed relative positions.
SMOOTHING_HALF_WIDTH = 3
# The scan covers rotation rates up to two full turns of the plane over the horizon.
TURNS = 2.0


def _contact_radius(problem: InverseProblem, theta: np.ndarray, omegas: np.ndarray,
                    fill: list[np.ndarray] | None = None) -> dict[int, np.ndarray]:
    """rho_max per theta index of the couple's radius (or of its rate, when the radius is not learned)
    on the omega grid; NaN where no data."""
    return {key: curve for key, (curve, _) in _contact_curves(problem, theta, omegas, fill).items()}


def _contact_curves(problem: InverseProblem, theta: np.ndarray, omegas: np.ndarray,
                    fill: list[np.ndarray] | None = None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """(rho_max, the step of closest approach that sets it) per key on the omega grid.

    ``fill``: per demonstration, states (N, K+1, 2*dims) that stand in for unobserved positions.
    """
    curves: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for d, demo in enumerate(problem.demos):
        params = demo.params_at(theta)
        alphas = params.initial_angles(demo.shape)
        steps = np.arange(1, demo.shape.steps + 1)
        positions = demo.observed[..., :2]
        if fill is not None:
            positions = np.where(np.isnan(positions), fill[d][..., :2], positions)
        for c, (ego, obstacle) in enumerate(demo.shape.couples):
            if c not in demo.rho_of and c not in demo.omega_of:
                continue
            relative = _smoothed(positions[ego] - positions[obstacle])[1:]
            seen = ~np.isnan(relative).any(axis=1)
            if not seen.any():
                continue
            angles = alphas[c] + omegas[:, None] * steps[None, seen] * params.dt_s
            reach = np.cos(angles) * relative[seen, 0] + np.sin(angles) * relative[seen, 1]
            key = demo.rho_of[c] if c in demo.rho_of else demo.omega_of[c]
            curve, contact = reach.min(axis=1), steps[seen][reach.argmin(axis=1)]
            if key in curves:
                lower = curves[key][0] <= curve
                curve = np.where(lower, curves[key][0], curve)
                contact = np.where(lower, curves[key][1], contact + 10_000 * d)  # steps of distinct demonstrations differ
            curves[key] = (curve, contact)
    return curves


def _smoothed(relative: np.ndarray) -> np.ndarray:
    """Local quadratic least-squares fit of each observed step over +-SMOOTHING_HALF_WIDTH steps.

    The minimum over k of noisy margins is biased low (by about 2-3 sigma at the paper's 45 steps),
    which puts the scan on the wrong curve; the relative motion is smooth over a few steps (thrust
    <= 1 N on 100 kg), so a local quadratic keeps the curve and cuts the noise. Missing steps are
    simply absent from each window.
    """
    steps = np.arange(len(relative))
    seen = ~np.isnan(relative).any(axis=1)
    out = np.full_like(relative, np.nan)
    for k in np.flatnonzero(seen):
        window = seen & (np.abs(steps - k) <= SMOOTHING_HALF_WIDTH)
        if window.sum() < 5:
            out[k] = relative[k]
            continue
        offsets = steps[window] - k
        design = np.stack([np.ones_like(offsets), offsets, offsets**2], axis=1).astype(float)
        coefficients, *_ = np.linalg.lstsq(design, relative[window], rcond=None)
        out[k] = coefficients[0]
    return out


def scan_start(problem: InverseProblem, theta: np.ndarray, loss_at_theta: float, *,
               fill: list[np.ndarray] | None = None, wide: bool = False) -> list[tuple[float, np.ndarray]]:
    """theta and the contact-curve candidates, as (loss, theta) sorted best first (unsolved ones left out).

    ``fill`` stands in for unobserved positions (see _contact_curves); ``wide`` adds each piece's
    quarter points to its midpoint.
    """
    omega_idx = sorted({t for demo in problem.demos for t in demo.omega_of.values()})
    rho_idx = sorted({t for demo in problem.demos for t in demo.rho_of.values()})
    scored = [(loss_at_theta, np.array(theta))]
    if not rho_idx and not omega_idx:
        return scored

    horizon_s = max(demo.shape.steps * demo.base.dt_s for demo in problem.demos)
    limit = TURNS * 2 * np.pi / horizon_s
    omegas = np.linspace(-limit, limit, CURVE_POINTS) if omega_idx else np.array([np.nan])
    candidates = []
    if omega_idx:
        with_steps = _contact_curves(problem, theta, omegas, fill)
        curves = {key: curve for key, (curve, _) in with_steps.items()}
        feasible, labels = [], []
        contacts = np.array([contact for _, contact in with_steps.values()], dtype=int).reshape(len(with_steps), len(omegas))
        for j, trial in _diagonal_points(problem, theta, omega_idx, omegas, curves, rho_idx):
            feasible.append(trial)
            labels.append((j, tuple(contacts[:, j].tolist())))
        candidates = _piece_points(feasible, labels, wide)
    else:
        curves = {}
        for t in rho_idx:
            # omega is fixed per couple: evaluate each couple's curve at its own rate.
            for demo in problem.demos:
                for c, tt in demo.rho_of.items():
                    if tt == t:
                        own = np.array([demo.params_at(theta).rotation_rate[c]])
                        curve = _contact_radius(problem, theta, own, fill).get(t)
                        if curve is not None:
                            curves[t] = np.fmin(curves.get(t, curve), curve)
        trial = np.array(theta)
        if _place_radii(problem, trial, {k: v[0] for k, v in curves.items()}, rho_idx):
            candidates.append(trial)

    scored += _solved(problem, candidates)
    if len(omega_idx) > 1:
        scored += _coordinate_sweeps(problem, _released(problem, theta, rho_idx), omegas, curves, rho_idx)
    return sorted(scored, key=lambda pair: pair[0])


def _diagonal_points(problem: InverseProblem, theta: np.ndarray, omega_idx: list[int], omegas: np.ndarray,
                     curves: dict[int, np.ndarray], rho_idx: list[int]) -> list[tuple[int, np.ndarray]]:
    """(grid index, theta) of every omega on the grid where the curves leave each learned rho a positive
    radius: every omega_idx set to omega, each rho to its curve's radius there (_place_radii)."""
    if not all(key in rho_idx for key in curves):
        points = []
        for j, omega in enumerate(omegas):
            trial = np.array(theta)
            trial[omega_idx] = omega
            if _place_radii(problem, trial, {key: curve[j] for key, curve in curves.items()}, rho_idx):
                points.append((j, trial))
        return points
    # Every curve sets a learned radius: the test is one mask over the grid, no per-point call.
    keys = list(curves)
    radii = np.array([curves[key] for key in keys]).reshape(len(keys), len(omegas))
    known = ~np.isnan(radii)
    allowed = ~np.any(known & (radii <= MIN_KOZ_RADIUS_M), axis=0)
    points = []
    for j in np.flatnonzero(allowed).tolist():
        trial = np.array(theta)
        trial[omega_idx] = omegas[j]
        for row, key in enumerate(keys):
            if known[row, j]:
                trial[key] = radii[row, j]
        points.append((j, trial))
    return points


def _piece_points(feasible: list[np.ndarray], labels: list[tuple[int, tuple]], wide: bool) -> list[np.ndarray]:
    """For every piece of the curve (the grid points whose steps of closest approach are the same),
    its median point, and its quartile points when ``wide``; the MAX_PIECES widest pieces if more.

    A piece is grouped by its steps, not by adjacency: noise makes neighbouring steps flicker near a
    piece's ends, which would split it into short runs and crowd the widest ones out.
    """
    pieces: dict[tuple, list[int]] = {}
    for n, (_, steps) in enumerate(labels):
        pieces.setdefault(steps, []).append(n)
    members = sorted(pieces.values(), key=len, reverse=True)[:MAX_PIECES]
    fractions = (0.25, 0.5, 0.75) if wide else (0.5,)
    chosen = {group[int(round(q * (len(group) - 1)))] for group in members for q in fractions}
    # Noise shifts the pieces (a step's margin is smoothed and biased), so that the truth may sit at
    # the border of two pieces rather than inside one: an even comb over the curve, at about the
    # width of a piece's well, covers the borders too.
    chosen |= set(range(0, len(feasible), COMB_STRIDE // (2 if wide else 1)))
    return [feasible[n] for n in sorted(chosen)]


def _solved(problem: InverseProblem, candidates: list[np.ndarray]) -> list[tuple[float, np.ndarray]]:
    scored = []
    for trial in candidates:
        loss, _ = problem.loss_or_inf(trial)
        if np.isfinite(loss):
            scored.append((loss, trial))
    return scored


def _coordinate_sweeps(problem: InverseProblem, best: tuple[float, np.ndarray], omegas: np.ndarray,
                       curves: dict, rho_idx: list[int]) -> list[tuple[float, np.ndarray]]:
    """Each learned omega along its own couple's contact curve, the others held at the best point so far.

    The diagonal scan above gives every couple the same omega; couples with different rates need
    their own 1-D scans. A couple's curve depends on its own omega only, so the curves computed on
    the grid serve every sweep; each scan solves at most CANDIDATES points.
    """
    own_curves: dict[int, set] = {}
    for demo in problem.demos:
        for c, t in demo.omega_of.items():
            own_curves.setdefault(t, set()).add(demo.rho_of.get(c, t))
    scored = []
    for _ in range(COORDINATE_SWEEPS):
        improved = False
        for t, keys in sorted(own_curves.items()):
            candidates: list[np.ndarray] = []
            peaks: list[int] = []
            for j, omega in enumerate(omegas):
                trial = np.array(best[1])
                trial[t] = omega
                radii = {key: curves[key][j] for key in keys if key in curves}
                if _place_radii(problem, trial, radii, rho_idx):
                    if any(_is_peak(curves[key], j) for key in keys if key in curves):
                        peaks.append(len(candidates))
                    candidates.append(trial)
            found = _zoomed(problem, candidates, peaks)
            if found:
                found += _golden(problem, min(found, key=lambda pair: pair[0]), t, keys, rho_idx, omegas[1] - omegas[0])
            scored += found
            if found and (lowest := min(found, key=lambda pair: pair[0]))[0] < best[0]:
                best, improved = lowest, True
        if not improved:
            break
    return scored


def _place_radii(problem: InverseProblem, trial: np.ndarray, radii: dict, rho_idx: list[int]) -> bool:
    """Set each learned rho to its contact radius; False if the data leave no positive radius."""
    for key, radius in radii.items():
        if np.isnan(radius):
            continue
        if key in rho_idx:
            if radius <= MIN_KOZ_RADIUS_M:
                return False
            trial[key] = radius
        elif radius < _fixed_radius(problem, key, trial):
            return False  # rho is not learned and the data cross its plane at this omega
    return True


def _fixed_radius(problem: InverseProblem, omega_key: int, theta: np.ndarray) -> float:
    for demo in problem.demos:
        for c, t in demo.omega_of.items():
            if t == omega_key:
                return float(demo.params_at(theta).koz_radius[c])
    return 0.0


def _is_peak(curve: np.ndarray, j: int) -> bool:
    """A local maximum of rho_max: where two steps of closest approach bind at once (a kink), which
    is where a couple that binds at two steps has its truth."""
    return 0 < j < len(curve) - 1 and curve[j] >= curve[j - 1] and curve[j] >= curve[j + 1]


def _zoomed(problem: InverseProblem, candidates: list[np.ndarray], peaks: list[int]) -> list[tuple[float, np.ndarray]]:
    """A 1-D search along one curve: CANDIDATES points spread over it plus its peaks, then again
    between the best one's neighbours, until the grid's resolution is reached (a few levels)."""
    losses: dict[int, float] = {}
    lo, hi = 0, len(candidates) - 1
    while hi >= lo:
        picks = np.unique(np.linspace(lo, hi, min(CANDIDATES, hi - lo + 1)).round().astype(int))
        picks = np.union1d(picks, np.array([i for i in peaks if lo <= i <= hi], dtype=int)).astype(int)
        for i in picks:
            if i not in losses:
                losses[int(i)] = problem.loss_or_inf(candidates[i])[0]
        level = [int(i) for i in picks if np.isfinite(losses[i])]
        if not level:
            break
        where = int(np.searchsorted(picks, min(level, key=lambda i: losses[i])))
        if all(j in losses for j in range(lo, hi + 1)):
            break  # every grid point in the range is solved
        lo, hi = int(picks[max(where - 1, 0)]), int(picks[min(where + 1, len(picks) - 1)])
        peaks = []  # the peaks are for the first level only: a zoom stays between its neighbours
    return [(loss, candidates[i]) for i, loss in losses.items() if np.isfinite(loss)]


def _released(problem: InverseProblem, theta: np.ndarray, rho_idx: list[int]) -> tuple[float, np.ndarray]:
    """theta with every learned rho at its minimum (no learned plane binds), and its loss: the sweeps'
    start, so that each couple is first scanned without the guesses of the others pushing the robots."""
    trial = np.array(theta)
    trial[rho_idx] = MIN_KOZ_RADIUS_M
    loss, _ = problem.loss_or_inf(trial)
    return loss, trial


def _golden(problem: InverseProblem, best: tuple[float, np.ndarray], t: int, keys: set, rho_idx: list[int],
            spacing: float) -> list[tuple[float, np.ndarray]]:
    """Golden-section search of omega[t] within one grid spacing of ``best``, its rho(s) on the curve."""
    scored: list[tuple[float, np.ndarray]] = []

    def at(omega: float) -> float:
        trial = np.array(best[1])
        trial[t] = omega
        radii = {key: curve[0] for key, curve in _contact_radius(problem, trial, np.array([omega])).items() if key in keys}
        if not _place_radii(problem, trial, radii, rho_idx):
            return np.inf
        loss, _ = problem.loss_or_inf(trial)
        if np.isfinite(loss):
            scored.append((loss, trial))
        return loss

    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    lo, hi = best[1][t] - spacing, best[1][t] + spacing
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = at(x1), at(x2)
    for _ in range(GOLDEN_STEPS - 2):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = at(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = at(x2)
    return scored
