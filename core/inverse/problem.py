"""The inverse game as a weighted least-squares problem: learned parameters theta -> whitened residual r(theta).

    r(theta) = [ w_d * mask_d * (x_d(theta) - x~_d) ]_{d = demonstrations},   loss = ||r||^2

x_d(theta) is demonstration d's equilibrium state trajectory (positions and velocities, k = 0..K)
and x~_d its observation; missing steps and missing velocities are masked out, and so are observed
velocities under the positions_only noise model. w = 1/sd per component when the request gives the
noise sds (then ||r||^2 is chi-square distributed at the truth), else 1: the paper's one unknown sd
on every component. Minimizing the loss is then maximum likelihood (docs/estimation.md). theta is shared
across demonstrations: a couple's (omega, rho) is matched by its (ego, obstacle) ids, and
``shared`` makes one (omega, rho) for every couple. A learned initial state belongs to one
demonstration. The Jacobian dr/dtheta comes from core.sensitivity (implicit differentiation).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from core.errors import ForwardSolveError
from core.forward.pipeline import Equilibrium
from core.inverse.sensitivity import (
    Sensitivity,
    equilibrium_sensitivity,
    sensitivity_from_active_set,
    solve_with_sensitivity,
    solved_equilibrium,
)
from core.model.game import GameParameters, GameShape, ParameterLayout
from core.model.scenario import game_parameters, game_shape
from schemas import Demonstration, LearnSettings, NoiseModel, Scenario

# rho is kept positive: the schema requires it, and rho <= 0 makes the hyperplane meaningless.
MIN_KOZ_RADIUS_M = 1e-3
# How many settled equilibria per demonstration are kept to predict the next one's active set from.
RECENT_EQUILIBRIA = 8
# ... and how far (in typical scales) a guess may be: on sigma-5 learns of the paper scenario every
# guess that settled was within 0.37, and most beyond 0.5 did not (each failure costs ~4 KKT solves).
GUESS_REACH = 0.5
# How many equilibria solved without a derivative are kept (a scan solves at most ~100 points), and
# at most this many QP variables' worth of them (~40 MB).
SCANNED_EQUILIBRIA = 128
SCANNED_VARIABLES = 1_000_000


@dataclass(frozen=True)
class ThetaEntry:
    """What one component of theta is, in words a result can report."""

    kind: str  # "rotation_rate" | "koz_radius" | "initial_state"
    couple: tuple[str, str] | None = None  # None for a shared (omega, rho) or an initial state
    demonstration: int | None = None  # initial state only
    robot: str | None = None
    component: int | None = None  # index into [position, velocity]

    @property
    def typical_scale(self) -> float:
        """Magnitude used to make steps and tolerances dimensionless (rad/s, m, or m and m/s)."""
        return {"rotation_rate": 1e-2, "koz_radius": 10.0}.get(self.kind, 1.0)


@dataclass
class DemoModel:
    """One demonstration: its game, its observation on the grid, and where theta enters its p."""

    scenario: Scenario
    shape: GameShape
    base: GameParameters
    observed: np.ndarray  # (N, K+1, 2*dims); NaN where unobserved
    mask: np.ndarray  # (N, K+1, 2*dims) bool: observed and used by the noise model
    weights: np.ndarray  # (N, K+1, 2*dims): 1/sd (sd given) or 1 (one unknown sd)
    omega_of: dict[int, int]  # couple index in this shape -> theta index
    rho_of: dict[int, int]
    initial_state_of: dict[int, int]  # flat index into initial_states -> theta index
    # The latest settled equilibria (theta, sensitivity), newest last: the one nearest a new theta
    # predicts its active set, which spares it the interior-point solve when the prediction settles
    # (as it does between close thetas: LM steps, posterior slices).
    recent: list[tuple[np.ndarray, Sensitivity]] = field(default_factory=list)

    # Equilibria solved without a derivative (the scan's candidates), by theta's bytes: the race then
    # differentiates its entrants without solving them again.
    scanned: dict[bytes, Equilibrium] = field(default_factory=dict)

    def keep_scanned(self, theta: np.ndarray, equilibrium: Equilibrium) -> None:
        self.scanned[np.asarray(theta, dtype=float).tobytes()] = equilibrium
        # Oldest first out; fewer for large games, whose equilibria take ~40 bytes per QP variable.
        limit = min(SCANNED_EQUILIBRIA, max(4, SCANNED_VARIABLES // self.shape.n_variables))
        while len(self.scanned) > limit:
            del self.scanned[next(iter(self.scanned))]

    def nearest(self, theta: np.ndarray, scales: np.ndarray) -> Sensitivity | None:
        """The kept equilibrium nearest theta (in typical scales), if within GUESS_REACH."""
        if not self.recent:
            return None
        # One array operation over the kept thetas (a loop of small ones cost ~0.07 ms per evaluation).
        seen = np.array([kept for kept, _ in self.recent])
        distances = np.max(np.abs(theta - seen) / scales, axis=1, initial=0.0)
        nearest = int(np.argmin(distances))
        return self.recent[nearest][1] if distances[nearest] <= GUESS_REACH else None

    def remember(self, theta: np.ndarray, sensitivity: Sensitivity) -> None:
        self.recent.append((np.array(theta, dtype=float), sensitivity))
        del self.recent[:-RECENT_EQUILIBRIA]

    @cached_property
    def columns(self) -> tuple[np.ndarray, np.ndarray]:
        """(columns of p that theta sets, the theta index of each); read only."""
        s = ParameterLayout.for_shape(self.shape).slices
        pairs = [(s["rotation_rate"].start + c, t) for c, t in self.omega_of.items()]
        pairs += [(s["koz_radius"].start + c, t) for c, t in self.rho_of.items()]
        pairs += [(s["initial_state"].start + f, t) for f, t in self.initial_state_of.items()]
        cols, thetas = zip(*pairs, strict=True) if pairs else ((), ())
        return _read_only(np.array(cols, dtype=int)), _read_only(np.array(thetas, dtype=int))

    def params_at(self, theta: np.ndarray) -> GameParameters:
        # Every array copied (what deepcopy gave, at a tenth of its cost: it ran per forward solve).
        arrays: dict[str, Any] = {f.name: np.array(getattr(self.base, f.name)) for f in dataclasses.fields(self.base) if f.name != "dt_s"}
        params = dataclasses.replace(self.base, **arrays)
        for c, t in self.omega_of.items():
            params.rotation_rate[c] = theta[t]
        for c, t in self.rho_of.items():
            params.koz_radius[c] = theta[t]
        flat = params.initial_states.reshape(-1)
        for f, t in self.initial_state_of.items():
            flat[f] = theta[t]
        return params

    def positions_mask(self) -> np.ndarray:
        d = self.shape.dims
        mask = np.zeros_like(self.mask)
        mask[..., :d] = self.mask[..., :d]
        return mask


@dataclass
class Evaluation:
    """r(theta), optionally dr/dtheta, and per-demonstration equilibria, at one theta."""

    theta: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray | None
    states: list[np.ndarray]  # per demonstration, (N, K+1, 2*dims)
    degenerate_rows: int = 0
    active_sets: list[tuple] = field(default_factory=list)
    # Per demonstration (with the Jacobian only): couples none of whose rows binds with a nonzero
    # multiplier. Their (omega, rho) have at most a one-sided effect: the data bound, not determine, them.
    unbound_couples: list[frozenset] = field(default_factory=list)

    @property
    def loss(self) -> float:
        return float(self.residual @ self.residual)


class InverseProblem:
    """theta <-> demonstrations; counts forward solves."""

    def __init__(self, demonstrations: list[Demonstration], settings: LearnSettings) -> None:
        self.settings = settings
        self.entries: list[ThetaEntry] = []
        initial: list[float] = []
        learn_planes = {"rotation_rate", "koz_radius"} & set(settings.parameters)
        wanted = {tuple(c) for c in settings.couples} if settings.couples else None
        index: dict[ThetaEntry, int] = {}

        def theta_index(entry: ThetaEntry, value: float) -> int:
            if entry not in index:
                index[entry] = len(self.entries)
                self.entries.append(entry)
                initial.append(value)
            return index[entry]

        self.demos: list[DemoModel] = []
        for d, demo in enumerate(demonstrations):
            scenario = demo.scenario
            shape, base = game_shape(scenario), game_parameters(scenario)
            observed, mask = _observation_arrays(scenario, demo, shape)
            if settings.noise.kind == "positions_only":
                mask[..., shape.dims:] = False
            weights = _whitening(settings.noise, shape)
            omega_of, rho_of, x0_of = {}, {}, {}
            for c, plane in enumerate(scenario.hyperplanes):
                couple = (plane.ego, plane.obstacle)
                if wanted is not None and couple not in wanted:
                    continue
                key = None if settings.shared else couple
                if "rotation_rate" in learn_planes:
                    omega_of[c] = theta_index(ThetaEntry("rotation_rate", key), plane.rotation_rate_rad_s)
                if "koz_radius" in learn_planes:
                    rho_of[c] = theta_index(ThetaEntry("koz_radius", key), plane.koz_radius_m)
            if "initial_state" in settings.parameters:
                nx = shape.state_dim
                for i, robot in enumerate(scenario.robots):
                    for a in range(nx):
                        # Positions start from the observed x_0 where there is one: it beats the scenario's
                        # guess. Velocities start from the scenario's: a noisy observed velocity is a poor
                        # start (sigma 5 m/s on a 1 m/s scale made learns fail).
                        observed_here = mask[i, 0, a] and a < shape.dims
                        guess = observed[i, 0, a] if observed_here else base.initial_states[i, a]
                        x0_of[i * nx + a] = theta_index(ThetaEntry("initial_state", None, d, robot.id, a), guess)
            self.demos.append(DemoModel(scenario, shape, base, observed, mask, weights, omega_of, rho_of, x0_of))
        self.theta0 = np.array(initial, dtype=float)
        self.forward_solves = 0  # equilibria solved: by the interior point or from a guessed active set
        self.interior_point_solves = 0  # of forward_solves, those not answered from a guessed active set

    @cached_property
    def scales(self) -> np.ndarray:
        """Each entry's typical scale (read only)."""
        return _read_only(np.array([e.typical_scale for e in self.entries]))

    @property
    def n_observations(self) -> int:
        return int(sum(demo.mask.sum() for demo in self.demos))

    def project(self, theta: np.ndarray) -> np.ndarray:
        """Keep rho positive."""
        theta = np.array(theta, dtype=float)
        for j, entry in enumerate(self.entries):
            if entry.kind == "koz_radius":
                theta[j] = max(theta[j], MIN_KOZ_RADIUS_M)
        return theta

    def evaluate(self, theta: np.ndarray, *, jacobian: bool = True) -> Evaluation:
        """r(theta) and dr/dtheta at the confirmed active-set solution; ForwardSolveError if unsolved.

        ``jacobian=False`` skips the derivative and uses the solver's states as they come (accurate
        to ~1e-5 m), which is all a coarse scan needs.
        """
        residuals, blocks, all_states, degenerate, actives, unbound = [], [], [], 0, [], []
        for demo in self.demos:
            params = demo.params_at(theta)
            if jacobian:
                cols, thetas = demo.columns
                sens = None
                if (solved := demo.scanned.get(np.asarray(theta, dtype=float).tobytes())) is not None:
                    sens = equilibrium_sensitivity(solved, cols)  # the scan's equilibrium, now differentiated
                else:
                    self.forward_solves += 1
                if sens is None and (near := demo.nearest(theta, self.scales)) is not None:
                    sens = sensitivity_from_active_set(demo.shape, params, cols, near)
                if sens is None:
                    self.interior_point_solves += 1
                    _, sens = solve_with_sensitivity(demo.shape, params, cols)
                if sens.confirmed:
                    demo.remember(theta, sens)
                else:
                    # The active set did not settle: its derivative (and its states) may be of the
                    # wrong piece. The optimizers treat this as a failed step.
                    raise ForwardSolveError("the active set of the equilibrium did not settle, so there is no trustworthy gradient")
                states = sens.states
                unbound.append(_unbound_couples(demo.shape, sens.active_set))
                degenerate += sens.active_set.n_degenerate
                actives.append((tuple(sens.active_set.hyperplane_rows), tuple(sens.active_set.box_entries)))
                block = np.zeros((int(demo.mask.sum()), len(theta)))
                # Several p-columns may share one theta entry (shared omega): their derivatives add.
                np.add.at(block.T, thetas, sens.dstates_dp[demo.mask].T)
                blocks.append(block * demo.weights[demo.mask][:, None])
            else:
                self.forward_solves += 1
                self.interior_point_solves += 1
                equilibrium = solved_equilibrium(demo.shape, params)
                demo.keep_scanned(theta, equilibrium)
                states = equilibrium.states
            residuals.append(demo.weights[demo.mask] * (states[demo.mask] - demo.observed[demo.mask]))
            all_states.append(states)
        return Evaluation(
            theta=np.array(theta, dtype=float),
            residual=np.concatenate(residuals),
            jacobian=np.vstack(blocks) if jacobian else None,
            states=all_states,
            degenerate_rows=degenerate,
            active_sets=actives,
            unbound_couples=unbound,
        )

    def loss_or_inf(self, theta: np.ndarray, *, jacobian: bool = False) -> tuple[float, Evaluation | None]:
        try:
            evaluation = self.evaluate(theta, jacobian=jacobian)
        except ForwardSolveError:
            return np.inf, None
        return evaluation.loss, evaluation

    def scenario_at(self, demo_index: int, theta: np.ndarray) -> Scenario:
        """The demonstration's scenario with theta written into its hyperplanes and robots."""
        demo = self.demos[demo_index]
        params = demo.params_at(theta)
        data = demo.scenario.model_dump()
        for c, plane in enumerate(data["hyperplanes"]):
            plane["rotation_rate_rad_s"] = float(params.rotation_rate[c])
            plane["koz_radius_m"] = float(params.koz_radius[c])
        d = demo.shape.dims
        for i, robot in enumerate(data["robots"]):
            robot["position_m"] = params.initial_states[i, :d].tolist()
            robot["velocity_m_s"] = params.initial_states[i, d:].tolist()
        return Scenario.model_validate(data)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _observation_arrays(scenario: Scenario, demo: Demonstration, shape: GameShape) -> tuple[np.ndarray, np.ndarray]:
    n, steps, d = shape.n_robots, shape.steps, shape.dims
    observed = np.full((n, steps + 1, 2 * d), np.nan)
    index = {robot.id: i for i, robot in enumerate(scenario.robots)}
    for robot in demo.observation.robots:
        i = index[robot.id]
        for offset, rows in ((0, robot.positions_m), (d, robot.velocities_m_s)):
            for k, row in enumerate(rows or []):
                if row is not None:
                    observed[i, k, offset:offset + d] = row
    return observed, ~np.isnan(observed)


def _whitening(noise: NoiseModel, shape: GameShape) -> np.ndarray:
    """(N, K+1, 2*dims) weights: 1/sd per component when the sds are given, else ones."""
    d = shape.dims
    weights = np.ones((shape.n_robots, shape.steps + 1, 2 * d))
    if noise.position_sd_m is not None:
        weights[..., :d] = 1.0 / np.broadcast_to(np.asarray(noise.position_sd_m, dtype=float), (d,))
    if noise.velocity_sd_m_s is not None:
        weights[..., d:] = 1.0 / np.broadcast_to(np.asarray(noise.velocity_sd_m_s, dtype=float), (d,))
    return weights


def _unbound_couples(shape: GameShape, active) -> frozenset:
    """Couples without a strongly binding row (active and not degenerate)."""
    strong = set(np.asarray(active.hyperplane_rows, dtype=int).tolist()) - set(
        np.asarray(active.degenerate_hyperplane_rows, dtype=int).tolist())
    bound = {row // shape.steps for row in strong}
    return frozenset(c for c in range(shape.n_couples) if c not in bound)
