"""The executor: forked workers end quietly when a scan stops early, results as with one job."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import EXAMPLE, REPO, make_map


def _scan(args: list[str]) -> subprocess.CompletedProcess:
    """`sfmaudit scan ARGS` in a real process: forked workers and their stderr as a user sees."""
    code = "from sfmaudit.cli import main; main()"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        [sys.executable, "-c", code, "scan", *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


def test_a_budget_spent_with_two_jobs_ends_the_workers_without_a_crash_report(tmp_path):
    # The shipped cascade keeps the workers busy inside onnxruntime when the pool is stopped:
    # pycolmap's glog handler then printed an "*** Aborted ... SIGTERM" stack per worker.
    run = _scan(
        [str(EXAMPLE), "-o", str(tmp_path / "r"), "--size", "128", "-q", "--no-reid"]
        + ["--models", str(REPO / "models"), "--jobs", "2", "--time-budget", "2s"]
    )
    assert run.returncode in (0, 1), run.stderr
    for word in ("Aborted", "SIGTERM", "stack trace", "Traceback"):
        assert word not in run.stderr, run.stderr
    assert "time budget" in (tmp_path / "r" / "summary.json").read_text()


def test_an_input_error_with_two_jobs_is_one_line(tmp_path):
    project = make_map(tmp_path / "project", photos=False)
    run = _scan([str(project), "-o", str(tmp_path / "r"), "--size", "64", "-q", "--jobs", "2"])
    assert run.returncode == 2
    errors = [line for line in run.stderr.splitlines() if line.startswith("sfmaudit: error:")]
    assert len(errors) == 1 and run.stderr.rstrip().endswith(errors[0][-40:]), run.stderr
    for word in ("Aborted", "SIGTERM", "stack trace", "Traceback"):
        assert word not in run.stderr, run.stderr
