"""Rerun recordings of finished jobs: one ``RecordingStream`` per job, written to a file, then closed.

Run as ``python -m service.recording`` by service/recorder.py, one short-lived process per recording,
with the job as JSON on standard input.

Entity paths::

    world/robots/<id>                   position on the ``time`` timeline (seconds)
    world/paths/<id>                    the whole trajectory, static
    world/goals/<id>                    static
    world/koz/<ego>-<obstacle>          keep-out zone following the obstacle (circle; cylinder in 3D)
    world/hyperplanes/<ego>-<obstacle>  the rotating hyperplane's boundary, tangent to the zone, per step
    world/thrust/<id>                   thrust arrows per step
    world/observed/<id>, world/learned/<id>   learn only: noisy observation against the learned fit, static
    plots/loss                          learn only: loss on the ``iteration`` timeline
    summary                             the result's message, static

All geometry comes from ``core.geometry``; this module only logs it.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from core.geometry import SceneGeometry, observed_tracks, scene_geometry
from schemas import Demonstration, Diagnostics, LearnRequest, LearnResult, Scenario, SolveResult
from service.recorder import PARTIAL_SUFFIX

APPLICATION_ID = "keepout"
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_KOZ_COLOUR = (214, 39, 40, 90)
_PLANE_COLOUR = (255, 200, 0)
_OBSERVED_COLOUR = (160, 160, 160)


def write_solve_recording(path: Path, job_id: str, scenario: Scenario, result: SolveResult) -> None:
    with _recording(path, job_id, _blueprint(scenario.dims, learn=False)) as rec:
        _log_scene(rec, scenario, result)


def write_learn_recording(path: Path, job_id: str, request: LearnRequest, result: LearnResult) -> None:
    demonstrations = request.all_demonstrations()
    scenario = demonstrations[0].scenario
    with _recording(path, job_id, _blueprint(scenario.dims, learn=True)) as rec:
        trajectory = result.trajectory or SolveResult(status="failed", message=result.message,
                                                      diagnostics=Diagnostics(solver=None, solve_ms=0.0))
        _log_scene(rec, scenario, trajectory, summary=result.message)
        _log_observations(rec, demonstrations, trajectory)
        if result.loss_history:
            rec.send_columns("plots/loss", indexes=[rr.TimeColumn("iteration", sequence=range(len(result.loss_history)))],
                             columns=rr.Scalars.columns(scalars=result.loss_history))
            rec.log("plots/loss", rr.SeriesLines(names="loss"), static=True)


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


def _blueprint(dims: int, *, learn: bool) -> rrb.Blueprint:
    scene = rrb.Spatial3DView(origin="world", name="Scene") if dims == 3 else rrb.Spatial2DView(origin="world", name="Scene")
    side: list[Any] = [rrb.TextDocumentView(origin="summary", name="Summary")]
    if learn:
        side.insert(0, rrb.TimeSeriesView(origin="plots", name="Loss"))
    return rrb.Blueprint(rrb.Horizontal(scene, rrb.Vertical(*side), column_shares=[3, 1]), collapse_panels=True)


def _colour(index: int) -> tuple[int, int, int]:
    return _PALETTE[index % len(_PALETTE)]


def _log_scene(rec: rr.RecordingStream, scenario: Scenario, result: SolveResult, *, summary: str | None = None) -> None:
    rec.log("summary", rr.TextDocument(f"{result.status}: {summary or result.message}"), static=True)
    three_d = scenario.dims == 3
    points, strips, arrows = (rr.Points3D, rr.LineStrips3D, rr.Arrows3D) if three_d else (rr.Points2D, rr.LineStrips2D, rr.Arrows2D)
    for index, robot in enumerate(scenario.robots):
        rec.log(f"world/goals/{robot.id}", points([robot.goal_m], colors=[_colour(index)], labels=[f"{robot.id} goal"], radii=[2.0]), static=True)
    if not result.robots:
        # Infeasible without a plan: the start positions still show where the conflict is.
        for index, robot in enumerate(scenario.robots):
            rec.log(f"world/robots/{robot.id}", points([robot.position_m], colors=[_colour(index)], labels=[robot.id], radii=[3.0]), static=True)
        return
    geometry = scene_geometry(result)
    time = [rr.TimeColumn("time", duration=geometry.times_s)]
    thrust_time = [rr.TimeColumn("time", duration=geometry.times_s[:-1])]
    colours = {robot.id: _colour(index) for index, robot in enumerate(scenario.robots)}
    for robot_id, positions in geometry.positions_m.items():
        rec.log(f"world/robots/{robot_id}", points.from_fields(colors=[colours[robot_id]], labels=[robot_id], radii=[3.0]), static=True)
        rec.send_columns(f"world/robots/{robot_id}", indexes=time, columns=points.columns(positions=positions))
        rec.log(f"world/paths/{robot_id}", strips([positions], colors=[colours[robot_id]], radii=[0.5]), static=True)
        arrows_of = geometry.thrust[robot_id]
        rec.log(f"world/thrust/{robot_id}", arrows.from_fields(colors=[colours[robot_id]]), static=True)
        rec.send_columns(f"world/thrust/{robot_id}", indexes=thrust_time,
                         columns=arrows.columns(origins=arrows_of.origins_m, vectors=arrows_of.vectors_m))
    _log_hyperplanes(rec, geometry, time)


def _log_hyperplanes(rec: rr.RecordingStream, geometry: SceneGeometry, time: list[rr.TimeColumn]) -> None:
    three_d = geometry.dims == 3
    strips = rr.LineStrips3D if three_d else rr.LineStrips2D
    for plane in geometry.hyperplanes:
        couple = f"{plane.ego}-{plane.obstacle}"
        if three_d:
            rec.log(f"world/koz/{couple}", rr.Cylinders3D.from_fields(
                radii=[plane.koz_radius_m], lengths=[plane.koz_length_m], colors=[_KOZ_COLOUR]), static=True)
            rec.send_columns(f"world/koz/{couple}", indexes=time, columns=rr.Cylinders3D.columns(centers=plane.centres_m))
        else:
            rec.log(f"world/koz/{couple}", rr.Ellipses2D.from_fields(
                half_sizes=[[plane.koz_radius_m, plane.koz_radius_m]], colors=[_KOZ_COLOUR], labels=[f"KOZ {couple}"]), static=True)
            rec.send_columns(f"world/koz/{couple}", indexes=time, columns=rr.Ellipses2D.columns(centers=plane.centres_m))
        rec.log(f"world/hyperplanes/{couple}", strips.from_fields(colors=[_PLANE_COLOUR], radii=[0.4]), static=True)
        rec.send_columns(f"world/hyperplanes/{couple}", indexes=time, columns=strips.columns(strips=plane.segments_m))


def _log_observations(rec: rr.RecordingStream, demonstrations: list[Demonstration], trajectory: SolveResult) -> None:
    dims = demonstrations[0].scenario.dims
    points, strips = (rr.Points3D, rr.LineStrips3D) if dims == 3 else (rr.Points2D, rr.LineStrips2D)
    several = len(demonstrations) > 1
    for number, demonstration in enumerate(demonstrations):
        prefix = f"world/observed/{number}" if several else "world/observed"
        for robot_id, (_, positions) in observed_tracks(demonstration.observation).items():
            rec.log(f"{prefix}/{robot_id}", points(positions, colors=[_OBSERVED_COLOUR], radii=[1.0]), static=True)
    for robot in trajectory.robots:
        rec.log(f"world/learned/{robot.id}", strips([robot.positions_m], radii=[0.7]), static=True)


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
