"""Bring a job store's schema to the current revision with Alembic (``migrations/``), once per start.

Several API processes may start at once against one PostgreSQL: each takes a transaction-scoped
advisory lock first, so one migrates and the others then find the schema current. On SQLite the
migration runs inside ``BEGIN IMMEDIATE``, which serialises it the same way.
"""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Engine

from service.storage.engine import IMMEDIATE

MIGRATIONS = Path(__file__).with_name("migrations")
# pg_advisory_xact_lock keys: any 64-bit numbers, fixed, that no other code of this database uses.
MIGRATION_LOCK_KEY = 0x6B65_6570_6F75_7401


def _config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    return config


def head() -> str:
    revision = ScriptDirectory.from_config(_config()).get_current_head()
    assert revision is not None
    return revision


def current(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def upgrade(engine: Engine) -> None:
    config = _config()
    with engine.execution_options(**{IMMEDIATE: True}).begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
        config.attributes["connection"] = connection
        command.upgrade(config, "head")
