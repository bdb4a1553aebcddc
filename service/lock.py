"""One ``keepout serve`` per data directory: an exclusive lock on ``<data_dir>/keepout.lock``.

A second server on the same directory would re-queue the first one's running jobs at start-up and run
them twice. The lock is an ``flock``, so the kernel drops it when its holder dies, even by ``kill -9``:
a restart after a crash is never refused.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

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
