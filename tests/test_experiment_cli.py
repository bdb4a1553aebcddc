"""``keepout experiment``: a few trials through the command line, its files and its errors."""

import csv

from service.cli import EXIT_INVALID, EXIT_OK, main


def test_velocity_experiment_writes_its_files_and_repeats_itself(tmp_path, capsys):
    arguments = ["experiment", "velocity", "--robots", "2", "3", "--levels", "0", "0.8", "--trials", "2", "--seed", "5", "--workers", "1"]
    assert main(arguments + ["-o", str(tmp_path / "a")]) == EXIT_OK
    assert main(arguments + ["-o", str(tmp_path / "b")]) == EXIT_OK
    out = capsys.readouterr()
    assert "velocity: 8/8 trials" in out.out
    assert "8/8 trials" in out.err  # the progress bar
    with open(tmp_path / "a" / "trials.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 8 and {r["n_robots"] for r in rows} == {"2", "3"}
    assert (tmp_path / "a" / "trials.csv").read_bytes() == (tmp_path / "b" / "trials.csv").read_bytes()
    for name in ("solved_fraction.png", "outcomes.png", "summary.csv", "summary.json", "timings.csv"):
        assert (tmp_path / "a" / name).stat().st_size > 0


def test_3d_experiment_writes_a_recording_of_its_plan(tmp_path):
    assert main(["experiment", "3d", "--workers", "1", "-o", str(tmp_path)]) == EXIT_OK
    assert (tmp_path / "plan.rrd").stat().st_size > 1000
    assert (tmp_path / "trajectories_3d.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_experiment_input_names_the_field(tmp_path, capsys):
    assert main(["experiment", "noise", "--trials", "100000", "-o", str(tmp_path)]) == EXIT_INVALID
    assert "trials_per_level" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_ctrl_c_stops_after_the_running_trials_and_keeps_them(tmp_path):
    import signal
    import subprocess
    import sys

    command = [sys.executable, "-m", "service.cli", "experiment", "velocity", "--robots", "2", "--levels", "0.3",
               "--trials", "200", "--workers", "1", "-o", str(tmp_path)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stderr is not None
    first = process.stderr.readline()  # the first progress line: a trial has finished
    assert "trials" in first, first
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 1, err
    assert "stopped by Ctrl-C" in out and "stopping after the running trials" in err
    with open(tmp_path / "trials.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert 1 <= len(rows) < 200
    assert [int(r["trial"]) for r in rows] == list(range(len(rows)))  # the first trials, none cut in half
