"""What an experiment produces: its summary, CSV tables and PNG figures, as bytes, so the CLI writes
them to a folder and the service stores them, from the same object.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MEDIA_TYPES = {".csv": "text/csv", ".png": "image/png", ".json": "application/json", ".rrd": "application/vnd.rerun.rrd"}


@dataclass
class ExperimentRun:
    kind: str
    summary: dict[str, Any]
    trials_done: int
    trials_total: int
    cancelled: bool
    elapsed_s: float
    files: dict[str, bytes] = field(default_factory=dict)  # name -> content (CSV, PNG, JSON)
    # Plans worth a recording, name -> (scenario, SolveResult): the service and the CLI render them.
    recordings: dict[str, tuple[dict[str, Any], Any]] = field(default_factory=dict)

    def write(self, folder: Path) -> list[Path]:
        folder.mkdir(parents=True, exist_ok=True)
        written = []
        for name, content in sorted(self.files.items()):
            path = folder / name
            path.write_bytes(content)
            written.append(path)
        return written


def csv_bytes(rows: list[dict[str, Any]], columns: list[str]) -> bytes:
    """Rows as CSV with a fixed column order; floats written with repr precision so a re-run compares equal."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(column)) for column in columns])
    return buffer.getvalue().encode()


def json_bytes(value: Any) -> bytes:
    return (json.dumps(finite(value), indent=2, allow_nan=False) + "\n").encode()


def finite(value: Any) -> Any:
    """``value`` with every NaN or infinity replaced by None: JSON has no NaN, and a reader should see 'no value'."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite(item) for item in value]
    return value


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)
