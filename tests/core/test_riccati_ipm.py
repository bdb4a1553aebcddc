"""The Riccati interior point against a second solver (PIQP on the CasADi template) and the independent KKT check."""

import numpy as np
import pytest

from core.forward.template import build_template
from core.forward.acceptance import kkt_report
from core.forward.solvers.shape_solvers import solvers_for
from core.model.scenario import game_parameters, game_shape
from core.forward.pipeline import unpack
from core.forward.solution import QPStatus
from core.model.scenario import as_scenario
from tests.builders import example, modified, paper_scenario, reference_scenario


def _moving_start() -> dict:
    scenario = paper_scenario()
    scenario["robots"][0]["velocity_m_s"] = [0.3, -0.2]
    scenario["robots"][1]["velocity_m_s"] = [-0.1, 0.25]
    return scenario


CASES = {
    "paper (terminal cost)": paper_scenario,
    "3D": lambda: example("3d_2robot"),
    "reference 6 robots (running cost, 15 couples)": lambda: reference_scenario(6),
    "reference 3 robots": lambda: reference_scenario(3),
    "moving start": _moving_start,
    "one robot, no couples": lambda: modified(paper_scenario(), robots=paper_scenario()["robots"][:1], hyperplanes=[]),
}


def _both(build):
    scenario = as_scenario(build())
    shape, params = game_shape(scenario), game_parameters(scenario)
    solvers = solvers_for(shape)
    riccati = solvers.solve_riccati(params)
    piqp = solvers.solve_piqp(params.pack(build_template(shape).layout), params)
    return shape, params, riccati, piqp


@pytest.mark.parametrize("name", CASES)
def test_agrees_with_piqp_and_passes_the_independent_kkt_check(name):
    shape, params, riccati, piqp = _both(CASES[name])
    assert riccati.success, riccati.verdict
    assert piqp.success, piqp.verdict
    assert unpack(shape, params, riccati).kkt.residual <= 1e-6
    assert riccati.objective == pytest.approx(piqp.objective, rel=1e-7)
    # The same trajectory (z holds thrusts in N and shifted states in m, m/s) ...
    assert np.abs(riccati.z - piqp.z).max() <= 1e-5 * max(1.0, np.abs(piqp.z).max())
    # ... and the same multipliers: thrust boxes, hyperplane rows and the dynamics rows' (whose
    # mapping back from the drift-free coordinates this checks).
    n_dyn = build_template(shape).n_dynamics_rows
    for ours, theirs in ((riccati.lam_x, piqp.lam_x), (riccati.lam_a[n_dyn:], piqp.lam_a[n_dyn:]),
                         (riccati.lam_a[:n_dyn], piqp.lam_a[:n_dyn])):
        scale = max(np.abs(theirs).max(initial=0.0), 1e-12)
        assert np.abs(ours - theirs).max(initial=0.0) <= 1e-4 * scale


def test_the_paper_converges_in_few_iterations_with_its_binding_row():
    shape, params, riccati, _ = _both(paper_scenario)
    assert riccati.success and riccati.iterations <= 25
    equilibrium = unpack(shape, params, riccati)
    assert (equilibrium.kkt.margins <= 1e-6).sum() >= 1  # the rotating plane binds somewhere
    assert equilibrium.hyperplane_multipliers.max() > 0


def test_an_infeasible_game_is_not_claimed_solved():
    scenario = paper_scenario()
    scenario["hyperplanes"][0]["koz_radius_m"] = 250.0  # larger than the initial separation
    shape, params, riccati, piqp = _both(lambda: scenario)
    assert not riccati.success
    assert riccati.status in (QPStatus.MAX_ITERATIONS, QPStatus.NUMERICAL_FAILURE)
    assert not piqp.success  # and the pipeline goes on to PIQP's verdict and the phase-1 certificate


def test_a_wrong_answer_fails_the_kkt_check_it_is_held_to():
    shape, params, riccati, _ = _both(paper_scenario)
    equilibrium = unpack(shape, params, riccati)
    pushed = equilibrium.thrust_multipliers * 1.01
    report = kkt_report(shape, params, equilibrium.states, equilibrium.controls,
                        equilibrium.hyperplane_multipliers, pushed)
    assert not report.is_optimal(1e-6)


def _random_scenario(rng: np.random.Generator) -> dict:
    n, dims, steps = int(rng.integers(1, 5)), int(rng.choice([2, 3])), int(rng.integers(1, 31))
    robots = []
    for i in range(n):
        angle = 2 * np.pi * i / n
        position = [100 * np.cos(angle), 100 * np.sin(angle)] + ([float(rng.normal(0, 10))] if dims == 3 else [])
        robots.append({
            "id": f"r{i}", "position_m": position, "velocity_m_s": rng.normal(0, 0.2, dims).tolist(),
            "goal_m": [-x for x in position], "mass_kg": float(rng.uniform(50, 200)),
            "max_thrust_n": float(rng.uniform(0.5, 3)), "control_weight": float(10 ** rng.uniform(-5, -2)),
        })
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    chosen = [pairs[k] for k in rng.permutation(len(pairs))[: int(rng.integers(0, len(pairs) + 1))]]
    return {
        "dims": dims, "dt_s": float(rng.uniform(2, 10)), "steps": steps,
        "cost": {"goal_cost": str(rng.choice(["terminal", "running"])), "goal_weight": float(10 ** rng.uniform(-2, 1))},
        "robots": robots,
        "hyperplanes": [{"ego": f"r{i}", "obstacle": f"r{j}", "rotation_rate_rad_s": float(rng.uniform(-0.02, 0.02)),
                         "koz_radius_m": float(rng.uniform(5, 40))} for i, j in chosen],
    }


def test_random_shapes_are_solved_exactly_or_certified_by_the_pipeline():
    """Robots 1-4, planar or 3D, 1-30 steps, any couples, both cost forms, mixed masses and weights:
    whichever path answers, a solved game passes the KKT check and matches PIQP's objective, and the
    Riccati path answers most of them (the rest fall back to PIQP behind the same KKT check)."""
    import core

    rng = np.random.default_rng(7)
    answered_by_riccati, solved = 0, 0
    for _ in range(16):
        data = _random_scenario(rng)
        result = core.solve(data)
        assert result.status in ("solved", "infeasible"), result.message
        if result.status != "solved":
            continue
        solved += 1
        answered_by_riccati += result.diagnostics.solver == "riccati-ipm"
        assert result.diagnostics.kkt_residual <= 1e-6
        shape, params, _, piqp = _both(lambda: data)
        if piqp.success:
            assert result.diagnostics.objective == pytest.approx(piqp.objective, rel=1e-6, abs=1e-9)
    assert solved >= 10 and answered_by_riccati >= 0.75 * solved  # 13 of 16 when written
