"""The scenario a client submits: robots, their goals, the orbit and the keep-out hyperplanes."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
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
    altitude_km: float = Field(400.0, gt=0.0, le=1e6, description=(
        "Altitude of the chief's circular reference orbit above the Earth's equatorial radius (6378.137 km), in km: "
        "sets the HCW mean motion n = sqrt(mu / a^3), mu = 398600.4418 km^3/s^2."))


# Names written into OEM metadata lines (CENTER_NAME): printable ASCII, no leading or trailing space.
_KVN_NAME = r"^[!-~]([ -~]*[!-~])?$"
# UTC has whole leap seconds since 1972; the upper bound keeps epoch + the longest plan (2000 steps of
# at most 1e6 s, 63 years) a representable date.
EARLIEST_EPOCH, LATEST_EPOCH = datetime(1972, 1, 1, tzinfo=UTC), datetime(2200, 1, 1, tzinfo=UTC)
ORIENTATION_FIELDS = ("inclination_deg", "raan_deg", "arg_latitude_deg")


class Chief(StrictModel):
    """The spacecraft whose Hill frame (RIC) the plan is written in, and where its circular orbit lies."""

    name: str = Field(min_length=1, max_length=64, pattern=_KVN_NAME, description=(
        "The chief's name: CENTER_NAME of the relative OEM export. Printable ASCII, no leading or trailing space."))
    inclination_deg: float | None = Field(None, ge=0.0, le=180.0, description=(
        "Inclination of the chief's circular orbit to the EME2000 equator, in degrees. "
        "With raan_deg and arg_latitude_deg it places the orbit: all three or none."))
    raan_deg: float | None = Field(None, ge=-360.0, le=360.0, description=(
        "Right ascension of the ascending node in EME2000, in degrees."))
    arg_latitude_deg: float | None = Field(None, ge=-360.0, le=360.0, description=(
        "Argument of latitude (angle from the ascending node along the orbit) at epoch_utc (t = 0), in degrees."))

    @model_validator(mode="after")
    def _orientation_all_or_none(self) -> Chief:
        given = {name: getattr(self, name) is not None for name in ORIENTATION_FIELDS}
        if any(given.values()) and not all(given.values()):
            errors = FieldErrors("Chief")
            for name in (name for name, present in given.items() if not present):
                errors.add((name,), "missing", f"{name} is required with the other orientation fields "
                           f"({', '.join(ORIENTATION_FIELDS)}): all three or none", None)
            errors.raise_if_any()
        return self

    @property
    def has_orbit(self) -> bool:
        return self.inclination_deg is not None


class CostSpec(StrictModel):
    goal_cost: Literal["terminal", "running"] = Field("terminal", description=(
        "terminal: w*||p_K - g||^2 + xi*sum ||u_k||^2; running: the average over k of w*||p_k - g||^2 + xi*||u_k||^2."))
    goal_weight: float = Field(1.0, ge=0.0, le=1e12, description="w in w*||p - g||^2, in 1/m^2.")


# Vectors have dims components; the scenario's validator checks that, and says so in the JSON schema
# (Scenario's allOf below) rather than by min/max_length here, so that the error names dims.
_VECTOR: JsonDict = {"minItems": 2, "maxItems": 3}


class RobotSpec(StrictModel):
    id: str = Field(min_length=1, max_length=64, description="Unique robot id: OBJECT_NAME in the OEM exports.")
    mass_kg: float = Field(100.0, gt=0.0, le=1e9, description="Mass, in kg.")
    max_thrust_n: float = Field(1.0, gt=0.0, le=1e9, description="Per-axis thrust limit |u|_inf <= u_max, in N.")
    position_m: list[Metres] = Field(json_schema_extra=_VECTOR, description=(
        "Initial position in the chief's Hill frame (x radial, y along-track[, z cross-track]), dims numbers, in m."))
    velocity_m_s: list[MetresPerSecond] = Field(json_schema_extra=_VECTOR, description=(
        "Initial velocity relative to the Hill frame, dims numbers, in m/s."))
    goal_m: list[Metres] = Field(json_schema_extra=_VECTOR, description="Goal position in the Hill frame, dims numbers, in m.")
    control_weight: float = Field(1e-4, gt=0.0, le=1e12, description="xi in xi*||u||^2, in 1/N^2; > 0 keeps the QP strictly convex.")


class HyperplaneSpec(StrictModel):
    ego: str = Field(description="Id of the robot that must stay outside the keep-out zone.")
    obstacle: str = Field(description="Id of the robot at the centre of the keep-out zone.")
    rotation_rate_rad_s: float = Field(ge=-100.0, le=100.0, description=(
        "omega: rate at which the separating line turns about the obstacle, in rad/s (positive counter-clockwise "
        "from x towards y)."))
    koz_radius_m: float = Field(gt=0.0, le=1e7, description=(
        "rho: radius of the keep-out zone around the obstacle in the x-y plane, in m (in 3D a cylinder along z)."))


def _vectors_of(dims: int) -> dict:
    vector = {"minItems": dims, "maxItems": dims}
    robot = {"properties": {"position_m": vector, "velocity_m_s": vector, "goal_m": vector}}
    return {"if": {"properties": {"dims": {"const": dims}}, "required": ["dims"]},
            "then": {"properties": {"robots": {"items": robot}}}}


class Scenario(StrictModel):
    model_config = ConfigDict(json_schema_extra={"allOf": [_vectors_of(2), _vectors_of(3)]})

    name: str | None = Field(None, description="A name for people; not used by the solver.")
    dims: Literal[2, 3] = Field(description="2: planar (x radial, y along-track); 3: adds z cross-track.")
    epoch_utc: AwareDatetime | None = Field(None, description=(
        "The UTC instant of t = 0 (k = 0), ISO 8601 with a time zone, e.g. 2026-03-01T12:00:00Z; another offset "
        "is converted to UTC. Required by the OEM and CZML exports, which date every state."))
    chief: Chief | None = Field(None, description=(
        "The spacecraft at the origin of the Hill frame, and its orbit's orientation: required by the inertial exports."))
    orbit: Orbit = Field(default_factory=Orbit, description="The chief's circular reference orbit.")
    dt_s: float = Field(gt=0.0, le=1e6, description="Time step, in s: states at t_k = k*dt_s.")
    steps: int = Field(ge=1, description="K: states k=0..K, controls k=0..K-1.")
    cost: CostSpec = Field(default_factory=CostSpec, description="Each robot's cost.")
    robots: list[RobotSpec] = Field(min_length=1, description="The robots, each with its own cost and thrust limit.")
    hyperplanes: list[HyperplaneSpec] = Field(default_factory=list, description=(
        "Keep-out couples: the ego stays outside the obstacle's zone, on the outer side of the rotating line, at k=1..K."))

    @field_validator("epoch_utc")
    @classmethod
    def _in_utc(cls, value: datetime | None) -> datetime | None:
        # An aware instant converts to UTC losslessly; the exports then write it as is.
        if value is None:
            return None
        value = value.astimezone(UTC)
        if not EARLIEST_EPOCH <= value <= LATEST_EPOCH:
            raise ValueError(f"epoch_utc must lie between {EARLIEST_EPOCH:%Y-%m-%d} and {LATEST_EPOCH:%Y-%m-%d} (UTC), "
                             f"got {value.isoformat()}")
        return value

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
