"""Schemathesis against a live ``keepout serve``: the OpenAPI document tells the truth about the service.

Every check (``--checks all``: no 5xx, documented statuses, headers and bodies, schema-valid input
accepted and invalid input refused, authentication enforced, OPTIONS' Allow, use after DELETE) over a
bounded number of examples per operation, in all phases: the documents' examples, the coverage of
each constraint, random fuzzing, and stateful sequences that follow the OpenAPI links from a
submission's 202 to the job it created. Deterministic generation keeps the count and the time fixed.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.server import API_KEY, Server

# A long check: .ci/run runs it after the everyday suite (pytest -m reliability).
pytestmark = pytest.mark.reliability

# Examples per operation and phase: ~1,500 requests, about a minute on two cores.
MAX_EXAMPLES = 12
RUN_TIMEOUT_S = 300.0
CONFIG = Path(__file__).with_name("schemathesis.toml")
_JOB_ANSWER = re.compile(r"request method=(GET|DELETE) path=/v1/jobs/[0-9a-f-]{36}(?:/result)? status=(200|204) ")


def test_schemathesis_finds_no_failure_and_reaches_accepted_jobs(tmp_path):
    server = Server(data_dir=tmp_path / "data", workers=2, env={"KEEPOUT_API_KEY": API_KEY, "KEEPOUT_LOG_LEVEL": "info"})
    fuzz(server, tmp_path)


def fuzz(server: Server, tmp_path: Path) -> None:
    """Start ``server`` (an API key, logging at info), run schemathesis against it, stop it; fail on any finding."""
    try:
        import schemathesis  # noqa: F401
    except ImportError:  # not a skip: this suite is part of CI
        pytest.fail("schemathesis is not installed: pip install 'schemathesis>=4.32'")
    server.start()
    try:
        run = subprocess.run(
            [sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG), "run", f"{server.base_url}/openapi.json",
             "--checks", "all", "--max-examples", str(MAX_EXAMPLES), "--generation-deterministic", "--no-color",
             "--header", f"Authorization: Bearer {API_KEY}", "--request-timeout", "30"],
            cwd=tmp_path, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
        )
        log = server.log_path.read_text(errors="replace")
    finally:
        server.stop()
    report = run.stdout[-6000:] + run.stderr[-2000:]
    assert run.returncode == 0, f"schemathesis found failures:\n{report}"
    assert re.search(r"\d+ generated, \d+ passed", run.stdout) and "failed" not in run.stdout.split("SUMMARY")[-1], report
    for phase in ("Examples", "Coverage", "Fuzzing", "Stateful"):
        assert f"✅ {phase}" in run.stdout, f"phase {phase} did not run or pass:\n{report}"
    # It reached accepted jobs: submissions were queued, and then answered by the job operations.
    queued = log.count("event=queued")
    reached = len(_JOB_ANSWER.findall(log))
    assert queued >= 5 and reached >= 5, f"{queued} job(s) queued, {reached} answer(s) about an existing job:\n{report}"
    assert "Traceback" not in log, log[-4000:]
