"""One shared server for the API tests (API key required, small limits, logging at info), started once per session."""

from __future__ import annotations

import httpx
import pytest

from service.store import JobStore
from tests.service.databases import BACKENDS, database_url
from tests.service.server import API_KEY, Server

# Small enough that tests can exceed them cheaply, large enough for the slow 2 x 2000-step scenario.
SHARED_ENV = {
    "KEEPOUT_API_KEY": API_KEY,
    "KEEPOUT_MAX_BODY_BYTES": "200000",
    "KEEPOUT_MAX_ROBOT_STEPS": "5000",
    "KEEPOUT_BODY_TIMEOUT_S": "2",
    "KEEPOUT_LOG_LEVEL": "info",  # test_openapi reads the job and request lines
}


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Server:
    running = Server(data_dir=tmp_path_factory.mktemp("shared") / "data", workers=2, env=SHARED_ENV).start()
    yield running
    running.stop()


@pytest.fixture
def client(server: Server) -> httpx.Client:
    with server.client(api_key=API_KEY) as authorised:
        yield authorised


@pytest.fixture
def anonymous(server: Server) -> httpx.Client:
    with server.client() as plain:
        yield plain


@pytest.fixture(params=BACKENDS)
def store(request, tmp_path) -> JobStore:
    """A fresh job store on SQLite and on the real PostgreSQL (test_store.py has its own, on its url fixture)."""
    with database_url(request.param, tmp_path) as url:
        opened = JobStore(url, synchronous="NORMAL")
        yield opened
        opened.close()
