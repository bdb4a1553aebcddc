"""What a recording holds, read back from the .rrd file with rerun's own reader (structure, not pixels).

Every expected value comes from the scenario or the result: margins recomputed here from the model's
definition (alpha from the initial offset, omega * t, rho), goal distances from the trajectory's rows,
one zone per obstacle from the couples. Nothing is taken from core.geometry or service.recording.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

import core
from schemas import LearnRequest, Scenario
from service.recording import write_learn_recording, write_solve_recording
from tests.builders import example, modified, paper_scenario
from tests.service.scenarios import infeasible_scenario

ROOT = Path(__file__).resolve().parents[2]
TOL_M = 1e-9  # the recording stores the result's floats: only arithmetic rounding separates them
ACTIVE_TOL_M = 1e-6  # a row binds when its margin is within this of zero (the result's definition)
GOAL_TOL_M = 1.0  # the verdict's tolerance for missing a goal


@dataclass
class Entity:
    static: dict[str, list] = field(default_factory=dict)  # component -> its value (one row)
    times_s: list[float] = field(default_factory=list)
    temporal: dict[str, list] = field(default_factory=dict)  # component -> one value per time row


def read_recording(path: Path) -> dict[str, Entity]:
    """Entity path -> what the file stores for it, from every chunk of the recording store."""
    reader = RrdReader(path)
    (store,) = reader.recordings()
    entities: dict[str, Entity] = {}
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        entity = entities.setdefault(chunk.entity_path, Entity())
        data = {name: batch.column(name).to_pylist() for name in batch.schema.names
                if (batch.schema.field(name).metadata or {}).get(b"rerun:kind") == b"data"}
        if chunk.is_static:
            entity.static.update({name: values[-1] for name, values in data.items()})
            continue
        times = [t / 1e9 for t in batch.column("time").cast("int64").to_pylist()] if "time" in batch.schema.names else []
        if times and not entity.times_s:
            entity.times_s = times
        for name, values in data.items():
            entity.temporal[name] = values
    return entities


def read_blueprint(path: Path) -> dict[str, dict[str, list]]:
    """Blueprint entity path -> its components' values, from the file's default blueprint."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    parts: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        parts.setdefault(chunk.entity_path, {}).update(
            {name: batch.column(name).to_pylist()[-1] for name in batch.schema.names
             if (batch.schema.field(name).metadata or {}).get(b"rerun:kind") == b"data"})
    return parts


def views(path: Path) -> dict[str, dict[str, list]]:
    """View id -> its class, name, origin, and the view's properties (e.g. 'VisualBounds2D:range')."""
    blueprint = read_blueprint(path)
    found = {}
    for key, value in blueprint.items():
        if key.startswith("/view/") and key.count("/") == 2:
            properties = {name: v for sub, parts in blueprint.items() if sub.startswith(key + "/") for name, v in parts.items()}
            found[key] = {**value, **properties}
    return found


def solved_recording(tmp_path: Path, scenario: dict, name: str) -> tuple[Scenario, object, dict[str, Entity], Path]:
    spec = Scenario.model_validate(scenario)
    result = core.solve(spec)
    assert result.status == "solved", result.message
    path = tmp_path / f"{name}.rrd"
    write_solve_recording(path, name, spec, result)
    return spec, result, read_recording(path), path


def expected_margins(scenario: Scenario, result, ego: str, obstacle: str, rho: float, omega: float) -> np.ndarray:
    """n_k.(p_ego - p_obstacle) - rho at k = 0..K, n_k at angle alpha + omega k dt, alpha from the initial offset."""
    positions = {r.id: np.array(r.positions_m, dtype=float)[:, :2] for r in result.robots}
    start = {r.id: np.array(r.position_m[:2], dtype=float) for r in scenario.robots}
    offset = start[ego] - start[obstacle]
    angles = math.atan2(offset[1], offset[0]) + omega * scenario.dt_s * np.arange(scenario.steps + 1)
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.sum(normals * (positions[ego] - positions[obstacle]), axis=1) - rho


def scalars(entity: Entity) -> np.ndarray:
    return np.array([row[0] for row in entity.temporal["Scalars:scalars"]], dtype=float)


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    return solved_recording(tmp_path_factory.mktemp("paper"), paper_scenario(), "paper")


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    return solved_recording(tmp_path_factory.mktemp("six"), example("reference_6robot"), "six")


def test_the_blueprint_puts_the_scene_beside_the_summary_and_three_plots(paper, six):
    for _, _, _, path in (paper, six):
        found = {(v["ViewBlueprint:class_identifier"][0], v["ViewBlueprint:space_origin"][0]) for v in views(path).values()}
        assert found == {("2D", "/"), ("TextDocument", "summary"), ("TimeSeries", "plots/margin"),
                         ("TimeSeries", "plots/thrust"), ("TimeSeries", "plots/goal_distance")}
        (scene,) = [v for v in views(path).values() if v["ViewBlueprint:class_identifier"] == ["2D"]]
        assert scene["ViewContents:query"] == ["/world/**"]
        name = scene["ViewBlueprint:display_name"][0]
        assert "x radial" in name and "y along-track ↑" in name and "(m)" in name, "the view states its convention"
        for plot in (v for v in views(path).values() if v["ViewBlueprint:class_identifier"] == ["TimeSeries"]):
            assert plot["TimeAxis:view_range"] == [{"start": 0, "end": int(round(path_horizon_s(path) * 1e9))}]


def path_horizon_s(path: Path) -> float:
    return {"paper": 44 * 5.0, "six": 15 * 10.0}[path.stem]


def test_entity_paths_per_robot_and_per_couple(six):
    scenario, result, entities, _ = six
    ids = [r.id for r in scenario.robots]
    couples = [f"{p.ego}-{p.obstacle}" for p in scenario.hyperplanes]
    for kind in ("robots", "paths", "starts", "goals", "thrust"):
        assert {f"/world/{kind}/{i}" for i in ids} <= entities.keys(), kind
    assert {f"/world/hyperplanes/{c}" for c in couples} <= entities.keys()
    assert {f"/plots/margin/{c}" for c in couples} <= entities.keys()
    assert {f"/plots/thrust/{i}" for i in ids} | {f"/plots/goal_distance/{i}" for i in ids} <= entities.keys()
    assert "/summary" in entities and "/plots/thrust/limit/1N" in entities
    # Robots are labelled, zones are not.
    for i in ids:
        assert entities[f"/world/robots/{i}"].static["Points2D:labels"] == [i]
    assert not any("Ellipses2D:labels" in e.static for p, e in entities.items() if p.startswith("/world/koz/"))


def test_the_2d_axes_are_annotated_y_up_and_the_bounds_hold_every_start_and_goal(paper, six):
    for scenario, _, entities, path in (paper, six):
        assert entities["/world"].static["Transform3D:scale"] == [[1.0, -1.0, 1.0]], "+y drawn up"
        labels = entities["/world/frame/axes"].static["Points2D:labels"]
        assert labels == ["x radial (m) →", "y along-track (m) ↑"]
        ticks = entities["/world/frame/ticks"].static
        for position, label in zip(ticks["Points2D:positions"], ticks["Points2D:labels"], strict=True):
            assert float(label) in (pytest.approx(position[0]), pytest.approx(position[1])), "a tick is labelled with its value in m"
        grid = entities["/world/frame/grid"].static["LineStrips2D:strips"]
        vertical = sorted(a[0] for a, b in grid if a[0] == b[0])
        spacing = set(np.round(np.diff(vertical), 9))
        assert len(vertical) >= 3 and len(spacing) == 1
        step = spacing.pop()
        mantissa = step / 10 ** math.floor(math.log10(step))
        assert mantissa in (pytest.approx(1), pytest.approx(2), pytest.approx(5)), f"a 1-2-5 grid, not {step}"
        assert f"Grid {step:g} m" in read_text(entities) and f"grid {step:g} m" in scene_name(path)
        (bounds,) = [v["VisualBounds2D:range"][0] for v in views(path).values() if "VisualBounds2D:range" in v]
        side = max(bounds["x_range"][1] - bounds["x_range"][0], bounds["y_range"][1] - bounds["y_range"][0])
        for robot in scenario.robots:
            for x, y in (robot.position_m, robot.goal_m):
                # The view's y range is in the flipped space: a point at y is shown at -y.
                assert bounds["x_range"][0] + 0.05 * side < x < bounds["x_range"][1] - 0.05 * side
                assert bounds["y_range"][0] + 0.05 * side < -y < bounds["y_range"][1] - 0.05 * side


def scene_name(path: Path) -> str:
    (scene,) = [v for v in views(path).values() if v["ViewBlueprint:class_identifier"] == ["2D"]]
    return scene["ViewBlueprint:display_name"][0]


def read_text(entities: dict[str, Entity]) -> str:
    return entities["/summary"].static["TextDocument:text"][0]


def test_one_keep_out_zone_per_obstacle_robot_following_it(six):
    scenario, result, entities, _ = six
    obstacles = {p.obstacle for p in scenario.hyperplanes}
    assert len(scenario.hyperplanes) == 15 and len(obstacles) == 5
    assert {p for p in entities if p.startswith("/world/koz/")} == {f"/world/koz/{o}" for o in obstacles}
    positions = {r.id: np.array(r.positions_m) for r in result.robots}
    for obstacle in obstacles:
        zone = entities[f"/world/koz/{obstacle}"]
        radii = {p.koz_radius_m for p in scenario.hyperplanes if p.obstacle == obstacle}
        assert [h[0] for h in zone.static["Ellipses2D:half_sizes"]] == sorted(radii) == [h[1] for h in zone.static["Ellipses2D:half_sizes"]]
        assert np.allclose([row[0] for row in zone.temporal["Ellipses2D:centers"]], positions[obstacle], atol=TOL_M)
        assert np.allclose(zone.times_s, result.times_s)


@pytest.mark.parametrize("case", ["paper", "six"])
def test_each_couples_margin_series_is_the_results_margin(case, request):
    scenario, result, entities, _ = request.getfixturevalue(case)
    for report in result.hyperplanes:
        couple = f"{report.ego}-{report.obstacle}"
        series = entities[f"/plots/margin/{couple}"]
        expected = expected_margins(scenario, result, report.ego, report.obstacle, report.koz_radius_m, report.rotation_rate_rad_s)
        assert np.allclose(series.times_s, result.times_s[1:]), "the rows k = 1..K, at t_k"
        margins = scalars(series)
        assert np.allclose(margins, expected[1:], atol=TOL_M)
        assert margins.min() == pytest.approx(report.min_margin_m, abs=TOL_M)
        assert (np.flatnonzero(margins <= ACTIVE_TOL_M) + 1).tolist() == report.active_steps
        assert f"ρ {report.koz_radius_m:.3g} m" in series.static["SeriesLines:names"][0]
        # Binding steps are marked on the ego's path and drawn bold.
        ego = np.array(next(r.positions_m for r in result.robots if r.id == report.ego))
        marks = entities.get(f"/world/binding/{couple}")
        assert (marks is None) == (not report.active_steps)
        if marks is not None:
            assert np.allclose(marks.static["Points2D:positions"], ego[report.active_steps], atol=TOL_M)
        widths = [row[0] for row in entities[f"/world/hyperplanes/{couple}"].temporal["LineStrips2D:radii"]]
        bold = [k for k, w in enumerate(widths) if w == min(widths)] if report.active_steps else []
        assert bold == report.active_steps, "ui-point radii are negative: the boldest is the smallest"


def test_thrust_is_plotted_against_its_limit_and_drawn_as_labelled_arrows(six):
    scenario, result, entities, _ = six
    for robot in result.robots:
        thrust = np.abs(np.array(robot.thrust_n)).max(axis=1)
        series = entities[f"/plots/thrust/{robot.id}"]
        assert np.allclose(scalars(series), thrust, atol=TOL_M) and np.allclose(series.times_s, result.times_s[:-1])
        arrows = entities[f"/world/thrust/{robot.id}"]
        assert [row[0] for row in arrows.temporal["Arrows2D:labels"]] == [f"{u:.2g} N" for u in thrust]
    assert np.allclose(scalars(entities["/plots/thrust/limit/1N"]), 1.0)


def test_goal_distances_end_at_goal_miss_and_the_reference_example_reports_its_misses(paper, six):
    for scenario, result, entities, _ in (paper, six):
        goals = {r.id: np.array(r.goal_m) for r in scenario.robots}
        for robot in result.robots:
            last = np.array(robot.positions_m[-1])
            assert robot.goal_miss_m == pytest.approx(np.linalg.norm(last - goals[robot.id]), abs=TOL_M)
            distances = scalars(entities[f"/plots/goal_distance/{robot.id}"])
            assert np.allclose(distances, np.linalg.norm(np.array(robot.positions_m) - goals[robot.id], axis=1), atol=TOL_M)
            assert distances[-1] == pytest.approx(robot.goal_miss_m, abs=TOL_M)
            assert f"| {robot.id} | {robot.goal_miss_m:.3g} |" in read_text(entities)
    _, paper_result, paper_entities, _ = paper
    assert "Goals missed" not in read_text(paper_entities)
    _, result, entities, _ = six  # 1 N on 100 kg cannot cover 200 m in 150 s
    misses = {r.id: r.goal_miss_m for r in result.robots}
    assert min(misses.values()) > 50.0, misses
    text = read_text(entities)
    assert f"Goals missed by more than {GOAL_TOL_M:g} m" in text and "thrust-limited" in text, "the verdict, with its cause"
    assert result.message in text
    worst = max(misses, key=misses.get)
    assert f"Farthest from its goal at the end: {worst}, {misses[worst]:.3g} m." in text


def test_3d_scene_has_a_triad_translucent_planes_and_cylinders(tmp_path):
    scenario, result, entities, path = solved_recording(tmp_path, example("3d_2robot"), "three")
    (scene,) = [v for v in views(path).values() if v["ViewBlueprint:class_identifier"] == ["3D"]]
    assert scene["ViewBlueprint:space_origin"] == ["world"] and "z cross-track up" in scene["ViewBlueprint:display_name"][0]
    assert scene["LineGrid3D:visible"] == [True]
    axes = entities["/world/frame/axes"].static
    assert axes["Arrows3D:labels"] == ["x radial (m)", "y along-track (m)", "z cross-track (m)"]
    vectors = np.array(axes["Arrows3D:vectors"])
    assert np.allclose(vectors / np.linalg.norm(vectors, axis=1, keepdims=True), np.eye(3)), "the triad is x, y, z"
    plane = entities["/world/hyperplanes/r1-r2"]
    assert all(len(v) == 4 for v in plane.temporal["Mesh3D:vertex_positions"]), "a quad per step"
    assert all(0 < (c[0] & 0xFF) < 255 for c in plane.temporal["Mesh3D:albedo_factor"]), "translucent"
    (report,) = result.hyperplanes
    obstacle = np.array(next(r.positions_m for r in result.robots if r.id == "r2"))
    for k, corners in enumerate(plane.temporal["Mesh3D:vertex_positions"]):
        corners = np.array(corners)
        normal = np.array([math.cos(report.alpha_rad + report.rotation_rate_rad_s * result.times_s[k]),
                           math.sin(report.alpha_rad + report.rotation_rate_rad_s * result.times_s[k])])
        # Every corner lies on the boundary: rho from the obstacle along n_k, in x-y; the plane is vertical.
        assert np.allclose((corners[:, :2] - obstacle[k, :2]) @ normal, report.koz_radius_m, atol=1e-9)
        assert np.ptp(corners[:, 2]) > 2 * report.koz_radius_m
    assert entities["/world/koz/r2"].static["Cylinders3D:radii"] == [report.koz_radius_m]
    # The margin is planar in 3D too: the zone is a cylinder along z.
    margins = scalars(entities["/plots/margin/r1-r2"])
    expected = expected_margins(scenario, result, "r1", "r2", report.koz_radius_m, report.rotation_rate_rad_s)
    assert np.allclose(margins, expected[1:], atol=TOL_M) and margins.min() == pytest.approx(report.min_margin_m, abs=TOL_M)


def test_an_infeasible_job_is_drawn_with_its_least_violating_plan_and_the_violations_marked(tmp_path):
    """Through the process service/recorder.py starts: the job on standard input, the file at its path."""
    scenario = modified(paper_scenario(), hyperplanes=[{**paper_scenario()["hyperplanes"][0], "rotation_rate_rad_s": 0.04}])
    spec = Scenario.model_validate(scenario)
    result = core.solve(spec)
    assert result.status == "infeasible" and not result.robots
    path = tmp_path / "infeasible.rrd"
    job = {"job_id": "infeasible", "kind": "solve", "request": spec.model_dump_json(), "result": result.model_dump_json(), "path": str(path)}
    done = subprocess.run([sys.executable, "-m", "service.recording"], input=json.dumps(job), capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    entities = read_recording(path)
    soft = core.solve(spec, soft=True)
    assert soft.violations
    robots = {r.id: np.array(r.positions_m) for r in soft.robots}
    assert np.allclose([row[0] for row in entities["/world/robots/r1"].temporal["Points2D:positions"]], robots["r1"], atol=1e-6)
    steps = sorted(v.step for v in soft.violations)
    marks = entities["/world/violations/r1-r2"].static
    assert np.allclose(marks["Points2D:positions"], robots["r1"][steps], atol=1e-6)
    assert sum(1 for label in marks["Points2D:labels"] if label) == 1, "only the worst step is labelled"
    margins = scalars(entities["/plots/margin/r1-r2"])
    for violation in soft.violations:
        assert margins[violation.step - 1] == pytest.approx(-violation.violation_m, abs=1e-6)
    assert np.all(margins[[k - 1 for k in range(1, spec.steps + 1) if k not in steps]] > -1e-6), "red exactly where violated"
    assert "least-violating plan" in read_text(entities) and "No collision-free plan exists" in read_text(entities)


def test_a_start_inside_a_zone_is_still_drawn(tmp_path):
    spec = Scenario.model_validate(infeasible_scenario())
    result = core.solve(spec)
    path = tmp_path / "inside.rrd"
    write_solve_recording(path, "inside", spec, result)
    entities = read_recording(path)
    assert {"/world/robots/r1", "/world/robots/r2", "/world/koz/r2", "/summary"} <= entities.keys()


def test_a_result_without_any_plan_shows_the_starts_and_each_obstacles_zone_there(tmp_path):
    spec = Scenario.model_validate(infeasible_scenario())
    failed = core.solve(spec).model_copy(update={"status": "failed", "robots": [], "message": "no path answered"})
    path = tmp_path / "failed.rrd"
    write_solve_recording(path, "failed", spec, failed)
    entities = read_recording(path)
    for robot in spec.robots:
        assert entities[f"/world/robots/{robot.id}"].static["Points2D:positions"] == [robot.position_m]
    (couple,) = spec.hyperplanes
    zone = entities[f"/world/koz/{couple.obstacle}"].static
    start = next(r.position_m for r in spec.robots if r.id == couple.obstacle)
    assert zone["Ellipses2D:centers"] == [start] and zone["Ellipses2D:half_sizes"] == [[couple.koz_radius_m] * 2]
    assert not any(p.startswith("/plots/") for p in entities), "no plan, no plots"
    assert read_text(entities).startswith("**failed: no path answered**")


def test_a_learn_recording_shows_the_observation_the_fit_and_the_loss(tmp_path):
    request = LearnRequest.model_validate(example("learn_paper_noisy"))
    result = core.learn(request)
    path = tmp_path / "learn.rrd"
    write_learn_recording(path, "learn", request, result)
    entities = read_recording(path)
    assert {"/world/observed/r1", "/world/learned/r1", "/plots/margin/r1-r2"} <= entities.keys()
    (bars,) = entities["/plots/loss"].static["BarChart:values"]
    assert bars["shape"] == [len(result.loss_history)] and np.allclose(bars["buffer"], result.loss_history)
    assert np.allclose(scalars(entities["/plots/loss"]), result.loss_history), "and on the iteration timeline"
    assert {("BarChart", "plots/loss")} <= {(v["ViewBlueprint:class_identifier"][0], v["ViewBlueprint:space_origin"][0])
                                             for v in views(path).values()}
    (plane,) = result.hyperplanes
    assert f"ω {plane.rotation_rate_rad_s:.5g} rad/s" in read_text(entities)
    # The margins are the learned game's: the learned rho and omega, not the request's initial guess.
    assert f"ρ {plane.koz_radius_m:.3g} m" in entities["/plots/margin/r1-r2"].static["SeriesLines:names"][0]
