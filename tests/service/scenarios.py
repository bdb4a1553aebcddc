"""Request bodies the service tests submit, built on the shared scenario builders."""

from __future__ import annotations

from tests.builders import modified, observation_of, paper_scenario, with_hyperplanes


def slow_scenario(steps: int = 2000) -> dict:
    """The paper's crossing over the same 220 s on a fine grid: ~2 s of template building in a fresh worker.

    Each ``steps`` value is its own game shape, so no worker has it cached.
    """
    return modified(paper_scenario(), name=f"slow-{steps}", steps=steps, dt_s=220.0 / steps)


def infeasible_scenario() -> dict:
    """r1 starts 20 m from r2, inside the 30 m keep-out zone: certified infeasible."""
    base = paper_scenario()
    r1, r2 = base["robots"]
    return modified(base, robots=[{**r1, "position_m": [0.0, 20.0]}, {**r2, "position_m": [0.0, 0.0]}])


def paper_learn_request() -> dict:
    """Noiseless paper trajectories, learning (omega, rho) from a wrong initial guess (0.012, 25)."""
    scenario = paper_scenario()
    return {"scenario": with_hyperplanes(scenario, 0.012, 25.0), "observation": observation_of(scenario)}
