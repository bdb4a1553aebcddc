"""Experiment fan-out benchmark: one experiment job on an embedded server of 2 workers, its trials shared
between them (KEEPOUT_EXPERIMENT_HELPERS=16, the default) against run by its own worker alone (0).

    python -m benchmarks.experiment_fanout [--trials 10] [--rounds 5]

Both servers are started side by side and get the same request in turn (one job at a time, alternating),
so a slow spell of the machine hits both. The request is the paper's noise study at two levels
(sigma 0 and 5 m) with --trials learns each. Reports submit-to-done wall time per set-up: median and
range, and the ratio of the medians measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import secrets
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 300.0
JOB_TIMEOUT_S = 900.0


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Embedded:
    def __init__(self, data_dir: Path, helpers: int, key: str) -> None:
        self.port = _free_port()
        self.key = key
        env = {**os.environ, "KEEPOUT_API_KEY": key, "KEEPOUT_EXPERIMENT_HELPERS": str(helpers), "KEEPOUT_LOG_LEVEL": "info"}
        self.log = data_dir.with_suffix(".log")
        with self.log.open("wb") as log:
            self.process = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), "--data-dir",
                                             str(data_dir), "--workers", "2"], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", headers={"Authorization": f"Bearer {key}"}, timeout=30)

    def wait_ready(self) -> None:
        """Ready, and both workers' kernels loaded (until then a worker answers by slower paths)."""
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            try:
                if self.client.get("/readyz").status_code == 200 and self.log.read_text().count("Riccati kernels ready") >= 2:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise SystemExit(f"server not ready:\n{self.log.read_text()[-2000:]}")
            time.sleep(0.2)

    def run(self, body: dict) -> float:
        started = time.perf_counter()
        job = self.client.post("/v1/experiments", json=body).json()
        while (state := self.client.get(f"/v1/jobs/{job['id']}").json())["status"] in ("queued", "running"):
            if time.perf_counter() - started > JOB_TIMEOUT_S:
                raise SystemExit(f"the experiment did not finish: {state}")
            time.sleep(0.05)
        if state["status"] != "succeeded":
            raise SystemExit(f"the experiment ended {state['status']}: {state['message']}")
        return time.perf_counter() - started

    def stop(self) -> None:
        self.client.close()
        self.process.terminate()
        self.process.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="learns per noise level (two levels)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    body = {"kind": "noise", "noise_levels_m": [0.0, 5.0], "trials_per_level": args.trials, "seed": 2026}
    key = secrets.token_hex(16)
    with tempfile.TemporaryDirectory(prefix="keepout-fanout-") as folder:
        setups = {"shared (helpers 16)": Embedded(Path(folder) / "shared", 16, key),
                  "alone (helpers 0)": Embedded(Path(folder) / "alone", 0, key)}
        try:
            for server in setups.values():
                server.wait_ready()
            for server in setups.values():  # warm-up: the learn's templates, once per worker
                server.run({**body, "trials_per_level": 2})
            walls: dict[str, list[float]] = {name: [] for name in setups}
            for round_number in range(args.rounds):
                order = list(setups.items()) if round_number % 2 == 0 else list(reversed(setups.items()))
                for name, server in order:
                    walls[name].append(server.run(body))
                print(f"  round {round_number + 1}: " + ", ".join(f"{n} {w[-1]:.1f} s" for n, w in walls.items()), flush=True)
        finally:
            for server in setups.values():
                server.stop()
    print(f"\nnoise experiment, 2 levels x {args.trials} learns, embedded server of 2 workers, {args.rounds} rounds alternating")
    print("| set-up | submit-to-done (s), median | min-max (s) |")
    print("|---|---|---|")
    for name, values in walls.items():
        print(f"| {name} | {statistics.median(values):.1f} | {min(values):.1f}-{max(values):.1f} |")
    alone, shared = statistics.median(walls["alone (helpers 0)"]), statistics.median(walls["shared (helpers 16)"])
    print(f"\nalone / shared: {alone / shared:.2f}x (2 workers: at most 2x)")


if __name__ == "__main__":
    main()
