"""Experiment jobs: the paper's studies as one request each, and what they return.

Every size a request can name is bounded here (levels, trials, robots), so a hostile request is
refused by validation with the field's name instead of running for hours.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from schemas.scenario import StrictModel

ExperimentKind = Literal["noise", "velocity", "generalize", "3d"]
SetupName = Literal["paper", "reference"]

# Table I lists sigma = 0:5:40; the paper's text says 20 levels from 0 to 20 (docs/experiments.md).
TABLE_I_NOISE_LEVELS_M = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0]
TEXT_NOISE_LEVELS_M = [float(level) for level in range(0, 21)]
# The reference code's velocity sweep: sigma_v = 0:0.1:1.0 m/s on every initial velocity component.
REFERENCE_VELOCITY_SIGMAS_M_S = [round(0.1 * i, 1) for i in range(11)]

MAX_LEVELS = 25
MAX_TRIALS_PER_LEVEL = 200
MAX_TRIALS = 2_000  # per experiment, over all levels (and robot counts)

NoiseLevel = Annotated[float, Field(ge=0.0, le=100.0)]
VelocitySigma = Annotated[float, Field(ge=0.0, le=5.0)]


class _Trials(StrictModel):
    trials_per_level: int = Field(20, ge=1, le=MAX_TRIALS_PER_LEVEL, description="Independent trials at each level.")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="Root of every trial's random stream: the same seed gives the same CSV.")


class NoiseExperiment(_Trials):
    """Learn (omega, rho) from noisy equilibria, at each noise level (the paper's Fig. 2 and Table I study)."""

    kind: Literal["noise"] = "noise"
    setup: SetupName = Field("paper", description=(
        "'paper': Table I (K 44, dt 5 s, terminal cost, truth omega 0.015 rad/s, rho 30 m). "
        "'reference': the reference code's (K 15, dt 10 s, running cost w 10, truth rho 20 m)."))
    noise_levels_m: list[NoiseLevel] = Field(
        default_factory=lambda: list(TABLE_I_NOISE_LEVELS_M), min_length=1, max_length=MAX_LEVELS,
        description="Standard deviations of the observation noise, in m for positions and m/s for velocities (default Table I's 0:5:40).")
    levels_preset: Literal["table-i", "text"] | None = Field(None, description=(
        "Instead of noise_levels_m: 'table-i' is Table I's 0:5:40; 'text' is the paper's text, 20 levels from 0 to 20, "
        "run as 0:1:20 like the reference code."))
    method: Literal["auto", "adam"] = Field("auto", description="The learn method; 'adam' is the paper's Algorithm 1.")
    adam_steps: int = Field(30, ge=1, le=500, description="Iterations of 'adam' (the paper uses 30).")
    learn_initial_state: bool = Field(False, description="Learn every robot's initial state as well, as the reference code's Monte Carlo does.")

    @model_validator(mode="after")
    def _bounded(self) -> NoiseExperiment:
        if self.levels_preset is not None:
            if "noise_levels_m" in self.model_fields_set:
                raise ValueError("give noise_levels_m or levels_preset, not both")
            self.noise_levels_m = list(TABLE_I_NOISE_LEVELS_M if self.levels_preset == "table-i" else TEXT_NOISE_LEVELS_M)
        _check_total(len(self.noise_levels_m) * self.trials_per_level, "levels x trials_per_level")
        return self


class VelocityExperiment(_Trials):
    """Forward solves from randomly perturbed initial velocities: how often is the game solved, and is it feasible?"""

    kind: Literal["velocity"] = "velocity"
    setup: SetupName = Field("reference", description=(
        "The layout is the reference code's half circle of N robots, all pairs coupled. 'reference': K 15, dt 10 s, "
        "running cost, rho 20 m. 'paper': Table I's values (K 44, dt 5 s, terminal cost, rho 30 m)."))
    robot_counts: list[Annotated[int, Field(ge=2, le=8)]] = Field(
        default_factory=lambda: [2, 3, 4, 5, 6], min_length=1, max_length=7, description="Numbers of robots N.")
    velocity_sigmas_m_s: list[VelocitySigma] = Field(
        default_factory=lambda: list(REFERENCE_VELOCITY_SIGMAS_M_S), min_length=1, max_length=MAX_LEVELS,
        description="Standard deviations of the N(0, sigma^2) added to every initial velocity component, in m/s.")

    @model_validator(mode="after")
    def _bounded(self) -> VelocityExperiment:
        _check_total(len(self.robot_counts) * len(self.velocity_sigmas_m_s) * self.trials_per_level,
                     "robot_counts x velocity_sigmas_m_s x trials_per_level")
        return self


class GeneralizeExperiment(StrictModel):
    """(omega, rho) learned from the 2-robot demonstration, reused for a larger fleet with new starts and goals."""

    kind: Literal["generalize"] = "generalize"
    noise_m: NoiseLevel = Field(0.0, description="Noise on the 2-robot demonstration, in m and m/s.")
    robots: int = Field(6, ge=3, le=8, description="Size of the fleet the learned parameters are reused for (all pairs coupled).")
    seed: int = Field(0, ge=0, le=2**32 - 1)


class ThreeDExperiment(StrictModel):
    """The same in 3D: a demonstration with out-of-plane motion, learned, then re-solved."""

    kind: Literal["3d"] = "3d"
    noise_m: NoiseLevel = Field(0.0, description="Noise on the 3D demonstration, in m and m/s.")
    seed: int = Field(0, ge=0, le=2**32 - 1)


ExperimentRequest = Annotated[
    NoiseExperiment | VelocityExperiment | GeneralizeExperiment | ThreeDExperiment, Field(discriminator="kind")
]


class ExperimentArtifact(StrictModel):
    name: str = Field(description="File name, e.g. 'trials.csv' or 'solved_fraction.png'.")
    media_type: str
    size_bytes: int = Field(ge=0)


class ExperimentResult(StrictModel):
    kind: ExperimentKind
    trials_done: int = Field(ge=0)
    trials_total: int = Field(ge=0)
    cancelled: bool = Field(False, description="True when the run was stopped early; the trials done are kept.")
    elapsed_s: float = Field(ge=0.0)
    summary: dict = Field(description="Per-level statistics, as in the summary CSV.")
    artifacts: list[ExperimentArtifact] = Field(default_factory=list)


def _check_total(trials: int, product: str) -> None:
    if trials > MAX_TRIALS:
        raise ValueError(f"{trials} trials in all ({product}); at most {MAX_TRIALS} per experiment")
