"""A Keepout client in one file: submit a scenario, follow the job, download what it produced.

    python examples/client.py examples/iss_2robot.json --url http://127.0.0.1:8000 --out plan/

It submits the scenario to POST /v1/solve, polls the job with a growing interval until it has
finished, then downloads the result (JSON), the relative OEM (a zip of one file per robot, REF_FRAME
RIC; see docs/frames.md) and the Rerun recording, and prints a summary. The API key, if the server
needs one, comes from --api-key or KEEPOUT_API_KEY. Only httpx is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import httpx

FIRST_POLL_S, MAX_POLL_S, BACKOFF = 0.1, 2.0, 1.5
FINISHED = ("succeeded", "failed", "cancelled")


def wait(client: httpx.Client, job: dict, timeout_s: float) -> dict:
    """Poll the job until it has finished, waiting 0.1 s, then 1.5 times longer each time, at most 2 s."""
    deadline, interval = time.monotonic() + timeout_s, FIRST_POLL_S
    while job["status"] not in FINISHED:
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job['id']} still {job['status']} after {timeout_s:g} s")
        time.sleep(interval)
        interval = min(interval * BACKOFF, MAX_POLL_S)
        response = client.get(job["links"]["self"])
        response.raise_for_status()
        job = response.json()
    return job


def download(client: httpx.Client, path: str, folder: Path, name: str, params: dict | None = None) -> Path:
    """GET path into folder, under the name the server's Content-Disposition gives, else ``name``."""
    response = client.get(path, params=params)
    if response.status_code != 200:
        problem = response.json() if response.headers.get("content-type", "").endswith("json") else {}
        raise RuntimeError(f"GET {path}: {response.status_code} {problem.get('detail', response.text[:200])}")
    disposition = response.headers.get("content-disposition", "")
    if "filename=" in disposition:
        name = disposition.split("filename=")[-1].strip('"')
    target = folder / Path(name).name
    target.write_bytes(response.content)
    return target


def summary(job: dict, result: dict) -> str:
    diagnostics = result["diagnostics"]
    lines = [f"job {job['id']}: {job['status']}, plan {result['status']} ({diagnostics['solver']}, "
             f"{diagnostics['solve_ms']:.0f} ms)", result["message"]]
    if diagnostics.get("min_separation_m") is not None:
        lines.append(f"closest approach {diagnostics['min_separation_m']:.3f} m")
    for robot in result["robots"]:
        miss = robot.get("goal_miss_m")
        lines.append(f"  {robot['id']}: {len(robot['positions_m'])} states" + ("" if miss is None else f", {miss:.3f} m from its goal"))
    for plane in result["hyperplanes"]:
        lines.append(f"  {plane['ego']} outside {plane['obstacle']}'s zone: min margin {plane['min_margin_m']:.3f} m")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Solve a scenario on a Keepout server and download its files.")
    parser.add_argument("scenario", type=Path, help="scenario JSON file (with epoch_utc for the OEM)")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default: %(default)s)")
    parser.add_argument("--api-key", default=os.environ.get("KEEPOUT_API_KEY"), help="default: $KEEPOUT_API_KEY")
    parser.add_argument("--out", type=Path, default=Path("keepout-plan"), help="folder for the files (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the job (default: %(default)s)")
    args = parser.parse_args(argv)

    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    args.out.mkdir(parents=True, exist_ok=True)
    with httpx.Client(base_url=args.url, headers=headers, timeout=30.0) as client:
        submitted = client.post("/v1/solve", json=json.loads(args.scenario.read_text()))
        if submitted.status_code != 202:
            print(f"refused: {submitted.status_code} {submitted.text[:500]}", file=sys.stderr)
            return 2
        job = wait(client, submitted.json(), args.timeout)
        if job["status"] != "succeeded":
            print(f"job {job['id']} {job['status']}: {job['message']}", file=sys.stderr)
            return 1
        result_path = download(client, job["links"]["result"], args.out, f"{job['id']}.json")
        result = json.loads(result_path.read_text())
        files = [result_path]
        if result["robots"]:
            files.append(download(client, f"/v1/jobs/{job['id']}/export", args.out, f"{job['id']}-oem.zip", {"format": "oem"}))
        files.append(download(client, job["links"]["recording"], args.out, f"{job['id']}.rrd"))
    print(summary(job, result))
    print("files: " + ", ".join(str(path) for path in files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
