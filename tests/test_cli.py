"""The keepout command line: exit codes and messages as documented."""

import json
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


def test_unreadable_input_exits_2(tmp_path):
    path = tmp_path / "s.json"
    path.write_text("{not json")
    completed = run_cli("solve", str(path))
    assert completed.returncode == 2 and "not valid JSON" in completed.stderr
