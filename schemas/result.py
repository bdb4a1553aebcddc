"""What a forward solve answers: the equilibrium trajectories, or why there is none."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class RobotTrajectory(BaseModel):
    id: str
    positions_m: list[list[float]] = Field(description="K+1 rows of dims.")
    velocities_m_s: list[list[float]] = Field(description="K+1 rows of dims.")
    thrust_n: list[list[float]] = Field(description="K rows of dims.")
    goal_miss_m: float | None = Field(None, description="Distance from the last position (k=K) to the goal, in metres.")


class HyperplaneReport(BaseModel):
    ego: str
    obstacle: str
    rotation_rate_rad_s: float
    koz_radius_m: float
    alpha_rad: float = Field(description="Initial angle of the normal, atan2 of p_ego(0) - p_obstacle(0).")
    min_margin_m: float | None = Field(description="min over k=1..K of n_k.(p_ego - p_obstacle) - rho; negative = violated.")
    active_steps: list[int] = Field(description="Steps k where the constraint binds: margin within 1e-6 m of zero.")


class Violation(BaseModel):
    ego: str
    obstacle: str
    step: int
    violation_m: float = Field(description="How far the ego is inside the rotating half-plane, in metres.")


# The paths a forward solve can be answered by, in the order they are tried: the Riccati interior
# point, PIQP on the scaled QP, PIQP on the raw QP, the phase-1 LP certificate (infeasible), the
# IPOPT fallback; a soft solve's least-violating plan comes from PIQP or IPOPT on the slack QP.
SolverPath = Literal["riccati-ipm", "piqp", "piqp-unscaled", "highs-phase1", "ipopt-fallback", "piqp-soft", "ipopt-soft"]


class Diagnostics(BaseModel):
    objective: float | None = None
    kkt_residual: float | None = Field(None, description="Per-robot KKT residual, computed independently of the solver.")
    min_separation_m: float | None = Field(None, description=(
        "Smallest distance between any two robots over k=0..K (coupled or not), in metres: in 3D the true distance."))
    min_planar_separation_m: float | None = Field(None, description=(
        "3D only: the smallest distance in the x-y plane, the plane the keep-out zones (cylinders along z) bind, in metres."))
    solver: SolverPath | None = Field(description="The path that answered; null when none did (status 'failed').")
    notes: list[str] = Field(default_factory=list, description="What each earlier path answered, in the order tried.")
    iterations: int | None = None
    solve_ms: float


class SolveResult(BaseModel):
    status: Literal["solved", "infeasible", "failed"]
    message: str
    times_s: list[float] = Field(default_factory=list)
    robots: list[RobotTrajectory] = Field(default_factory=list)
    hyperplanes: list[HyperplaneReport] = Field(default_factory=list)
    diagnostics: Diagnostics
    violations: list[Violation] = Field(default_factory=list)
