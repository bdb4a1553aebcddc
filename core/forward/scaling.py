"""Diagonal scaling of the game's QP, so the interior-point solver sees numbers of order one.

Unscaled, thrusts (~1 N), positions (~100 m) and costs (~1e6 for running costs) differ by many
orders of magnitude, and PIQP hit its iteration limit on feasible cases of the velocity sweep;
scaled, the same cases solve in ~11 iterations. With column scales S, row scales R and a cost
scale c, the solver sees

    min c (1/2 z~' S H S z~ + g' S z~)   s.t.  R lba <= R A S z~ <= R uba,  lbx/S <= z~ <= ubx/S

and, from its stationarity condition, the original multipliers are lam_a = R lam_a~ / c and
lam_x = lam_x~ / (c S), with z = S z~.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.model.game import GameParameters, GameShape
from core.model.indices import indices_for

THRUST_SHARE = 0.25


@dataclass
class Scales:
    columns: np.ndarray  # S: one per decision variable
    rows: np.ndarray  # R: one per constraint row
    cost: float  # c


@dataclass
class PhysicalScales:
    """The few numbers every scaling is made of."""

    travel_m: float  # positions
    speed_m_s: float  # velocities: travel over the horizon
    cost: float  # c


def physical_scales(shape: GameShape, params: GameParameters) -> PhysicalScales:
    """Physical scales: positions by the travel distance (or rho), velocities by travel/horizon, the cost by its curvatures."""
    travel_m = max(float(np.abs(params.initial_states[:, : shape.dims] - params.goals).max()), 1.0)
    if shape.n_couples:
        travel_m = max(travel_m, float(np.abs(params.koz_radius).max()))
    speed_m_s = travel_m / (shape.steps * params.dt_s)
    averaging = 1.0 / (shape.steps + 1) if shape.goal_cost == "running" else 1.0
    goal_curvature = 2 * averaging * max(float(np.max(params.goal_weight)) * travel_m**2, 1e-300)
    thrust_curvature = 2 * averaging * float(np.max(params.control_weight * params.max_thrust**2))
    # Scaling by the goal curvature alone pushes the thrust gradients (xi/w ~ 1e-8 smaller) below the
    # solver's absolute tolerance; by the thrust curvature alone, the running-cost cases stall. A
    # weighted geometric mean (exponent measured on the paper and velocity-sweep cases) serves both.
    cost = 1.0 / (goal_curvature ** (1 - THRUST_SHARE) * max(thrust_curvature, 1e-300) ** THRUST_SHARE)
    return PhysicalScales(travel_m, speed_m_s, cost)


def problem_scales(shape: GameShape, params: GameParameters) -> Scales:
    """Per-variable and per-row scales of the template's QP: thrust by u_max, states and rows by the physical scales."""
    physical = physical_scales(shape, params)
    travel_m, speed_m_s = physical.travel_m, physical.speed_m_s
    index = indices_for(shape)
    columns = np.empty(shape.n_variables)
    columns[index.controls] = params.max_thrust[:, None, None]
    columns[index.positions] = travel_m
    columns[index.velocities] = speed_m_s
    # Each dynamics row is the identity on its state component minus A x - B u; scale it like that component.
    per_state = np.concatenate([np.full(shape.dims, 1.0 / travel_m), np.full(shape.dims, 1.0 / speed_m_s)])
    dynamics_rows = np.tile(per_state, shape.steps * shape.n_robots)
    rows = np.concatenate([dynamics_rows, np.full(shape.n_hyperplane_rows, 1.0 / travel_m)])
    return Scales(columns=columns, rows=rows, cost=physical.cost)
