"""The game's symbolic QP for one shape (CasADi), built once and cached.

For fixed (omega, rho) the robots' stacked KKT conditions are those of one convex QP
(docs/model.md): minimize sum_i J^i subject to the dynamics, thrust boxes and the shared
rotating-hyperplane rows. Everything numeric is a runtime parameter ``p``, so one template
serves every scenario of the same shape, which is what learning needs. The decision vector's
layout is core/model/game.py's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from core.model.game import GameShape, ParameterLayout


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


def build_template(shape: GameShape) -> QPTemplate:
    """The shape's symbolic QP, built once and kept with the shape's solvers (core/forward/shape_cache.py)."""
    from core.forward.solvers.shape_solvers import solvers_for  # the solvers own their template

    return solvers_for(shape).template


def new_template(shape: GameShape) -> QPTemplate:
    """Build the symbolic QP of a shape: costs, dynamics, thrust boxes, hyperplanes."""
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
