"""A fresh install serves at once: jobs are answered while the kernels compile, and they compile once."""

from __future__ import annotations

import re
import time

import pytest

from tests.builders import paper_scenario
from tests.service.server import Server, wait_for

# A long check: .ci/run runs it after the everyday suite (pytest -m reliability).
pytestmark = pytest.mark.reliability

# Compiling both kernels takes ~40 s on these two cores; the bound only stops a hung test.
COMPILE_TIMEOUT_S = 300.0


def _solve(client, scenario: dict) -> dict:
    response = client.post("/v1/solve", json=scenario)
    assert response.status_code == 202, response.text
    done = wait_for(client, response.json()["id"], timeout=60.0)
    assert done["status"] == "succeeded", done
    return client.get(done["links"]["result"]).json()


def test_a_first_start_answers_before_the_kernels_are_compiled_and_compiles_once(tmp_path):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    server = Server(data_dir=tmp_path / "data", workers=2,
                    env={"NUMBA_CACHE_DIR": str(cache), "KEEPOUT_LOG_LEVEL": "info", "KEEPOUT_RECORDINGS": "false"})
    server.start()
    try:
        with server.client() as client:
            first = _solve(client, paper_scenario())
            # Answered while the kernels were still compiling: the Riccati path declined, another answered.
            assert first["status"] == "solved" and first["diagnostics"]["solver"] != "riccati-ipm"
            assert first["diagnostics"]["notes"][0] == "riccati-ipm stopped with 'kernels still compiling'"
            assert first["diagnostics"]["kkt_residual"] <= 1e-6
            deadline = time.monotonic() + COMPILE_TIMEOUT_S
            while len(re.findall("Riccati kernels ready", server.log_path.read_text())) < 2:
                assert time.monotonic() < deadline, f"kernels not ready in {COMPILE_TIMEOUT_S} s:\n{server.log()}"
                time.sleep(0.5)
            log = server.log_path.read_text()
            assert log.count("Riccati kernels ready: compiled") == 1, log[-4000:]
            assert log.count("Riccati kernels ready: loaded from cache") == 1, log[-4000:]
            # Once ready, every worker answers by the Riccati path.
            later = [_solve(client, paper_scenario()) for _ in range(4)]
            assert {result["diagnostics"]["solver"] for result in later} == {"riccati-ipm"}
    finally:
        server.stop()
