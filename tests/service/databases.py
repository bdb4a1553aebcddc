"""The job store's databases for tests: SQLite in a temporary directory, and a fresh schema of the real
PostgreSQL per test (so runs, and engineers sharing the server, never see each other's jobs).

PostgreSQL is at ``KEEPOUT_TEST_POSTGRES_URL`` (default: the local server, database ``test``). In CI
(``CI=true``) a PostgreSQL that does not answer fails the tests that need it; elsewhere they skip, saying why.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from urllib.parse import quote

import pytest
import sqlalchemy as sa

POSTGRES_URL = os.environ.get("KEEPOUT_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
BACKENDS = ("sqlite", "postgresql")


def _admin_engine() -> sa.Engine:
    engine = sa.create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as connection:
            connection.execute(sa.text("SELECT 1"))
    except sa.exc.OperationalError as error:
        reason = f"PostgreSQL at {POSTGRES_URL} does not answer ({type(error.orig).__name__})"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason}; CI must run the PostgreSQL tests")
        pytest.skip(reason)
    return engine


@contextmanager
def postgres_schema() -> Iterator[str]:
    """The URL of a new, empty schema of the test PostgreSQL, dropped afterwards."""
    engine = _admin_engine()
    schema = f"keepout_test_{uuid.uuid4().hex[:12]}"
    with engine.connect() as connection:
        connection.execute(sa.text(f'CREATE SCHEMA "{schema}"'))
    try:
        yield f"{POSTGRES_URL}?options={quote(f'-csearch_path={schema}')}"
    finally:
        with engine.connect() as connection:
            connection.execute(sa.text(f'DROP SCHEMA "{schema}" CASCADE'))
        engine.dispose()


@contextmanager
def database_url(backend: str, tmp_path) -> Iterator[str]:
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'jobs.sqlite3'}"
    else:
        with postgres_schema() as url:
            yield url
