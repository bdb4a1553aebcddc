"""Explaining an infeasible game from its phase-1 certificate: which couples, which steps, why."""

from __future__ import annotations

import numpy as np

from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.model.game import GameParameters, GameShape
from schemas import Scenario, Violation

# Slacks below this (metres) are solver noise, not violations.



def violations_from_slacks(scenario: Scenario, shape: GameShape, slacks_m: np.ndarray) -> list[Violation]:
    found = []
    for c, plane in enumerate(scenario.hyperplanes):
        for k in range(1, shape.steps + 1):
            amount = float(slacks_m[shape.hyperplane_row(c, k)])
            if amount > ACCEPTANCE_TOLERANCE:
                found.append(Violation(ego=plane.ego, obstacle=plane.obstacle, step=k, violation_m=amount))
    return found


def likely_causes(scenario: Scenario, params: GameParameters, violations: list[Violation]) -> list[str]:
    """Plain reasons for the violated couples, when a simple bound already explains them."""
    causes = []
    couples = {(v.ego, v.obstacle) for v in violations}
    for plane in scenario.hyperplanes:
        if (plane.ego, plane.obstacle) not in couples:
            continue
        i, j = scenario.robot_index(plane.ego), scenario.robot_index(plane.obstacle)
        separation = float(np.linalg.norm(params.initial_states[i, :2] - params.initial_states[j, :2]))
        radius, rate = plane.koz_radius_m, abs(plane.rotation_rate_rad_s)
        if separation < radius:
            causes.append(
                f"{plane.ego} starts {separation:.2f} m from {plane.obstacle}, inside koz_radius_m {radius:g}"
            )
        # Hugging a plane that rotates at omega at distance rho needs a relative centripetal
        # acceleration of rho*omega^2; per-axis limits give each robot at most sqrt(2)*u_max/m in the plane.
        needed = radius * rate**2
        ego, obstacle = scenario.robots[i], scenario.robots[j]
        available = np.sqrt(2) * (ego.max_thrust_n / ego.mass_kg + obstacle.max_thrust_n / obstacle.mass_kg)
        if needed > available:
            causes.append(
                f"following the rotation of {plane.ego}->{plane.obstacle} needs {needed:.3g} m/s^2 of relative "
                f"acceleration (koz_radius_m*rotation_rate^2) but the two robots' thrust limits give at most {available:.3g} m/s^2"
            )
    return causes


def describe_violations(violations: list[Violation]) -> str:
    by_couple: dict[tuple[str, str], list[Violation]] = {}
    for v in violations:
        by_couple.setdefault((v.ego, v.obstacle), []).append(v)
    parts = []
    for (ego, obstacle), rows in by_couple.items():
        steps = [v.step for v in rows]
        worst = max(v.violation_m for v in rows)
        parts.append(
            f"{ego} cannot stay outside {obstacle}'s rotating hyperplane at {len(steps)} step(s) "
            f"(k={_ranges(steps)}), by up to {worst:.3g} m"
        )
    return "; ".join(parts)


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
