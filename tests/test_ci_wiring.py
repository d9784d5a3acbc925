"""The shipped CI wiring runs as written: the GitHub action's steps and the GitLab job's script.

A real runner is not available here, so the steps' commands run in bash with the variables a
runner sets (the install step is left out: the package is installed already).
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import yaml
from conftest import EXAMPLE, REPO

INPUTS = {"map": str(EXAMPLE), "size": "64", "max-cameras": "2", "fail-on": "leak>0.99"}


def _expand(text: str, inputs: dict[str, str], outputs: dict[str, str]) -> str:
    """${{ inputs.x }} and ${{ steps.scan.outputs.y }} as a runner fills them."""
    text = re.sub(r"\$\{\{\s*inputs\.([\w-]+)\s*\}\}", lambda m: inputs[m.group(1)], text)
    return re.sub(
        r"\$\{\{\s*steps\.scan\.outputs\.([\w-]+)\s*\}\}", lambda m: outputs[m.group(1)], text
    )


def _outputs(path: Path) -> dict[str, str]:
    """key=value lines a step appended to $GITHUB_OUTPUT."""
    lines = path.read_text().splitlines() if path.is_file() else []
    return dict(line.split("=", 1) for line in lines if "=" in line)


def _run_step(step: dict, inputs: dict, outputs: dict, env: dict, cwd: Path) -> int:
    """One `run:` step in bash, its `env:` expanded."""
    step_env = {k: _expand(str(v), inputs, outputs) for k, v in (step.get("env") or {}).items()}
    run = subprocess.run(
        ["bash", "-c", _expand(step["run"], inputs, outputs)],
        cwd=cwd,
        env={**env, **step_env},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "Traceback" not in run.stderr, run.stderr
    return run.returncode


def _runner_env(tmp_path: Path) -> dict[str, str]:
    """What a GitHub runner sets for a step of this action."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GITHUB_")}
    return env | {
        "GITHUB_ACTION_PATH": str(REPO),
        "GITHUB_OUTPUT": str(tmp_path / "output"),
        "GITHUB_STEP_SUMMARY": str(tmp_path / "step-summary.md"),
        "SFMAUDIT_MODELS": str(REPO / "models"),
    }


def test_the_action_scans_writes_the_step_summary_and_gates(tmp_path):
    action = yaml.safe_load((REPO / "action.yml").read_text())
    assert action["runs"]["using"] == "composite"
    defaults = {k: str(v.get("default", "")) for k, v in action["inputs"].items()}
    steps = action["runs"]["steps"]
    assert any(s.get("uses", "").startswith("actions/upload-artifact") for s in steps)
    assert "pip install" in next(s for s in steps if s.get("id") == "install")["run"]
    env = _runner_env(tmp_path)
    for fail_on, want in (("leak>0.99", 0), ("leak>0", 1)):
        inputs = defaults | INPUTS | {"fail-on": fail_on}
        (tmp_path / "output").unlink(missing_ok=True)
        codes = []
        for step in steps:
            if "run" not in step or step.get("id") == "install":
                continue
            codes.append(_run_step(step, inputs, _outputs(tmp_path / "output"), env, tmp_path))
        assert codes == [0, want]  # the scan step never fails; the gate step does
        out = _outputs(tmp_path / "output")
        assert out["exit-code"] == str(want) and out["verdict"] == ("leak" if want else "pass")
        assert (tmp_path / "sfmaudit-report" / "report.html").is_file()
    assert (tmp_path / "step-summary.md").read_text().count("## sfmaudit:") == 2


def test_the_gitlab_job_script_runs_and_fails_on_a_leak(tmp_path):
    job = yaml.safe_load((REPO / "ci" / "sfmaudit.gitlab-ci.yml").read_text())["sfmaudit"]
    assert job["artifacts"]["reports"]["junit"].endswith("junit.xml")
    script = [line for line in job["script"] if "pip install" not in line]
    variables = {k: str(v) for k, v in job["variables"].items()}
    env = {k: v for k, v in os.environ.items() if not k.startswith("GITHUB_")}
    env |= variables | {"CI_PROJECT_DIR": str(tmp_path), "SFMAUDIT_MODELS": str(REPO / "models")}
    env |= {"SFMAUDIT_MAP": str(EXAMPLE), "SFMAUDIT_SIZE": "64", "SFMAUDIT_MAX_CAMERAS": "2"}
    env |= {"SFMAUDIT_FAIL_ON": "leak>0"}
    run = subprocess.run(
        ["bash", "-c", "\n".join(script)],  # one shell for the job, as GitLab runs it
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 1, run.stdout + run.stderr
    assert "## sfmaudit: **LEAK**" in run.stdout
    assert (tmp_path / "sfmaudit-report" / "junit.xml").is_file()
