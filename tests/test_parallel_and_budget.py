"""--jobs gives the same summary as one job; --time-budget scans a spread-out prefix."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run_cli, run_summary, stable

from sfmaudit.results import reid_metrics
from sfmaudit.viewpoints import farthest_point_sample, spread_order


def _scan(project, out, *extra) -> dict:
    """Scan and return summary.json."""
    return run_summary("scan", project, "-o", out, "--size", "64", "-q", "--no-reid", *extra)


def test_two_jobs_give_the_same_summary_as_one(project, tmp_path):
    one = _scan(project, tmp_path / "one", "--jobs", "1")
    two = _scan(project, tmp_path / "two", "--jobs", "2")
    assert stable(one) == stable(two)
    assert one["aggregate"]["scored"] == 6


def test_a_spent_time_budget_scans_fewer_cameras_and_says_so(project, tmp_path):
    summary = _scan(project, tmp_path / "tb", "--jobs", "1", "--time-budget", "0.001s")
    assert summary["aggregate"]["cameras"] == 1  # the first view starts before any time passes
    assert any("time budget" in note for note in summary["view_notes"])
    lo, hi = summary["leak"]["ssim"]["ci"]
    assert lo <= summary["aggregate"]["mean"]["leak"] <= hi


def test_time_budget_rejects_what_is_not_a_duration(project, tmp_path):
    run = run_cli("scan", project, "--time-budget", "soon")
    assert run.code == 2 and "duration" in run.out + run.err


def test_spread_order_prefixes_are_the_farthest_point_samples():
    points = np.random.default_rng(0).normal(size=(40, 3))
    order = spread_order(points, seed=2)
    assert sorted(order.tolist()) == list(range(40))
    for k in (1, 5, 17):
        assert sorted(order[:k].tolist()) == farthest_point_sample(points, k, seed=2).tolist()


def test_reid_above_chance_is_zero_at_chance_and_one_when_always_first():
    hit = {"hit_top1": True, "hit_top5": True, "chance_top1": 0.25}
    miss = {"hit_top1": False, "hit_top5": False, "chance_top1": 0.25}
    assert reid_metrics(hit)["reid"] == 1
    # One hit in four at chance 1/4: the mean is 0.
    mean = np.mean([reid_metrics(r)["reid"] for r in (hit, miss, miss, miss)])
    assert mean == pytest.approx(0)
