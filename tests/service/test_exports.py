"""GET /v1/jobs/{id}/export against a live server: each file read back by an independent reader (the oem
package's parser, json, csv) and compared with the job's own result and an independent frame conversion."""

from __future__ import annotations

import csv
import io
import json
import zipfile
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient
from oem import OrbitEphemerisMessage

from core.frames import CircularChiefOrbit
from core.model.dynamics import EARTH_MU_KM3_S2, EARTH_RADIUS_KM
from service.main import create_app
from service.settings import Settings
from tests.builders import modified, paper_scenario
from tests.core.test_frames import independent_ric_to_inertial
from tests.service.scenarios import infeasible_scenario, paper_learn_request, slow_scenario
from tests.service.server import API_KEY, submit, wait_for

STATE_TOLERANCE_KM = 1e-9
INERTIAL_TOLERANCE_KM = 1e-6
EPOCH = "2026-03-01T12:00:00Z"
CHIEF = {"name": "ISS", "inclination_deg": 51.6, "raan_deg": 30.0, "arg_latitude_deg": 10.0}
REQUIRED_METADATA = ("OBJECT_NAME", "OBJECT_ID", "CENTER_NAME", "REF_FRAME", "TIME_SYSTEM", "START_TIME", "STOP_TIME")


def _dated(scenario: dict, **changes) -> dict:
    return modified(scenario, epoch_utc=EPOCH, chief=CHIEF, **changes)


@pytest.fixture(scope="module")
def solved(server):
    """A 3D solve with an epoch and a chief orbit: (scenario, job, result)."""
    with server.client(api_key=API_KEY) as client:
        scenario = _dated(_spatial_paper())
        job = wait_for(client, submit(client, "/v1/solve", scenario)["id"], timeout=180.0)
        assert job["status"] == "succeeded", job
        return scenario, job, client.get(job["links"]["result"]).json()


def _spatial_paper() -> dict:
    scenario = paper_scenario()
    scenario["dims"] = 3
    for robot, z in zip(scenario["robots"], (5.0, -5.0), strict=True):
        robot["position_m"] = [*robot["position_m"], z]
        robot["velocity_m_s"] = [*robot["velocity_m_s"], 0.0]
        robot["goal_m"] = [*robot["goal_m"], -z]
    return scenario


def _export(client, job_id: str, format: str, **params):
    return client.get(f"/v1/jobs/{job_id}/export", params={"format": format, **params})


def _read_oem(tmp_path, text: str, name: str = "plan.oem") -> OrbitEphemerisMessage:
    path = tmp_path / name
    path.write_text(text)
    return OrbitEphemerisMessage.open(path)


def _epochs(times_s) -> list[datetime]:
    start = datetime(2026, 3, 1, 12, tzinfo=UTC)
    return [start + timedelta(seconds=t) for t in times_s]


def test_relative_oem_parses_back_with_the_results_states_and_the_required_fields(client, solved, tmp_path):
    scenario, job, result = solved
    response = _export(client, job["id"], "oem", robot="r1")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain")
    assert response.headers["content-disposition"] == f'attachment; filename="{job["id"]}-r1-ric.oem"'
    text = response.text
    message = _read_oem(tmp_path, text)
    assert message.header["CCSDS_OEM_VERS"] == "2.0" and message.header["ORIGINATOR"] == "KEEPOUT"
    assert "CREATION_DATE" in message.header
    (segment,) = message.segments
    assert all(key in segment.metadata for key in REQUIRED_METADATA)
    meta = segment.metadata
    assert (meta["OBJECT_NAME"], meta["OBJECT_ID"], meta["CENTER_NAME"]) == ("r1", "r1", "ISS")
    assert meta["REF_FRAME"] == "RIC" and meta["TIME_SYSTEM"] == "UTC"
    assert (meta["START_TIME"].isot, meta["STOP_TIME"].isot) == ("2026-03-01T12:00:00.000000", "2026-03-01T12:03:40.000000")
    robot = result["robots"][0]
    states = list(segment.states)
    assert len(states) == len(result["times_s"])
    for state, want_epoch, position, velocity in zip(states, _epochs(result["times_s"]), robot["positions_m"],
                                                      robot["velocities_m_s"], strict=True):
        assert abs(state.epoch.to_datetime(timezone=UTC) - want_epoch) < timedelta(microseconds=1)
        assert np.max(np.abs(state.position - np.array(position) / 1000.0)) < STATE_TOLERANCE_KM
        assert np.max(np.abs(state.velocity - np.array(velocity) / 1000.0)) < STATE_TOLERANCE_KM
    comments = [line[len("COMMENT "):] for line in text.splitlines() if line.startswith("COMMENT")]
    assert any("docs/frames.md" in line for line in comments)
    thrust_rows = [line.split() for line in comments if line[:4].isdigit()]
    assert len(thrust_rows) == len(robot["thrust_n"])
    np.testing.assert_allclose([[float(v) for v in row[1:]] for row in thrust_rows], robot["thrust_n"], rtol=1e-9, atol=1e-12)


def test_without_robot_the_oem_is_a_zip_of_one_message_per_robot(client, solved, tmp_path):
    _, job, result = solved
    response = _export(client, job["id"], "oem")
    assert response.status_code == 200 and response.headers["content-type"] == "application/zip"
    archive = zipfile.ZipFile(io.BytesIO(response.content))
    assert sorted(archive.namelist()) == [f"{job['id']}-r1-ric.oem", f"{job['id']}-r2-ric.oem"]
    for robot in result["robots"]:
        message = _read_oem(tmp_path, archive.read(f"{job['id']}-{robot['id']}-ric.oem").decode())
        assert message.segments[0].metadata["OBJECT_NAME"] == robot["id"]
        assert np.max(np.abs(message.states[-1].position - np.array(robot["positions_m"][-1]) / 1000.0)) < STATE_TOLERANCE_KM


def test_inertial_oem_matches_an_independent_conversion_and_the_chief_is_circular(client, solved, tmp_path):
    scenario, job, result = solved
    response = _export(client, job["id"], "oem-inertial")
    assert response.status_code == 200, response.text
    archive = zipfile.ZipFile(io.BytesIO(response.content))
    orbit = CircularChiefOrbit(scenario["orbit"]["altitude_km"], CHIEF["inclination_deg"], CHIEF["raan_deg"],
                               CHIEF["arg_latitude_deg"])
    for robot in result["robots"]:
        message = _read_oem(tmp_path, archive.read(f"{job['id']}-{robot['id']}-eme2000.oem").decode())
        assert (message.segments[0].metadata["REF_FRAME"], message.segments[0].metadata["CENTER_NAME"]) == ("EME2000", "EARTH")
        for state, t, position, velocity in zip(message.states, result["times_s"], robot["positions_m"],
                                                robot["velocities_m_s"], strict=True):
            want_r, want_v = independent_ric_to_inertial(orbit, t, position, velocity)
            assert np.max(np.abs(state.position - want_r)) < INERTIAL_TOLERANCE_KM
            assert np.max(np.abs(state.velocity - want_v)) < INERTIAL_TOLERANCE_KM
    chief = _read_oem(tmp_path, archive.read(f"{job['id']}-ISS-eme2000.oem").decode())
    radius_km = EARTH_RADIUS_KM + scenario["orbit"]["altitude_km"]
    for state in chief.states:
        assert abs(np.linalg.norm(state.position) - radius_km) < INERTIAL_TOLERANCE_KM
        assert abs(np.linalg.norm(state.velocity) - np.sqrt(EARTH_MU_KM3_S2 / radius_km)) < 1e-9
        assert abs(np.dot(state.position, state.velocity)) < 1e-6


def test_czml_loads_as_json_with_the_chief_and_each_robots_inertial_path(client, solved, tmp_path):
    scenario, job, result = solved
    response = _export(client, job["id"], "czml")
    assert response.status_code == 200 and response.headers["content-type"] == "application/json"
    assert response.headers["content-disposition"] == f'attachment; filename="{job["id"]}.czml"'
    packets = json.loads(response.content)
    assert [packet["id"] for packet in packets] == ["document", "chief", "robot/r1", "robot/r2"]
    assert packets[0]["version"] == "1.0" and packets[0]["clock"]["interval"].startswith("2026-03-01T12:00:00")
    assert "point" in packets[1] and packets[1]["name"] == "ISS"
    inertial = zipfile.ZipFile(io.BytesIO(_export(client, job["id"], "oem-inertial").content))
    for packet, robot in zip(packets[2:], result["robots"], strict=True):
        assert "path" in packet and packet["position"]["referenceFrame"] == "INERTIAL"
        samples = np.array(packet["position"]["cartesian"]).reshape(-1, 4)
        np.testing.assert_allclose(samples[:, 0], result["times_s"])
        message = _read_oem(tmp_path, inertial.read(f"{job['id']}-{robot['id']}-eme2000.oem").decode())
        np.testing.assert_allclose(samples[:, 1:] / 1000.0, [state.position for state in message.states], atol=1e-9)


def test_csv_round_trips(client, solved):
    _, job, result = solved
    response = _export(client, job["id"], "csv")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert list(rows[0]) == ["robot_id", "t_s", "epoch_utc", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "fx_n", "fy_n", "fz_n"]
    steps = len(result["times_s"])
    assert len(rows) == steps * len(result["robots"])
    for index, robot in enumerate(result["robots"]):
        mine = rows[index * steps:(index + 1) * steps]
        assert {row["robot_id"] for row in mine} == {robot["id"]}
        assert [float(row["t_s"]) for row in mine] == result["times_s"]
        assert [[float(row[c]) for c in ("x_m", "y_m", "z_m")] for row in mine] == robot["positions_m"]
        assert [[float(row[c]) for c in ("vx_m_s", "vy_m_s", "vz_m_s")] for row in mine] == robot["velocities_m_s"]
        assert [[float(row[c]) for c in ("fx_n", "fy_n", "fz_n")] for row in mine[:-1]] == robot["thrust_n"]
        assert (mine[-1]["fx_n"], mine[-1]["fy_n"], mine[-1]["fz_n"]) == ("", "", "")
        assert [datetime.fromisoformat(row["epoch_utc"]) for row in mine] == _epochs(result["times_s"])


def test_a_plan_without_epoch_or_chief_is_refused_naming_the_field(client):
    job = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"], timeout=180.0)
    assert job["status"] == "succeeded", job
    for format, field in (("oem", "epoch_utc"), ("czml", "epoch_utc"), ("oem-inertial", "epoch_utc")):
        response = _export(client, job["id"], format)
        assert response.status_code == 422, (format, response.text)
        assert response.headers["content-type"] == "application/problem+json"
        assert [error["field"] for error in response.json()["errors"]] == [field], format
    rows = list(csv.DictReader(io.StringIO(_export(client, job["id"], "csv").text)))
    assert rows and all(row["epoch_utc"] == "" for row in rows), "CSV needs no epoch"
    dated = wait_for(client, submit(client, "/v1/solve", modified(paper_scenario(), epoch_utc=EPOCH,
                                                                  chief={"name": "ISS"}))["id"], timeout=180.0)
    relative = _export(client, dated["id"], "oem")
    assert relative.status_code == 200, ("a relative OEM needs no orbit", dated, relative.text)
    for format in ("oem-inertial", "czml"):
        response = _export(client, dated["id"], format)
        assert response.status_code == 422, (format, response.text)
        assert [error["field"] for error in response.json()["errors"]] == ["chief.inclination_deg"]
    undated = wait_for(client, submit(client, "/v1/solve", modified(paper_scenario(), epoch_utc=EPOCH))["id"], timeout=180.0)
    response = _export(client, undated["id"], "oem-inertial")
    assert response.status_code == 422 and response.json()["errors"][0]["field"] == "chief", (undated, response.text)
    bad = _export(client, job["id"], "kml")
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "format"
    assert _export(client, job["id"], "oem", robot="r9").status_code == 422
    assert _export(client, "00000000-0000-0000-0000-000000000000", "csv").status_code == 404


def test_unfinished_infeasible_and_learn_jobs(client, tmp_path):
    running = submit(client, "/v1/solve", _dated(slow_scenario(1994)))
    response = _export(client, running["id"], "csv")
    assert response.status_code == 409, response.text
    client.delete(f"/v1/jobs/{running['id']}")
    infeasible = wait_for(client, submit(client, "/v1/solve", _dated(infeasible_scenario()))["id"], timeout=180.0)
    response = _export(client, infeasible["id"], "oem")
    assert response.status_code == 422 and "infeasible" in response.json()["detail"]
    soft = wait_for(client, submit(client, "/v1/solve?soft=true", _dated(infeasible_scenario()))["id"], timeout=180.0)
    text = _export(client, soft["id"], "oem", robot="r1").text
    assert "COMMENT Least-violating plan" in text and _read_oem(tmp_path, text).states
    request = paper_learn_request()
    request["scenario"] = _dated(request["scenario"])
    learned = wait_for(client, submit(client, "/v1/learn", request)["id"], timeout=240.0)
    trajectory = client.get(learned["links"]["result"]).json()["trajectory"]
    rows = list(csv.DictReader(io.StringIO(_export(client, learned["id"], "csv").text)))
    assert [float(row["x_m"]) for row in rows if row["robot_id"] == "r1"] == [p[0] for p in trajectory["robots"][0]["positions_m"]]
    assert _export(client, learned["id"], "oem-inertial").status_code == 200


def test_a_failed_job_is_422(tmp_path):
    app = create_app(Settings(data_dir=tmp_path, workers=0, recordings=False))
    store = app.state.store
    job, _ = store.submit("solve", json.dumps(_dated(paper_scenario())), {"soft": False})
    claimed = store.claim("test-worker")
    fault = {"type": "urn:keepout:problem:solver-fault", "title": "Solver fault", "status": 500, "detail": "every path failed"}
    assert store.finish(claimed.claim, "failed", fault["detail"], problem=fault)
    client = TestClient(app, base_url="http://127.0.0.1")
    response = client.get(f"/v1/jobs/{job.id}/export", params={"format": "csv"})
    assert response.status_code == 422 and "failed" in response.json()["detail"]


def test_the_epoch_and_chief_are_refused_with_their_field_paths(client):
    cases = [
        ({"epoch_utc": "2026-03-01T12:00:00"}, "epoch_utc", "timezone"),
        ({"epoch_utc": "2300-01-01T00:00:00Z"}, "epoch_utc", "between 1972-01-01 and 2200-01-01"),
        ({"chief": {"name": "ISS", "raan_deg": 10.0}}, "chief.inclination_deg", "all three or none"),
        ({"chief": {"name": "bad\nname"}}, "chief.name", "pattern"),
        ({"chief": {"name": "ISS", "inclination_deg": 200.0, "raan_deg": 0.0, "arg_latitude_deg": 0.0}},
         "chief.inclination_deg", "180"),
    ]
    for changes, field, words in cases:
        response = client.post("/v1/solve", json=modified(paper_scenario(), **changes))
        assert response.status_code == 422, changes
        errors = response.json()["errors"]
        assert field in [error["field"] for error in errors], (changes, errors)
        assert any(words in error["detail"] for error in errors if error["field"] == field), (changes, errors)
    # Another offset is the same instant, stored in UTC.
    job = submit(client, "/v1/solve", modified(paper_scenario(), epoch_utc="2026-03-01T14:00:00+02:00"))
    job = wait_for(client, job["id"], timeout=180.0)
    rows = list(csv.DictReader(io.StringIO(_export(client, job["id"], "csv").text)))
    assert rows[0]["epoch_utc"] == "2026-03-01T12:00:00.000000Z"


def _plan_with_ids(*ids: str, epoch: str = EPOCH):
    from service.exports import plan_from_files

    scenario = modified(paper_scenario(), epoch_utc=epoch)
    for robot, robot_id in zip(scenario["robots"], ids, strict=True):
        robot["id"] = robot_id
    scenario["hyperplanes"] = []
    steps = scenario["steps"]
    result = {"status": "solved", "message": "", "times_s": [k * scenario["dt_s"] for k in range(steps + 1)],
              "robots": [{"id": robot_id, "positions_m": [[0.0, float(k)] for k in range(steps + 1)],
                          "velocities_m_s": [[0.0, 1.0]] * (steps + 1), "thrust_n": [[0.0, 0.0]] * steps} for robot_id in ids],
              "diagnostics": {"solver": "piqp", "solve_ms": 1.0}}
    return plan_from_files(scenario, result, label="job")


def test_robot_ids_cannot_forge_oem_lines_or_escape_the_zip():
    from service.exports import ExportUnavailable, export

    with pytest.raises(ExportUnavailable) as refused:
        export(_plan_with_ids("r1", "r2\nOBJECT_NAME = x"), "oem")
    assert refused.value.field == "robots.1.id"
    exported = export(_plan_with_ids("../up", 'a "quoted" id'), "oem")
    names = zipfile.ZipFile(io.BytesIO(exported.content)).namelist()
    assert names == ["job-.._up-ric.oem", "job-a__quoted__id-ric.oem"], names
    assert all("/" not in name and '"' not in name for name in names)
    with pytest.raises(ExportUnavailable) as refused:
        export(_plan_with_ids("r1", "r2"), "csv", robot="r1")
    assert refused.value.field == "robot"
    named = _plan_with_ids("r1", "r2")
    named.scenario.name = "crossing\nMETA_START\nOBJECT_NAME = forged"
    text = export(named, "oem", robot="r1").content.decode()
    lines = text.splitlines()
    assert lines.count("META_START") == 1 and "OBJECT_NAME = forged" not in lines
    assert "(crossing META_START OBJECT_NAME = forged)" in text


def test_epochs_count_the_leap_second_at_the_end_of_2016():
    from service.exports import ExportUnavailable, export

    # 2016-12-31T23:59:60 was UTC's last leap second: 10 s after 23:59:50 is 23:59:60, 15 s after is 00:00:04.
    plan = _plan_with_ids("r1", "r2", epoch="2016-12-31T23:59:50Z")
    rows = list(csv.DictReader(io.StringIO(export(plan, "csv").content.decode())))
    assert [row["epoch_utc"] for row in rows[:4]] == ["2016-12-31T23:59:50.000000Z", "2016-12-31T23:59:55.000000Z",
                                                        "2016-12-31T23:59:60.000000Z", "2017-01-01T00:00:04.000000Z"]
    oem_text = export(plan, "oem", robot="r1").content.decode()
    assert "\n2016-12-31T23:59:60.000000 " in oem_text and "STOP_TIME = 2017-01-01T00:03:29.000000" in oem_text
    with pytest.raises(ExportUnavailable) as refused:
        export(_plan_with_ids("r1", "r2", epoch="2016-12-31T23:56:20Z"), "oem")  # its last state, 220 s on, is 23:59:60
    assert refused.value.field == "epoch_utc" and "leap second" in refused.value.detail
