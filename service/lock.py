"""One ``keepout serve`` per data directory (an exclusive lock on ``<data_dir>/keepout.lock``), and one
worker pool per shared PostgreSQL store (an advisory lock).

A second server on the same directory would re-queue the first one's running jobs at start-up and run
them twice. The lock is an ``flock``, so the kernel drops it when its holder dies, even by ``kill -9``:
a restart after a crash is never refused.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

LOCK_FILE_NAME = "keepout.lock"


class DataDirectoryInUse(Exception):
    """Another process holds the data directory's lock."""


class DataDirectoryLock:
    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_FILE_NAME
        self._fd: int | None = None

    def acquire(self) -> DataDirectoryLock:
        """Take the lock, or raise DataDirectoryInUse naming the directory (never waits)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by worker processes
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DataDirectoryInUse(
                f"another keepout serve (pid {holder}) is using the data directory {self.data_dir} "
                f"(it holds {self.path}); stop it, or give this one another --data-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class DatabaseInUse(Exception):
    """Another server's worker pool already runs jobs from this PostgreSQL database."""


# pg_try_advisory_lock key of the process pool (fixed; no other code of the database uses it).
_POOL_LOCK_KEY = 0x6B65_6570_6F75_7404


class DatabasePoolLock:
    """The data-directory lock's counterpart for a shared PostgreSQL store: one process pool per database.

    A process pool re-queues, at its start, every run no live worker of its own holds; a second pool on
    the same database would take the first one's running jobs for interrupted ones. A session-level
    advisory lock, held on a connection of its own for the pool's life, forbids that; PostgreSQL drops
    it when the connection dies, so a restart after ``kill -9`` is never refused. API processes without
    workers (``--workers 0``) do not take it.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._connection: Connection | None = None

    def acquire(self) -> DatabasePoolLock:
        connection = self.engine.connect()
        held = connection.execute(sa.text("SELECT pg_try_advisory_lock(:key)"), {"key": _POOL_LOCK_KEY}).scalar()
        connection.commit()
        if not held:
            connection.close()
            raise DatabaseInUse(
                "another keepout serve runs a worker pool on this PostgreSQL database; start this one with "
                "--workers 0 (an API replica), or give it another database")
        self._connection = connection
        return self

    def release(self) -> None:
        if self._connection is not None:
            try:
                self._connection.execute(sa.text("SELECT pg_advisory_unlock(:key)"), {"key": _POOL_LOCK_KEY})
                self._connection.commit()
            finally:
                self._connection.close()
                self._connection = None
