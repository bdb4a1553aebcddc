"""Explaining an infeasible game from its phase-1 certificate: which couples, which steps, why."""

from __future__ import annotations

import numpy as np

from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.model.game import GameParameters, GameShape
from schemas import Scenario, Violation

# A robot that ends farther than this from its goal is named in the result's message.
GOAL_MISS_TOLERANCE_M = 1.0
# What the message names; `violations` in the result lists every row.
WORST_COUPLES_NAMED = 3
CAUSES_NAMED = 3
MESSAGE_LIMIT_CHARS = 2000


def violations_from_slacks(scenario: Scenario, shape: GameShape, slacks_m: np.ndarray) -> list[Violation]:
    found = []
    for c, plane in enumerate(scenario.hyperplanes):
        for k in range(1, shape.steps + 1):
            amount = float(slacks_m[shape.hyperplane_row(c, k)])
            if amount > ACCEPTANCE_TOLERANCE:
                found.append(Violation(ego=plane.ego, obstacle=plane.obstacle, step=k, violation_m=amount))
    return found


def likely_causes(scenario: Scenario, params: GameParameters, violations: list[Violation]) -> list[str]:
    """Plain reasons for the violated couples, where a simple bound already explains them, most certain first.

    Three bounds are checked per violated couple, in this order: the ego starts inside the zone;
    following the rotation needs more centripetal acceleration than the thrust limits give; the
    row at the couple's first violated step cannot be met by any thrust on its own (coasting
    leaves the ego that far inside the line and full thrust of both robots cannot make up the
    difference).
    """
    first_step: dict[tuple[str, str], int] = {}
    for v in violations:
        key = (v.ego, v.obstacle)
        first_step[key] = min(first_step.get(key, v.step), v.step)
    inside, unreachable, too_fast = [], [], []
    for c, plane in enumerate(scenario.hyperplanes):
        key = (plane.ego, plane.obstacle)
        if key not in first_step:
            continue
        i, j = scenario.robot_index(plane.ego), scenario.robot_index(plane.obstacle)
        separation = float(np.linalg.norm(params.initial_states[i, :2] - params.initial_states[j, :2]))
        radius, rate = plane.koz_radius_m, abs(plane.rotation_rate_rad_s)
        if separation < radius:
            inside.append(f"{plane.ego} starts {separation:.2f} m from {plane.obstacle}, inside koz_radius_m {radius:g}")
            continue
        # Hugging a plane that rotates at omega at distance rho needs a relative centripetal
        # acceleration of rho*omega^2; per-axis limits give each robot at most sqrt(2)*u_max/m in the plane.
        needed = radius * rate**2
        ego, obstacle = scenario.robots[i], scenario.robots[j]
        available = np.sqrt(2) * (ego.max_thrust_n / ego.mass_kg + obstacle.max_thrust_n / obstacle.mass_kg)
        if needed > available:
            too_fast.append(
                f"following the rotation of {plane.ego}->{plane.obstacle} needs {needed:.3g} m/s^2 of relative "
                f"acceleration (koz_radius_m*rotation_rate^2) but the two robots' thrust limits give at most {available:.3g} m/s^2")
            continue
        coasting, reach = _single_row_bound(scenario, params, c, i, j, first_step[key])
        if coasting + reach < 0:
            unreachable.append(
                f"{plane.ego} and {plane.obstacle} coast to {-coasting:.3g} m inside the line by k={first_step[key]} "
                f"and their thrust limits can make up at most {reach:.3g} m by then")
    return inside + too_fast + unreachable


def _single_row_bound(scenario: Scenario, params: GameParameters, couple: int, ego: int, obstacle: int,
                      step: int) -> tuple[float, float]:
    """(coasting margin, thrust reach) of couple's row at ``step``: the margin n_k.(p_ego - p_obs) - rho
    with no thrust, and the most any thrust within the limits can add to it."""
    a = params.state_matrix
    powers = [np.eye(a.shape[0])]
    for _ in range(step):
        powers.append(a @ powers[-1])
    alpha = params.initial_angles_of(ego, obstacle)
    normal = np.array([np.cos(alpha + params.rotation_rate[couple] * step * params.dt_s),
                       np.sin(alpha + params.rotation_rate[couple] * step * params.dt_s)])
    coast = powers[step] @ (params.initial_states[ego] - params.initial_states[obstacle])
    margin = float(normal @ coast[:2]) - float(params.koz_radius[couple])
    reach = 0.0
    for j in range(step):  # n' (A^(k-1-j) B_r)_pos u_j is largest at u_j = u_max * sign, per robot
        for robot in (ego, obstacle):
            row = normal @ (powers[step - 1 - j] @ params.input_matrices[robot])[:2]
            reach += float(np.abs(row).sum()) * float(params.max_thrust[robot])
    return margin, reach


def infeasibility_message(violations: list[Violation], causes: list[str]) -> str:
    """One readable paragraph, at most MESSAGE_LIMIT_CHARS: the counts, the worst couples by metres, the likely causes."""
    by_couple: dict[tuple[str, str], list[Violation]] = {}
    for v in violations:
        by_couple.setdefault((v.ego, v.obstacle), []).append(v)
    worst_first = sorted(by_couple.items(), key=lambda item: -max(v.violation_m for v in item[1]))
    total = sum(v.violation_m for v in violations)
    parts = []
    for (ego, obstacle), rows in worst_first[:WORST_COUPLES_NAMED]:
        steps = sorted(v.step for v in rows)
        parts.append(f"{ego} cannot stay outside {obstacle}'s rotating hyperplane by up to "
                     f"{max(v.violation_m for v in rows):.3g} m at {len(steps)} step(s) (k={_ranges(steps)})")
    message = (f"No collision-free plan exists: {len(violations)} hyperplane row(s) of {len(by_couple)} couple(s) "
               f"cannot be met ({total:.4g} m in all). Worst: " + "; ".join(parts))
    if len(worst_first) > WORST_COUPLES_NAMED:
        message += f"; and {len(worst_first) - WORST_COUPLES_NAMED} more couple(s), every row listed in violations"
    message += "."
    if causes:
        named = causes[:CAUSES_NAMED]
        message += " Likely cause: " + "; ".join(named)
        if len(causes) > CAUSES_NAMED:
            message += f"; and {len(causes) - CAUSES_NAMED} more like these"
        message += "."
    if len(message) > MESSAGE_LIMIT_CHARS:  # only very long robot ids get here
        message = message[: MESSAGE_LIMIT_CHARS - 1] + "…"
    return message


def _ranges(steps: list[int]) -> str:
    spans, start, previous = [], steps[0], steps[0]
    for k in steps[1:] + [None]:
        if k is not None and k == previous + 1:
            previous = k
            continue
        spans.append(f"{start}" if start == previous else f"{start}-{previous}")
        if k is not None:
            start = previous = k
    return ",".join(spans)


def goal_misses(scenario: Scenario, params: GameParameters, misses_m: np.ndarray) -> str:
    """A sentence naming the robots that end more than GOAL_MISS_TOLERANCE_M from their goals, and why.

    For each, a proven lower bound on its miss: with d the direction from where it would coast to
    its goal, no thrust within the limits moves its last position along d by more than
    sum_j |d'(A^(K-1-j) B)_pos|_1 u_max, so the miss is at least the coasting distance minus that.
    A bound above the tolerance means the horizon is too short for the thrust (thrust-limited);
    otherwise the weights (or the hyperplanes) traded arrival for thrust.
    """
    missing = [i for i in np.argsort(-misses_m) if misses_m[i] > GOAL_MISS_TOLERANCE_M]
    if not missing:
        return ""
    steps, dims = scenario.steps, scenario.dims
    powers = _matrix_powers(params.state_matrix, steps + 1)
    parts = []
    for i in missing[:WORST_COUPLES_NAMED]:
        robot = scenario.robots[i]
        coast = (powers[steps] @ params.initial_states[i])[:dims]
        gap = params.goals[i] - coast
        distance = float(np.linalg.norm(gap))
        direction = gap / distance if distance > 0 else np.zeros(dims)
        # the sum over the thrusts' steps j of |d'(A^(K-1-j) B)_pos|_1 runs over every power below K
        along = np.einsum("p,mpn->mn", direction, powers[:steps, :dims, :]) @ params.input_matrices[i]
        reach = float(np.abs(along).sum()) * float(params.max_thrust[i])
        bound = distance - reach
        horizon_s = steps * scenario.dt_s
        if bound > GOAL_MISS_TOLERANCE_M:
            why = (f"thrust-limited: with {robot.max_thrust_n:g} N on {robot.mass_kg:g} kg no plan gets it closer than "
                   f"{bound:.3g} m in {horizon_s:g} s")
        else:
            why = "reachable within the thrust limits, so the cost weights or the hyperplanes held it back"
        parts.append(f"{robot.id} ends {misses_m[i]:.3g} m from its goal ({why})")
    more = f"; and {len(missing) - WORST_COUPLES_NAMED} more robot(s)" if len(missing) > WORST_COUPLES_NAMED else ""
    return " Goals missed by more than {:g} m: {}{}.".format(GOAL_MISS_TOLERANCE_M, "; ".join(parts), more)


def _matrix_powers(a: np.ndarray, count: int) -> np.ndarray:
    """(count, n, n): A^0 .. A^(count-1), by doubling: a few batched products rather than count - 1 small
    ones (a Python loop of them took 18 ms for a 2,000-step plan)."""
    powers = np.eye(a.shape[0])[None]
    while len(powers) < count:
        powers = np.concatenate([powers, powers[: count - len(powers)] @ (powers[-1] @ a)])
    return powers
