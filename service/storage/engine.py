"""An engine for the job store's URL: SQLite (embedded, the default) or PostgreSQL through psycopg 3.

SQLite: WAL, ``synchronous`` per process (FULL for submissions, NORMAL for workers), foreign keys on,
a 30 s busy timeout. The driver's own transaction handling is turned off so that a write transaction
can be ``BEGIN IMMEDIATE`` (the write lock up front: read-then-write never deadlocks on upgrade) while a
plain read runs on its own, as it did before this layer.

Every driver error leaves the engine as a StorageError, so the service handles one exception type.
"""

from __future__ import annotations

import errno
import sqlite3
from pathlib import Path
from typing import Any, Literal

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import Engine, ExceptionContext

from service.storage.errors import StorageError

Synchronous = Literal["NORMAL", "FULL"]
# An execution option: this connection's transactions take SQLite's write lock at BEGIN.
IMMEDIATE = "keepout_immediate"
_SQLITE_FULL = 13
_PG_DISK_FULL = "53100"
_PG_UNREACHABLE_CLASSES = ("08", "57P")  # connection exceptions; admin/crash shutdown


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{Path(path)}"


def normalised_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 here: SQLAlchemy's default for them is psycopg2."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


def open_engine(url: str, *, synchronous: Synchronous = "FULL") -> Engine:
    url = normalised_url(url)
    backend = sa.make_url(url).get_backend_name()
    if backend == "sqlite":
        engine = sa.create_engine(url, connect_args={"timeout": 30.0}, pool_size=8, max_overflow=56)
        _configure_sqlite(engine, synchronous)
    elif backend == "postgresql":
        # pre_ping: after a PostgreSQL restart a pooled connection is dead; test it before use.
        engine = sa.create_engine(url, pool_size=8, max_overflow=24, pool_pre_ping=True, pool_timeout=10)
    else:
        raise ValueError(f"unsupported database {backend!r}: use sqlite:///PATH or postgresql://...")
    event.listen(engine, "handle_error", _as_storage_error)
    return engine


def _configure_sqlite(engine: Engine, synchronous: Synchronous) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: sqlite3.Connection, _: Any) -> None:
        dbapi_connection.isolation_level = None  # no implicit BEGIN from the driver: we say when
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        # In WAL mode NORMAL survives a killed process; FULL also survives power loss.
        cursor.execute(f"PRAGMA synchronous={synchronous}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: sa.Connection) -> None:
        # Without IMMEDIATE nothing is begun: each statement commits by itself, as sqlite3 does in autocommit.
        if connection.get_execution_options().get(IMMEDIATE):
            connection.exec_driver_sql("BEGIN IMMEDIATE")


def _as_storage_error(context: ExceptionContext) -> None:
    original = context.original_exception
    if isinstance(original, StorageError):
        return
    raise StorageError(str(original), full=_is_full(original),
                       unreachable=bool(context.is_disconnect) or _is_unreachable(original)) from original


def _is_full(error: BaseException) -> bool:
    if isinstance(error, sqlite3.Error):
        return getattr(error, "sqlite_errorcode", None) == _SQLITE_FULL or "full" in str(error).lower()
    if getattr(error, "sqlstate", None) == _PG_DISK_FULL:
        return True
    return isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)


def _is_unreachable(error: BaseException) -> bool:
    sqlstate = getattr(error, "sqlstate", None)
    if sqlstate is not None:
        return sqlstate.startswith(_PG_UNREACHABLE_CLASSES)
    # psycopg's OperationalError without a state: the connection could not be made or was lost.
    return type(error).__module__.startswith("psycopg") and type(error).__name__ == "OperationalError"
