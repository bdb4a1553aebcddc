"""What a recording draws, in plain arrays: keep-out zones, rotating hyperplanes, thrust arrows.

The rotating hyperplane of couple (ego, obstacle) at step k has the unit normal
``n_k = [cos(alpha + omega * t_k), sin(alpha + omega * t_k)]`` with ``t_k = k * dt``; the ego must keep
``n_k . (p_ego - p_obstacle) >= rho``. Its boundary line touches the keep-out circle of radius rho at
``p_obstacle + rho * n_k`` and runs along ``[-sin, cos]``; it is drawn as a segment of that line.
In 3D the constraint is planar (on x, y only), so the keep-out zone is a vertical cylinder.

The normals are not ``core.kkt.hyperplane_normals``: that needs a ``GameShape`` and ``GameParameters``
built from a Scenario, takes alpha from the initial states, and for a learn job the scenario holds the
initial guess, not the learned rotation rate. A result carries its own alpha and omega; they are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import Observation, SolveResult

# Half-length of a drawn hyperplane segment, in keep-out radii.
SEGMENT_HALF_LENGTH_RADII = 2.0
# The longest thrust arrow is drawn this fraction of the scene's extent.
THRUST_ARROW_FRACTION = 0.1


@dataclass(frozen=True)
class HyperplaneGeometry:
    ego: str
    obstacle: str
    koz_radius_m: float
    koz_length_m: float  # 3D: cylinder length, every robot's z range plus a radius each side; 0 in 2D
    centres_m: np.ndarray  # (K+1, dims): the obstacle, centre of the keep-out zone
    normals: np.ndarray  # (K+1, 2): n_k
    tangent_points_m: np.ndarray  # (K+1, dims): p_obstacle + rho * n_k (z of the obstacle in 3D)
    segments_m: np.ndarray  # (K+1, 2, dims): the two ends of the drawn boundary segment


@dataclass(frozen=True)
class ThrustArrows:
    origins_m: np.ndarray  # (K, dims): position at the step the thrust is applied
    vectors_m: np.ndarray  # (K, dims): thrust scaled so the longest arrow is THRUST_ARROW_FRACTION of the scene


@dataclass(frozen=True)
class SceneGeometry:
    dims: int
    times_s: np.ndarray  # (K+1,)
    positions_m: dict[str, np.ndarray]  # robot id -> (K+1, dims)
    thrust: dict[str, ThrustArrows]
    hyperplanes: list[HyperplaneGeometry]


def scene_geometry(result: SolveResult) -> SceneGeometry:
    """The drawable geometry of a result that carries trajectories (``result.robots`` non-empty)."""
    times = np.asarray(result.times_s, dtype=float)
    positions = {robot.id: np.asarray(robot.positions_m, dtype=float) for robot in result.robots}
    dims = next(iter(positions.values())).shape[1] if positions else 2
    everything = np.concatenate(list(positions.values())) if positions else np.zeros((1, dims))
    extent = float(np.max(np.ptp(everything, axis=0))) or 1.0
    largest = max((float(np.abs(robot.thrust_n).max(initial=0.0)) for robot in result.robots), default=0.0)
    scale = THRUST_ARROW_FRACTION * extent / largest if largest > 0 else 0.0
    thrust = {
        robot.id: ThrustArrows(origins_m=positions[robot.id][:-1], vectors_m=scale * np.asarray(robot.thrust_n, dtype=float).reshape(-1, dims))
        for robot in result.robots
    }
    z_span = float(np.ptp(everything[:, 2])) if dims == 3 else None
    planes = [_hyperplane(plane.ego, plane.obstacle, plane.alpha_rad, plane.rotation_rate_rad_s, plane.koz_radius_m, times,
                          positions[plane.obstacle], z_span)
              for plane in result.hyperplanes if plane.obstacle in positions]
    return SceneGeometry(dims=dims, times_s=times, positions_m=positions, thrust=thrust, hyperplanes=planes)


def _hyperplane(ego: str, obstacle: str, alpha: float, omega: float, rho: float, times: np.ndarray,
                centres: np.ndarray, z_span: float | None) -> HyperplaneGeometry:
    angle = alpha + omega * times
    normals = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    along = np.stack([-normals[:, 1], normals[:, 0]], axis=1)
    tangent = centres.copy()
    tangent[:, :2] = centres[:, :2] + rho * normals
    half = SEGMENT_HALF_LENGTH_RADII * rho
    ends = np.stack([tangent, tangent], axis=1)
    ends[:, 0, :2] -= half * along
    ends[:, 1, :2] += half * along
    length = 0.0 if z_span is None else z_span + 2 * rho
    return HyperplaneGeometry(ego=ego, obstacle=obstacle, koz_radius_m=rho, koz_length_m=length, centres_m=centres,
                              normals=normals, tangent_points_m=tangent, segments_m=ends)


def observed_tracks(observation: Observation) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Robot id -> (times (M,), positions (M, dims)) over the observed steps only (missing rows dropped)."""
    tracks = {}
    times = np.asarray(observation.times_s, dtype=float)
    for robot in observation.robots:
        present = [k for k, row in enumerate(robot.positions_m) if row is not None]
        tracks[robot.id] = (times[present], np.asarray([robot.positions_m[k] for k in present], dtype=float))
    return tracks
