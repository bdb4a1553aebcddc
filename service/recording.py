"""Rerun recordings of finished jobs: one ``RecordingStream`` per job, written to a file, then closed.

Run as ``python -m service.recording`` by service/recorder.py, one short-lived process per recording,
with the job as JSON on standard input.

What a person sees (the file's default blueprint): the scene in the Hill frame, beside it a summary
(the verdict, goal misses, a legend) and three plots on the ``time`` timeline (seconds): each couple's
margin to its hyperplane, each robot's thrust against its limit, each robot's distance to its goal.
A 2D scene is drawn x (radial) to the right and y (along-track) up: Rerun's 2D space has y down, so
``world`` carries a y-flip and the stored positions stay the model's. A 3D scene is seen obliquely,
z (cross-track) up, over a grid in the orbit plane z = 0.

Entity paths::

    world                               2D: the y-up flip; 3D: z-up view coordinates (static)
    world/frame/grid|ticks|axes         grid lines, tick labels in m, axis names (3D: a labelled x-y-z triad)
    world/robots/<id>                   position per step, labelled with the robot's id
    world/paths/<id>, world/starts/<id>, world/goals/<id>   static
    world/thrust/<id>                   the thrust u_k per step, as an arrow labelled with |u_k|_inf in N
    world/koz/<obstacle>                one keep-out zone per obstacle robot (circle; cylinder in 3D)
    world/hyperplanes/<ego>-<obstacle>  the couple's rotating boundary per step, in the ego's colour, faded
                                        where the row is slack, bold where it binds, red where violated
                                        (3D: a translucent vertical plane with its outline)
    world/binding/<ego>-<obstacle>      static: the ego at the steps where the row binds
    world/violations/<ego>-<obstacle>   static: the ego at the steps where the row is violated (infeasible)
    world/observed/<id>, world/learned/<id>   learn only: noisy observation against the learned fit, static
    plots/margin/<ego>-<obstacle>       n_k.(p_ego - p_obstacle) - rho in m, k = 1..K; plots/margin/zero
    plots/thrust/<id>, plots/thrust/limit/<N>   |u_k|_inf in N, and each distinct max_thrust_n
    plots/goal_distance/<id>            |p_k - goal| in m
    plots/loss                          learn only: loss on the ``iteration`` timeline
    summary                             markdown, static

An infeasible result without a plan is drawn with its least-violating plan (``core.solve(soft=True)``),
so the recording shows where the conflict is. All geometry comes from ``core.geometry``; this module
only logs it.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

import core
from core.geometry import SceneFrame, SceneGeometry, goal_distances_m, observed_tracks, scene_frame, scene_geometry, thrust_levels_n
from schemas import Demonstration, Diagnostics, LearnRequest, LearnResult, Scenario, SolveResult
from service.recorder import PARTIAL_SUFFIX

APPLICATION_ID = "keepout"
TIMELINE = "time"
# Robots' colours (tab10 without its red, which is kept for violations).
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (188, 189, 34), (23, 190, 207), (127, 127, 127), (57, 59, 121)]
_VIOLATION = (220, 20, 20)
_THRUST = (40, 40, 40)
_GRID = (225, 225, 225)
_TEXT = (90, 90, 90)
_OBSERVED = (150, 150, 150)
_BACKGROUND = (255, 255, 255)
_AXIS_COLOURS = [(200, 40, 40), (40, 150, 40), (40, 80, 200)]
_AXIS_NAMES = ["x radial", "y along-track", "z cross-track"]
# How much of a colour is kept when faded onto the white background (a slack hyperplane, a start, a zone):
# Rerun draws lines opaque, so fading is a blend, not an alpha. Alpha of a 3D plane and cylinder.
_FADED, _START, _ZONE = 0.4, 0.45, 0.8
_PLANE_ALPHA, _CYLINDER_ALPHA = 70, 40
# A 2D view shows this fraction of the scene's side beyond the frame; legends list at most this many series.
_VIEW_MARGIN, _MOST_LEGEND_ENTRIES = 0.06, 8
_THIN, _LINE, _BOLD = -0.6, -1.2, -2.5
# Draw order in 2D, back to front.
_ORDER = {"grid": 0.0, "zone": 1.0, "plane": 2.0, "path": 3.0, "observed": 3.5, "mark": 4.0, "thrust": 5.0, "robot": 6.0}


def write_solve_recording(path: Path, job_id: str, scenario: Scenario, result: SolveResult) -> None:
    drawn, note = result, ""
    if result.status == "infeasible" and not result.robots:
        soft = core.solve(scenario, soft=True)
        if soft.robots:
            drawn, note = soft, "The scene shows the least-violating plan (what `?soft=true` returns); violated rows in red."
    frame = scene_frame(scenario, drawn if drawn.robots else None)
    with _recording(path, job_id, _blueprint(scenario, drawn, frame, learn=False)) as rec:
        _log_scene(rec, scenario, drawn, frame)
        _log_panels(rec, scenario, drawn)
        _log_summary(rec, scenario, drawn, frame, headline=f"{result.status}: {drawn.message}", note=note)


def write_learn_recording(path: Path, job_id: str, request: LearnRequest, result: LearnResult) -> None:
    demonstrations = request.all_demonstrations()
    scenario = demonstrations[0].scenario
    trajectory = result.trajectory or SolveResult(status="failed", message=result.message,
                                                  diagnostics=Diagnostics(solver=None, solve_ms=0.0))
    frame = scene_frame(scenario, trajectory if trajectory.robots else None)
    with _recording(path, job_id, _blueprint(scenario, trajectory, frame, learn=True)) as rec:
        _log_scene(rec, scenario, trajectory, frame)
        _log_panels(rec, scenario, trajectory)
        _log_learning(rec, demonstrations, trajectory, result)
        learned = [f"{p.ego}→{p.obstacle}: ω {p.rotation_rate_rad_s:.5g} rad/s{_interval(p.rotation_rate_ci95)}, "
                   f"ρ {p.koz_radius_m:.4g} m{_interval(p.koz_radius_ci95)}" for p in result.hyperplanes]
        fit = f"fit RMS {result.fit_rms_m:.3g} m over the observed steps" if result.fit_rms_m is not None else ""
        _log_summary(rec, scenario, trajectory, frame, headline=f"learn {result.status}: {result.message}",
                     note="\n".join(["**Learned** (95% intervals):", "", *(f"- {line}" for line in learned), "", fit, "",
                                     "Grey dots: the observation; the scene is the equilibrium with the learned values."]))


class _recording:
    """Log into ``<path>.partial``; rename to ``path`` only once flushed and closed, so a served file is whole.

    A kill mid-write leaves the partial file; the worker pool sweeps those.
    """

    def __init__(self, path: Path, job_id: str, blueprint: rrb.Blueprint) -> None:
        self.path, self.partial = path, path.with_name(path.name + PARTIAL_SUFFIX)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=job_id, send_properties=False)
        self.rec.save(self.partial, default_blueprint=blueprint)

    def __enter__(self) -> rr.RecordingStream:
        return self.rec

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if kind is None:
            os.replace(self.partial, self.path)
        else:
            self.partial.unlink(missing_ok=True)


def _blueprint(scenario: Scenario, result: SolveResult, frame: SceneFrame, *, learn: bool) -> rrb.Blueprint:
    """The scene on the left, framed on ``frame``; the summary and the plots stacked on the right."""
    if scenario.dims == 3:
        eye, target = frame.eye_m()
        scene: Any = rrb.Spatial3DView(
            origin="world", background=_BACKGROUND,
            name=f"Hill frame (m): x radial, y along-track, z cross-track up; grid {frame.grid_spacing_m:g} m in the orbit plane",
            line_grid=rrb.LineGrid3D(visible=True, spacing=frame.grid_spacing_m, plane=rr.components.Plane3D([0.0, 0.0, 1.0], 0.0),
                                     color=[200, 200, 200, 255]),
            eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=eye.tolist(), look_target=target.tolist(),
                                           eye_up=[0.0, 0.0, 1.0]))
    else:
        # The view's space is the root's, where y is flipped: its y range is the negated scene range.
        # A margin beyond the frame keeps the tick labels on the frame's edges inside the view.
        (x_lo, y_lo), (x_hi, y_hi) = (frame.lower_m - _VIEW_MARGIN * frame.side_m).tolist(), (frame.upper_m + _VIEW_MARGIN * frame.side_m).tolist()
        scene = rrb.Spatial2DView(
            origin="/", contents="/world/**", background=_BACKGROUND,
            name=f"Hill frame (m): x radial → (away from Earth), y along-track ↑; grid {frame.grid_spacing_m:g} m",
            visual_bounds=rrb.VisualBounds2D(x_range=[x_lo, x_hi], y_range=[-y_hi, -y_lo]))
    # The plots show the whole horizon, not a window that follows the time cursor.
    horizon = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                                    end=rrb.TimeRangeBoundary.absolute(seconds=scenario.steps * scenario.dt_s)))
    most_thrust = max(robot.max_thrust_n for robot in scenario.robots)
    # From zero, so that a miss reads as a distance; a plan can move away from its goal before closing in.
    distances = goal_distances_m(result, scenario).values() if result.robots else []
    farthest_m = max((float(d.max()) for d in distances), default=1.0) or 1.0
    side: list[Any] = [
        rrb.TextDocumentView(origin="summary", name="Summary"),
        rrb.TimeSeriesView(origin="plots/margin", name="Margin to each hyperplane (m), 0 = binding", axis_x=horizon,
                           plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=len(scenario.hyperplanes) <= _MOST_LEGEND_ENTRIES)),
        rrb.TimeSeriesView(origin="plots/thrust", name="Thrust |u|∞ (N) against the limit", axis_x=horizon,
                           axis_y=rrb.ScalarAxis(range=(0.0, 1.15 * most_thrust)), plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftBottom)),
        rrb.TimeSeriesView(origin="plots/goal_distance", name="Distance to goal (m)", axis_x=horizon,
                           axis_y=rrb.ScalarAxis(range=(0.0, 1.05 * farthest_m)), plot_legend=rrb.PlotLegend(rrb.Corner2D.RightTop)),
    ]
    if learn:
        side.append(rrb.BarChartView(origin="plots/loss", name="Learning loss (m²) per iteration"))
    return rrb.Blueprint(rrb.Horizontal(scene, rrb.Vertical(*side, row_shares=[3] + [2] * (len(side) - 1)), column_shares=[3, 2]),
                         collapse_panels=True)


def _colour(index: int, alpha: int = 255) -> tuple[int, int, int, int]:
    return (*_PALETTE[index % len(_PALETTE)], alpha)


def _faded(index: int, kept: float) -> tuple[int, int, int, int]:
    """The robot's colour blended onto the white background, keeping ``kept`` of it."""
    red, green, blue = _PALETTE[index % len(_PALETTE)]
    return (round(255 - kept * (255 - red)), round(255 - kept * (255 - green)), round(255 - kept * (255 - blue)), 255)


def _log_scene(rec: rr.RecordingStream, scenario: Scenario, result: SolveResult, frame: SceneFrame) -> None:
    """Everything under ``world``: the frame, robots, paths, goals, thrust, zones and hyperplanes."""
    three_d = scenario.dims == 3
    points, strips, arrows = (rr.Points3D, rr.LineStrips3D, rr.Arrows3D) if three_d else (rr.Points2D, rr.LineStrips2D, rr.Arrows2D)
    order: dict[str, Any] = {} if three_d else {key: {"draw_order": value} for key, value in _ORDER.items()}
    colours = {robot.id: index for index, robot in enumerate(scenario.robots)}

    if three_d:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        length = 2 * frame.grid_spacing_m
        rec.log("world/frame/axes", rr.Arrows3D(vectors=[[length, 0, 0], [0, length, 0], [0, 0, length]], origins=[[0, 0, 0]] * 3,
                                                colors=_AXIS_COLOURS, labels=[f"{name} (m)" for name in _AXIS_NAMES],
                                                radii=[_LINE]), static=True)
        z = frame.lower_m[2]
        ticks = [[x, frame.lower_m[1], z] for x in frame.ticks_m[0]] + [[frame.lower_m[0], y, z] for y in frame.ticks_m[1]]
        labels = [f"x {x:g}" for x in frame.ticks_m[0]] + [f"y {y:g}" for y in frame.ticks_m[1]]
        rec.log("world/frame/ticks", rr.Points3D(ticks, labels=labels, colors=[_TEXT], radii=[-1.5]), static=True)
    else:
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("world/frame/grid", rr.LineStrips2D(frame.grid_lines_m(), colors=[_GRID], radii=[_THIN], **order["grid"]), static=True)
        (x_lo, y_lo), y_hi = frame.lower_m.tolist(), float(frame.upper_m[1])
        ticks = [[x, y_lo] for x in frame.ticks_m[0]] + [[x_lo, y] for y in frame.ticks_m[1]]
        labels = [f"{x:g}" for x in frame.ticks_m[0]] + [f"{y:g}" for y in frame.ticks_m[1]]
        rec.log("world/frame/ticks", rr.Points2D(ticks, labels=labels, colors=[_TEXT], radii=[-1.5], **order["grid"]), static=True)
        # x's name on the bottom edge halfway between two middle ticks, y's under the top edge: clear of the tick labels.
        x_ticks = frame.ticks_m[0].tolist()
        half = frame.grid_spacing_m / 2
        rec.log("world/frame/axes", rr.Points2D(
            [[x_ticks[len(x_ticks) // 2] + half, y_lo], [x_lo + frame.grid_spacing_m, y_hi]], colors=[_TEXT], radii=[-0.5],
            labels=["x radial (m) →", "y along-track (m) ↑"], **order["grid"]), static=True)

    for robot in scenario.robots:
        colour = _colour(colours[robot.id])
        if three_d:
            goal: Any = rr.Boxes3D(centers=[robot.goal_m], half_sizes=[[frame.marker_half_size_m] * 3], colors=[colour], radii=[_LINE])
        else:
            goal = rr.Boxes2D(centers=[robot.goal_m], half_sizes=[[frame.marker_half_size_m] * 2], colors=[colour], radii=[_LINE],
                              **order["mark"])
        rec.log(f"world/goals/{robot.id}", goal, static=True)
        rec.log(f"world/starts/{robot.id}", points([robot.position_m], colors=[_faded(colours[robot.id], _START)], radii=[-3.0],
                                                   **order.get("mark", {})), static=True)
    if not result.robots:
        # No plan at all: the starts show where the robots are, each obstacle's zone around its start.
        for robot in scenario.robots:
            rec.log(f"world/robots/{robot.id}", points([robot.position_m], colors=[_colour(colours[robot.id])], labels=[robot.id],
                                                       radii=[-5.0], **order.get("robot", {})), static=True)
        starts = {robot.id: robot.position_m for robot in scenario.robots}
        radii: dict[str, set[float]] = {}
        for couple in scenario.hyperplanes:
            radii.setdefault(couple.obstacle, set()).add(couple.koz_radius_m)
        for obstacle, rhos in radii.items():
            if three_d:
                height = float(frame.upper_m[2] - frame.lower_m[2])
                zone: Any = rr.Cylinders3D(centers=[starts[obstacle]] * len(rhos), radii=sorted(rhos), lengths=[height] * len(rhos),
                                           colors=[_colour(colours[obstacle], _CYLINDER_ALPHA)], line_radii=[_THIN],
                                           fill_mode=rr.components.FillMode.TransparentFillMajorWireframe)
            else:
                zone = rr.Ellipses2D(centers=[starts[obstacle]] * len(rhos), half_sizes=[[rho, rho] for rho in sorted(rhos)],
                                     colors=[_faded(colours[obstacle], _ZONE)], line_radii=[_LINE], **order["zone"])
            rec.log(f"world/koz/{obstacle}", zone, static=True)
        return

    geometry = scene_geometry(result)
    times = geometry.times_s
    time = [rr.TimeColumn(TIMELINE, duration=times)]
    thrust_time = [rr.TimeColumn(TIMELINE, duration=times[:-1])]
    levels = thrust_levels_n(result)
    for robot_id, positions in geometry.positions_m.items():
        colour = _colour(colours[robot_id])
        rec.log(f"world/robots/{robot_id}", points.from_fields(colors=[colour], labels=[robot_id], radii=[-5.0], **order.get("robot", {})),
                static=True)
        rec.send_columns(f"world/robots/{robot_id}", indexes=time, columns=points.columns(positions=positions))
        rec.log(f"world/paths/{robot_id}", strips([positions], colors=[colour], radii=[_LINE], **order.get("path", {})), static=True)
        rec.log(f"world/thrust/{robot_id}", arrows.from_fields(colors=[_THRUST], radii=[_LINE]), static=True)
        rec.send_columns(f"world/thrust/{robot_id}", indexes=thrust_time, columns=arrows.columns(
            origins=geometry.thrust[robot_id].origins_m, vectors=geometry.thrust[robot_id].vectors_m,
            labels=[f"{level:.2g} N" for level in levels[robot_id].tolist()]))
    _log_zones(rec, geometry, colours, time, order)
    _log_hyperplanes(rec, result, geometry, colours, time, order)


def _log_zones(rec: rr.RecordingStream, geometry: SceneGeometry, colours: dict[str, int], time: list[rr.TimeColumn],
               order: dict[str, Any]) -> None:
    """One zone per obstacle robot, in its colour; couples around one obstacle with different radii draw one ring each."""
    radii: dict[str, list[Any]] = {}
    for plane in geometry.hyperplanes:
        group = radii.setdefault(plane.obstacle, [])
        if all(abs(other.koz_radius_m - plane.koz_radius_m) > 1e-9 for other in group):
            group.append(plane)
    for obstacle, planes in radii.items():
        colour = _faded(colours[obstacle], _ZONE)
        centres = planes[0].centres_m
        if geometry.dims == 3:
            rec.log(f"world/koz/{obstacle}", rr.Cylinders3D.from_fields(
                radii=[p.koz_radius_m for p in planes], lengths=[p.koz_length_m for p in planes], colors=[_colour(colours[obstacle], _CYLINDER_ALPHA)],
                fill_mode=rr.components.FillMode.TransparentFillMajorWireframe, line_radii=[_THIN]), static=True)
            rec.send_columns(f"world/koz/{obstacle}", indexes=time,
                             columns=rr.Cylinders3D.columns(centers=[row for row in centres.tolist() for _ in planes]).partition([len(planes)] * len(centres)))
        else:
            rec.log(f"world/koz/{obstacle}", rr.Ellipses2D.from_fields(
                half_sizes=[[p.koz_radius_m, p.koz_radius_m] for p in planes], colors=[colour], line_radii=[_LINE], **order["zone"]), static=True)
            rec.send_columns(f"world/koz/{obstacle}", indexes=time,
                             columns=rr.Ellipses2D.columns(centers=[row for row in centres.tolist() for _ in planes]).partition([len(planes)] * len(centres)))


def _log_hyperplanes(rec: rr.RecordingStream, result: SolveResult, geometry: SceneGeometry, colours: dict[str, int],
                     time: list[rr.TimeColumn], order: dict[str, Any]) -> None:
    """Each couple's boundary in its ego's colour: faded while slack, bold where it binds, red where violated."""
    three_d = geometry.dims == 3
    points, strips = (rr.Points3D, rr.LineStrips3D) if three_d else (rr.Points2D, rr.LineStrips2D)
    reports = {(p.ego, p.obstacle): p for p in result.hyperplanes}
    violated: dict[tuple[str, str], dict[int, float]] = {}
    for violation in result.violations:
        violated.setdefault((violation.ego, violation.obstacle), {})[violation.step] = violation.violation_m
    for plane in geometry.hyperplanes:
        couple, key = f"{plane.ego}-{plane.obstacle}", (plane.ego, plane.obstacle)
        bad = violated.get(key, {})
        binding = set(reports[key].active_steps) - set(bad)
        ego = colours[plane.ego]
        steps = range(len(geometry.times_s))
        line_colours = [(*_VIOLATION, 255) if k in bad else _colour(ego) if k in binding else _faded(ego, _FADED) for k in steps]
        widths = [_BOLD if k in bad or k in binding else _LINE for k in steps]
        path = f"world/hyperplanes/{couple}"
        if three_d and plane.plane_corners_m is not None:
            corners = plane.plane_corners_m
            rec.log(path, rr.Mesh3D.from_fields(triangle_indices=[[0, 1, 2], [0, 2, 3]],
                                                face_rendering=rr.components.MeshFaceRendering.DoubleSided), static=True)
            fills = [(*_VIOLATION, _PLANE_ALPHA) if k in bad else _colour(ego, _PLANE_ALPHA if k in binding else _PLANE_ALPHA // 2)
                     for k in steps]
            rec.send_columns(path, indexes=time, columns=[
                *rr.Mesh3D.columns(vertex_positions=corners.reshape(-1, 3)).partition([4] * len(corners)),
                *rr.Mesh3D.columns(albedo_factor=fills)])
            outline = [[*c, c[0]] for c in corners.tolist()]
            rec.send_columns(path, indexes=time, columns=strips.columns(strips=outline, colors=line_colours, radii=widths))
        else:
            rec.log(path, strips.from_fields(**order.get("plane", {})), static=True)
            rec.send_columns(path, indexes=time, columns=strips.columns(strips=plane.segments_m, colors=line_colours, radii=widths))
        ego_positions = geometry.positions_m[plane.ego].tolist()
        if binding:
            rec.log(f"world/binding/{couple}", points([ego_positions[k] for k in sorted(binding)], colors=[_colour(ego)], radii=[-4.0],
                                                     **order.get("mark", {})), static=True)
        if bad:
            worst = max(bad, key=lambda k: bad[k])
            rec.log(f"world/violations/{couple}", points(
                [ego_positions[k] for k in sorted(bad)], colors=[_VIOLATION], radii=[-4.5],
                labels=[f"{plane.ego} {bad[k]:.3g} m inside ({plane.obstacle}, k={k})" if k == worst else "" for k in sorted(bad)],
                **order.get("mark", {})), static=True)


def _log_panels(rec: rr.RecordingStream, scenario: Scenario, result: SolveResult) -> None:
    """The plots beside the scene, on the scene's timeline: margins, thrust against its limit, goal distances."""
    if not result.robots:
        return
    geometry = scene_geometry(result)
    times = geometry.times_s
    colours = {robot.id: index for index, robot in enumerate(scenario.robots)}
    constrained = [rr.TimeColumn(TIMELINE, duration=times[1:])]  # the rows hold at k = 1..K
    for plane in geometry.hyperplanes:
        assert plane.margins_m is not None  # every result with a plan has the ego's trajectory
        couple = f"{plane.ego}-{plane.obstacle}"
        rec.log(f"plots/margin/{couple}", rr.SeriesLines(names=f"{plane.ego}→{plane.obstacle} (ρ {plane.koz_radius_m:.3g} m)",
                                                          colors=[_colour(colours[plane.ego])], widths=[1.5]), static=True)
        rec.send_columns(f"plots/margin/{couple}", indexes=constrained, columns=rr.Scalars.columns(scalars=plane.margins_m[1:]))
    if geometry.hyperplanes:
        rec.log("plots/margin/zero", rr.SeriesLines(names="0 m: binding", colors=[_VIOLATION], widths=[1.0]), static=True)
        rec.send_columns("plots/margin/zero", indexes=constrained, columns=rr.Scalars.columns(scalars=[0.0] * (len(times) - 1)))

    steps = [rr.TimeColumn(TIMELINE, duration=times[:-1])]
    for robot_id, level in thrust_levels_n(result).items():
        rec.log(f"plots/thrust/{robot_id}", rr.SeriesLines(names=robot_id, colors=[_colour(colours[robot_id])], widths=[1.5],
                                                           interpolation_mode=rr.components.InterpolationMode.StepAfter), static=True)
        rec.send_columns(f"plots/thrust/{robot_id}", indexes=steps, columns=rr.Scalars.columns(scalars=level))
    limits: dict[float, list[str]] = {}
    for robot in scenario.robots:
        limits.setdefault(robot.max_thrust_n, []).append(robot.id)
    for limit, ids in limits.items():
        path = f"plots/thrust/limit/{limit:g}N"
        rec.log(path, rr.SeriesLines(names=f"limit {limit:g} N ({', '.join(ids) if len(limits) > 1 else 'all'})",
                                     colors=[_VIOLATION], widths=[1.0]), static=True)
        rec.send_columns(path, indexes=steps, columns=rr.Scalars.columns(scalars=[limit] * (len(times) - 1)))

    every = [rr.TimeColumn(TIMELINE, duration=times)]
    for robot_id, distance in goal_distances_m(result, scenario).items():
        rec.log(f"plots/goal_distance/{robot_id}", rr.SeriesLines(names=robot_id, colors=[_colour(colours[robot_id])], widths=[1.5]),
                static=True)
        rec.send_columns(f"plots/goal_distance/{robot_id}", indexes=every, columns=rr.Scalars.columns(scalars=distance))


def _log_summary(rec: rr.RecordingStream, scenario: Scenario, result: SolveResult, frame: SceneFrame, *, headline: str,
                 note: str = "") -> None:
    """The verdict first, then the goals robot by robot, then a legend of the scene."""
    lines = [f"**{headline}**"]
    if note:
        lines += ["", note]
    if result.robots:
        # The verdict with its tolerance and cause is core's, in the message above (core.forward.diagnosis,
        # not imported here: it loads the compiled solver's modules, a third of a second per recording).
        farthest = max(result.robots, key=lambda r: r.goal_miss_m or 0.0)
        verdict = f"**Farthest from its goal at the end: {farthest.id}, {farthest.goal_miss_m or 0.0:.3g} m.**"
        limits = {robot.id: robot.max_thrust_n for robot in scenario.robots}
        peaks = {robot_id: float(level.max(initial=0.0)) for robot_id, level in thrust_levels_n(result).items()}
        lines += ["", verdict, "", "| robot | goal miss (m) | peak thrust / limit (N) |", "|---|---|---|"]
        lines += [f"| {r.id} | {r.goal_miss_m:.3g} | {peaks[r.id]:.2g} / {limits[r.id]:g} |" for r in result.robots
                  if r.goal_miss_m is not None]
    lines += ["", "**Legend.** Dot: a robot now, labelled; faint dot: its start; square: its goal; line: its path. "
              "Dark arrow: the thrust u_k at this step, labelled |u_k|∞ in N (drawn to one scale). "
              "Ring: the keep-out zone around an obstacle robot, in its colour. "
              "Straight line (3D: translucent plane) in the ego's colour: that couple's rotating hyperplane, "
              "faint while slack, bold at the steps it binds (also marked on the ego's path); red: violated.",
              "", f"Grid {frame.grid_spacing_m:g} m. Hill frame: x radial (away from Earth), y along-track"
              + (", z cross-track." if scenario.dims == 3 else ".")]
    rec.log("summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)


def _interval(bounds: Sequence[float] | None) -> str:
    return f" [{bounds[0]:.4g}, {bounds[1]:.4g}]" if bounds else ""


def _log_learning(rec: rr.RecordingStream, demonstrations: list[Demonstration], trajectory: SolveResult, result: LearnResult) -> None:
    dims = demonstrations[0].scenario.dims
    points, strips = (rr.Points3D, rr.LineStrips3D) if dims == 3 else (rr.Points2D, rr.LineStrips2D)
    order: dict[str, Any] = {} if dims == 3 else {"draw_order": _ORDER["observed"]}
    several = len(demonstrations) > 1
    for number, demonstration in enumerate(demonstrations):
        prefix = f"world/observed/{number}" if several else "world/observed"
        for robot_id, (_, positions) in observed_tracks(demonstration.observation).items():
            rec.log(f"{prefix}/{robot_id}", points(positions, colors=[_OBSERVED], radii=[-2.0], **order), static=True)
    for robot in trajectory.robots:
        rec.log(f"world/learned/{robot.id}", strips([robot.positions_m], colors=[_OBSERVED], radii=[_THIN], **order), static=True)
    if result.loss_history:
        # On its own timeline for the time panel, and as static bars, which show whichever timeline is selected.
        rec.send_columns("plots/loss", indexes=[rr.TimeColumn("iteration", sequence=range(len(result.loss_history)))],
                         columns=rr.Scalars.columns(scalars=result.loss_history))
        rec.log("plots/loss", rr.SeriesLines(names="loss"), static=True)
        rec.log("plots/loss", rr.BarChart(result.loss_history, color=_PALETTE[0]), static=True)


def main() -> int:
    """Render one job's recording: {"job_id", "kind", "request", "result", "path"} on standard input."""
    job = json.loads(sys.stdin.read())
    path = Path(job["path"])
    if job["kind"] == "solve":
        write_solve_recording(path, job["job_id"], Scenario.model_validate_json(job["request"]),
                              SolveResult.model_validate_json(job["result"]))
    else:
        write_learn_recording(path, job["job_id"], LearnRequest.model_validate_json(job["request"]),
                              LearnResult.model_validate_json(job["result"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
