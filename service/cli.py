"""The ``keepout`` command: ``solve``, ``learn``, ``serve`` and ``experiment``.

Exit codes: 0 solved (or learned), 3 infeasible, 2 invalid input (with the field path), 1 anything else.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from core.errors import InvalidModelError
from service import experiment_command

EXIT_OK, EXIT_FAULT, EXIT_INVALID, EXIT_INFEASIBLE = 0, 1, 2, 3


def _read_json(path: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SystemExit(_fail(EXIT_INVALID, f"{path}: no such file")) from None
    except json.JSONDecodeError as error:
        raise SystemExit(_fail(EXIT_INVALID, f"{path}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno})")) from None


def _fail(code: int, message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return code


def format_validation_error(error: ValidationError) -> str:
    from service.problems import field_path  # here: the problems module imports FastAPI, which solve/learn never need

    lines = [f"invalid input ({error.error_count()} problem(s)):"]
    for item in error.errors():
        lines.append(f"  {field_path(item['loc'])}: {item['msg']}")
    return "\n".join(lines)


def _write(result: Any, output: str | None) -> None:
    text = result.model_dump_json(indent=2)
    if output:
        Path(output).write_text(text + "\n")
    else:
        print(text)


def _solve_summary(result: Any) -> str:
    d = result.diagnostics
    lines = [f"status: {result.status}", f"message: {result.message}"]
    if result.status == "solved" or result.robots:
        separation = d.min_separation_m if d.min_separation_m is None else round(d.min_separation_m, 3)
        lines.append(
            f"objective {d.objective:.6g} | KKT residual {d.kkt_residual:.1e} | min separation {separation} m"
            f" | solver {d.solver} | {d.solve_ms:.1f} ms"
        )
        for robot in result.robots:
            end = ", ".join(f"{v:.3f}" for v in robot.positions_m[-1])
            lines.append(f"  {robot.id}: ends at ({end}) m")
        for plane in result.hyperplanes:
            lines.append(
                f"  {plane.ego}->{plane.obstacle}: min margin {plane.min_margin_m:.3f} m, active at {len(plane.active_steps)} step(s)"
            )
    for violation in result.violations[:10]:
        lines.append(f"  violation {violation.ego}->{violation.obstacle} k={violation.step}: {violation.violation_m:.3f} m")
    if len(result.violations) > 10:
        lines.append(f"  ... {len(result.violations) - 10} more violation(s)")
    return "\n".join(lines)


def cmd_solve(args: argparse.Namespace) -> int:
    import core

    data = _read_json(args.scenario)
    try:
        result = core.solve(data, soft=args.soft)
    except ValidationError as error:
        return _fail(EXIT_INVALID, format_validation_error(error))
    _write(result, args.output)
    print(_solve_summary(result), file=sys.stderr if not args.output else sys.stdout)
    return {"solved": EXIT_OK, "infeasible": EXIT_INFEASIBLE}.get(result.status, EXIT_FAULT)


def cmd_learn(args: argparse.Namespace) -> int:
    import core

    data = _read_json(args.request)
    try:
        result = core.learn(data, progress=_progress_bar if not args.quiet else None)
    except ValidationError as error:
        return _fail(EXIT_INVALID, format_validation_error(error))
    except InvalidModelError as error:
        return _fail(EXIT_INVALID, str(error))
    if not args.quiet:
        _progress_bar(1.0, result.status)
        print(file=sys.stderr)
    _write(result, args.output)
    lines = [f"status: {result.status}", f"message: {result.message}"]
    for plane in result.hyperplanes:
        lines.append(f"  {plane.ego}->{plane.obstacle}: rotation_rate {plane.rotation_rate_rad_s:.6g} rad/s {plane.rotation_rate_ci95}, "
                     f"koz_radius {plane.koz_radius_m:.4g} m {plane.koz_radius_ci95}")
    print("\n".join(lines), file=sys.stderr if not args.output else sys.stdout)
    return EXIT_OK if result.status in ("converged", "max_iterations") else EXIT_FAULT


def _progress_bar(fraction: float, message: str) -> None:
    width = 30
    filled = int(round(width * min(max(fraction, 0.0), 1.0)))
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% {message[:60]:60s}")
    sys.stderr.flush()


def cmd_serve(args: argparse.Namespace) -> int:
    from service.server import run

    return run(host=args.host, port=args.port, data_dir=args.data_dir, workers=args.workers)


def build_parser() -> argparse.ArgumentParser:
    from service.version import package_version

    parser = argparse.ArgumentParser(prog="keepout", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"keepout {package_version()}")
    commands = parser.add_subparsers(dest="command", required=True)
    solve = commands.add_parser("solve", help="solve a scenario's game")
    solve.add_argument("scenario", help="scenario JSON file")
    solve.add_argument("-o", "--output", help="write the SolveResult JSON here (default: stdout)")
    solve.add_argument("--soft", action="store_true", help="if infeasible, return the least-violating plan")
    solve.set_defaults(handler=cmd_solve)
    learn = commands.add_parser("learn", help="learn hyperplane parameters from observed trajectories")
    learn.add_argument("request", help="LearnRequest JSON file")
    learn.add_argument("-o", "--output", help="write the LearnResult JSON here (default: stdout)")
    learn.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    learn.set_defaults(handler=cmd_learn)
    serve = commands.add_parser("serve", help="run the HTTP service (settings also from KEEPOUT_* variables)")
    serve.add_argument("--host", default=None, help="default 127.0.0.1")
    serve.add_argument("--port", type=int, default=None, help="default 8000")
    serve.add_argument("--data-dir", default=None, help="where jobs, results and recordings live")
    serve.add_argument("--workers", type=int, default=None, help="worker processes that run jobs")
    serve.set_defaults(handler=cmd_serve)
    experiment_command.add_to(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        return _fail(EXIT_FAULT, "interrupted")


if __name__ == "__main__":
    sys.exit(main())
