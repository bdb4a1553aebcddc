"""The Riccati interior point against a second solver (PIQP on the CasADi template) and the independent KKT check."""

import numpy as np
import pytest

from core.forward.acceptance import ACCEPTANCE_TOLERANCE, kkt_report
from core.forward.pipeline import unpack
from core.forward.solution import QPStatus
from core.forward.solvers.riccati_kernel import BLAS_FROM_CONTROLS, RAISED_START_FROM_CONTROLS
from core.forward.solvers.shape_solvers import solvers_for
from core.forward.template import build_template
from core.model.scenario import as_scenario, game_parameters, game_shape
from tests.builders import example, modified, paper_scenario, reference_scenario


def _moving_start() -> dict:
    scenario = paper_scenario()
    scenario["robots"][0]["velocity_m_s"] = [0.3, -0.2]
    scenario["robots"][1]["velocity_m_s"] = [-0.1, 0.25]
    return scenario


def _spatial_fleet(n_robots: int) -> dict:
    """The reference layout lifted to 3-D: robots on a tilted half circle, goals opposite, all pairs."""
    scenario = reference_scenario(n_robots, koz_radius=10.0)
    scenario.update(dims=3, name=f"spatial-{n_robots}robot")
    for i, robot in enumerate(scenario["robots"]):
        lift = 20.0 * (-1) ** i
        robot["position_m"] = [*robot["position_m"], lift]
        robot["velocity_m_s"] = [0.0, 0.0, 0.0]
        robot["goal_m"] = [*robot["goal_m"], -lift]
    return scenario


CASES = {
    "paper (terminal cost)": paper_scenario,
    "3D": lambda: example("3d_2robot"),
    "reference 6 robots (running cost, 15 couples)": lambda: reference_scenario(6),
    "reference 3 robots": lambda: reference_scenario(3),
    # 20 and 18 thrust components: the kernel's products through BLAS (riccati_kernel.BLAS_FROM_CONTROLS).
    "reference 10 robots (45 couples)": lambda: reference_scenario(10, koz_radius=5.0),
    "3-D, 6 robots (15 couples)": lambda: _spatial_fleet(6),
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


@pytest.mark.parametrize("steps", [44, 1000])
def test_an_answer_s_short_sharpening_gives_the_sensitivities_iterate_where_sharpening_is_quick_or_impossible(steps):
    """core.solve's answers get at most ANSWER_SHARPENING_ITERATIONS: at K = 44 sharpening succeeds in one
    and the two iterates are the same; at K = 1000 it cannot succeed and the converged iterate is
    returned either way."""
    scenario = as_scenario(modified(paper_scenario(), steps=steps))
    shape, params = game_shape(scenario), game_parameters(scenario)
    solvers = solvers_for(shape)
    sharp, answer = solvers.solve_riccati(params), solvers.solve_riccati(params, for_sensitivities=False)
    assert sharp.success and answer.success and unpack(shape, params, answer).kkt.is_optimal()
    assert answer.iterations == sharp.iterations and np.array_equal(answer.z, sharp.z)


def test_where_sharpening_takes_longer_the_answer_leaves_out_only_rows_of_negligible_force():
    """At K = 114 sharpening needs more than the answer's budget: the same equilibrium to the tolerances,
    and the rows listed as binding (margin <= 1e-6 m) only for the sensitivities are rows that bind with
    a multiplier below 1e-4 of the contact's (their margin is ~sqrt of the complementarity tolerance
    in the answer)."""
    scenario = as_scenario(modified(paper_scenario(), steps=114))
    shape, params = game_shape(scenario), game_parameters(scenario)
    solvers = solvers_for(shape)
    sharp, answer = (unpack(shape, params, solvers.solve_riccati(params, for_sensitivities=flag)) for flag in (True, False))
    assert answer.kkt.is_optimal() and sharp.kkt.is_optimal()
    binding = {name: set(np.flatnonzero(e.kkt.margins[0] <= ACCEPTANCE_TOLERANCE)) for name, e in (("sharp", sharp), ("answer", answer))}
    extra = binding["sharp"] - binding["answer"]
    assert binding["answer"] <= binding["sharp"] and extra, "a row the short sharpening leaves out"
    force = sharp.hyperplane_multipliers[0]
    assert force[sorted(extra)].max() <= 1e-4 * force.max()
    assert answer.kkt.margins[0][sorted(extra)].max() <= 1e-2  # metres: close, not far, from binding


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
    """Robots 1-4, planar or 3D, 1-30 steps, any couples, both cost forms, mixed masses and weights.

    The Riccati path may decline a game (stop, or answer with a KKT residual above the acceptance
    tolerance); that is allowed, because the pipeline then tries the next path behind the same check.
    What must hold, case by case:
    - a Riccati answer that passes the independent KKT check is the one the pipeline returns, and its
      objective is PIQP's;
    - a game the Riccati path declines is still solved by another path, within the KKT tolerance and
      at PIQP's objective, or certified infeasible with its violations, and the decline is recorded.
    How often the Riccati path answers is speed, not correctness (benchmarks/forward_benchmark.py), so
    no rate is asserted; only that it answers at least one game, so its acceptance branch is exercised
    (with this seed it declines some too; the declines are checked whenever they occur).
    """
    import core

    rng = np.random.default_rng(7)
    accepted, declined = [], []
    for case in range(16):
        data = _random_scenario(rng)
        result = core.solve(data)
        assert result.status in ("solved", "infeasible"), (case, result.message)
        shape, params, riccati, piqp = _both(lambda: data)
        report = unpack(shape, params, riccati).kkt if riccati.success else None
        riccati_passes = report is not None and report.is_optimal(ACCEPTANCE_TOLERANCE)
        if result.status == "solved":
            assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE, (case, result.diagnostics)
            if piqp.success:  # the second opinion, when it has one
                assert result.diagnostics.objective == pytest.approx(piqp.objective, rel=1e-6, abs=1e-9), case
        if riccati_passes:
            accepted.append(case)
            assert result.status == "solved" and result.diagnostics.solver == "riccati-ipm", (case, result.diagnostics)
            assert piqp.success, (case, f"PIQP stopped with {piqp.verdict} on a game the Riccati path solved")
            assert riccati.objective == pytest.approx(piqp.objective, rel=1e-6, abs=1e-9), case
            continue
        declined.append(case)
        why = riccati.verdict if report is None else f"KKT residual {report.residual:.2e}"
        assert result.diagnostics.solver != "riccati-ipm", (case, why)
        assert any("riccati-ipm" in note for note in result.diagnostics.notes), (case, result.diagnostics.notes)
        if result.status == "infeasible":
            assert result.violations and all(v.violation_m > 0 for v in result.violations), (case, result.message)
    assert accepted, f"no random game was answered by the Riccati path (declined: {declined})"


@pytest.mark.parametrize("name", ["reference 10 robots (45 couples)", "3-D, 6 robots (15 couples)"])
def test_the_fleet_cases_take_the_kernels_blas_products(name):
    scenario = as_scenario(CASES[name]())
    assert len(scenario.robots) * scenario.dims >= BLAS_FROM_CONTROLS


def test_a_fleet_through_blas_stays_exact_over_a_long_horizon():
    """8 planar robots (16 thrusts: the BLAS products) for 400 steps. The recursion for P must keep it
    exactly symmetric: an asymmetric part of rounding grows as A'EA (open loop; the feedback does not
    damp it) and enters the gains through B'P, built from P's rows. Computed in whole rows and not
    mirrored, this case ended in a numerical failure with a KKT residual of 4e-6."""
    scenario = as_scenario(modified(reference_scenario(8, koz_radius=5.0), steps=400))
    shape, params = game_shape(scenario), game_parameters(scenario)
    assert len(scenario.robots) * scenario.dims >= BLAS_FROM_CONTROLS
    riccati = solvers_for(shape).solve_riccati(params)
    assert riccati.success, riccati.verdict
    assert unpack(shape, params, riccati).kkt.residual <= 1e-6


def test_a_dense_fleet_starts_its_near_rows_at_unit_complementarity():
    """20 robots x 190 couples at K = 44 (the rows' start slacks mostly below 1): with every multiplier
    starting at 1 the kernel took 52 iterations, ~20 of them blocked at the boundary; starting the near
    rows at 1/s it takes 31, to an answer the independent check accepts."""
    scenario = as_scenario(modified(reference_scenario(20, koz_radius=5.0), steps=44, dt_s=5.0))
    shape, params = game_shape(scenario), game_parameters(scenario)
    assert len(scenario.robots) * scenario.dims >= RAISED_START_FROM_CONTROLS
    riccati = solvers_for(shape).solve_riccati(params, for_sensitivities=False)
    assert riccati.success, riccati.verdict
    assert riccati.iterations <= 36
    assert unpack(shape, params, riccati).kkt.residual <= ACCEPTANCE_TOLERANCE


def test_the_two_robot_kernel_is_the_general_one_with_the_fleet_compiled_in(monkeypatch):
    """solve_planar_pair unrolls the loops over two robots' states; the arithmetic is the same, so the
    answer is identical to the bit."""
    from core.forward.solvers import riccati_ipm, riccati_kernel

    scenario = as_scenario(modified(paper_scenario(), steps=60))
    shape, params = game_shape(scenario), game_parameters(scenario)
    assert riccati_ipm._kernel(shape) is riccati_kernel.solve_planar_pair
    pair = riccati_ipm.solve_riccati(shape, params)
    monkeypatch.setattr(riccati_ipm, "_kernel", lambda _shape: riccati_kernel.solve_planar)
    general = riccati_ipm.solve_riccati(shape, params)
    assert pair.success and pair.iterations == general.iterations
    for ours, theirs in ((pair.z, general.z), (pair.lam_a, general.lam_a), (pair.lam_x, general.lam_x)):
        assert np.array_equal(ours, theirs)
