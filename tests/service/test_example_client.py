"""examples/client.py, run as a user would against a live server: it submits, polls, and downloads files that open."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

from oem import OrbitEphemerisMessage

from tests.builders import EXAMPLES
from tests.service.server import API_KEY, ROOT, verify_rrd


def test_the_example_client_downloads_the_result_the_oem_and_the_recording(server, tmp_path):
    out = tmp_path / "plan"
    completed = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "client.py"), str(EXAMPLES / "iss_2robot.json"), "--url", server.base_url,
         "--out", str(out), "--timeout", "180"],
        capture_output=True, text=True, timeout=240, env={"KEEPOUT_API_KEY": API_KEY, "PATH": "/usr/bin:/bin"})
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert "plan solved" in completed.stdout and "closest approach" in completed.stdout
    files = {path.suffix: path for path in out.iterdir()}
    assert set(files) == {".json", ".zip", ".rrd"}, files
    result = json.loads(files[".json"].read_text())
    assert result["status"] == "solved"
    with zipfile.ZipFile(files[".zip"]) as archive:
        names = sorted(archive.namelist())
        assert len(names) == 2 and all(name.endswith("-ric.oem") for name in names)
        archive.extractall(tmp_path / "oem")
    message = OrbitEphemerisMessage.open(tmp_path / "oem" / names[0])
    assert message.segments[0].metadata["CENTER_NAME"] == "ISS"
    assert len(message.states) == len(result["times_s"])
    verify_rrd(files[".rrd"])
