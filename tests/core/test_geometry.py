"""What a recording draws must be true of the scene: checked with plane geometry, not geometry.py's formulas.

Every expected value below comes from the scenario (alpha from the initial offset, omega, rho, dt) or
from the solved trajectories, and is compared with the drawn objects by distances, cross products
and sides of lines.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import core
from core.geometry import observed_tracks, scene_geometry
from schemas import Observation
from tests.builders import example, observation_of, paper_scenario

TOL = 1e-9  # relative to the scene's ~100 m: the geometry is plain arithmetic


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def positions(result, robot_id: str) -> np.ndarray:
    return np.array(next(r.positions_m for r in result.robots if r.id == robot_id), dtype=float)


def expected_normals(scenario: dict, plane: dict) -> np.ndarray:
    """n_k of the model: angle alpha + omega k dt, alpha = atan2 of the initial planar offset ego - obstacle."""
    start = {r["id"]: np.array(r["position_m"][:2], dtype=float) for r in scenario["robots"]}
    offset = start[plane["ego"]] - start[plane["obstacle"]]
    angles = math.atan2(offset[1], offset[0]) + plane["rotation_rate_rad_s"] * scenario["dt_s"] * np.arange(scenario["steps"] + 1)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def signed_distance_from_line(point: np.ndarray, ends: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Distance of `point` from the line through ends[:, 0], ends[:, 1]; positive on the side away from `centre`."""
    a, b = ends[:, 0, :2], ends[:, 1, :2]
    direction = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    side_of = lambda p: cross(direction, p[:, :2] - a)  # signed distance, left of a->b positive
    return -np.sign(side_of(centre)) * side_of(point)


@pytest.fixture(scope="module")
def paper():
    scenario = paper_scenario()
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    return scenario, result


def test_each_drawn_segment_is_tangent_to_the_keep_out_circle_where_the_normal_points(paper):
    scenario, result = paper
    (plane,) = scene_geometry(result).hyperplanes
    rho = scenario["hyperplanes"][0]["koz_radius_m"]
    centre = positions(result, "r2")  # the obstacle
    assert np.allclose(plane.centres_m, centre, atol=TOL), "the zone is centred on the obstacle"

    a, b = plane.segments_m[:, 0], plane.segments_m[:, 1]
    assert np.all(np.linalg.norm(b - a, axis=1) > rho), "a visible segment, longer than the radius"
    # The line's distance from the centre is rho: it touches the circle, neither cuts nor misses it.
    distance = np.abs(cross(b - a, centre - a)) / np.linalg.norm(b - a, axis=1)
    assert np.allclose(distance, rho, rtol=TOL)
    # The touching point is the foot of the perpendicular from the centre; it lies on the circle and
    # inside the drawn segment, and it is the point reported as the tangent point.
    t = np.sum((centre - a) * (b - a), axis=1) / np.sum((b - a) ** 2, axis=1)
    foot = a + t[:, None] * (b - a)
    assert np.all((0.0 < t) & (t < 1.0))
    assert np.allclose(np.linalg.norm(foot - centre, axis=1), rho, rtol=TOL)
    assert np.allclose(plane.tangent_points_m, foot, atol=TOL * rho)
    # The line is perpendicular to n_k (angle alpha + omega k dt) and touches the circle on n_k's side.
    normals = expected_normals(scenario, scenario["hyperplanes"][0])
    assert np.allclose(np.sum((b - a) * normals, axis=1), 0.0, atol=TOL * rho)
    assert np.allclose(foot - centre, rho * normals, atol=TOL * rho)


def test_the_drawn_normals_start_towards_the_ego_and_turn_at_omega(paper):
    scenario, result = paper
    (plane,) = scene_geometry(result).hyperplanes
    omega, dt = scenario["hyperplanes"][0]["rotation_rate_rad_s"], scenario["dt_s"]
    n = plane.normals
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    offset = positions(result, "r1")[0] - positions(result, "r2")[0]
    assert abs(cross(n[0], offset)) < TOL * np.linalg.norm(offset) and n[0] @ offset > 0, "n_0 points at the ego"
    # Consecutive normals are one step of omega * dt apart, anticlockwise.
    assert np.allclose(cross(n[:-1], n[1:]), math.sin(omega * dt))
    assert np.allclose(np.sum(n[:-1] * n[1:], axis=1), math.cos(omega * dt))
    assert math.isclose(math.atan2(n[0, 1], n[0, 0]), result.hyperplanes[0].alpha_rad, abs_tol=1e-12)


@pytest.mark.parametrize("radius", [None, 120.0])  # the solved radius, and one the plan violates at many steps
def test_the_ego_is_on_the_outer_side_of_the_drawn_line_exactly_when_its_margin_is_non_negative(paper, radius):
    scenario, result = paper
    if radius is not None:  # draw the same trajectories with a larger zone: the line must move with rho
        planes = [result.hyperplanes[0].model_copy(update={"koz_radius_m": radius})]
        result = result.model_copy(update={"hyperplanes": planes})
        scenario = {**scenario, "hyperplanes": [{**scenario["hyperplanes"][0], "koz_radius_m": radius}]}
    (plane,) = scene_geometry(result).hyperplanes
    rho = scenario["hyperplanes"][0]["koz_radius_m"]
    ego, obstacle = positions(result, "r1"), positions(result, "r2")
    margin = np.sum(expected_normals(scenario, scenario["hyperplanes"][0]) * (ego - obstacle), axis=1) - rho
    outer = signed_distance_from_line(ego, plane.segments_m, obstacle)
    assert np.allclose(outer, margin, atol=1e-9 * (1 + np.abs(margin)))  # the ego's distance from the line is the margin
    clear = np.abs(margin) > 1e-6
    assert np.array_equal(outer[clear] > 0, margin[clear] > 0)
    if radius is None:
        assert np.all(margin[1:] >= -1e-6), "a solved plan keeps the ego outside at k = 1..K"
        assert math.isclose(margin[1:].min(), result.hyperplanes[0].min_margin_m, abs_tol=1e-7)
    else:
        assert (margin[1:] < -1.0).sum() >= 5 and (margin[1:] > 1.0).sum() >= 5, "both sides are exercised"


def test_thrust_arrows_start_at_the_robot_and_point_along_the_thrust(paper):
    _, result = paper
    geometry = scene_geometry(result)
    ratios = []
    for robot in result.robots:
        arrows, thrust = geometry.thrust[robot.id], np.array(robot.thrust_n, dtype=float)
        # u_k acts during step k, from x_k: the arrow for u_k starts where the robot is at step k.
        assert np.allclose(arrows.origins_m, positions(result, robot.id)[:-1], atol=TOL)
        assert arrows.vectors_m.shape == thrust.shape
        assert np.allclose(cross(arrows.vectors_m, thrust), 0.0, atol=1e-12)
        assert np.all(np.sum(arrows.vectors_m * thrust, axis=1) >= 0.0), "same direction, not reversed"
        moving = np.linalg.norm(thrust, axis=1) > 1e-9
        assert np.allclose(arrows.vectors_m[~moving], 0.0, atol=1e-9)
        ratios.extend(np.linalg.norm(arrows.vectors_m[moving], axis=1) / np.linalg.norm(thrust[moving], axis=1))
    assert np.allclose(ratios, ratios[0]), "one scale for every arrow of the scene, so lengths compare"
    # ... chosen so the largest thrust component (the per-axis limit's measure) spans a tenth of the
    # scene's larger side; an arrow is then at most sqrt(dims) times that long.
    every = np.concatenate([positions(result, r.id) for r in result.robots])
    tenth = 0.1 * (every.max(axis=0) - every.min(axis=0)).max()
    largest_component = max(np.abs(a.vectors_m).max() for a in geometry.thrust.values())
    assert largest_component == pytest.approx(tenth, rel=1e-9)
    longest = max(np.linalg.norm(a.vectors_m, axis=1).max() for a in geometry.thrust.values())
    assert longest <= math.sqrt(2) * tenth * (1 + 1e-12)


def test_observed_tracks_drop_missing_steps():
    observation = Observation.model_validate(observation_of(paper_scenario(), missing_steps=(3, 7)))
    times, track = observed_tracks(observation)["r1"]
    assert len(times) == len(track) == len(observation.times_s) - 2 and 3 * 5.0 not in times
    kept = [k for k in range(len(observation.times_s)) if k not in (3, 7)]
    assert np.array_equal(track, np.array([observation.robots[0].positions_m[k] for k in kept]))


def test_3d_keep_out_cylinders_are_drawn_around_every_robot_and_the_planes_stay_horizontal():
    """The constraint uses x, y only, so the zone is a cylinder along z: drawn centred on the obstacle,
    it must reach every robot's z at every step; the hyperplane is drawn at the obstacle's height."""
    scenario = example("3d_2robot")
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    geometry = scene_geometry(result)
    every_z = np.stack([positions(result, r.id)[:, 2] for r in result.robots])  # (N, K+1)
    for plane in geometry.hyperplanes:
        centre = positions(result, plane.obstacle)
        assert np.allclose(plane.centres_m, centre, atol=TOL)
        reach = np.abs(every_z - centre[:, 2]).max()
        assert plane.koz_length_m / 2 > reach, (plane.koz_length_m, reach)
        assert np.allclose(plane.tangent_points_m[:, 2], centre[:, 2]) and np.allclose(plane.segments_m[..., 2], centre[:, None, 2])
        # Tangent in the x-y projection, as in 2D.
        a, b = plane.segments_m[:, 0, :2], plane.segments_m[:, 1, :2]
        distance = np.abs(cross(b - a, centre[:, :2] - a)) / np.linalg.norm(b - a, axis=1)
        assert np.allclose(distance, plane.koz_radius_m, rtol=TOL)
    assert all(plane.koz_length_m == 0.0 for plane in scene_geometry(core.solve(paper_scenario())).hyperplanes)
