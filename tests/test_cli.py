"""The keepout command line: exit codes and messages as documented."""

import json
import re
import subprocess
import sys

from tests.builders import EXAMPLES, paper_scenario


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=120)


def test_solve_writes_the_result_and_exits_0(tmp_path):
    output = tmp_path / "result.json"
    completed = run_cli("solve", str(EXAMPLES / "paper_2robot.json"), "-o", str(output))
    assert completed.returncode == 0, completed.stderr
    result = json.loads(output.read_text())
    assert result["status"] == "solved" and len(result["robots"]) == 2
    assert "status: solved" in completed.stdout and "min separation" in completed.stdout


def test_infeasible_exits_3(tmp_path):
    scenario = paper_scenario()
    scenario["hyperplanes"][0]["koz_radius_m"] = 150.0
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scenario))
    completed = run_cli("solve", str(path), "-o", str(tmp_path / "r.json"))
    assert completed.returncode == 3
    assert "inside koz_radius_m 150" in completed.stdout


def test_invalid_input_exits_2_with_the_field_path(tmp_path):
    scenario = paper_scenario()
    scenario["robots"][1]["goal_m"] = [1.0]
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scenario))
    completed = run_cli("solve", str(path))
    assert completed.returncode == 2
    assert "robots.1.goal_m: Value error" not in completed.stderr  # our own message, not a generic one
    assert "robots.1.goal_m" in completed.stderr and "expected 2 components" in completed.stderr


def test_a_request_file_is_taken_with_its_json_types_only_as_a_body_is(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({**paper_scenario(), "steps": "44"}))
    completed = run_cli("solve", str(path))
    assert completed.returncode == 2 and "steps: Input should be a valid integer" in completed.stderr, completed.stderr


def test_unreadable_input_exits_2(tmp_path):
    path = tmp_path / "s.json"
    path.write_text("{not json")
    completed = run_cli("solve", str(path))
    assert completed.returncode == 2 and "not valid JSON" in completed.stderr


def _written(tmp_path, name: str, data: dict):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_soft_solve_of_an_infeasible_scenario_prints_the_violations_and_exits_3(tmp_path):
    from tests.service.scenarios import infeasible_scenario

    completed = run_cli("solve", str(_written(tmp_path, "s.json", infeasible_scenario())), "--soft")
    assert completed.returncode == 3, completed.stderr
    assert "Traceback" not in completed.stderr
    assert "KKT residual n/a" in completed.stdout and re.search(r"violation r1->r2 k=1: \d+\.\d{3} m", completed.stdout)


def test_solve_prints_a_one_screen_summary_by_default_and_the_full_result_with_json():
    summary = run_cli("solve", str(EXAMPLES / "paper_2robot.json"))
    assert summary.returncode == 0 and summary.stdout.startswith("status: solved")
    assert len(summary.stdout.splitlines()) < 25 and "positions_m" not in summary.stdout
    # Rounded to what the numbers mean: millimetres, whole milliseconds, one digit of the residual.
    assert re.search(r"min separation \d+\.\d{3} m \| solver \S+ \| \d+ ms", summary.stdout), summary.stdout
    assert re.search(r"KKT residual \d\.\de-\d+", summary.stdout) and "-0.000" not in summary.stdout
    full = run_cli("solve", str(EXAMPLES / "paper_2robot.json"), "--json")
    assert full.returncode == 0 and json.loads(full.stdout)["status"] == "solved"
    assert full.stderr.startswith("status: solved")


def test_version_and_plain_text_help():
    from service.version import package_version

    completed = run_cli("--version")
    assert completed.returncode == 0 and completed.stdout.strip() == f"keepout {package_version()}"
    for command in ((), ("solve",), ("learn",), ("export",), ("serve",), ("worker",), ("experiment",)):
        text = run_cli(*command, "--help").stdout
        assert text.startswith("usage: keepout") and "``" not in text and ":class:" not in text, command


def test_learn_summary_rounds_rates_to_5_significant_digits_and_radii_to_millimetres():
    from schemas import LearnResult
    from service.cli import _learn_summary

    result = LearnResult.model_validate({
        "status": "converged", "message": "ok", "iterations": 7, "fit_rms_m": 0.012345678,
        "hyperplanes": [{"ego": "r1", "obstacle": "r2", "rotation_rate_rad_s": 0.0150001234567, "koz_radius_m": 29.99987654321,
                         "rotation_rate_ci95": [0.01491234567, 0.0151987654], "koz_radius_ci95": [29.51234567, 30.49876543]}],
        "diagnostics": {"learn_ms": 1234.567, "forward_solves": 40, "degenerate_rows": 0}})
    text = _learn_summary(result)
    assert "rotation_rate 0.015 rad/s [0.014912, 0.015199]" in text
    assert "koz_radius 30.000 m [29.512, 30.499]" in text and "fit RMS 0.012 m" in text and "1235 ms" in text


def test_export_writes_each_format_and_refuses_what_the_scenario_lacks(tmp_path):
    from oem import OrbitEphemerisMessage

    scenario = paper_scenario()
    dated = {**scenario, "epoch_utc": "2026-03-01T12:00:00Z", "chief": {"name": "ISS", "inclination_deg": 51.6,
                                                                     "raan_deg": 30.0, "arg_latitude_deg": 0.0}}
    scenario_path, dated_path = _written(tmp_path, "s.json", scenario), _written(tmp_path, "d.json", dated)
    result_path = tmp_path / "result.json"
    assert run_cli("solve", str(dated_path), "-o", str(result_path)).returncode == 0
    result = json.loads(result_path.read_text())
    oem_path = tmp_path / "r1.oem"
    completed = run_cli("export", str(result_path), "--scenario", str(dated_path), "--format", "oem", "--robot", "r1", "-o", str(oem_path))
    assert completed.returncode == 0, completed.stderr
    states = OrbitEphemerisMessage.open(oem_path).states
    assert abs(states[-1].position[1] - result["robots"][0]["positions_m"][-1][1] / 1000.0) < 1e-9
    for format in ("oem-inertial", "czml", "csv"):
        assert run_cli("export", str(result_path), "--scenario", str(dated_path), "--format", format,
                       "-o", str(tmp_path / f"plan.{format}")).returncode == 0, format
    csv_rows = (tmp_path / "plan.csv").read_text().splitlines()
    assert csv_rows[0].startswith("robot_id,t_s,epoch_utc") and len(csv_rows) == 1 + 2 * len(result["times_s"])
    for format, field in (("oem", "epoch_utc"), ("oem-inertial", "epoch_utc")):
        refused = run_cli("export", str(result_path), "--scenario", str(scenario_path), "--format", format, "-o", str(tmp_path / "x"))
        assert refused.returncode == 2 and f"{scenario_path}: {field}:" in refused.stderr, refused.stderr
    undated_chief = _written(tmp_path, "c.json", {**scenario, "epoch_utc": "2026-03-01T12:00:00Z"})
    refused = run_cli("export", str(result_path), "--scenario", str(undated_chief), "--format", "czml", "-o", str(tmp_path / "x"))
    assert refused.returncode == 2 and ": chief:" in refused.stderr and not (tmp_path / "x").exists()


def test_a_reader_that_goes_away_gets_no_traceback():
    completed = subprocess.run(f"{sys.executable} -m service.cli solve {EXAMPLES / '3d_2robot.json'} | head -1",
                               shell=True, capture_output=True, text=True, timeout=120)
    assert completed.stdout == "status: solved\n" and "Traceback" not in completed.stderr, completed.stderr


def test_a_learn_whose_fit_is_far_above_the_given_noise_exits_4(tmp_path):
    """sigma 1 data, but the request claims 0.2 m and 0.2 m/s: learned values come back flagged poor_fit, exit 4."""
    from core.experiments.setups import PAPER_GUESS, observation_of, with_hyperplanes

    request = {"scenario": with_hyperplanes(paper_scenario(), *PAPER_GUESS), "observation": observation_of(paper_scenario(), noise_m=1.0, seed=3),
               "learn": {"noise": {"position_sd_m": 0.2, "velocity_sd_m_s": 0.2}}}
    path = tmp_path / "request.json"
    path.write_text(json.dumps(request))
    completed = run_cli("learn", str(path), "-q", "-o", str(tmp_path / "learned.json"))
    assert completed.returncode == 4, completed.stderr
    assert json.loads((tmp_path / "learned.json").read_text())["status"] == "poor_fit"
    assert "poor_fit" in completed.stdout
