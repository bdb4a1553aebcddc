"""The game as plain data: its shape (what changes the structure) and its numbers (SI units).

Nothing here imports a solver library; core/forward/template.py turns a shape into its symbolic QP.

Decision vector of every QP path, stage-wise: ``z = [u_0, d_1, u_1, d_2, ..., u_{K-1}, d_K]`` where ``u_k`` stacks
every robot's thrust (N) and ``d_k = x_k - x_goal`` stacks every robot's state shifted by its goal
(position goal, zero velocity). The shift makes the QP's linear term vanish for terminal costs, so
the solver's relative tolerances are measured against the true objective rather than ``w*|g|^2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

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
    def for_shape(shape: GameShape) -> ParameterLayout:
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

    def initial_angles_of(self, ego: int, obstacle: int) -> float:
        """alpha of one couple (robot indices), as in ``initial_angles``."""
        offset = self.initial_states[ego, :2] - self.initial_states[obstacle, :2]
        return float(np.arctan2(offset[1], offset[0]))
