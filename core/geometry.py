"""What a recording draws, in plain arrays: keep-out zones, rotating hyperplanes, thrust arrows.

The rotating hyperplane of couple (ego, obstacle) at step k has the unit normal
``n_k = [cos(alpha + omega * t_k), sin(alpha + omega * t_k)]`` with ``t_k = k * dt``; the ego must keep
``n_k . (p_ego - p_obstacle) >= rho``. Its boundary line touches the keep-out circle of radius rho at
``p_obstacle + rho * n_k`` and runs along ``[-sin, cos]``; it is drawn as a segment of that line.
In 3D the constraint is planar (on x, y only), so the keep-out zone is a vertical cylinder and the
hyperplane a vertical plane through that line.

Also here, for the panels beside the scene: each couple's margin ``n_k . (p_ego - p_obstacle) - rho`` per
step, each robot's distance to its goal and its thrust against the per-axis limit (``|u_k|_inf``), and
the frame a view looks at (bounds padded around everything drawn, a 1-2-5 grid).

The normals are not ``core.forward.acceptance.hyperplane_normals``: that needs a ``GameShape`` and ``GameParameters``
built from a Scenario, takes alpha from the initial states, and for a learn job the scenario holds the
initial guess, not the learned rotation rate. A result carries its own alpha and omega; they are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import Observation, Scenario, SolveResult

# Half-length of a drawn hyperplane segment, in keep-out radii.
SEGMENT_HALF_LENGTH_RADII = 2.0
# The longest thrust arrow is drawn this fraction of the scene's extent.
THRUST_ARROW_FRACTION = 0.1
# A view's bounds reach this fraction of the scene's larger side beyond every start, goal, path and zone.
FRAME_PADDING_FRACTION = 0.08
# The grid spacing is the 1-2-5 step that puts at most this many lines across the scene's larger side.
MOST_GRID_LINES = 10
# Goals are drawn as squares of this half-size, in fractions of the scene's larger side.
MARKER_FRACTION = 0.012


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
    # (K+1,): n_k . (p_ego - p_obstacle) - rho on x, y; the model constrains k = 1..K, k = 0 is only drawn.
    margins_m: np.ndarray | None = None
    # 3D: (K+1, 4, 3) corners of the vertical plane through the segment, over the cylinder's height; else None.
    plane_corners_m: np.ndarray | None = None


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
                          positions[plane.obstacle], z_span, positions.get(plane.ego))
              for plane in result.hyperplanes if plane.obstacle in positions]
    return SceneGeometry(dims=dims, times_s=times, positions_m=positions, thrust=thrust, hyperplanes=planes)


def _hyperplane(ego: str, obstacle: str, alpha: float, omega: float, rho: float, times: np.ndarray,
                centres: np.ndarray, z_span: float | None, ego_positions: np.ndarray | None = None) -> HyperplaneGeometry:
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
    margins = None if ego_positions is None else np.sum(normals * (ego_positions[:, :2] - centres[:, :2]), axis=1) - rho
    corners = None
    if z_span is not None:  # the cylinder's height, centred on the obstacle: bottom edge, then top edge reversed
        low, high = ends.copy(), ends.copy()
        low[..., 2] -= length / 2
        high[..., 2] += length / 2
        corners = np.concatenate([low, high[:, ::-1]], axis=1)
    return HyperplaneGeometry(ego=ego, obstacle=obstacle, koz_radius_m=rho, koz_length_m=length, centres_m=centres,
                              normals=normals, tangent_points_m=tangent, segments_m=ends, margins_m=margins,
                              plane_corners_m=corners)


def goal_distances_m(result: SolveResult, scenario: Scenario) -> dict[str, np.ndarray]:
    """Robot id -> (K+1,) distance from its position at each step to its goal (all dims), in m."""
    goals = {robot.id: np.asarray(robot.goal_m, dtype=float) for robot in scenario.robots}
    return {robot.id: np.linalg.norm(np.asarray(robot.positions_m, dtype=float) - goals[robot.id], axis=1)
            for robot in result.robots}


def thrust_levels_n(result: SolveResult) -> dict[str, np.ndarray]:
    """Robot id -> (K,) |u_k|_inf, in N: the measure the per-axis limit max_thrust_n bounds."""
    return {robot.id: np.abs(np.asarray(robot.thrust_n, dtype=float).reshape(len(robot.thrust_n), -1)).max(axis=1, initial=0.0)
            for robot in result.robots}


@dataclass(frozen=True)
class SceneFrame:
    """What a view of the scene shows: padded bounds, the grid and its labelled ticks."""
    lower_m: np.ndarray  # (dims,)
    upper_m: np.ndarray  # (dims,)
    grid_spacing_m: float
    ticks_m: tuple[np.ndarray, ...]  # per axis, the multiples of the spacing within the bounds
    marker_half_size_m: float

    @property
    def side_m(self) -> float:
        return float(np.max(self.upper_m - self.lower_m))

    @property
    def centre_m(self) -> np.ndarray:
        return (self.lower_m + self.upper_m) / 2

    def grid_lines_m(self) -> np.ndarray:
        """(L, 2, 2) x-y segments: one line across the bounds at every tick of x, then of y."""
        (x_lo, y_lo), (x_hi, y_hi) = self.lower_m[:2], self.upper_m[:2]
        vertical = [[[x, y_lo], [x, y_hi]] for x in self.ticks_m[0]]
        horizontal = [[[x_lo, y], [x_hi, y]] for y in self.ticks_m[1]]
        return np.asarray(vertical + horizontal, dtype=float).reshape(-1, 2, 2)

    def eye_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(eye position, look target) of a 3D view that sees the whole box obliquely, from the -y, +z side."""
        diagonal = float(np.linalg.norm(self.upper_m - self.lower_m))
        direction = np.array([0.35, -0.8, 0.5])
        return self.centre_m + 0.95 * diagonal * direction / np.linalg.norm(direction), self.centre_m


def scene_frame(scenario: Scenario, result: SolveResult | None = None) -> SceneFrame:
    """Bounds around every start and goal, every planned position and every keep-out zone, padded."""
    points = [np.asarray([r.position_m for r in scenario.robots] + [r.goal_m for r in scenario.robots], dtype=float)]
    radius: dict[str, float] = {}  # obstacle -> its largest keep-out radius; the zone's rim reaches that far in x, y
    for plane in (result.hyperplanes if result is not None and result.hyperplanes else scenario.hyperplanes):
        radius[plane.obstacle] = max(radius.get(plane.obstacle, 0.0), plane.koz_radius_m)
    tracks = {robot.id: np.asarray(robot.positions_m, dtype=float) for robot in (result.robots if result is not None else [])}
    starts = {robot.id: np.asarray([robot.position_m], dtype=float) for robot in scenario.robots}
    for robot_id, rho in radius.items():
        centres = tracks.get(robot_id, starts.get(robot_id))
        if centres is None:
            continue
        for corner in ([-rho, -rho], [rho, rho]):
            rim = centres.copy()
            rim[:, :2] += corner
            points.append(rim)
    points.extend(tracks.values())
    every = np.concatenate(points)
    lower, upper = every.min(axis=0), every.max(axis=0)
    side = float(np.max(upper - lower)) or 1.0
    lower, upper = lower - FRAME_PADDING_FRACTION * side, upper + FRAME_PADDING_FRACTION * side
    spacing = _grid_spacing(float(np.max(upper - lower)))
    ticks = tuple(spacing * np.arange(np.ceil(lo / spacing), np.floor(hi / spacing) + 1) for lo, hi in zip(lower, upper, strict=True))
    return SceneFrame(lower_m=lower, upper_m=upper, grid_spacing_m=spacing, ticks_m=ticks,
                      marker_half_size_m=MARKER_FRACTION * side)


def _grid_spacing(side_m: float) -> float:
    """The smallest of 1, 2, 5 times a power of ten that puts at most MOST_GRID_LINES lines across side_m."""
    decade = 10.0 ** np.floor(np.log10(side_m / MOST_GRID_LINES))
    return next(step * decade for step in (1.0, 2.0, 5.0, 10.0) if side_m / (step * decade) <= MOST_GRID_LINES)


def observed_tracks(observation: Observation) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Robot id -> (times (M,), positions (M, dims)) over the observed steps only (missing rows dropped)."""
    tracks = {}
    times = np.asarray(observation.times_s, dtype=float)
    for robot in observation.robots:
        present = [k for k, row in enumerate(robot.positions_m) if row is not None]
        tracks[robot.id] = (times[present], np.asarray([robot.positions_m[k] for k in present], dtype=float))
    return tracks
