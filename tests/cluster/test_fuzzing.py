"""The hardening issue's schemathesis run against an API replica of the cluster (PostgreSQL store,
jobs run by a Celery worker): the same checks, the same bounds, as on the embedded default."""

from __future__ import annotations

import pytest

from tests.service.server import Server
from tests.service.test_fuzzing import fuzz

# Long checks against the real servers: .ci/run's long pass (pytest -m reliability).
pytestmark = pytest.mark.reliability


def test_schemathesis_finds_no_failure_on_the_cluster(fresh_cluster, tmp_path):
    fresh_cluster.worker()
    fuzz(Server(data_dir=tmp_path / "fuzzed", workers=0, env=fresh_cluster.env), tmp_path)
