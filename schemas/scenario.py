"""The scenario a client submits: robots, their goals, the orbit and the keep-out hyperplanes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator
from pydantic.json_schema import JsonDict

from schemas._errors import FieldErrors


@dataclass(frozen=True)
class ScenarioLimits:
    """Size limits, configurable by whoever validates (the service passes its settings).

    Pass them as validation context: ``Scenario.model_validate(data, context={"limits": ...})``.
    """

    max_steps: int = 2000
    max_robots: int = 64
    max_robot_steps: int = 64 * 2000


def _limits(info: ValidationInfo) -> ScenarioLimits:
    context = info.context or {}
    limits = context.get("limits") if isinstance(context, dict) else None
    return limits if isinstance(limits, ScenarioLimits) else ScenarioLimits()


# Physical bounds: far beyond close-proximity operations, but small enough that squares and products
# in the solver stay finite (1e200 m would overflow to inf instead of naming the field).
Metres = Annotated[float, Field(ge=-1e7, le=1e7)]
MetresPerSecond = Annotated[float, Field(ge=-1e5, le=1e5)]


class StrictModel(BaseModel):
    # Unknown fields are refused: a misspelt "koz_radius" silently ignored would be worse than an error.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Orbit(StrictModel):
    altitude_km: float = Field(400.0, gt=0.0, le=1e6, description="Altitude of the circular reference orbit.")


class CostSpec(StrictModel):
    goal_cost: Literal["terminal", "running"] = "terminal"
    goal_weight: float = Field(1.0, ge=0.0, le=1e12, description="w in w*||p - g||^2 (1/m^2).")


# Vectors have dims components; the scenario's validator checks that, and says so in the JSON schema
# (Scenario's allOf below) rather than by min/max_length here, so that the error names dims.
_VECTOR: JsonDict = {"minItems": 2, "maxItems": 3}


class RobotSpec(StrictModel):
    id: str = Field(min_length=1, max_length=64)
    mass_kg: float = Field(100.0, gt=0.0, le=1e9)
    max_thrust_n: float = Field(1.0, gt=0.0, le=1e9, description="Per-axis thrust limit |u|_inf <= u_max.")
    position_m: list[Metres] = Field(json_schema_extra=_VECTOR)
    velocity_m_s: list[MetresPerSecond] = Field(json_schema_extra=_VECTOR)
    goal_m: list[Metres] = Field(json_schema_extra=_VECTOR)
    control_weight: float = Field(1e-4, gt=0.0, le=1e12, description="xi in xi*||u||^2 (1/N^2); > 0 keeps the QP strictly convex.")


class HyperplaneSpec(StrictModel):
    ego: str = Field(description="Robot that must stay outside the keep-out zone.")
    obstacle: str = Field(description="Robot at the centre of the keep-out zone.")
    rotation_rate_rad_s: float = Field(ge=-100.0, le=100.0)
    koz_radius_m: float = Field(gt=0.0, le=1e7)


def _vectors_of(dims: int) -> dict:
    vector = {"minItems": dims, "maxItems": dims}
    robot = {"properties": {"position_m": vector, "velocity_m_s": vector, "goal_m": vector}}
    return {"if": {"properties": {"dims": {"const": dims}}, "required": ["dims"]},
            "then": {"properties": {"robots": {"items": robot}}}}


class Scenario(StrictModel):
    model_config = ConfigDict(json_schema_extra={"allOf": [_vectors_of(2), _vectors_of(3)]})

    name: str | None = None
    dims: Literal[2, 3]
    orbit: Orbit = Field(default_factory=Orbit)
    dt_s: float = Field(gt=0.0, le=1e6)
    steps: int = Field(ge=1, description="K: states k=0..K, controls k=0..K-1.")
    cost: CostSpec = Field(default_factory=CostSpec)
    robots: list[RobotSpec] = Field(min_length=1)
    hyperplanes: list[HyperplaneSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check_consistency(self, info: ValidationInfo) -> Scenario:
        limits = _limits(info)
        errors = FieldErrors("Scenario")
        if self.steps > limits.max_steps:
            errors.add(("steps",), "too_many_steps", f"steps must be at most {limits.max_steps}, got {self.steps}", self.steps)
        if len(self.robots) > limits.max_robots:
            errors.add(("robots",), "too_many_robots", f"at most {limits.max_robots} robots, got {len(self.robots)}", len(self.robots))
        if len(self.robots) * self.steps > limits.max_robot_steps:
            errors.add(
                ("robots",), "too_large",
                f"robots x steps must be at most {limits.max_robot_steps}, got {len(self.robots)} x {self.steps}",
                len(self.robots) * self.steps,
            )
        seen_ids: dict[str, int] = {}
        for index, robot in enumerate(self.robots):
            if robot.id in seen_ids:
                errors.add(("robots", index, "id"), "duplicate_robot", f"robot id {robot.id!r} is already used by robots[{seen_ids[robot.id]}]", robot.id)
            seen_ids.setdefault(robot.id, index)
            for field in ("position_m", "velocity_m_s", "goal_m"):
                vector = getattr(robot, field)
                if len(vector) != self.dims:
                    errors.add(("robots", index, field), "wrong_length", f"expected {self.dims} components for dims={self.dims}, got {len(vector)}", vector)
        seen_couples: dict[tuple[str, str], int] = {}
        for index, plane in enumerate(self.hyperplanes):
            for field in ("ego", "obstacle"):
                name = getattr(plane, field)
                if name not in seen_ids:
                    errors.add(("hyperplanes", index, field), "unknown_robot", f"no robot has id {name!r}; known ids: {sorted(seen_ids)}", name)
            if plane.ego == plane.obstacle:
                errors.add(("hyperplanes", index, "obstacle"), "self_couple", f"ego and obstacle must differ, both are {plane.ego!r}", plane.obstacle)
            couple = (plane.ego, plane.obstacle)
            if couple in seen_couples:
                errors.add(("hyperplanes", index), "duplicate_couple", f"couple {couple} is already given by hyperplanes[{seen_couples[couple]}]", list(couple))
            seen_couples.setdefault(couple, index)
        errors.raise_if_any()
        return self

    def robot_index(self, robot_id: str) -> int:
        return next(i for i, robot in enumerate(self.robots) if robot.id == robot_id)
