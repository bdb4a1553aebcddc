"""The one exception the job store raises when its database cannot answer, whichever database it is."""

from __future__ import annotations


class StorageError(Exception):
    """The database refused or could not take a statement (full disk, locked, unreachable, constraint).

    ``full`` says the cause is lack of space (SQLite's SQLITE_FULL, ENOSPC, PostgreSQL's disk_full);
    ``unreachable`` that the server could not be reached or dropped the connection. The driver's
    message stays in ``str(error)`` for the log: it may name files or hosts, so it is never sent to clients.
    """

    def __init__(self, message: str, *, full: bool = False, unreachable: bool = False) -> None:
        super().__init__(message)
        self.full, self.unreachable = full, unreachable
