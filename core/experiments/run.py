"""One entry point for every experiment kind: a validated request in, an ExperimentRun out."""

from __future__ import annotations

from importlib import import_module

from core.experiments.artifacts import ExperimentRun
from core.experiments.trials import Progress, ShouldStop, TrialRunner, run_trials
from core.forward.solvers import kernels

_MODULES = {"noise": "core.experiments.noise_bands", "velocity": "core.experiments.velocity_sweep",
            "generalize": "core.experiments.generalize", "3d": "core.experiments.three_d"}


def run_experiment(request, *, workers: int = 1, progress: Progress | None = None, should_stop: ShouldStop | None = None,
                   trial_runner: TrialRunner = run_trials) -> ExperimentRun:
    """``request`` is one of schemas.experiment's experiment models (its ``kind`` picks the study).

    ``trial_runner`` runs the study's trials (the single-run kinds, generalize and 3d, have none to share).
    In a server still compiling the Riccati kernels it waits for them first: the same seed must give the
    same rows, and a trial answered meanwhile by another path would differ in its last digits and its path.
    """
    kernels.wait_until_available()
    return import_module(_MODULES[request.kind]).run(request, workers=workers, progress=progress, should_stop=should_stop,
                                                     trial_runner=trial_runner)
