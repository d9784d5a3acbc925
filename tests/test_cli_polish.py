"""What a new user's walk through the commands found: each fixed behaviour, tested."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from conftest import EXAMPLE, run_cli

FAST = ("--size", "64", "--threads", "1")


def test_fail_on_is_case_insensitive(project, tmp_path):
    code, out, _ = run_cli("scan", project, "-o", tmp_path / "r", *FAST, "--fail-on", "SSIM>2")
    assert code == 0
    gate = json.loads((tmp_path / "r" / "summary.json").read_text())["gate"]
    assert gate["fail_on"] == ["mean_ssim>2"]


def test_keep_zero_names_keep_in_its_error(project, tmp_path):
    code, _, err = run_cli("scan", project, "-o", tmp_path / "r", *FAST, "--keep", "0")
    assert code == 2 and "'--keep'" in err and "--strip" not in err


def test_quiet_still_prints_one_verdict_line(project, tmp_path):
    code, out, _ = run_cli(
        "scan", project, "-o", tmp_path / "r", *FAST, "-q", "--fail-on", "ssim>-1"
    )
    lines = [line for line in out.splitlines() if line.strip()]
    assert code == 1 and len(lines) == 1 and lines[0].startswith("sfmaudit: LEAK: mean_ssim>-1")


def test_tables_are_not_cut_at_80_columns_in_a_log(project, tmp_path):
    code, out, _ = run_cli("compare", project, "-o", tmp_path / "r", *FAST, "--strip", "color")
    assert code == 0
    assert max(len(line) for line in out.splitlines()) > 80
    assert "verdict" in out  # the last column of the compare table survives


@pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")
def test_pointing_at_sparse_0_finds_the_projects_database_and_photos(tmp_path):
    shutil.copytree(EXAMPLE, tmp_path / "room")
    code, out, _ = run_cli("info", tmp_path / "room" / "sparse" / "0", "--json")
    facts = json.loads(out)
    assert code == 0
    assert facts["attributes"]["descriptors"] and facts["attributes"]["photos"] == 24
    assert facts["resolved"]["database"] == str(tmp_path / "room" / "database.db")


def test_strip_with_nothing_to_strip_is_refused(project, tmp_path):
    code, _, err = run_cli("strip", project, tmp_path / "out")
    assert code == 2 and "nothing to strip" in err
    assert not (tmp_path / "out").exists()


def test_strip_force_replaces_an_earlier_stripped_model_only(project, tmp_path):
    out = tmp_path / "out"
    assert run_cli("strip", project, out, "--strip", "color")[0] == 0
    code, _, err = run_cli("strip", project, out, "--strip", "sift")
    assert code == 2 and "--force" in err
    assert run_cli("strip", project, out, "--strip", "sift", "--force")[0] == 0
    assert not any(p.name.startswith(".sfmaudit") for p in tmp_path.iterdir())
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.md").write_text("mine")
    code, _, err = run_cli("strip", project, foreign, "--strip", "sift", "--force")
    assert code == 2 and (foreign / "todo.md").read_text() == "mine"


def test_help_does_not_import_scipy_or_scikit_image():
    probe = (
        "import sys, sfmaudit.cli; "
        "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'skimage'))))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
