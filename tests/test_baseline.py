"""Release to release: --baseline scans the last release's cameras and gates on the change."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import EXAMPLE, REPO, run_cli, run_summary
from markdown_it import MarkdownIt

from sfmaudit.gate import Threshold

FAST = ("--size", "64", "--threads", "1", "-q", "--no-reid", "--max-cameras", "3")
MODELS = ("--models", str(REPO / "models"))


@pytest.fixture(scope="module")
def first(tmp_path_factory) -> Path:
    """The bundled room scanned once: the previous release's summary."""
    out = tmp_path_factory.mktemp("baseline") / "r"
    run_summary("scan", EXAMPLE, "-o", out, *FAST, *MODELS)
    return out / "summary.json"


def test_delta_thresholds_parse_and_need_a_baseline(tmp_path):
    t = Threshold.parse("delta_worst_leak>0.05")
    assert (t.delta, t.aggregate, t.metric, t.text) == (True, "worst", "leak", t.text)
    assert Threshold.parse(t.text) == t and not Threshold.parse("leak>0.1").delta
    run = run_cli("scan", EXAMPLE, "-o", tmp_path / "r", *FAST, "--fail-on", "delta_leak>0")
    assert run.code == 2 and "--baseline" in run.err


def test_a_second_scan_against_the_first_shows_no_change_and_passes(first, tmp_path):
    summary = run_summary(
        "scan",
        EXAMPLE,
        "-o",
        tmp_path / "r",
        *FAST,
        *MODELS,
        "--baseline",
        first,
        "--fail-on",
        "delta_leak>0.001,delta_worst_leak>0.001",
        codes=(0,),
    )
    change = summary["change"]
    assert change["cameras_compared"] == 3 and not change["new_cameras"]
    assert change["overall"]["leak"]["mean"] == pytest.approx(0, abs=1e-9)
    assert summary["verdict"] == "pass" and summary["exit_code"] == 0
    cameras = {c["name"] for c in json.loads(first.read_text())["cameras"]}
    assert {c["name"] for c in summary["cameras"]} == cameras


def test_an_unstripped_map_against_a_stripped_baseline_fails_on_the_change(tmp_path):
    stripped = tmp_path / "stripped"
    run_summary("scan", EXAMPLE, "-o", stripped, *FAST, *MODELS, "--strip", "color,sift")
    md = tmp_path / "summary.md"
    run = run_cli(
        "scan",
        EXAMPLE,
        "-o",
        tmp_path / "r",
        *FAST,
        *MODELS,
        "--baseline",
        stripped / "summary.json",
        "--fail-on",
        "delta_leak>0.02",
        "--markdown",
        md,
        "--artifact",
        "sfmaudit-report",
    )
    assert run.code == 1, run.out + run.err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert any(t.startswith("delta_mean_leak>0.02") for t in summary["triggered"])
    worst = summary["change"]["cameras"][0]
    assert worst["delta"]["leak"] > 0.02 and worst["camera"] in md.read_text()
    html = MarkdownIt("commonmark").enable("table").render(md.read_text())
    assert "<table>" in html and "<strong>LEAK</strong>" in html
    assert "sfmaudit-report" in html and worst["camera"] in html


def test_a_baseline_made_with_other_settings_is_refused_naming_them(first, tmp_path):
    run = run_cli(
        "scan",
        EXAMPLE,
        "-o",
        tmp_path / "r",
        "--size",
        "128",
        "-q",
        "--no-reid",
        *MODELS,
        "--baseline",
        first,
    )
    assert run.code == 2 and "size 64" in run.err and "128" in run.err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    run = run_cli("scan", EXAMPLE, "-o", tmp_path / "r2", *FAST, "--baseline", bad)
    assert run.code == 2 and "bad.json" in run.err and "Traceback" not in run.err


def test_github_step_summary_gets_the_markdown(first, tmp_path, monkeypatch):
    step = tmp_path / "step.md"
    step.write_text("earlier step\n")
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(step))
    run_summary("scan", EXAMPLE, "-o", tmp_path / "r", *FAST, *MODELS, "--baseline", first)
    text = step.read_text()
    assert text.startswith("earlier step\n") and "## sfmaudit:" in text
