"""The keepout command: solve, learn, export, serve, worker and experiment.

Exit codes: 0 solved (or learned), 3 infeasible, 4 learned but the fit is poor (poor_fit: far above the
noise floor, no intervals), 2 invalid input (with the field path), 1 anything else.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from core.errors import InvalidModelError
from service import experiment_command

EXIT_OK, EXIT_FAULT, EXIT_INVALID, EXIT_INFEASIBLE, EXIT_POOR_FIT = 0, 1, 2, 3, 4


def _read_json(path: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SystemExit(_fail(EXIT_INVALID, f"{path}: no such file")) from None
    except json.JSONDecodeError as error:
        raise SystemExit(_fail(EXIT_INVALID, f"{path}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno})")) from None


def _read_request(path: str, model: Any) -> Any:
    """A request file validated as the API validates a body: strict JSON types (0 is not false, "5" is not 5)."""
    _read_json(path)  # its own messages for a missing file and for text that is not JSON
    try:
        return model.model_validate_json(Path(path).read_bytes(), strict=True)
    except ValidationError as error:
        raise SystemExit(_fail(EXIT_INVALID, format_validation_error(error))) from None


def _fail(code: int, message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return code


def format_validation_error(error: ValidationError) -> str:
    from service.problems import field_path  # here: the problems module imports FastAPI, which solve/learn never need

    lines = [f"invalid input ({error.error_count()} problem(s)):"]
    for item in error.errors():
        lines.append(f"  {field_path(item['loc'])}: {item['msg']}")
    return "\n".join(lines)


def _write(result: Any, output: str | None, as_json: bool) -> None:
    """The full result to ``output`` if given, and to stdout with --json."""
    text = result.model_dump_json(indent=2)
    if output:
        Path(output).write_text(text + "\n")
    if as_json:
        print(text)


# Printed numbers are rounded to what they mean: metres to the millimetre, times to the millisecond,
# rates to 5 significant digits; a residual needs only its order of magnitude.
def _millimetres(value: float) -> str:
    return f"{round(value, 3) + 0.0:.3f}"  # + 0.0: no "-0.000"


def _metres(value: float | None) -> str:
    return "n/a" if value is None else _millimetres(value) + " m"


def _significant(value: float | None, digits: int = 5) -> str:
    return "n/a" if value is None else f"{value:.{digits}g}"


def _interval(bounds: list[float] | None, form: str) -> str:
    return "" if bounds is None else " [" + ", ".join(format(bound, form) for bound in bounds) + "]"


def _solve_summary(result: Any) -> str:
    d = result.diagnostics
    lines = [f"status: {result.status}", f"message: {result.message}"]
    if result.robots:
        residual = "n/a" if d.kkt_residual is None else f"{d.kkt_residual:.1e}"
        planar = "" if d.min_planar_separation_m is None else f" (x-y: {_metres(d.min_planar_separation_m)})"
        lines.append(f"objective {_significant(d.objective, 6)} | KKT residual {residual} | min separation "
                     f"{_metres(d.min_separation_m)}{planar} | solver {d.solver} | {d.solve_ms:.0f} ms")
        for robot in result.robots:
            end = ", ".join(_millimetres(v) for v in robot.positions_m[-1])
            lines.append(f"  {robot.id}: ends at ({end}) m" + ("" if robot.goal_miss_m is None else
                                                                f", {_metres(robot.goal_miss_m)} from its goal"))
        for plane in result.hyperplanes:
            lines.append(f"  {plane.ego}->{plane.obstacle}: min margin {_metres(plane.min_margin_m)}, "
                         f"active at {len(plane.active_steps)} step(s)")
    for violation in result.violations[:10]:
        lines.append(f"  violation {violation.ego}->{violation.obstacle} k={violation.step}: {_metres(violation.violation_m)}")
    if len(result.violations) > 10:
        lines.append(f"  ... {len(result.violations) - 10} more violation(s)")
    return "\n".join(lines)


def _learn_summary(result: Any) -> str:
    lines = [f"status: {result.status}", f"message: {result.message}"]
    if result.fit_rms_m is not None:
        lines.append(f"fit RMS {_metres(result.fit_rms_m)} | {result.iterations} iteration(s) | "
                     f"{result.diagnostics.forward_solves} forward solve(s) | {result.diagnostics.learn_ms:.0f} ms")
    for plane in result.hyperplanes:
        lines.append(f"  {plane.ego}->{plane.obstacle}: rotation_rate {plane.rotation_rate_rad_s:.5g} rad/s"
                     f"{_interval(plane.rotation_rate_ci95, '.5g')}, koz_radius {plane.koz_radius_m:.3f} m"
                     f"{_interval(plane.koz_radius_ci95, '.3f')}")
    return "\n".join(lines)


def cmd_solve(args: argparse.Namespace) -> int:
    import core
    from schemas import Scenario

    data = _read_request(args.scenario, Scenario)
    try:
        result = core.solve(data, soft=args.soft)
    except ValidationError as error:
        return _fail(EXIT_INVALID, format_validation_error(error))
    _write(result, args.output, args.json)
    print(_solve_summary(result), file=sys.stderr if args.json else sys.stdout)
    return {"solved": EXIT_OK, "infeasible": EXIT_INFEASIBLE}.get(result.status, EXIT_FAULT)


def cmd_learn(args: argparse.Namespace) -> int:
    import core
    from schemas import LearnRequest

    data = _read_request(args.request, LearnRequest)
    try:
        result = core.learn(data, progress=_progress_bar if not args.quiet else None)
    except ValidationError as error:
        return _fail(EXIT_INVALID, format_validation_error(error))
    except InvalidModelError as error:
        return _fail(EXIT_INVALID, str(error))
    if not args.quiet:
        _progress_bar(1.0, result.status)
        print(file=sys.stderr)
    _write(result, args.output, args.json)
    print(_learn_summary(result), file=sys.stderr if args.json else sys.stdout)
    return {"converged": EXIT_OK, "max_iterations": EXIT_OK, "poor_fit": EXIT_POOR_FIT}.get(result.status, EXIT_FAULT)


def cmd_export(args: argparse.Namespace) -> int:
    from service.exports import ExportUnavailable, export, plan_from_files

    result, request = _read_json(args.result), _read_json(args.scenario)
    try:
        plan = plan_from_files(request, result, label=Path(args.result).stem)
        exported = export(plan, args.format, args.robot)
    except ValidationError as error:
        return _fail(EXIT_INVALID, format_validation_error(error))
    except ExportUnavailable as refusal:
        where = f"{args.scenario}: {refusal.field}: " if refusal.field and refusal.field != "robot" else ""
        return _fail(EXIT_INVALID, where + refusal.detail)
    Path(args.output).write_bytes(exported.content)
    print(f"wrote {args.output} ({exported.media_type.split(';')[0]}, {len(exported.content):,} bytes)")
    return EXIT_OK


def _progress_bar(fraction: float, message: str) -> None:
    width = 30
    filled = int(round(width * min(max(fraction, 0.0), 1.0)))
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% {message[:60]:60s}")
    sys.stderr.flush()


def cmd_serve(args: argparse.Namespace) -> int:
    from service.server import run

    return run(host=args.host, port=args.port, data_dir=args.data_dir, workers=args.workers)


def cmd_worker(args: argparse.Namespace) -> int:
    from service.queue.worker import run

    return run(queues=args.queues.split(",") if args.queues else None, concurrency=args.concurrency)


def build_parser() -> argparse.ArgumentParser:
    from service.version import package_version

    doc = __doc__ or ""
    parser = argparse.ArgumentParser(prog="keepout", description=doc.splitlines()[0], epilog=doc.split("\n\n")[1].strip())
    parser.add_argument("--version", action="version", version=f"keepout {package_version()}",
                        help="print the installed version and exit")
    commands = parser.add_subparsers(dest="command", required=True)
    solve = commands.add_parser("solve", help="solve a scenario's game and print a summary",
                                description="Solve a scenario's game; print a one-screen summary (--json: the full result).")
    solve.add_argument("scenario", help="scenario JSON file")
    solve.add_argument("-o", "--output", help="also write the full SolveResult JSON to this file")
    solve.add_argument("--json", action="store_true", help="print the full SolveResult JSON instead of the summary")
    solve.add_argument("--soft", action="store_true", help="if infeasible, return the least-violating plan")
    solve.set_defaults(handler=cmd_solve)
    learn = commands.add_parser("learn", help="learn hyperplane parameters from observed trajectories",
                                description="Learn (omega, rho) from observed trajectories; print a summary (--json: the full result).")
    learn.add_argument("request", help="LearnRequest JSON file")
    learn.add_argument("-o", "--output", help="also write the full LearnResult JSON to this file")
    learn.add_argument("--json", action="store_true", help="print the full LearnResult JSON instead of the summary")
    learn.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    learn.set_defaults(handler=cmd_learn)
    exporter = commands.add_parser(
        "export", help="write a result's plan as CCSDS OEM, CZML or CSV",
        description="Write the plan of RESULT.json (a SolveResult, or a LearnResult's learned trajectory) in a format "
                    "mission-planning tools load. OEM: a zip of one file per robot, or --robot's file. The frames are "
                    "defined in docs/frames.md.")
    exporter.add_argument("result", metavar="RESULT.json", help="SolveResult or LearnResult JSON file (keepout solve/learn -o, or GET .../result)")
    exporter.add_argument("--scenario", required=True, metavar="SCENARIO.json",
                          help="the scenario (or learn request) JSON the result was computed from: epoch, chief, orbit")
    exporter.add_argument("--format", required=True, choices=["oem", "oem-inertial", "czml", "csv"],
                          help="oem: RIC relative to the chief; oem-inertial: EME2000; czml: Cesium; csv: one row per robot per step")
    exporter.add_argument("--robot", help="OEM only: this robot's file instead of the zip of all")
    exporter.add_argument("-o", "--output", required=True, help="the file to write")
    exporter.set_defaults(handler=cmd_export)
    serve = commands.add_parser("serve", help="run the HTTP service (settings also from KEEPOUT_* variables)")
    serve.add_argument("--host", default=None, help="default 127.0.0.1")
    serve.add_argument("--port", type=int, default=None, help="default 8000")
    serve.add_argument("--data-dir", default=None, help="where jobs, results and recordings live")
    serve.add_argument("--workers", type=int, default=None, help="worker processes that run jobs")
    serve.set_defaults(handler=cmd_serve)
    worker = commands.add_parser("worker", help="run a Celery worker for KEEPOUT_BROKER_URL (jobs from the shared store)")
    worker.add_argument("--queues", default=None, help="comma-separated lanes to consume: small, big (default both)")
    worker.add_argument("--concurrency", type=int, default=None, help="worker processes (default: CPU count)")
    worker.set_defaults(handler=cmd_worker)
    experiment_command.add_to(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        return _fail(EXIT_FAULT, "interrupted")
    except BrokenPipeError:
        # The reader went away (keepout solve X.json | head): no traceback. As Python's docs advise, stdout
        # goes to devnull so that the final flush cannot fail again, and the exit code says output was lost.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAULT


if __name__ == "__main__":
    sys.exit(main())
