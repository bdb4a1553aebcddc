"""Recordings are rendered on their first download, each in a short-lived process, and the file is kept.

A rerun ``RecordingStream`` leaves ~0.4-1 MB behind in the process that made it, whatever is closed,
so a long-lived worker writing one per job grew without bound. Here each recording is made by a
fresh ``python -m service.recording`` that exits when the file is whole; the API serves the file
from then on. At most ``MAX_CONCURRENT_RENDERS`` run at once, and one job is rendered once even if
many clients ask for it together. An infeasible job's render also solves its least-violating plan to
draw it (one soft solve), within the same timeout.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
from pathlib import Path

# service.recording writes <id>.rrd as <id>.rrd.partial, renamed once whole: a kill mid-write leaves one.
PARTIAL_SUFFIX = ".partial"
MAX_CONCURRENT_RENDERS = 2
_log = logging.getLogger("keepout.recorder")


class RecordingFailed(Exception):
    """The rendering process failed or overran its time; the log has its output."""


def recording_path(directory: Path, job_id: str) -> Path:
    return directory / f"{job_id}.rrd"


class Recorder:
    def __init__(self, directory: Path, timeout_s: float) -> None:
        self.directory, self.timeout_s = directory, timeout_s
        self._slots: asyncio.Semaphore | None = None
        self._pending: dict[str, asyncio.Future[Path]] = {}

    async def ensure(self, job_id: str, kind: str, request: str, result: str) -> Path:
        """The job's recording file, rendered first if it does not exist yet."""
        path = recording_path(self.directory, job_id)
        if path.is_file():
            return path
        pending = self._pending.get(job_id)
        if pending is not None:
            return await asyncio.shield(pending)
        future: asyncio.Future[Path] = asyncio.get_running_loop().create_future()
        self._pending[job_id] = future
        try:
            await self._render(job_id, kind, request, result, path)
            future.set_result(path)
        except BaseException as error:
            future.set_exception(error)
            raise
        finally:
            del self._pending[job_id]
            if future.done() and not future.cancelled():
                future.exception()  # retrieved, so a failure nobody else awaited is not reported as lost
        return path

    async def _render(self, job_id: str, kind: str, request: str, result: str, path: Path) -> None:
        if self._slots is None:
            self._slots = asyncio.Semaphore(MAX_CONCURRENT_RENDERS)
        payload = json.dumps({"job_id": job_id, "kind": kind, "request": request, "result": result, "path": str(path)})
        async with self._slots:
            self.directory.mkdir(parents=True, exist_ok=True)
            process = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "service.recording", stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
            try:
                _, errors = await asyncio.wait_for(process.communicate(payload.encode()), self.timeout_s)
            except TimeoutError:
                process.kill()
                await process.wait()
                raise RecordingFailed(f"rendering took longer than {self.timeout_s:g} s") from None
        if process.returncode != 0 or not path.is_file():
            _log.error("rendering the recording of job %s failed (exit %s): %s", job_id, process.returncode,
                       errors.decode(errors="replace")[-2000:])
            raise RecordingFailed("rendering failed")
