"""The experiment jobs' studies, with a few trials each: their files, their determinism, and that
their outcomes agree with independent facts."""

import csv
import io

import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from core.experiments import velocity_sweep
from core.experiments.run import run_experiment
from core.experiments.trials import run_trials, trials_of
from schemas.experiment import ExperimentRequest, NoiseExperiment, VelocityExperiment
from tests.core.test_infeasibility import lp_feasible

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def rows_of(content: bytes) -> list[dict]:
    return list(csv.DictReader(io.StringIO(content.decode())))


def png_size(content: bytes) -> tuple[int, int]:
    assert content[:8] == PNG_SIGNATURE
    return int.from_bytes(content[16:20], "big"), int.from_bytes(content[20:24], "big")


def test_every_level_draws_fresh_seeds_and_a_root_seed_fixes_them():
    trials = trials_of(7, levels=3, repetitions=4)
    seeds = [t.seed for t in trials]
    assert len(set(seeds)) == len(seeds)  # no level reuses another level's noise
    assert seeds == [t.seed for t in trials_of(7, 3, 4)]
    assert set(seeds).isdisjoint(t.seed for t in trials_of(8, 3, 4))


def test_a_stop_keeps_the_trials_already_done():
    calls = []
    rows, stopped = run_trials(lambda config, trial: {"level": trial.level}, None, trials_of(0, 2, 5),
                               progress=lambda done, total: calls.append((done, total)), should_stop=lambda: len(calls) >= 3)
    assert stopped and len(rows) == 3
    assert calls == [(1, 10), (2, 10), (3, 10)]


def test_velocity_sweep_outcomes_agree_with_an_independent_lp():
    config = VelocityExperiment(robot_counts=[2, 6], velocity_sigmas_m_s=[0.0, 0.5], trials_per_level=3, seed=3)
    run = run_experiment(config)
    rows = rows_of(run.files["trials.csv"])
    assert len(rows) == 12 and run.trials_done == run.trials_total == 12 and not run.cancelled
    assert list(rows[0]) == velocity_sweep.TRIAL_COLUMNS
    for row in rows:
        scenario = velocity_sweep.perturbed_scenario(int(row["n_robots"]), "reference", float(row["velocity_sigma_m_s"]), int(row["seed"]))
        assert row["status"] in ("solved", "infeasible")  # never 'failed' on this sweep
        assert (row["status"] == "solved") == lp_feasible(scenario)
    summary = rows_of(run.files["summary.csv"])
    assert len(summary) == 4
    six_at_half = next(r for r in summary if r["n_robots"] == "6" and r["velocity_sigma_m_s"] == "0.5")
    assert float(six_at_half["path_solved_fraction"]) == 0.05  # the reference run's PATH rate, drawn beside ours
    for name in ("solved_fraction.png", "outcomes.png"):
        width, height = png_size(run.files[name])
        assert 600 <= width <= 2000 and 300 <= height <= 1200


def test_the_same_seed_gives_the_same_csv_and_another_seed_another():
    config = VelocityExperiment(robot_counts=[4], velocity_sigmas_m_s=[0.6], trials_per_level=4, seed=11)
    first, again = run_experiment(config), run_experiment(config)
    other = run_experiment(config.model_copy(update={"seed": 12}))
    assert first.files["trials.csv"] == again.files["trials.csv"]
    assert first.files["summary.csv"].split(b"\n")[0] == again.files["summary.csv"].split(b"\n")[0]
    assert first.files["trials.csv"] != other.files["trials.csv"]


def test_noise_experiment_recovers_the_truth_without_noise_and_writes_its_figures():
    run = run_experiment(NoiseExperiment(noise_levels_m=[0.0, 5.0], trials_per_level=2, seed=1))
    rows = rows_of(run.files["trials.csv"])
    assert len(rows) == 4 and {r["sigma_m"] for r in rows} == {"0.0", "5.0"}
    for row in rows:
        if row["sigma_m"] == "0.0":
            assert float(row["rotation_rate_rad_s"]) == pytest.approx(0.015, abs=1e-8)
            assert float(row["koz_radius_m"]) == pytest.approx(30.0, abs=1e-5)
        else:
            assert abs(float(row["rotation_rate_rad_s"]) - 0.015) < 3e-3  # sigma 5: ~10 bound sds
    assert rows[2]["seed"] != rows[0]["seed"]
    for name in ("bands.png", "reconstruction.png", "omega_error.png"):
        width, height = png_size(run.files[name])
        assert width >= 500 and height >= 300


def test_generalize_plans_the_fleet_with_the_learned_values():
    run = run_experiment(TypeAdapter(ExperimentRequest).validate_python({"kind": "generalize", "robots": 4}))
    learned = run.summary["learned"]
    assert learned["rotation_rate_rad_s"] == pytest.approx(0.015, abs=1e-8)
    assert run.summary["plan"]["status"] == "solved"
    # Planned with (almost) the truth, the fleet's plan is the truth's plan.
    assert run.summary["reconstruction_error_m2"] < 1e-6
    assert run.summary["plan"]["min_separation_m"] >= learned["koz_radius_m"] - 1e-6
    plan = rows_of(run.files["plan.csv"])
    assert len(plan) == 4 * 45 and {r["robot_id"] for r in plan} == {"r1", "r2", "r3", "r4"}
    png_size(run.files["trajectories.png"])
    scenario, plan_result = run.recordings["plan"]
    assert plan_result.status == "solved" and len(scenario["robots"]) == 4


def test_requests_that_would_run_for_hours_are_refused_with_the_field():
    with pytest.raises(ValidationError, match="trials_per_level"):
        NoiseExperiment(trials_per_level=10_000)
    with pytest.raises(ValidationError, match="at most 2000 per experiment"):
        VelocityExperiment(robot_counts=[2, 3, 4, 5, 6], velocity_sigmas_m_s=list(np.linspace(0, 1, 21)), trials_per_level=100)
    with pytest.raises(ValidationError, match="robot_counts"):
        VelocityExperiment(robot_counts=[40])
    with pytest.raises(ValidationError):
        TypeAdapter(ExperimentRequest).validate_python({"kind": "sweep"})


def test_an_experiment_in_a_process_still_compiling_the_kernels_waits_for_them(monkeypatch):
    """A server answers solves by other paths while its Riccati kernels compile; an experiment's trials
    wait instead, so the same seed gives the same rows (paths and digits) whenever it runs. By order:
    no trial starts before the kernels are declared ready."""
    import threading

    from core.forward.solvers import kernels

    ready = threading.Event()
    monkeypatch.setattr(kernels, "_deferred", True)
    monkeypatch.setattr(kernels, "_ready", ready)
    config = VelocityExperiment(robot_counts=[2], velocity_sigmas_m_s=[0.0], trials_per_level=2, seed=5)
    progress, runs = [], []
    worker = threading.Thread(target=lambda: runs.append(run_experiment(config, progress=lambda done, total: progress.append(done))))
    worker.start()
    worker.join(1.0)
    assert worker.is_alive() and progress == []  # waiting, with no trial run
    ready.set()
    worker.join(60.0)
    assert not worker.is_alive() and progress == [1, 2]
    assert runs[0].files["trials.csv"] == run_experiment(config).files["trials.csv"]
    assert {row["solver"] for row in rows_of(runs[0].files["trials.csv"])} == {"riccati-ipm"}
