"""compare shows what each variant still localises beside the leak it removes."""

from __future__ import annotations

import pytest
from conftest import EXAMPLE, run_summary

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


def test_require_recall_ranks_only_the_variants_that_still_localise(tmp_path):
    summary = _compare(tmp_path, "--strip", "sift", "--keep", "0.5", "--require-recall", "0.9")
    by = {v["label"]: v for v in summary["variants"]}
    assert "no sift" not in summary["ranking"] and by["no sift"]["excluded"]
    assert summary["ranking"] == ["keep 50%"]
    assert (
        summary["next_step"].startswith("sfmaudit strip ") and "--keep 0.5" in summary["next_step"]
    )


def test_no_utility_skips_localisation(tmp_path):
    summary = _compare(tmp_path, "--strip", "color", "--no-utility")
    assert all(v["utility"] is None for v in summary["variants"])
