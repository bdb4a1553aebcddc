"""Where an answer is accepted: the per-robot KKT residual of docs/model.md, computed from a trajectory and multipliers in plain loops.

It deliberately shares no code with any solver's formulation (CasADi's template, the Riccati
interior point), so it is an independent check of whatever a solver returned. Robot r's
Lagrangian, with the shared hyperplane multipliers mu >= 0 and signed thrust-box multipliers nu
(positive = upper bound active):

    L^r = J^r - sum_{c ∋ r} sum_k mu_{c,k} H_{c,k} + sum_k lam_{k+1}'(x_{k+1} - A x_k - B u_k) + sum_k nu_k' u_k

Stationarity in x^r_k (k=1..K) is solved backwards for the costates lam (it fixes them uniquely),
so the test lies in stationarity in u^r_k:  grad_u J^r - B' lam_{k+1} + nu_k = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from core.forward.conditioning import FLOOR_SPREAD, capped_floors, goal_curvature, rounding_floors
from core.forward.solvers.kernels import signatures_compiled
from core.model.game import GameParameters, GameShape
from core.model.indices import indices_for

# The one acceptance tolerance. An answer is accepted when its KKT residual is at most this; a row
# whose margin is within this many metres of zero binds; a phase-1 total violation (metres) at
# most this is feasible, and smaller violations are not reported.
ACCEPTANCE_TOLERANCE = 1e-6


@dataclass
class KKTReport:
    stationarity: float  # relative to the size of the terms that must cancel
    primal_infeasibility_m: float  # dynamics (m or m/s), thrust box (N), hyperplanes (m)
    dual_infeasibility: float  # most negative hyperplane multiplier, relative to the multipliers' scale
    complementarity: float  # max |mu * H| and |nu * slack|, relative like stationarity
    margins: np.ndarray | None = field(default=None, repr=False)  # (C, K) H_{c,k}, as checked
    # Per robot (N,): its stationarity, and the floor rounding sets it (core/forward/conditioning.py), uncapped.
    stationarity_by_robot: np.ndarray | None = field(default=None, repr=False)
    rounding_floors: np.ndarray | None = field(default=None, repr=False)

    @property
    def residual(self) -> float:
        return max(self.stationarity, self.primal_infeasibility_m, self.dual_infeasibility, self.complementarity)

    @property
    def stationarity_floors(self) -> np.ndarray | None:
        """Per robot: what the check alone accepts of its stationarity, its rounding floor capped."""
        return None if self.rounding_floors is None else capped_floors(self.rounding_floors)

    def is_optimal(self, tolerance: float = ACCEPTANCE_TOLERANCE) -> bool:
        """Every residual at most ``tolerance``; a robot's stationarity may instead be at most its floor,
        where rounding alone reads more than ``tolerance`` (any double-precision answer would)."""
        return self._others_hold(tolerance) and not self._unresolved(tolerance, self.stationarity_floors)

    def is_optimal_but_unresolvable(self, tolerance: float = ACCEPTANCE_TOLERANCE) -> bool:
        """Not is_optimal only because some robots' stationarity, though within the spread of their
        rounding floor (FLOOR_SPREAD), is above what the check alone accepts: it cannot judge them."""
        floors = None if self.rounding_floors is None else FLOOR_SPREAD * self.rounding_floors
        return (self._others_hold(tolerance) and self._unresolved(tolerance, self.stationarity_floors)
                and not self._unresolved(tolerance, floors))

    def unresolvable_robots(self, tolerance: float = ACCEPTANCE_TOLERANCE) -> list[int]:
        """The robots whose stationarity is above what the check alone accepts (see is_optimal_but_unresolvable)."""
        floors = self.stationarity_floors
        if self.stationarity_by_robot is None or floors is None:
            return []
        return [int(r) for r in np.flatnonzero(self._beyond(tolerance, floors))]

    def robots_at_floor(self, tolerance: float = ACCEPTANCE_TOLERANCE) -> list[int]:
        """The robots whose stationarity passes only by their rounding floor (or beyond, see above)."""
        if self.stationarity_by_robot is None:
            return []
        return [int(r) for r in np.flatnonzero(self.stationarity_by_robot > tolerance)]

    def _others_hold(self, tolerance: float) -> bool:
        # Each compared on its own, so that a NaN fails (max() would pass one that is not its first argument).
        return all(value <= tolerance for value in (self.primal_infeasibility_m, self.dual_infeasibility, self.complementarity))

    def _unresolved(self, tolerance: float, floors: np.ndarray | None) -> bool:
        """Whether some robot's stationarity is not within both ``tolerance`` and its entry of ``floors``
        (a NaN is not within anything)."""
        if self.stationarity <= tolerance:
            return False
        if self.stationarity_by_robot is None or floors is None:
            return True
        return bool(self._beyond(tolerance, floors).any())

    def _beyond(self, tolerance: float, floors: np.ndarray) -> np.ndarray:
        """Per robot: its stationarity is not within both ``tolerance`` and its floor (a NaN is within nothing)."""
        assert self.stationarity_by_robot is not None
        return ~(self.stationarity_by_robot <= np.maximum(tolerance, floors))


def hyperplane_normals(shape: GameShape, params: GameParameters) -> np.ndarray:
    """(C, K+1, 2) unit normals n_k = [cos(alpha + omega k dt), sin(...)]; row k=0 is alpha itself."""
    alphas = params.initial_angles(shape)
    steps = np.arange(shape.steps + 1)
    angles = alphas[:, None] + params.rotation_rate[:, None] * steps[None, :] * params.dt_s
    return np.stack([np.cos(angles), np.sin(angles)], axis=-1)


def hyperplane_margins(shape: GameShape, params: GameParameters, states: np.ndarray,
                       normals: np.ndarray | None = None) -> np.ndarray:
    """(C, K) values H_{c,k} for k=1..K, from states (N, K+1, 2*dims)."""
    if normals is None:
        normals = hyperplane_normals(shape, params)
    ego, obstacle = indices_for(shape).ego, indices_for(shape).obstacle
    relative = states[ego, 1:, :2] - states[obstacle, 1:, :2]
    return np.einsum("ckd,ckd->ck", normals[:, 1:], relative) - params.koz_radius[:, None]


def kkt_report(
    shape: GameShape,
    params: GameParameters,
    states: np.ndarray,  # (N, K+1, 2*dims)
    controls: np.ndarray,  # (N, K, dims)
    hyperplane_multipliers: np.ndarray,  # (C, K), >= 0
    thrust_multipliers: np.ndarray,  # (N, K, dims), signed
) -> KKTReport:
    index = indices_for(shape)
    normals = hyperplane_normals(shape, params)
    margins = hyperplane_margins(shape, params, states, normals)
    stationarity, primal, dual, complementarity = _kkt_terms(
        np.ascontiguousarray(states), np.ascontiguousarray(controls),
        np.ascontiguousarray(hyperplane_multipliers, dtype=float).reshape(shape.n_couples, shape.steps),
        np.ascontiguousarray(thrust_multipliers), params.state_matrix, params.input_matrices,
        params.initial_states, params.goals, params.goal_weight, params.control_weight, params.max_thrust,
        index.ego, index.obstacle, normals, np.ascontiguousarray(margins), params.koz_radius,
        shape.goal_cost == "running",
    )
    return KKTReport(float(stationarity.max(initial=0.0)), primal, dual, complementarity, margins,
                     stationarity_by_robot=stationarity, rounding_floors=rounding_floors(shape, params))


@njit(cache=True, error_model="numpy", inline="always")
def _exact_sum(a, b):
    """(s, e) with s = fl(a + b) and s + e = a + b exactly (Knuth's TwoSum)."""
    s = a + b
    b_virtual = s - a
    return s, (a - (s - b_virtual)) + (b - b_virtual)


@njit(cache=True, error_model="numpy", inline="always")
def _exact_product(a, b):
    """(p, e) with p = fl(a * b) and p + e = a * b exactly (Dekker's TwoProduct, splitting at 2^27 + 1)."""
    p = a * b
    a_split, b_split = 134217729.0 * a, 134217729.0 * b
    a_high, b_high = a_split - (a_split - a), b_split - (b_split - b)
    a_low, b_low = a - a_high, b - b_high
    return p, ((a_high * b_high - p) + a_high * b_low + a_low * b_high) + a_low * b_low


@njit(cache=True, error_model="numpy")
def _kkt_terms(states, controls, mu, nu, a_matrix, b_matrices, initial_states, goals, goal_weight, control_weight,
               max_thrust, ego, obstacle, normals, margins, koz_radius, running):
    """The residuals of the module docstring, as loops over robots and steps (compiled: in numpy the
    backward costate recursion alone is K small products, each a few microseconds of overhead).
    ``margins`` are the hyperplane values H_{c,k} (hyperplane_margins)."""
    n, steps_1, nx = states.shape
    steps, d = steps_1 - 1, controls.shape[2]
    n_c = mu.shape[0]
    scale = 1.0 / (steps + 1) if running else 1.0
    # Gradients of J^r in its positions minus the shared hyperplane forces: drive_k for k=1..K; and the
    # costates lam_k, k=1..K, backwards from x-stationarity: lam_K = -drive_K, lam_k = lam_{k+1} A - drive_k.
    # Both kept as unevaluated sums high + low, every product and sum with its rounding error carried
    # along (compensated dot products, Ogita, Rump & Oishi 2005): they sum forces up to ~1e9 times the
    # thrust gradients they must balance, whose rounding in plain double precision alone would read up
    # to ~3e-7 of stationarity on long horizons.
    drive, drive_low = np.zeros((n, steps + 1, nx)), np.zeros((n, steps + 1, nx))
    for r in range(n):
        for k in range(1, steps + 1):
            if running or k == steps:
                for j in range(d):
                    offset, offset_error = _exact_sum(states[r, k, j], -goals[r, j])
                    weight = 2 * goal_weight[r] * scale
                    drive[r, k, j], pull_error = _exact_product(weight, offset)
                    drive_low[r, k, j] = pull_error + weight * offset_error
    for c in range(n_c):  # dH/dp_ego = n_k, dH/dp_obstacle = -n_k
        for k in range(1, steps + 1):
            for j in range(2):
                force, force_error = _exact_product(mu[c, k - 1], normals[c, k, j])
                for robot, sign in ((ego[c], -1.0), (obstacle[c], 1.0)):
                    drive[robot, k, j], sum_error = _exact_sum(drive[robot, k, j], sign * force)
                    drive_low[robot, k, j] += sum_error + sign * force_error
    costate = np.zeros((n, steps + 1, nx))
    costate_low = np.zeros((n, steps + 1, nx))
    for r in range(n):
        for j in range(nx):
            costate[r, steps, j], costate_low[r, steps, j] = -drive[r, steps, j], -drive_low[r, steps, j]
        for k in range(steps - 1, 0, -1):
            for j in range(nx):
                high, low = -drive[r, k, j], -drive_low[r, k, j]
                for i in range(nx):
                    product, product_error = _exact_product(costate[r, k + 1, i], a_matrix[i, j])
                    high, sum_error = _exact_sum(high, product)
                    low += sum_error + product_error + costate_low[r, k + 1, i] * a_matrix[i, j]
                costate[r, k, j], costate_low[r, k, j] = _exact_sum(high, low)
    # Stationarity in u: grad_u J^r - B' lam_{k+1} + nu_k = 0, relative to the largest of its terms per robot.
    stationarity, complementarity = np.zeros(n), 0.0
    pushed = np.zeros((steps, d))  # B' lam_{k+1} of the robot at hand, high + low
    pushed_low = np.zeros((steps, d))
    for r in range(n):
        term_size = 1e-12
        for k in range(steps):
            for j in range(d):
                high, low = 0.0, 0.0
                for i in range(nx):
                    product, product_error = _exact_product(b_matrices[r, i, j], costate[r, k + 1, i])
                    high, sum_error = _exact_sum(high, product)
                    low += sum_error + product_error + b_matrices[r, i, j] * costate_low[r, k + 1, i]
                pushed[k, j], pushed_low[k, j] = _exact_sum(high, low)
                term_size = max(term_size, abs(2 * control_weight[r] * controls[r, k, j] * scale), abs(pushed[k, j]),
                                abs(nu[r, k, j]))
        for k in range(steps):
            for j in range(d):
                difference, error = _exact_sum(2 * control_weight[r] * controls[r, k, j] * scale, -pushed[k, j])
                residual = (difference + nu[r, k, j]) + (error - pushed_low[k, j])
                stationarity[r] = max(stationarity[r], abs(residual) / term_size)
                limit = max_thrust[r]
                gap = max(nu[r, k, j], 0.0) * (limit - controls[r, k, j]) + max(-nu[r, k, j], 0.0) * (limit + controls[r, k, j])
                complementarity = max(complementarity, abs(gap) / term_size)
    # Primal: dynamics (from the given x_0), thrust boxes, hyperplanes.
    primal = 0.0
    for r in range(n):
        for j in range(nx):
            primal = max(primal, abs(states[r, 0, j] - initial_states[r, j]))
        for k in range(steps):
            for j in range(nx):
                predicted = 0.0
                for i in range(nx):
                    predicted += a_matrix[j, i] * states[r, k, i]
                for i in range(d):
                    predicted += b_matrices[r, j, i] * controls[r, k, i]
                primal = max(primal, abs(states[r, k + 1, j] - predicted))
            for j in range(d):
                primal = max(primal, abs(controls[r, k, j]) - max_thrust[r])
    for c in range(n_c):
        for k in range(steps):
            primal = max(primal, -margins[c, k])
    # mu is in cost per metre, like the costates' position part: judge its sign and mu*H against that
    # scale (never below the largest mu itself) and the problem's length scale, so neither check
    # turns absolute when the weights are small.
    mu_scale = 1e-300
    for c in range(n_c):
        for k in range(steps):
            mu_scale = max(mu_scale, abs(mu[c, k]))
    for r in range(n):
        for k in range(1, steps + 1):
            for j in range(d):
                mu_scale = max(mu_scale, abs(costate[r, k, j]))
    dual = 0.0
    for c in range(n_c):
        for k in range(steps):
            dual = max(dual, -mu[c, k] / mu_scale)
    if n_c:
        length = 1.0
        for r in range(n):
            for j in range(d):
                length = max(length, abs(initial_states[r, j] - goals[r, j]))
        for c in range(n_c):
            length = max(length, koz_radius[c])
        for c in range(n_c):
            for k in range(steps):
                complementarity = max(complementarity, abs(mu[c, k] * margins[c, k]) / (mu_scale * length))
    return stationarity, primal, dual, complementarity


def compile_check() -> int:
    """Compile (or load from numba's cache) the check, on a 2-step game of one robot and no couples in
    the types every answer has; returns how many signatures this call compiled (a job answered before
    the warm-up may have compiled them already, in a process that found no cache yet)."""
    compiled_before = signatures_compiled(_kkt_terms, goal_curvature)
    shape = GameShape(n_robots=1, couples=(), steps=2, dims=2, goal_cost="terminal")
    params = GameParameters(
        initial_states=np.zeros((1, 4)), goals=np.ones((1, 2)), goal_weight=np.ones(1), control_weight=np.ones(1),
        max_thrust=np.ones(1), state_matrix=np.eye(4), input_matrices=np.tile(np.eye(4, 2), (1, 1, 1)),
        rotation_rate=np.zeros(0), koz_radius=np.zeros(0), dt_s=1.0,
    )
    kkt_report(shape, params, np.zeros((1, 3, 4)), np.zeros((1, 2, 2)), np.zeros((0, 2)), np.zeros((1, 2, 2)))
    return signatures_compiled(_kkt_terms, goal_curvature) - compiled_before
