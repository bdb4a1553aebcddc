"""An experiment job inside a worker: the study run trial by trial under the store's cancellation flag,
its plan's recording rendered in a short-lived process, and what is stored kept within bounds.

The worker (service.workers.run_job, on either execution backend) calls ``run`` and stores what it
returns. A cancelled run stops after its current trial and keeps the trials done: its result and
artifacts are stored on the cancelled job (``keep_cancelled``).
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from core.experiments.artifacts import MEDIA_TYPES, finite
from schemas.experiment import ExperimentArtifact, ExperimentResult
from service.cost import Experiment
from service.store import Artifact, ClaimedJob, JobStore, StorageError
from service.workers import RunStopped

if TYPE_CHECKING:
    from core.experiments.trials import TrialRunner

# Artifacts are KB to a few MB (the default velocity sweep's 1,100-trial CSV is 51 kB, a figure 40-130 kB,
# the 6-robot plan's recording 0.55 MB): a bigger one is not stored, and the result's summary says why,
# rather than filling the job store.
MAX_ARTIFACT_BYTES = 16 * 2**20
MAX_JOB_ARTIFACTS_BYTES = 64 * 2**20
_KEEP_RETRY_S = 0.5
_KEEP_ATTEMPTS = 20
_log = logging.getLogger("keepout.experiments")


@dataclass(frozen=True)
class ExperimentOutcome:
    result_json: str
    artifacts: list[Artifact]
    cancelled: bool  # stopped early: by a cancel, or out of time
    out_of_time: bool
    message: str


class TrialProgress:
    """run_experiment's ``progress`` and ``should_stop`` over the worker's throttled progress reporter.

    A report the store refuses (the job is no longer this run's: cancelled, or timed out) raises
    RunStopped in the reporter; here it only asks the run to stop before its next trial, so the trials
    done are kept.
    """

    def __init__(self, report: Callable[[float, str], None], deadline: float | None = None) -> None:
        self._report, self._deadline = report, deadline
        self.stopped = self.out_of_time = False

    def __call__(self, done: int, total: int) -> None:
        if self.stopped:
            return
        try:
            self._report(done / total if total else 1.0, f"{done}/{total} trials")
        except RunStopped:
            self.stopped = True

    def should_stop(self) -> bool:
        if not self.stopped and self._deadline is not None and time.perf_counter() > self._deadline:
            self.stopped = self.out_of_time = True
        return self.stopped


def run(request: Experiment, report: Callable[[float, str], None], *, recordings: bool, recording_timeout_s: float,
        deadline: float | None = None, trial_runner: TrialRunner | None = None) -> ExperimentOutcome:
    """Run ``request`` and package its files: its trials in this process, or shared out over the
    workers by ``trial_runner`` (service.trial_sharing); the service's workers are the parallelism.

    Past ``deadline`` (time.perf_counter) no trial is started: the run ends with the trials done.
    """
    from core.experiments.run import run_experiment
    from core.experiments.trials import run_trials

    progress = TrialProgress(report, deadline)
    ran = run_experiment(request, workers=1, progress=progress, should_stop=progress.should_stop,
                         trial_runner=trial_runner or run_trials)
    files = dict(ran.files)
    not_kept: dict[str, str] = {}
    # A cancelled run is not kept waiting for a render: its CSV and figures are what it asked to keep.
    if recordings and not ran.cancelled:
        for name, (scenario, result) in ran.recordings.items():
            try:
                files[f"{name}.rrd"] = render_recording(name, scenario, result.model_dump_json(), timeout_s=recording_timeout_s)
            except RecordingNotRendered as error:
                not_kept[f"{name}.rrd"] = str(error)
    artifacts = _bounded(files, not_kept)
    summary = ran.summary if not not_kept else {**ran.summary, "artifacts_not_kept": not_kept}
    result = ExperimentResult(
        kind=ran.kind, trials_done=ran.trials_done, trials_total=ran.trials_total, cancelled=ran.cancelled,
        elapsed_s=ran.elapsed_s, summary=finite(summary),
        artifacts=[ExperimentArtifact(name=a.name, media_type=a.media_type, size_bytes=len(a.content)) for a in artifacts])
    message = f"{ran.trials_done}/{ran.trials_total} trials"
    if progress.out_of_time:
        message += " (stopped before its run's timeout, KEEPOUT_JOB_TIMEOUT_*: the trials done are kept)"
    if not_kept:
        message += f"; not kept: {', '.join(sorted(not_kept))} (see the result's summary)"
    return ExperimentOutcome(result.model_dump_json(), artifacts, ran.cancelled, progress.out_of_time, message)


def keep_cancelled(store: JobStore, job: ClaimedJob, outcome: ExperimentOutcome) -> bool:
    """Store a cancelled run's trials on its cancelled job; retried a while if the store cannot take them now."""
    message = f"cancelled by request; {outcome.message} kept"
    for _ in range(_KEEP_ATTEMPTS):
        try:
            return store.keep_cancelled_run(job.claim, message, result=outcome.result_json, artifacts=outcome.artifacts)
        except StorageError as error:
            _log.warning("keeping the trials of cancelled job %s: %s (retrying)", job.id, error)
            time.sleep(_KEEP_RETRY_S)
    return False


class RecordingNotRendered(Exception):
    """The rendering process failed or overran its time; the worker's log has its output."""


def render_recording(name: str, scenario: dict[str, Any], result_json: str, *, timeout_s: float) -> bytes:
    """A plan's Rerun recording, made by a fresh ``python -m service.recording`` (as the API's recorder
    does): a rerun stream leaves memory behind in the process that made it, and a worker lives long."""
    with tempfile.TemporaryDirectory(prefix="keepout-experiment-") as folder:
        path = Path(folder) / f"{name}.rrd"
        payload = json.dumps({"job_id": name, "kind": "solve", "request": json.dumps(scenario), "result": result_json,
                              "path": str(path)})
        try:
            done = subprocess.run([sys.executable, "-m", "service.recording"], input=payload.encode(), capture_output=True,
                                  timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            raise RecordingNotRendered(f"rendering took longer than {timeout_s:g} s") from None
        if done.returncode != 0 or not path.is_file():
            _log.error("rendering the experiment's %s recording failed (exit %s): %s", name, done.returncode,
                       done.stderr.decode(errors="replace")[-2000:])
            raise RecordingNotRendered("rendering failed")
        return path.read_bytes()


def _bounded(files: dict[str, bytes], not_kept: dict[str, str]) -> list[Artifact]:
    """The files as artifacts, each within MAX_ARTIFACT_BYTES and all within MAX_JOB_ARTIFACTS_BYTES;
    what is left out is named in ``not_kept`` with its size and the limit."""
    kept, total = [], 0
    for name, content in sorted(files.items(), key=lambda item: len(item[1])):
        if len(content) > MAX_ARTIFACT_BYTES:
            not_kept[name] = f"{len(content)} bytes, above the {MAX_ARTIFACT_BYTES} bytes an artifact may have"
        elif total + len(content) > MAX_JOB_ARTIFACTS_BYTES:
            not_kept[name] = f"{len(content)} bytes, beyond the {MAX_JOB_ARTIFACTS_BYTES} bytes of artifacts a job may keep"
        else:
            total += len(content)
            kept.append(Artifact(name, MEDIA_TYPES.get(Path(name).suffix, "application/octet-stream"), content))
    return sorted(kept, key=lambda artifact: artifact.name)
