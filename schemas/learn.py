"""The inverse game: observed expert trajectories in, hyperplane parameters out."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, model_validator

from schemas._errors import FieldErrors
from schemas.result import SolveResult
from schemas.scenario import Scenario, StrictModel

LearnableParameter = Literal["rotation_rate", "koz_radius", "initial_state"]
DEFAULT_PARAMETERS: tuple[LearnableParameter, ...] = ("rotation_rate", "koz_radius")
LEARNABLE: tuple[str, ...] = ("rotation_rate", "koz_radius", "initial_state")
# Adam's rates: per learnable parameter, and the initial state's positions and velocities apart
# (their units differ: the reference code uses 10 for m and 1e-2 for m/s).
RATE_KEYS: tuple[str, ...] = LEARNABLE + ("initial_position", "initial_velocity")


class ObservedRobot(StrictModel):
    id: str = Field(description="Id of the observed robot, as in the scenario.")
    positions_m: list[list[float] | None] = Field(description="Observed Hill-frame positions at k=0..K: K+1 rows of dims, in m; null marks a missing step.")
    velocities_m_s: list[list[float] | None] | None = Field(None, description=(
        "Observed velocities at k=0..K, K+1 rows of dims, in m/s; optional entirely; null rows are missing steps."))


class Observation(StrictModel):
    times_s: list[float] = Field(description="Must equal the scenario's grid k*dt_s, k=0..K, in s.")
    robots: list[ObservedRobot] = Field(min_length=1, description="The observed robots (any subset of the scenario's).")


class Demonstration(StrictModel):
    scenario: Scenario = Field(description="The set-up of this demonstration; its hyperplane values are the initial guesses.")
    observation: Observation = Field(description="What was observed of it.")

    @model_validator(mode="after")
    def _check_observation_fits(self) -> Demonstration:
        check_observation(self.scenario, self.observation, ("observation",))
        return self


def _learning_rates_schema(schema: dict[str, Any]) -> None:
    """State what _check_learning_rates enforces: known parameter names, each with a positive rate."""
    for option in schema.get("anyOf", [schema]):
        if option.get("type") == "object":
            option["propertyNames"] = {"enum": list(RATE_KEYS)}
            option["additionalProperties"] = {"type": "number", "exclusiveMinimum": 0}


NoiseKind = Literal["full_state", "positions_only"]
# A standard deviation: one number for every axis, or one per axis (dims numbers).
StandardDeviation = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class NoiseModel(StrictModel):
    """The observation's errors: independent zero-mean Gaussians, one standard deviation per component."""

    kind: NoiseKind = Field("full_state", description=(
        "full_state (the paper's): every observed position (m) and velocity (m/s) component carries noise; "
        "positions_only: observed velocities are not used."))
    position_sd_m: StandardDeviation | list[StandardDeviation] | None = Field(None, description=(
        "Known noise sd of each position component, in m: one for every axis, or one per axis. Unset: one unknown sd "
        "shared by every used component (m and m/s alike), estimated from the fit."))
    velocity_sd_m_s: StandardDeviation | list[StandardDeviation] | None = Field(None, description=(
        "Known noise sd of each velocity component, in m/s (full_state only; given together with position_sd_m)."))

    @model_validator(mode="after")
    def _check_pairing(self) -> NoiseModel:
        errors = FieldErrors("NoiseModel")
        if self.kind == "positions_only" and self.velocity_sd_m_s is not None:
            errors.add(("velocity_sd_m_s",), "unused", "positions_only does not use velocities: leave velocity_sd_m_s out", self.velocity_sd_m_s)
        elif self.kind == "full_state" and (self.position_sd_m is None) != (self.velocity_sd_m_s is None):
            missing = "velocity_sd_m_s" if self.velocity_sd_m_s is None else "position_sd_m"
            errors.add((missing,), "missing", "full_state needs position_sd_m and velocity_sd_m_s together (their ratio weighs "
                       "positions against velocities), or neither", None)
        errors.raise_if_any()
        return self

    @property
    def known(self) -> bool:
        return self.position_sd_m is not None


class LearnSettings(StrictModel):
    parameters: list[LearnableParameter] = Field(default_factory=lambda: list(DEFAULT_PARAMETERS), min_length=1, description=(
        "What to learn: rotation_rate (omega, rad/s), koz_radius (rho, m), initial_state (positions m, velocities m/s)."))
    couples: list[tuple[str, str]] | None = Field(
        None, description="(ego, obstacle) ids whose omega and rho are learned; default every couple. Others keep their values."
    )
    shared: bool = Field(False, description="One (omega, rho) for all couples.")
    method: Literal["auto", "adam"] = Field("auto", description=(
        "auto: contact-curve scan, then Levenberg-Marquardt to the maximum-likelihood fit, likelihood-ratio intervals along the "
        "omega-rho valley; adam: the paper's Algorithm 1."))
    max_iterations: int = Field(100, ge=1, le=100_000, description="Most optimizer iterations.")
    tolerance: float = Field(1e-6, gt=0.0, description="auto: stop when the relative step falls below this; adam (when set): when ||grad loss|| does.")
    learning_rates: dict[str, float] | None = Field(None, description=(
        "adam only; keys rotation_rate (rad/s per step), koz_radius (m), initial_state (both parts of x_0), or "
        "initial_position (m) and initial_velocity (m/s) apart, which take precedence over initial_state."),
                                                    json_schema_extra=_learning_rates_schema)
    noise: NoiseModel = Field(default_factory=NoiseModel, description=(
        "The noise model, i.e. the weights of the maximum-likelihood fit (docs/estimation.md); default full_state, sd unknown."))

    @model_validator(mode="after")
    def _check_learning_rates(self) -> LearnSettings:
        errors = FieldErrors("LearnSettings")
        for key, rate in (self.learning_rates or {}).items():
            if key not in RATE_KEYS:
                errors.add(("learning_rates", key), "unknown_parameter", f"expected one of {list(RATE_KEYS)}, got {key!r}", key)
            elif not rate > 0:
                errors.add(("learning_rates", key), "not_positive", f"a learning rate must be > 0, got {rate}", rate)
        errors.raise_if_any()
        return self


def _absent_not_null(schema: dict[str, Any]) -> None:
    """The JSON schema of an optional field that may be left out but not sent as null."""
    options = [option for option in schema.pop("anyOf", []) if option.get("type") != "null"]
    if options:
        schema.update(options[0])
    schema.pop("default", None)


# Which sources a request gives, as JSON Schema can state it (the model validator says the same in words).
_ONE_SOURCE: list[JsonValue] = [
    {"required": ["scenario", "observation"], "not": {"required": ["demonstrations"]}},
    {"required": ["demonstrations"], "not": {"anyOf": [{"required": ["scenario"]}, {"required": ["observation"]}]}},
]


class LearnRequest(StrictModel):
    model_config = ConfigDict(json_schema_extra={"oneOf": _ONE_SOURCE})

    scenario: Scenario | None = Field(None, json_schema_extra=_absent_not_null, description=(
        "With observation: one demonstration; its hyperplane values are the initial guesses."))
    observation: Observation | None = Field(None, json_schema_extra=_absent_not_null, description="What was observed of scenario.")
    demonstrations: list[Demonstration] | None = Field(None, min_length=1, json_schema_extra=_absent_not_null, description=(
        "Instead of scenario + observation: several demonstrations sharing the learned values (couples matched by ids)."))
    learn: LearnSettings = Field(default_factory=LearnSettings, description="What to learn and how.")

    @model_validator(mode="after")
    def _check_one_source(self) -> LearnRequest:
        errors = FieldErrors("LearnRequest")
        # Left out means "not this source"; an explicit null is refused, as the JSON schema says. Checked
        # after validation, not by a "before" validator, which would hand the field over as parsed Python
        # and so lose strict JSON's ISO 8601 instants.
        for name in ("scenario", "observation", "demonstrations"):
            if name in self.model_fields_set and getattr(self, name) is None:
                errors.add((name,), "null", "leave the field out instead of sending null", None)
        errors.raise_if_any()
        single = self.scenario is not None or self.observation is not None
        if single and self.demonstrations:
            errors.add(("demonstrations",), "ambiguous", "give either scenario+observation or demonstrations, not both", None)
        elif not single and not self.demonstrations:
            errors.add(("scenario",), "missing", "give scenario+observation, or a non-empty demonstrations list", None)
        elif single and (self.scenario is None or self.observation is None):
            missing = "observation" if self.observation is None else "scenario"
            errors.add((missing,), "missing", f"{missing} is required together with the other", None)
        errors.raise_if_any()
        if self.scenario is not None and self.observation is not None:
            check_observation(self.scenario, self.observation, ("observation",))
        self._check_learnable()
        return self

    def _check_learnable(self) -> None:
        """Every couple to learn must exist in some demonstration; omega/rho need at least one couple."""
        errors = FieldErrors("LearnRequest")
        known = {(h.ego, h.obstacle) for d in self.all_demonstrations() for h in d.scenario.hyperplanes}
        for index, couple in enumerate(self.learn.couples or []):
            if tuple(couple) not in known:
                errors.add(
                    ("learn", "couples", index), "unknown_couple",
                    f"no scenario has the couple (ego={couple[0]!r}, obstacle={couple[1]!r}); known couples: {sorted(known)}",
                    list(couple),
                )
        wants_planes = {"rotation_rate", "koz_radius"} & set(self.learn.parameters)
        if wants_planes and not known:
            errors.add(
                ("learn", "parameters"), "nothing_to_learn",
                f"{sorted(wants_planes)} need at least one hyperplane couple, and no scenario has one", self.learn.parameters,
            )
        dims = {d.scenario.dims for d in self.all_demonstrations()}
        for field in ("position_sd_m", "velocity_sd_m_s"):
            sd = getattr(self.learn.noise, field)
            if isinstance(sd, list) and {len(sd)} != dims:
                errors.add(("learn", "noise", field), "wrong_length",
                           f"one sd per axis: expected {sorted(dims)[0]} numbers (the scenario's dims), got {len(sd)}", sd)
        errors.raise_if_any()

    def all_demonstrations(self) -> list[Demonstration]:
        if self.demonstrations:
            return list(self.demonstrations)
        assert self.scenario is not None and self.observation is not None
        return [Demonstration.model_construct(scenario=self.scenario, observation=self.observation)]


def check_observation(scenario: Scenario, observation: Observation, prefix: tuple[str | int, ...]) -> None:
    """The observation must sit on the scenario's time grid, name its robots, and hold data."""
    errors = FieldErrors("Observation")
    expected_times = [k * scenario.dt_s for k in range(scenario.steps + 1)]
    grid_ok = len(observation.times_s) == len(expected_times) and all(
        abs(got - want) <= 1e-6 * max(1.0, abs(want)) for got, want in zip(observation.times_s, expected_times, strict=True)
    )
    if not grid_ok:
        errors.add(
            prefix + ("times_s",), "grid_mismatch",
            f"expected {len(expected_times)} times k*{scenario.dt_s} s for k=0..{scenario.steps}, "
            f"got {len(observation.times_s)} starting {observation.times_s[:3]}",
            observation.times_s[:5],
        )
    known = {robot.id for robot in scenario.robots}
    observed_any = observed_after_start = False
    first_index: dict[str, int] = {}
    for index, robot in enumerate(observation.robots):
        if robot.id not in known:
            errors.add(prefix + ("robots", index, "id"), "unknown_robot", f"no robot has id {robot.id!r}; known ids: {sorted(known)}", robot.id)
        if robot.id in first_index:
            errors.add(
                prefix + ("robots", index, "id"), "duplicate_robot",
                f"robot id {robot.id!r} is observed twice: first at observation.robots[{first_index[robot.id]}]", robot.id,
            )
        else:
            first_index[robot.id] = index
        for field in ("positions_m", "velocities_m_s"):
            rows = getattr(robot, field)
            if rows is None:
                continue
            if len(rows) != scenario.steps + 1:
                errors.add(prefix + ("robots", index, field), "wrong_length", f"expected {scenario.steps + 1} rows, got {len(rows)}", len(rows))
            for step, row in enumerate(rows):
                if row is None:
                    continue
                observed_any = True
                observed_after_start = observed_after_start or step >= 1
                if len(row) != scenario.dims:
                    errors.add(prefix + ("robots", index, field, step), "wrong_length", f"expected {scenario.dims} components, got {len(row)}", row)
                    break
    if not observed_any:
        errors.add(prefix + ("robots",), "no_data", "every step of every robot is missing: nothing to learn from", None)
    elif not observed_after_start:
        errors.add(
            prefix + ("robots",), "no_data_after_start",
            "only step k=0 is observed, which the parameters do not affect: observe at least one step k >= 1", None,
        )
    errors.raise_if_any()


class LearnedHyperplane(BaseModel):
    ego: str = Field(description="Id of the robot kept outside the zone.")
    obstacle: str = Field(description="Id of the robot at the zone's centre.")
    rotation_rate_rad_s: float = Field(description="Learned omega, in rad/s.")
    koz_radius_m: float = Field(description="Learned rho, in m.")
    rotation_rate_ci95: list[float] | None = Field(None, description="95% interval [low, high] of omega, in rad/s.")
    koz_radius_ci95: list[float] | None = Field(None, description=(
        "95% interval [low, high] of rho, in m, within rho's domain: a low end of 0.001 m (the least radius learned) "
        "means the data do not bound rho from below."))
    rotation_rate_crb_sd_rad_s: float | None = Field(None, description=(
        "Local Cramer-Rao standard deviation of omega at the estimate, at the noise sd used: the least an unbiased "
        "estimator could reach with these data, linearized there, in rad/s."))
    koz_radius_crb_sd_m: float | None = Field(None, description="Local Cramer-Rao standard deviation of rho at the estimate, in m.")


class NoiseReport(BaseModel):
    kind: NoiseKind = Field(description="The noise model used (see NoiseModel).")
    source: Literal["given", "estimated"] = Field(description=(
        "given: the request's sds; estimated: sqrt(weighted residual / (observations - parameters)) at the fit."))
    position_sd_m: list[float] = Field(description="The noise sd of each position axis the intervals and bounds use, in m.")
    velocity_sd_m_s: list[float] | None = Field(None, description="The same for each velocity axis, in m/s (full_state).")
    fit_test: Literal["chi_square", "f_against_dynamics_fit"] | None = Field(None, description=(
        "How the fit was tested against the noise floor: chi-square of the weighted residual (sd given), or an F "
        "test against the best fit the dynamics allow without the game (sd estimated); null when the data allow no test."))
    fit_p_value: float | None = Field(None, description=(
        "Probability of a fit at least this poor if the model and the noise level hold; below 1e-3 the status is poor_fit."))


class LearnDiagnostics(BaseModel):
    learn_ms: float = Field(description="Wall time of the whole learn, in ms.")
    forward_solves: int = Field(description="Forward equilibria solved while learning.")
    degenerate_rows: int = Field(description="Binding rows with a near-zero multiplier at the answer (one-sided derivative).")
    interval_method: Literal["gauss_newton", "likelihood_ratio"] | None = Field(None, description=(
        "How the 95% intervals were formed: the Gauss-Newton covariance where the linearization holds over the interval "
        "(an exact fit, or adam); else likelihood_ratio: the values a 95% profile likelihood-ratio test does not reject, "
        "each one's critical value simulated at it along the omega-rho valley; null without intervals."))
    noise: NoiseReport | None = Field(None, description="The noise level behind the intervals and bounds, and the fit's test against it.")


class LearnResult(BaseModel):
    status: Literal["converged", "max_iterations", "poor_fit", "failed"] = Field(description=(
        "How learning stopped; poor_fit: the fit is far above the noise floor the data imply (a wrong basin or a wrong "
        "model), so no interval is given."))
    message: str = Field(description="For people: what was learned, or why not.")
    hyperplanes: list[LearnedHyperplane] = Field(default_factory=list, description="The learned values of each learned couple.")
    initial_state: dict[str, dict[str, list[float]]] | None = Field(
        None, description="When learned: robot id -> {position_m, velocity_m_s}."
    )
    loss_history: list[float] = Field(default_factory=list, description=(
        "Loss ||r||^2 at each iteration: summed squared differences from the observation, in m^2 (+ (m/s)^2 for velocities)."))
    iterations: int = Field(0, description="Optimizer iterations taken.")
    fit_rms_m: float | None = Field(None, description="RMS distance between the learned equilibrium and the observed positions, in m.")
    trajectory: SolveResult | None = Field(None, description="The equilibrium of the first demonstration's scenario with the learned values.")
    diagnostics: LearnDiagnostics = Field(description="Cost of learning.")
