"""Long horizons on the fast path: the paper scenario at 5 s steps up to K = 2000 (1.8 orbits), with its
rotating plane and with a fixed one (omega = 0), answered by the Riccati interior point, accepted by
the independent KKT check and at the objective of an independent IPOPT solve.

IPOPT (benchmarks/naive_opti.py, tol 1e-12, exact bounds) takes 2-30 s at these horizons, so the
everyday suite compares with it live at short horizons and K = 300 and with its recorded objectives
elsewhere; the sweep over K (the horizons where the plane's turns made the fast path stop, cycle or
lose precision in earlier kernels) re-derives every objective live in .ci/run's long pass
(reliability marker).
PIQP is no second opinion here: it stops at its iteration limit from K = 300 on.
"""


import pytest

import core
from benchmarks.naive_opti import solve_with_opti
from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.forward.conditioning import stationarity_floors
from core.forward.solvers.shape_solvers import solvers_for
from core.model.scenario import as_scenario, game_parameters, game_shape
from tests.builders import paper_scenario

ROTATING, FIXED = paper_scenario()["hyperplanes"][0]["rotation_rate_rad_s"], 0.0
# IPOPT's options: exact bounds (its default relaxes every bound by 1e-8 of its size, 3e-7 m on the
# keep-out radius, which puts its objective ~3.5e-9 below the true one at these horizons).
IPOPT_OPTIONS = {"tol": 1e-12, "bound_relax_factor": 0.0}
# solve_with_opti(scenario, ipopt_options=IPOPT_OPTIONS) on the scenarios below, all 'success'.
IPOPT_OBJECTIVES = {
    (300, FIXED): 14692.640723174434,
    (1000, ROTATING): 12856.947845395807,
    (1000, FIXED): 14692.640701820015,
    (2000, ROTATING): 8306.251821465521,
    (2000, FIXED): 14692.64070047201,
}
OBJECTIVE_RTOL = 1e-6


def _paper(steps: int, rotation_rate: float) -> dict:
    scenario = paper_scenario()
    scenario.update(steps=steps, dt_s=5.0, name=f"paper-{steps}")
    scenario["hyperplanes"][0]["rotation_rate_rad_s"] = rotation_rate
    return scenario


def _ipopt_objective(scenario: dict) -> float:
    objective, _, success = solve_with_opti(as_scenario(scenario), ipopt_options=IPOPT_OPTIONS)
    assert success
    return objective


def _assert_the_fast_path_answers(steps: int, rotation_rate: float, reference: float | None = None,
                                  objective_rtol: float = OBJECTIVE_RTOL) -> None:
    scenario = _paper(steps, rotation_rate)
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm", result.diagnostics.notes
    # Within the tolerance, or, for stationarity alone, the rounding floor of a long horizon.
    checked = as_scenario(scenario)
    floor = stationarity_floors(game_shape(checked), game_parameters(checked)).max()
    assert result.diagnostics.kkt_residual <= max(ACCEPTANCE_TOLERANCE, floor)
    reference = reference if reference is not None else _ipopt_objective(scenario)
    assert result.diagnostics.objective == pytest.approx(reference, rel=objective_rtol)


def _ids(cases):
    return [f"{steps}-{'fixed' if rate == 0 else 'rotating'}" for steps, rate in cases]


# Everyday: a few cheap horizons where earlier kernels stopped (K = 76, 88: Mehrotra's corrector held
# a thrust bound in place; 185: a cycle), and the long ones against IPOPT's recorded objectives.
EVERYDAY = [(76, ROTATING), (88, ROTATING), (185, ROTATING), (300, ROTATING), (1000, ROTATING),
            (2000, ROTATING), (300, FIXED), (1000, FIXED), (2000, FIXED)]


@pytest.mark.parametrize("steps, rotation_rate", EVERYDAY, ids=_ids(EVERYDAY))
def test_the_fast_path_answers_long_horizons(steps, rotation_rate):
    _assert_the_fast_path_answers(steps, rotation_rate, IPOPT_OBJECTIVES.get((steps, rotation_rate)))


# The sweep, every objective from IPOPT live (~4 min in all). K = 768, 936 and 1520 are three of the 13
# horizons (768, 771, 772, 936, 943, 1441, 1520-1526 even, 1605, 1607, 1612) where the kernel once
# stopped with a non-finite Newton step: a step pushed to within 1e-8 of the boundary let one slack fall
# ~5000x, until its barrier term outgrew the value Hessians' precision. Every K = 1..2000, with the
# rotating plane and with a fixed one, is now answered by the fast path. K = 1946: the classical sweep lost
# positive semidefiniteness and stopped (IPOPT answered); the square-root sweep answers. K = 1361: the
# classical sweep's answer was 3.4e-6 above IPOPT's objective, the square-root sweep's is 1.1e-7 above; so
# at K = 1698, 1864 and 1947 (1.4e-5, 3.2e-6 and 2.8e-6 above before, held to 3e-5 then; now 3.0e-7,
# 1.8e-7 and 1.5e-7), where a KKT residual within the classical sweep's rounding did not pin the objective.
SWEEP = ([(k, ROTATING) for k in range(76, 94)]
         + [(k, ROTATING) for k in (150, 165, 178, 191, 229, 300, 439, 768, 936, 1000, 1361, 1520, 1698, 1864, 1946,
                                    1947, 2000)]
         + [(k, FIXED) for k in (76, 88, 300, 785, 873, 1000, 1294)])


@pytest.mark.reliability
@pytest.mark.parametrize("steps, rotation_rate", SWEEP, ids=_ids(SWEEP))
def test_the_fast_path_answers_a_sweep_of_horizons(steps, rotation_rate):
    _assert_the_fast_path_answers(steps, rotation_rate)


# IPOPT at K = 1000 and 2000 takes ~80 s: a long check, run by .ci/run after the everyday suite.
@pytest.mark.reliability
@pytest.mark.parametrize("key", list(IPOPT_OBJECTIVES), ids=lambda key: f"{key[0]}-{'fixed' if key[1] == 0 else 'rotating'}")
def test_the_recorded_objectives_are_ipopts(key):
    assert _ipopt_objective(_paper(*key)) == pytest.approx(IPOPT_OBJECTIVES[key], rel=1e-9)


def _stationarity_in_long_double(shape, params, equilibrium) -> float:
    """The check's stationarity, re-derived in numpy's extended precision (64-bit significand) as whole-
    array operations: a second, independent reader of the same definition (core/forward/acceptance.py)."""
    import numpy as np

    from core.forward.acceptance import hyperplane_normals
    from core.model.indices import indices_for

    wide = np.longdouble
    states, controls = equilibrium.states.astype(wide), equilibrium.controls.astype(wide)
    mu, nu = equilibrium.hyperplane_multipliers.astype(wide), equilibrium.thrust_multipliers.astype(wide)
    a, b = params.state_matrix.astype(wide), params.input_matrices.astype(wide)
    normals = hyperplane_normals(shape, params).astype(wide)
    index, steps, dims = indices_for(shape), shape.steps, shape.dims
    drive = np.zeros(states.shape, dtype=wide)  # terminal goal pull, minus the hyperplane forces
    drive[:, steps, :dims] = 2 * params.goal_weight.astype(wide)[:, None] * (states[:, steps, :dims] - params.goals.astype(wide))
    for c in range(shape.n_couples):
        forces = mu[c][:, None] * normals[c, 1:]
        drive[index.ego[c], 1:, :2] -= forces
        drive[index.obstacle[c], 1:, :2] += forces
    worst = 0.0
    for r in range(shape.n_robots):
        costate = np.zeros((steps + 1, states.shape[2]), dtype=wide)
        costate[steps] = -drive[r, steps]
        for k in range(steps - 1, 0, -1):
            costate[k] = costate[k + 1] @ a - drive[r, k]
        pushed = costate[1:] @ b[r]
        thrust = 2 * wide(params.control_weight[r]) * controls[r]
        size = max(np.abs(thrust).max(), np.abs(pushed).max(), np.abs(nu[r]).max(), wide(1e-12))
        worst = max(worst, float(np.abs(thrust - pushed + nu[r]).max() / size))
    return worst


def test_the_check_reads_stationarity_to_extended_precision_on_a_long_horizon():
    """With a fixed plane at K = 1000, plain double precision misreads the answer's stationarity by ~5e-8
    (the costates sum forces ~1e9 times the thrust gradients); the check's compensated sums agree with
    an extended-precision evaluation to its own rounding (~1e-10)."""
    import numpy as np

    from core.forward.pipeline import unpack
    from core.forward.solvers.shape_solvers import solvers_for

    if np.finfo(np.longdouble).eps > 1e-18:
        pytest.skip("numpy's longdouble is plain double on this platform: no wider reference")
    scenario = as_scenario(_paper(1000, FIXED))
    shape, params = game_shape(scenario), game_parameters(scenario)
    equilibrium = unpack(shape, params, solvers_for(shape).solve_riccati(params))
    reference = _stationarity_in_long_double(shape, params, equilibrium)
    assert equilibrium.kkt.stationarity == pytest.approx(reference, abs=1e-9)


@pytest.mark.reliability
@pytest.mark.parametrize("steps", [100, 300])
def test_the_fast_path_answers_the_reference_six_robots_at_long_horizons(steps):
    from tests.builders import reference_scenario

    scenario = reference_scenario(6)
    scenario.update(steps=steps, dt_s=5.0, name=f"reference-6-{steps}")
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm", result.diagnostics.notes
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE
    assert result.diagnostics.objective == pytest.approx(_ipopt_objective(scenario), rel=OBJECTIVE_RTOL)


def test_an_iterate_that_stops_improving_ends_the_iterations():
    """At K = 266 with a fixed plane only exact stationarity is left, at ~100x its tolerance, and it stops
    improving: the kernel ran to its limit of 120 iterations before the stagnation stop, and now answers
    with the best iterate STAGNANT_ITERATIONS after it last improved (iterations counts those run),
    accepted by the check and at IPOPT's objective."""
    scenario = as_scenario(_paper(266, FIXED))
    solution = solvers_for(game_shape(scenario)).solve_riccati(game_parameters(scenario), for_sensitivities=False)
    assert solution.success and solution.iterations <= 40
    _assert_the_fast_path_answers(266, FIXED)


@pytest.mark.parametrize("steps", [90, 93, 172])
def test_a_cycle_at_the_centring_floor_ends_in_plain_newton_steps(steps):
    """At K = 90, 93 and 172 (rotating) a thrust near its bound and a hyperplane row made the iterates
    alternate between two points at full steps once both centring targets were at their floors,
    Mehrotra's corrector and the plain one in turn, for 80-100 iterations (100, 120 and 88 in all).
    Once such a stall comes with the rows' complementarity at its floor and the targets floored, every
    later corrector is plain: each horizon is answered in at most 40 iterations, accepted by the check
    and at IPOPT's objective."""
    scenario = as_scenario(_paper(steps, ROTATING))
    solution = solvers_for(game_shape(scenario)).solve_riccati(game_parameters(scenario), for_sensitivities=False)
    assert solution.success and solution.iterations <= 40
    _assert_the_fast_path_answers(steps, ROTATING)
