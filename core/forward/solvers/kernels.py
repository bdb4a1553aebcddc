"""The compiled Riccati kernels' readiness: loaded once per process, compiled once per machine.

numba compiles the kernels on first use (about 20 s each: planar, planar pair and spatial) and caches the machine
code on disk. A library call simply waits for that. A server cannot: its workers load the kernels
in a background thread (``load(..., background=True)``) and, until they are ready, the Riccati path
declines and the pipeline answers with its other paths. A file lock makes one process compile
while the others wait and then load the cached code, instead of each compiling the same kernels.
"""

from __future__ import annotations

import fcntl
import logging
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

_log = logging.getLogger("keepout.kernels")
_ready = threading.Event()
_deferred = False  # True once loading moved to the background: until ready, callers must not block


def available() -> bool:
    """Whether the Riccati path may run now without waiting for a compile."""
    return not _deferred or _ready.is_set()


def ready() -> bool:
    return _ready.is_set()


def signatures_compiled(*functions) -> int:
    """How many signatures these numba functions compiled in this process, rather than loaded from the
    on-disk cache: a warm-up reports the difference across its calls."""
    return sum(sum(function.stats.cache_misses.values()) for function in functions)


def wait_until_available(timeout_s: float = 600.0) -> None:
    """Block until the Riccati path runs (at once unless a background warm-up is still compiling): for
    work whose answers must not depend on when it ran, such as an experiment's trials. Raises
    TimeoutError past ``timeout_s`` (a compile takes ~40 s)."""
    if _deferred and not _ready.wait(timeout_s):
        raise TimeoutError(f"the Riccati kernels were not ready after {timeout_s:g} s")


def load(warm: Callable[[], str], *, background: bool = False, lock_path: Path | None = None) -> threading.Thread | None:
    """Run ``warm`` (compiles or loads the kernels; returns 'compiled' or 'loaded from cache') under the
    lock; in a daemon thread when ``background``, in which case the thread is returned."""
    global _deferred
    if not background:
        _load(warm, lock_path)
        return None
    _deferred = True
    thread = threading.Thread(target=_load, args=(warm, lock_path), name="keepout-kernels", daemon=True)
    thread.start()
    return thread


def _load(warm: Callable[[], str], lock_path: Path | None) -> None:
    started = time.perf_counter()
    with _exclusive(lock_path):
        waited = time.perf_counter() - started
        _log.info("loading the KKT check and the Riccati kernels (planar, spatial); a fresh install compiles them, ~20 s each")
        how = warm()
    _log.info("Riccati kernels ready: %s in %.1f s (%.1f s waiting for another process)",
              how, time.perf_counter() - started, waited)
    _ready.set()


@contextmanager
def _exclusive(lock_path: Path | None):
    if lock_path is None:
        yield
        return
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)  # blocks without the GIL: the process keeps serving meanwhile
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
