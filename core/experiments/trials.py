"""Running an experiment's trials: each with its own random stream, serially or over processes,
with progress after every trial and a stop that keeps the trials already done.

A trial's stream is seeded by (root seed, level, trial), so every level draws fresh noise, and the
same root seed gives the same trials whatever the order or the number of processes that ran them.
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

Progress = Callable[[int, int], None]  # (trials done, trials in all)
ShouldStop = Callable[[], bool]
TrialFunction = Callable[[Any, "Trial"], dict]


@dataclass(frozen=True)
class Trial:
    """One trial: which level (an index into the experiment's levels), which repetition, and its seed."""

    level: int
    repetition: int
    seed: int


def trials_of(root_seed: int, levels: int, repetitions: int) -> list[Trial]:
    """Every (level, repetition) with a seed of its own, drawn from numpy's SeedSequence on the triple."""
    return [
        Trial(level, repetition, int(np.random.SeedSequence([root_seed, level, repetition]).generate_state(1, np.uint32)[0]))
        for level in range(levels) for repetition in range(repetitions)
    ]


class TrialRunner(Protocol):
    """What runs an experiment's trials: ``run_trials`` here (in this process or a local pool), or a
    caller's own, e.g. the service's, which shares them out over its workers through the job store."""

    def __call__(self, function: TrialFunction, config: Any, trials: Sequence[Trial], *, workers: int = 1,
                 progress: Progress | None = None, should_stop: ShouldStop | None = None) -> tuple[list[dict], bool]: ...


def run_trials(function: TrialFunction, config: Any, trials: Sequence[Trial], *, workers: int = 1,
               progress: Progress | None = None, should_stop: ShouldStop | None = None) -> tuple[list[dict], bool]:
    """``function(config, trial)`` for every trial; returns (rows in trial order, stopped early).

    ``function`` and ``config`` must be picklable when ``workers > 1``. ``should_stop`` is polled
    between trials (and while waiting for running ones), so a stop takes at most one trial's time.
    """
    rows: dict[int, dict] = {}
    stopped = False
    if workers <= 1:
        for index, trial in enumerate(trials):
            if should_stop is not None and should_stop():
                stopped = True
                break
            rows[index] = function(config, trial)
            if progress is not None:
                progress(len(rows), len(trials))
        return [rows[i] for i in sorted(rows)], stopped
    # spawn, not fork: the caller may hold threads (a server) or solver state that must not be copied.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_leave_interrupts_to_the_parent) as pool:
        pending: dict[Future, int] = {}
        queue = list(enumerate(trials))
        queue.reverse()
        while queue or pending:
            while queue and len(pending) < 2 * workers and not stopped:
                index, trial = queue.pop()
                pending[pool.submit(function, config, trial)] = index
            done, _ = wait(list(pending), timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                rows[pending.pop(future)] = future.result()
                if progress is not None:
                    progress(len(rows), len(trials))
            if not stopped and should_stop is not None and should_stop():
                stopped = True
                queue.clear()
                for future in list(pending):
                    if future.cancel():
                        pending.pop(future)
    return [rows[i] for i in sorted(rows)], stopped


def _leave_interrupts_to_the_parent() -> None:
    """In a trial process: Ctrl-C reaches the whole process group, and only the parent decides what it
    means (stop after the running trials), so a trial is never cut in half."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
