"""Pydantic models: the one language that core, service, CLI and clients share."""

from schemas.job import Job, JobKind, JobLinks, JobPage, JobStatus, Problem
from schemas.learn import (
    Demonstration,
    LearnDiagnostics,
    LearnedHyperplane,
    LearnRequest,
    LearnResult,
    LearnSettings,
    NoiseModel,
    NoiseReport,
    Observation,
    ObservedRobot,
)
from schemas.result import Diagnostics, HyperplaneReport, RobotTrajectory, SolveResult, SolverPath, Violation
from schemas.scenario import CostSpec, HyperplaneSpec, Orbit, RobotSpec, Scenario, ScenarioLimits

__all__ = [
    "Demonstration",
    "Job",
    "JobKind",
    "JobLinks",
    "JobPage",
    "JobStatus",
    "LearnDiagnostics",
    "LearnRequest",
    "LearnResult",
    "LearnSettings",
    "LearnedHyperplane",
    "NoiseModel",
    "NoiseReport",
    "Observation",
    "ObservedRobot",
    "Problem",
    "CostSpec",
    "Diagnostics",
    "HyperplaneReport",
    "HyperplaneSpec",
    "Orbit",
    "RobotSpec",
    "RobotTrajectory",
    "Scenario",
    "ScenarioLimits",
    "SolveResult",
    "SolverPath",
    "Violation",
]
