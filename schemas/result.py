"""What a forward solve answers: the equilibrium trajectories, or why there is none."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class RobotTrajectory(BaseModel):
    id: str = Field(description="The robot's id, as in the scenario.")
    positions_m: list[list[float]] = Field(description="Positions in the chief's Hill frame at k=0..K: K+1 rows of dims, in m.")
    velocities_m_s: list[list[float]] = Field(description="Velocities relative to the Hill frame at k=0..K: K+1 rows of dims, in m/s.")
    thrust_n: list[list[float]] = Field(description=(
        "Thrust force held over [t_k, t_k+1) for k=0..K-1 (zero-order hold), Hill axes: K rows of dims, in N."))
    goal_miss_m: float | None = Field(None, description="Distance from the last position (k=K) to the goal, in metres.")


class HyperplaneReport(BaseModel):
    ego: str = Field(description="Id of the robot kept outside the zone.")
    obstacle: str = Field(description="Id of the robot at the zone's centre.")
    rotation_rate_rad_s: float = Field(description="omega the plan was solved with, in rad/s.")
    koz_radius_m: float = Field(description="rho the plan was solved with, in m.")
    alpha_rad: float = Field(description="Initial angle of the normal, atan2 of p_ego(0) - p_obstacle(0) in the x-y plane, in rad.")
    min_margin_m: float | None = Field(description="min over k=1..K of n_k.(p_ego - p_obstacle) - rho, in m; negative = violated.")
    active_steps: list[int] = Field(description="Steps k where the constraint binds: margin within 1e-6 m of zero.")


class Violation(BaseModel):
    ego: str = Field(description="Id of the robot inside the zone.")
    obstacle: str = Field(description="Id of the robot at the zone's centre.")
    step: int = Field(description="The step k (time k*dt_s) of the violated row.")
    violation_m: float = Field(description="How far the ego is inside the rotating half-plane, in metres.")


# The paths a forward solve can be answered by, in the order they are tried: the Riccati interior
# point, PIQP on the scaled QP, PIQP on the raw QP, the phase-1 LP certificate (infeasible), the
# IPOPT fallback; a soft solve's least-violating plan comes from PIQP or IPOPT on the slack QP.
SolverPath = Literal["riccati-ipm", "piqp", "piqp-unscaled", "highs-phase1", "ipopt-fallback", "piqp-soft", "ipopt-soft"]


class Diagnostics(BaseModel):
    objective: float | None = Field(None, description="Sum over robots of their costs at the answer (dimensionless).")
    kkt_residual: float | None = Field(None, description="Per-robot KKT residual, computed independently of the solver.")
    min_separation_m: float | None = Field(None, description=(
        "Smallest distance between any two robots over k=0..K (coupled or not), in metres: in 3D the true distance."))
    min_planar_separation_m: float | None = Field(None, description=(
        "3D only: the smallest distance in the x-y plane, the plane the keep-out zones (cylinders along z) bind, in metres."))
    solver: SolverPath | None = Field(description="The path that answered; null when none did (status 'failed').")
    notes: list[str] = Field(default_factory=list, description="What each earlier path answered, in the order tried.")
    iterations: int | None = Field(None, description="Iterations of the path that answered.")
    solve_ms: float = Field(description="Wall time of the whole solve, in ms.")


class SolveResult(BaseModel):
    status: Literal["solved", "infeasible", "failed"] = Field(description=(
        "solved: an equilibrium; infeasible: none exists (certified), or with soft=true the least-violating plan; "
        "failed: no solver path answered."))
    message: str = Field(description="For people: what was found and, if infeasible, which couples conflict and why.")
    times_s: list[float] = Field(default_factory=list, description="t_k = k*dt_s for k=0..K, in s from the epoch.")
    robots: list[RobotTrajectory] = Field(default_factory=list, description="Each robot's plan; empty without one.")
    hyperplanes: list[HyperplaneReport] = Field(default_factory=list, description="Each keep-out couple at the answer.")
    diagnostics: Diagnostics = Field(description="How the answer was found and checked.")
    violations: list[Violation] = Field(default_factory=list, description=(
        "For an infeasible result: every keep-out row the least-violating plan violates (couple, step, metres)."))
