"""compare shows what each variant still localises beside the leak it removes."""

from __future__ import annotations

import pytest
from conftest import EXAMPLE, run_summary
from test_search import assert_no_overlap, chart_labels

from sfmaudit.advice import kept_recall, release_bytes

pytestmark = pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")


def _compare(tmp_path, *extra) -> dict:
    """compare on the bundled room (interpolation attack, 3 cameras, no re-id)."""
    fast = ("--size", "64", "--threads", "1", "-q", "--max-cameras", "3")
    args = ("compare", EXAMPLE, "-o", tmp_path / "r", *fast, "--no-reid", "--no-subsets")
    return run_summary(*args, *extra, codes=(0,))


def test_every_variant_reports_its_utility_and_release_size(tmp_path):
    summary = _compare(tmp_path, "--strip", "sift", "--keep", "0.5", "--keep", "0.2")
    by = {v["label"]: v for v in summary["variants"]}
    base = by["unstripped"]["utility"]
    assert base["queries_tried"] == 3 and base["queries_localised"] == 3
    assert all(r["recall"] == 1 for r in base["recall"])
    no_sift = by["no sift"]["utility"]
    assert no_sift["reason"] and no_sift["queries_localised"] == 0
    assert by["no sift"]["utility"]["release"]["database_bytes"] < base["release"]["database_bytes"]
    for label in ("keep 50%", "keep 20%"):  # a subsample never localises more than its parent
        assert by[label]["utility"]["queries_localised"] <= base["queries_localised"]
        assert by[label]["utility"]["release"]["model_bytes"] < base["release"]["model_bytes"]
    html = (tmp_path / "r" / "report.html").read_text()
    assert "Leak removed against localisation kept" in html


def test_require_recall_advises_only_the_variants_that_still_localise(tmp_path):
    summary = _compare(tmp_path, "--strip", "sift", "--keep", "0.5", "--require-recall", "0.9")
    by = {v["label"]: v for v in summary["variants"]}
    assert by["no sift"]["excluded"] and by["no sift"]["rank"] == 2  # ranked after, marked why
    assert summary["ranking"] == ["keep 50%", "no sift"] and summary["recommended"] == "keep 50%"
    assert summary["recall_rule"]["share"] is None and summary["recall_rule"]["required"] == 0.9
    assert (
        summary["next_step"].startswith("sfmaudit strip ") and "--keep 0.5" in summary["next_step"]
    )


def test_the_default_compare_never_advises_a_variant_that_cannot_localise(tmp_path):
    # "no color, no sift" removes the most leak and localises nothing: the bad advice.
    strips = ("--strip", "color,sift", "--strip", "sift", "--strip", "color", "--keep", "0.5")
    summary = _compare(tmp_path, *strips)
    by = {v["label"]: v for v in summary["variants"]}
    rule = summary["recall_rule"]
    assert rule["measured"] and rule["share"] == 0.9 and rule["required"] == pytest.approx(0.9)
    assert by["no color, no sift"]["leakage_removed"] >= by["no color"]["leakage_removed"]
    for label in ("no sift", "no color, no sift"):
        assert by[label]["excluded"].startswith("recall 0% < 90%: the variant has no SIFT")
        assert by[label]["rank"] > 2
    best = by[summary["recommended"]]
    assert not best["excluded"] and kept_recall(best) >= rule["required"] and best["rank"] == 1
    advice = summary["recommendation"]
    assert advice["label"] == best["label"] and advice["recall"] == kept_recall(best)
    assert advice["bytes"] == release_bytes(best) and advice["leak"] == pytest.approx(
        best["aggregate"]["mean"]["leak"]
    )
    assert "# recall 100% (baseline 100%), mean leak " in summary["next_step"]
    assert advice["settings"]["paper"]["cameras"] == 3  # what the advice rests on, by setting
    html = (tmp_path / "r" / "report.html").read_text()
    assert "Advised release: <strong>" + best["label"] in html and "not advised: recall 0%" in html
    assert_no_overlap(*chart_labels(html))


def test_no_utility_skips_localisation_and_ranks_by_leak_alone(tmp_path):
    summary = _compare(tmp_path, "--strip", "color", "--strip", "sift", "--no-utility")
    assert all(v["utility"] is None for v in summary["variants"])
    assert not summary["recall_rule"]["measured"]
    assert not any(v["excluded"] for v in summary["variants"])
    assert "recall not measured (--no-utility)" in summary["next_step"]
