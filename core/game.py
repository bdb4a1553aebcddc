"""The game as plain data (shape + numeric parameters) and its symbolic QP, built once per shape.

For fixed (omega, rho) the robots' stacked KKT conditions are those of one convex QP
(MODEL.md): minimize sum_i J^i subject to the dynamics, thrust boxes and the shared
rotating-hyperplane rows. Everything numeric is a runtime parameter ``p`` so one template
serves every scenario of the same shape, which is what learning needs.

Decision vector, stage-wise: ``z = [u_0, d_1, u_1, d_2, ..., u_{K-1}, d_K]`` where ``u_k`` stacks
every robot's thrust (N) and ``d_k = x_k - x_goal`` stacks every robot's state shifted by its goal
(position goal, zero velocity). The shift makes the QP's linear term vanish for terminal costs, so
the solver's relative tolerances are measured against the true objective rather than ``w*|g|^2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Literal

import casadi as ca
import numpy as np

GoalCost = Literal["terminal", "running"]


@dataclass(frozen=True)
class GameShape:
    """Everything that changes the symbolic structure; two scenarios of one shape share a template."""

    n_robots: int
    couples: tuple[tuple[int, int], ...]  # (ego, obstacle) robot indices
    steps: int
    dims: int
    goal_cost: GoalCost

    @property
    def state_dim(self) -> int:
        return 2 * self.dims

    @property
    def n_couples(self) -> int:
        return len(self.couples)

    @property
    def n_hyperplane_rows(self) -> int:
        return self.n_couples * self.steps

    @property
    def stage_dim(self) -> int:
        return self.n_robots * (self.dims + self.state_dim)

    @property
    def n_variables(self) -> int:
        return self.steps * self.stage_dim

    def control_index(self, step: int, robot: int) -> np.ndarray:
        """Positions in z of robot's thrust at step k (0..K-1)."""
        start = step * self.stage_dim + robot * self.dims
        return np.arange(start, start + self.dims)

    def state_index(self, step: int, robot: int) -> np.ndarray:
        """Positions in z of robot's shifted state at step k (1..K)."""
        start = (step - 1) * self.stage_dim + self.n_robots * self.dims + robot * self.state_dim
        return np.arange(start, start + self.state_dim)

    @cached_property
    def control_indices(self) -> np.ndarray:
        """(N, K, dims) positions in z of every thrust."""
        return np.array([[self.control_index(k, i) for k in range(self.steps)] for i in range(self.n_robots)])

    @cached_property
    def state_indices(self) -> np.ndarray:
        """(N, K, 2*dims) positions in z of every shifted state k=1..K."""
        return np.array([[self.state_index(k, i) for k in range(1, self.steps + 1)] for i in range(self.n_robots)])

    def hyperplane_row(self, couple: int, step: int) -> int:
        """Row of couple c at step k (1..K) among the hyperplane rows."""
        return couple * self.steps + (step - 1)


@dataclass(frozen=True)
class ParameterLayout:
    """Named slices of the packed parameter vector p."""

    slices: dict[str, slice]
    size: int

    @staticmethod
    def for_shape(shape: GameShape) -> "ParameterLayout":
        n, nx, d, c = shape.n_robots, shape.state_dim, shape.dims, shape.n_couples
        sizes = {
            "initial_state": n * nx,
            "goal": n * d,
            "goal_weight": n,
            "control_weight": n,
            "max_thrust": n,
            "state_matrix": nx * nx,
            "input_matrices": n * nx * d,
            "rotation_rate": c,
            "koz_radius": c,
            "dt": 1,
        }
        slices, offset = {}, 0
        for name, size in sizes.items():
            slices[name] = slice(offset, offset + size)
            offset += size
        return ParameterLayout(slices, offset)


@dataclass
class GameParameters:
    """Numeric values of a game, in SI units. Arrays are indexed by robot, then couple."""

    initial_states: np.ndarray  # (N, 2*dims): [position, velocity]
    goals: np.ndarray  # (N, dims)
    goal_weight: np.ndarray  # (N,)
    control_weight: np.ndarray  # (N,)
    max_thrust: np.ndarray  # (N,)
    state_matrix: np.ndarray  # (2*dims, 2*dims)
    input_matrices: np.ndarray  # (N, 2*dims, dims): B per robot (carries 1/mass)
    rotation_rate: np.ndarray  # (C,)
    koz_radius: np.ndarray  # (C,)
    dt_s: float

    def pack(self, layout: ParameterLayout) -> np.ndarray:
        p = np.empty(layout.size)
        s = layout.slices
        p[s["initial_state"]] = self.initial_states.ravel()
        p[s["goal"]] = self.goals.ravel()
        p[s["goal_weight"]] = self.goal_weight
        p[s["control_weight"]] = self.control_weight
        p[s["max_thrust"]] = self.max_thrust
        p[s["state_matrix"]] = self.state_matrix.ravel(order="F")
        p[s["input_matrices"]] = np.concatenate([b.ravel(order="F") for b in self.input_matrices])
        p[s["rotation_rate"]] = self.rotation_rate
        p[s["koz_radius"]] = self.koz_radius
        p[s["dt"]] = self.dt_s
        return p

    def initial_angles(self, shape: GameShape) -> np.ndarray:
        """alpha per couple: atan2 of the planar p_ego(0) - p_obstacle(0), fixed for the horizon."""
        couples = np.array(shape.couples, dtype=int).reshape(-1, 2)
        offset = self.initial_states[couples[:, 0], :2] - self.initial_states[couples[:, 1], :2]
        return np.arctan2(offset[:, 1], offset[:, 0])


@dataclass
class QPTemplate:
    """Symbolic QP of one game shape: ``min 1/2 z'Hz + g'z + f0`` s.t. ``lba <= A z <= uba``, ``lbx <= z <= ubx``.

    Rows of A: first the dynamics (equalities, N*2*dims per step), then the hyperplane rows
    ``n_k.(p_ego - p_obs) - rho >= 0`` ordered by couple then step k=1..K.
    """

    shape: GameShape
    layout: ParameterLayout
    z: ca.SX
    p: ca.SX
    cost: ca.SX
    constraints: ca.SX
    lower: np.ndarray  # row bounds of ``constraints`` (constant: 0 = dynamics, [0, inf) = hyperplanes)
    upper: np.ndarray
    lower_bounds: ca.SX
    upper_bounds: ca.SX

    @property
    def n_dynamics_rows(self) -> int:
        return self.shape.steps * self.shape.n_robots * self.shape.state_dim

    @cached_property
    def hessian(self) -> ca.SX:
        return ca.hessian(self.cost, self.z)[0]

    @cached_property
    def constraint_jacobian(self) -> ca.SX:
        return ca.jacobian(self.constraints, self.z)

    @cached_property
    def at_zero(self) -> tuple[ca.SX, ca.SX, ca.SX]:
        """(gradient g, row values A*0 + c, cost f0) at z = 0: the QP's linear and constant parts in p."""
        zero = ca.DM.zeros(self.z.shape)
        return (
            ca.substitute(ca.gradient(self.cost, self.z), self.z, zero),
            ca.substitute(self.constraints, self.z, zero),
            ca.substitute(self.cost, self.z, zero),
        )

    @cached_property
    def qp_data(self) -> ca.Function:
        """p -> (H, g, A, lba, uba, lbx, ubx, f0): the QP's numbers for one scenario."""
        gradient_at_zero, constraints_at_zero, cost_at_zero = self.at_zero
        return ca.Function(
            "qp_data",
            [self.p],
            [
                self.hessian,
                gradient_at_zero,
                self.constraint_jacobian,
                ca.DM(self.lower) - constraints_at_zero,
                ca.DM(self.upper) - constraints_at_zero,
                self.lower_bounds,
                self.upper_bounds,
                cost_at_zero,
            ],
            ["p"],
            ["h", "g", "a", "lba", "uba", "lbx", "ubx", "f0"],
        )


def _hyperplane_rows(shape: GameShape, p_sym: dict[str, ca.SX], positions) -> list[ca.SX]:
    """n_k.(p_ego_k - p_obs_k) - rho for every couple and k=1..K, with alpha from the initial positions."""
    nx = shape.state_dim
    x0 = p_sym["initial_state"]
    rows = []
    for c, (ego, obstacle) in enumerate(shape.couples):
        offset0 = x0[ego * nx : ego * nx + 2] - x0[obstacle * nx : obstacle * nx + 2]
        alpha = ca.atan2(offset0[1], offset0[0])
        for k in range(1, shape.steps + 1):
            angle = alpha + p_sym["rotation_rate"][c] * k * p_sym["dt"]
            relative = positions(k, ego)[:2] - positions(k, obstacle)[:2]
            rows.append(ca.cos(angle) * relative[0] + ca.sin(angle) * relative[1] - p_sym["koz_radius"][c])
    return rows


@lru_cache(maxsize=64)
def build_template(shape: GameShape) -> QPTemplate:
    """Build the symbolic QP once per shape (cached): costs, dynamics, thrust boxes, hyperplanes."""
    n, d, nx, steps = shape.n_robots, shape.dims, shape.state_dim, shape.steps
    layout = ParameterLayout.for_shape(shape)
    p = ca.SX.sym("p", layout.size)
    ps = {name: p[sl] for name, sl in layout.slices.items()}
    a_matrix = ca.reshape(ps["state_matrix"], nx, nx)
    b_matrices = [ca.reshape(ps["input_matrices"][i * nx * d : (i + 1) * nx * d], nx, d) for i in range(n)]
    goal_states = [ca.vertcat(ps["goal"][i * d : (i + 1) * d], ca.DM.zeros(d)) for i in range(n)]
    z = ca.SX.sym("z", shape.n_variables)

    def shifted_state(k: int, i: int) -> ca.SX:
        if k == 0:
            return ps["initial_state"][i * nx : (i + 1) * nx] - goal_states[i]
        return z[shape.state_index(k, i).tolist()]

    def control(k: int, i: int) -> ca.SX:
        return z[shape.control_index(k, i).tolist()]

    def position(k: int, i: int) -> ca.SX:
        return shifted_state(k, i)[:d] + ps["goal"][i * d : (i + 1) * d]

    dynamics = []
    for k in range(steps):
        for i in range(n):
            # x_{k+1} = A x_k + B u_k, written in shifted coordinates d = x - x_goal.
            drift = a_matrix @ goal_states[i] - goal_states[i]
            dynamics.append(shifted_state(k + 1, i) - (a_matrix @ shifted_state(k, i) + b_matrices[i] @ control(k, i) + drift))
    hyperplanes = _hyperplane_rows(shape, ps, position)

    cost = 0
    for i in range(n):
        weight, effort = ps["goal_weight"][i], ps["control_weight"][i]
        if shape.goal_cost == "terminal":
            cost += weight * ca.sumsqr(shifted_state(steps, i)[:d])
            cost += effort * sum(ca.sumsqr(control(k, i)) for k in range(steps))
        else:
            running = sum(weight * ca.sumsqr(shifted_state(k, i)[:d]) for k in range(steps + 1))
            running += sum(effort * ca.sumsqr(control(k, i)) for k in range(steps))
            cost += running / (steps + 1)

    n_dyn, n_hyp = len(dynamics) * nx, len(hyperplanes)
    constraints = ca.vertcat(*dynamics, *hyperplanes)
    lower = np.zeros(n_dyn + n_hyp)
    upper = np.concatenate([np.zeros(n_dyn), np.full(n_hyp, np.inf)])
    thrust = ca.vertcat(*[ps["max_thrust"][i] * ca.DM.ones(d) for i in range(n)])
    stage_upper = ca.vertcat(thrust, ca.inf * ca.DM.ones(n * nx))
    upper_bounds = ca.repmat(stage_upper, steps, 1)
    return QPTemplate(
        shape=shape,
        layout=layout,
        z=z,
        p=p,
        cost=cost,
        constraints=constraints,
        lower=lower,
        upper=upper,
        lower_bounds=-upper_bounds,
        upper_bounds=upper_bounds,
    )
