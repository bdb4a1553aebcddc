"""Implicit derivatives of the equilibrium: against central differences, closed-form identities, and failures."""

import copy
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from core.errors import ForwardSolveError
from core.forward.acceptance import hyperplane_margins
from core.forward.pipeline import solve_game
from core.forward.solution import QPStatus
from core.forward.template import build_template
from core.inverse.sensitivity import (
    _solve_on_active_set,
    equilibrium_sensitivity,
    sensitivity_for,
    sensitivity_from_active_set,
    solve_with_sensitivity,
)
from core.model.scenario import as_scenario, game_parameters, game_shape
from tests.builders import modified, paper_scenario, reference_scenario

# Central differences of the active-set solution (no solver noise) on an unchanged active set.
BRANCH_FD_RTOL = 1e-5
# Central differences of the interior-point states themselves (accurate to ~1e-5 m).
SOLVER_FD_RTOL = 2e-3
# Steps of the solver-level differences: large enough to swamp its ~1e-5 m noise.
OMEGA_STEP = 1e-5  # rad/s
LENGTH_STEP = 1e-3  # m, m/s
# The active-set solution has no solver noise, so its differences can use small steps, which
# keeps them off the kinks where some thrust bound starts or stops binding.
BRANCH_OMEGA_STEP = 1e-7
BRANCH_LENGTH_STEP = 1e-5


def game(data: dict, rotation_rate: float | None = None, koz_radius: float | None = None):
    scenario = as_scenario(data)
    shape, params = game_shape(scenario), game_parameters(scenario)
    if rotation_rate is not None:
        params.rotation_rate[:] = rotation_rate
    if koz_radius is not None:
        params.koz_radius[:] = koz_radius
    return shape, params


def learned_columns(shape) -> np.ndarray:
    s = build_template(shape).layout.slices
    return np.r_[np.arange(s["rotation_rate"].start, s["rotation_rate"].stop),
                 np.arange(s["koz_radius"].start, s["koz_radius"].stop),
                 np.arange(s["initial_state"].start, s["initial_state"].stop)]


def perturbed(shape, params, column: int, delta: float):
    """A copy of params with p[column] += delta, through the named arrays."""
    s = build_template(shape).layout.slices
    params = copy.deepcopy(params)
    for name, target in (("rotation_rate", params.rotation_rate), ("koz_radius", params.koz_radius),
                         ("initial_state", params.initial_states.reshape(-1))):
        if s[name].start <= column < s[name].stop:
            target[column - s[name].start] += delta
            return params
    raise AssertionError(f"column {column} is not learnable")


def step_for(shape, column: int, *, branch: bool = False) -> float:
    s = build_template(shape).layout.slices
    if s["rotation_rate"].start <= column < s["rotation_rate"].stop:
        return BRANCH_OMEGA_STEP if branch else OMEGA_STEP
    return BRANCH_LENGTH_STEP if branch else LENGTH_STEP


def branch_states(shape, params):
    """States of the confirmed active-set solution, and the active set itself."""
    _, sens = solve_with_sensitivity(shape, params, [0])
    active = (tuple(sens.active_set.hyperplane_rows), tuple(sens.active_set.box_entries))
    return sens.states, active


# Points away from active-set changes: the central-difference test asserts that the active set is
# the same at +-h, so it cannot pass by straddling a kink unnoticed.
POINTS = [
    ("paper truth", paper_scenario(), 0.015, 30.0),
    ("paper guess", paper_scenario(), 0.008, 10.0),
    ("reference 2 robots", reference_scenario(2), 0.015, 20.0),
]


@pytest.mark.parametrize("name,data,omega,rho", POINTS, ids=[p[0] for p in POINTS])
def test_implicit_jacobian_matches_central_differences_on_the_branch(name, data, omega, rho):
    shape, params = game(data, omega, rho)
    columns = learned_columns(shape)
    _, sens = solve_with_sensitivity(shape, params, columns)
    assert sens.confirmed and not sens.regularized
    reference_active = (tuple(sens.active_set.hyperplane_rows), tuple(sens.active_set.box_entries))
    assert sens.active_set.hyperplane_rows.size, "the point must exercise a binding hyperplane"
    for j, column in enumerate(columns):
        h = step_for(shape, column, branch=True)
        plus, active_plus = branch_states(shape, perturbed(shape, params, column, h))
        minus, active_minus = branch_states(shape, perturbed(shape, params, column, -h))
        assert active_plus == active_minus == reference_active, f"column {column} straddles an active-set change"
        fd = (plus - minus) / (2 * h)
        error = np.abs(fd - sens.dstates_dp[..., j]).max() / np.abs(fd).max()
        assert error <= BRANCH_FD_RTOL, f"{name}: column {column} relative error {error:.2e}"


def test_implicit_jacobian_matches_differences_of_the_solver_itself():
    """Independent of the active-set re-solve: difference the interior-point states solve_game returns."""
    shape, params = game(paper_scenario())
    columns = learned_columns(shape)
    _, sens = solve_with_sensitivity(shape, params, columns)
    for j, column in enumerate(columns):
        h = step_for(shape, column)
        plus = solve_game(shape, perturbed(shape, params, column, h)).equilibrium.states
        minus = solve_game(shape, perturbed(shape, params, column, -h)).equilibrium.states
        fd = (plus - minus) / (2 * h)
        error = np.abs(fd - sens.dstates_dp[..., j]).max() / np.abs(fd).max()
        assert error <= SOLVER_FD_RTOL, f"column {column} relative error {error:.2e}"


def test_binding_row_stays_binding_to_first_order():
    """Closed form: on a binding row H = n_k(omega).(p_ego - p_obs) - rho = 0 for all nearby (omega, rho), so
    n_k . d(p_ego - p_obs)/d rho = 1 and n_k . d(p_ego - p_obs)/d omega + (dn_k/d omega) . (p_ego - p_obs) = 0."""
    shape, params = game(paper_scenario())
    columns = learned_columns(shape)[:2]  # omega, rho of the one couple
    _, sens = solve_with_sensitivity(shape, params, columns)
    (ego, obstacle), alpha = shape.couples[0], params.initial_angles(shape)[0]
    for row in sens.active_set.hyperplane_rows:
        k = row + 1
        angle = alpha + params.rotation_rate[0] * k * params.dt_s
        normal = np.array([np.cos(angle), np.sin(angle)])
        d_normal = k * params.dt_s * np.array([-np.sin(angle), np.cos(angle)])
        relative = sens.states[ego, k, :2] - sens.states[obstacle, k, :2]
        d_relative = sens.dstates_dp[ego, k, :2] - sens.dstates_dp[obstacle, k, :2]
        assert normal @ d_relative[:, 1] == pytest.approx(1.0, abs=1e-8)
        assert normal @ d_relative[:, 0] + d_normal @ relative == pytest.approx(0.0, abs=1e-6 * k * params.dt_s * 100)


def test_scale_aware_active_set_beats_a_fixed_multiplier_threshold():
    """ParametricMCPs' 1e-3 threshold drops the paper's binding plane (mu ~ 3e-4): its gradient is wrong."""
    shape, params = game(paper_scenario())
    equilibrium = solve_game(shape, params).equilibrium
    columns = learned_columns(shape)[:2]
    ours = equilibrium_sensitivity(equilibrium, columns)
    fixed = equilibrium_sensitivity(equilibrium, columns, rule="fixed")
    assert ours.active_set.hyperplane_rows.size == 1
    assert fixed.active_set.hyperplane_rows.size == 0
    h = BRANCH_LENGTH_STEP
    fd = (branch_states(shape, perturbed(shape, params, columns[1], h))[0]
          - branch_states(shape, perturbed(shape, params, columns[1], -h))[0]) / (2 * h)
    relative = lambda sens: np.abs(fd - sens.dstates_dp[..., 1]).max() / np.abs(fd).max()
    assert relative(ours) <= BRANCH_FD_RTOL
    assert relative(fixed) >= 0.5


def test_weakly_active_row_is_reported_degenerate():
    """Raise rho until a plan the plane does not affect just touches it: binding with a zero multiplier."""
    data = paper_scenario()
    data["robots"][1]["goal_m"] = [-100.0, 0.0]  # r2 holds station, so the robots need not cross
    shape, params = game(data, -0.0035, 5.0)
    equilibrium = solve_game(shape, params).equilibrium
    assert equilibrium.hyperplane_multipliers.max() < 1e-9, "the plane must be slack before rho is raised"
    touching = copy.deepcopy(params)
    touching.koz_radius[:] += hyperplane_margins(shape, params, equilibrium.states).min()
    touched = solve_game(shape, touching).equilibrium
    sens = equilibrium_sensitivity(touched, [0])
    assert sens.active_set.degenerate_hyperplane_rows.size >= 1


def test_no_gradient_from_an_unsolved_forward_problem():
    shape, params = game(paper_scenario())
    equilibrium = solve_game(shape, params).equilibrium
    unsolved = replace(equilibrium, solution=replace(equilibrium.solution, status=QPStatus.MAX_ITERATIONS))
    with pytest.raises(ForwardSolveError, match="unsolved"):
        equilibrium_sensitivity(unsolved, [0])
    infeasible_shape, infeasible = game(modified(paper_scenario()), koz_radius=500.0)
    with pytest.raises(ForwardSolveError, match="forward solve failed: the game is certified infeasible"):
        solve_with_sensitivity(infeasible_shape, infeasible, [0])


# Guessed active sets (no interior point) must land on the same QP optimum as the interior-point path.
GUESS_RTOL = 1e-8


@pytest.mark.parametrize("name,data,omega,rho", POINTS, ids=[p[0] for p in POINTS])
def test_active_set_predicted_from_a_neighbour_gives_the_interior_point_answer(name, data, omega, rho):
    shape, params = game(data, omega, rho)
    columns = learned_columns(shape)[:2]  # omega, rho
    _, start = solve_with_sensitivity(shape, params, columns)
    settled = 0
    for d_omega, d_rho in ((2e-5, 0.05), (-1e-4, 0.3), (3e-4, -1.0), (1e-3, 2.0)):
        moved = game(data, omega + d_omega, rho + d_rho)[1]
        _, reference = solve_with_sensitivity(shape, moved, columns)
        for guess in (start, start.active_set):
            found = sensitivity_from_active_set(shape, moved, columns, guess)
            if found is None:
                continue  # declined: the caller falls back to the interior point
            settled += 1
            assert found.confirmed
            assert np.array_equal(found.active_set.hyperplane_rows, reference.active_set.hyperplane_rows)
            assert np.array_equal(found.active_set.box_entries, reference.active_set.box_entries)
            assert np.abs(found.states - reference.states).max() <= GUESS_RTOL * np.abs(reference.states).max()
            scale = np.abs(reference.dstates_dp).max()
            assert np.abs(found.dstates_dp - reference.dstates_dp).max() <= GUESS_RTOL * scale
    assert settled >= 4, f"{name}: the neighbours' guesses settled only {settled} times of 8"


def test_guessed_active_set_declines_an_infeasible_game():
    shape, params = game(paper_scenario(), 0.015, 30.0)
    columns = learned_columns(shape)[:2]
    _, start = solve_with_sensitivity(shape, params, columns)
    infeasible = game(paper_scenario(), 0.015, 5_000.0)[1]
    with pytest.raises(ForwardSolveError):
        solve_with_sensitivity(shape, infeasible, columns)
    assert sensitivity_from_active_set(shape, infeasible, columns, start) is None


def test_buffered_qp_numbers_are_casadis_own():
    shape, params = game(paper_scenario(), 0.012, 25.0)
    template = build_template(shape)
    p = params.pack(template.layout)
    qp = sensitivity_for(shape).qp_numbers(p)
    h, g, a, lba, _, lbx, ubx, _ = template.qp_data(p)
    assert np.array_equal(qp.h.toarray(), np.asarray(ca.densify(h)))
    assert np.array_equal(qp.a.toarray(), np.asarray(ca.densify(a)))
    for ours, theirs in ((qp.g, g), (qp.lba, lba), (qp.lbx, lbx), (qp.ubx, ubx)):
        assert np.array_equal(ours, np.asarray(theirs).ravel())


def test_the_active_set_solve_is_the_dense_kkt_solution():
    """The banded LU (its stage order, its probe riding along with the right-hand side) against numpy's
    dense solve of the same KKT system, for the QP's own right-hand side and for another one."""
    shape, params = game(paper_scenario(), 0.015, 30.0)
    _, sens = solve_with_sensitivity(shape, params, learned_columns(shape)[:2])
    numbers = sensitivity_for(shape)
    qp = numbers.qp_numbers(params.pack(numbers.template.layout))
    active = sens.active_set
    assert len(active.hyperplane_rows) and len(active.box_entries)  # both kinds of rows are in the system
    solved = _solve_on_active_set(qp, active.hyperplane_rows, active.box_entries, active.box_sides)
    n, d = qp.h.shape[0], qp.n_dynamics_rows
    rows = np.r_[np.arange(d), d + active.hyperplane_rows]
    binding = np.vstack([qp.a.toarray()[rows], np.eye(n)[active.box_entries]])
    kkt = np.block([[qp.h.toarray(), binding.T], [binding, np.zeros((len(binding), len(binding)))]])
    bounds = np.where(active.box_sides > 0, qp.ubx[active.box_entries], qp.lbx[active.box_entries])
    dense = np.linalg.solve(kkt, np.r_[-qp.g, qp.lba[rows], bounds])
    assert np.abs(solved.z - dense[:n]).max() <= 1e-9 * np.abs(dense[:n]).max()
    multipliers = np.r_[solved.lam_a[rows], solved.lam_x[active.box_entries]]
    assert np.abs(multipliers - dense[n:]).max() <= 1e-6 * np.abs(dense[n:]).max()
    other = np.random.default_rng(0).standard_normal(len(kkt))
    assert np.linalg.norm(kkt @ solved.solve(other) - other) <= 1e-9 * np.linalg.norm(other) * np.abs(kkt).max()
