"""core.geometry against the solver's own convention: the drawn line is the constraint's boundary."""

from __future__ import annotations

import numpy as np

import core
from core.geometry import observed_tracks, scene_geometry
from schemas import Observation
from tests.builders import example, observation_of, paper_scenario

TOL = 1e-9


def test_hyperplane_segments_are_tangent_to_the_zone_and_match_the_margins():
    result = core.solve(paper_scenario())
    geometry = scene_geometry(result)
    (plane,) = geometry.hyperplanes
    rho = plane.koz_radius_m
    offset = plane.tangent_points_m - plane.centres_m
    assert np.allclose(np.linalg.norm(offset, axis=1), rho, atol=TOL), "tangent point on the circle"
    direction = plane.segments_m[:, 1] - plane.segments_m[:, 0]
    assert np.allclose(np.sum(direction * plane.normals, axis=1), 0.0, atol=TOL), "segment perpendicular to n_k"
    midpoint = plane.segments_m.mean(axis=1)
    assert np.allclose(midpoint, plane.tangent_points_m, atol=TOL)
    # n_k . (p_ego - p_obstacle) - rho is the margin the solver reports (k = 1..K).
    margins = np.sum((geometry.positions_m["r1"] - plane.centres_m) * plane.normals, axis=1)[1:] - rho
    assert abs(margins.min() - result.hyperplanes[0].min_margin_m) < 1e-7
    assert np.isclose(np.arctan2(plane.normals[0, 1], plane.normals[0, 0]), result.hyperplanes[0].alpha_rad)


def test_thrust_arrows_scale_to_a_tenth_of_the_scene():
    geometry = scene_geometry(core.solve(paper_scenario()))
    longest = max(np.abs(arrows.vectors_m).max() for arrows in geometry.thrust.values())
    extent = max(np.ptp(np.concatenate(list(geometry.positions_m.values())), axis=0))
    assert np.isclose(longest, 0.1 * extent)


def test_observed_tracks_drop_missing_steps():
    observation = Observation.model_validate(observation_of(paper_scenario(), missing_steps=(3, 7)))
    times, positions = observed_tracks(observation)["r1"]
    assert len(times) == len(positions) == len(observation.times_s) - 2 and 3 * 5.0 not in times


def test_3d_keep_out_cylinders_span_every_robots_z_plus_a_radius_each_side():
    geometry = scene_geometry(core.solve(example("3d_2robot")))
    z = np.concatenate([positions[:, 2] for positions in geometry.positions_m.values()])
    for plane in geometry.hyperplanes:
        assert np.isclose(plane.koz_length_m, np.ptp(z) + 2 * plane.koz_radius_m)
    assert all(plane.koz_length_m == 0.0 for plane in scene_geometry(core.solve(paper_scenario())).hyperplanes)
