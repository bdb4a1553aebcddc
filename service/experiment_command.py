"""``keepout experiment KIND``: one of the paper's studies, run here, its files written to a folder.

Trials run in parallel over processes; a progress bar with an estimated time to finish goes to stderr.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError

from schemas.experiment import ExperimentRequest


def add_to(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "experiment", help="run one of the paper's studies (noise, velocity, generalize, 3d) and write its CSV, PNG and recordings",
        description="Run one of the paper's studies. Writes CSV tables, PNG figures, summary.json and, for generalize and 3d, "
                    "a recording of the plan (plan.rrd) into OUTDIR.")
    parser.add_argument("kind", choices=["noise", "velocity", "generalize", "3d"])
    parser.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="folder for the files (created if missing)")
    parser.add_argument("--trials", type=int, help="trials per level (noise, velocity)")
    parser.add_argument("--levels", nargs="+", metavar="SIGMA",
                        help="noise levels in m (noise; default Table I's 0:5:40; 'table-i' or 'text' for the paper's two lists) "
                             "or velocity sigmas in m/s (velocity; default 0:0.1:1)")
    parser.add_argument("--robots", type=int, nargs="+", metavar="N", help="fleet sizes (velocity; default 2..6) or the one fleet size (generalize)")
    parser.add_argument("--setup", choices=["paper", "reference"], help="paper: Table I; reference: the reference code's set-up")
    parser.add_argument("--method", choices=["auto", "adam"], help="learn method (noise; default auto)")
    parser.add_argument("--adam-steps", type=int, help="iterations of adam (default 30, as in the paper)")
    parser.add_argument("--learn-initial-state", action="store_true", help="learn the initial states too (noise)")
    parser.add_argument("--noise", type=float, help="noise on the demonstration in m (generalize, 3d)")
    parser.add_argument("--seed", type=int, help="root seed: the same seed gives the same CSV (default 0)")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="processes for the trials")
    parser.set_defaults(handler=run_command)


def request_from(args: argparse.Namespace) -> dict:
    request: dict = {"kind": args.kind}
    options = {
        "trials_per_level": args.trials, "setup": args.setup, "method": args.method, "adam_steps": args.adam_steps, "seed": args.seed,
        "noise_m": args.noise,
    }
    if args.kind == "noise" and args.levels and args.levels[0] in ("table-i", "text"):
        options["levels_preset"] = args.levels[0]
    elif args.kind == "noise":
        options["noise_levels_m"] = args.levels
        options["learn_initial_state"] = args.learn_initial_state or None
    elif args.kind == "velocity":
        options["velocity_sigmas_m_s"] = args.levels  # strings: validation converts them or names the bad one
        options["robot_counts"] = args.robots
    elif args.kind == "generalize" and args.robots:
        options["robots"] = args.robots[0]
    request.update({key: value for key, value in options.items() if value is not None})
    return request


def run_command(args: argparse.Namespace) -> int:
    from core.experiments.run import run_experiment
    from service.cli import EXIT_FAULT, EXIT_INVALID, EXIT_OK, format_validation_error  # here: cli imports this module

    try:
        config = TypeAdapter(ExperimentRequest).validate_python(request_from(args))
    except ValidationError as error:
        print(f"error: {format_validation_error(error)}", file=sys.stderr)
        return EXIT_INVALID
    folder = Path(args.output)
    started = time.monotonic()

    shown = [0.0]
    # On a terminal the bar is redrawn in place a few times a second; in a log, a line every 10 s.
    interval_s, end = (0.25, "\r") if sys.stderr.isatty() else (10.0, "\n")

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        if now - shown[0] < interval_s and done < total:
            return
        shown[0] = now
        elapsed = now - started
        eta = elapsed / done * (total - done) if done else float("nan")
        filled = int(30 * done / total) if total else 30
        bar = f"[{'#' * filled}{'.' * (30 - filled)}] {done}/{total} trials, {elapsed:.0f} s, about {eta:.0f} s to go"
        sys.stderr.write(f"\r{bar} " if end == "\r" else f"{bar}\n")
        sys.stderr.flush()

    stop = _InterruptToStop()
    with stop:
        run = run_experiment(config, workers=max(1, args.workers), progress=progress, should_stop=stop.requested)
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    written = run.write(folder)
    for name, (scenario, result) in run.recordings.items():
        written.append(_record(folder / f"{name}.rrd", scenario, result))
    stopped = " (stopped by Ctrl-C: the trials done are kept)" if run.cancelled else ""
    print(f"{run.kind}: {run.trials_done}/{run.trials_total} trials in {run.elapsed_s:.1f} s{stopped}")
    for path in written:
        print(f"  wrote {path}")
    return EXIT_FAULT if run.cancelled else EXIT_OK


class _InterruptToStop:
    """The first Ctrl-C asks the run to stop after the trials that are running (their rows are kept and
    written); a second one interrupts at once."""

    def __init__(self) -> None:
        self._requested = False
        self._previous: Any = None

    def requested(self) -> bool:
        return self._requested

    def _handle(self, signum: int, frame: Any) -> None:
        if self._requested:
            raise KeyboardInterrupt
        self._requested = True
        print("\nstopping after the running trials (Ctrl-C again to quit now)", file=sys.stderr)

    def __enter__(self) -> _InterruptToStop:
        self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *_: object) -> None:
        signal.signal(signal.SIGINT, self._previous)


def _record(path: Path, scenario: dict, result) -> Path:
    from schemas import Scenario
    from service.recording import write_solve_recording

    write_solve_recording(path, path.stem, Scenario.model_validate(scenario), result)
    return path
