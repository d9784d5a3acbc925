"""A metric is one function plus one registry line: a toy one is scored, gated, reported, compared.

The toy is the mean absolute error of the grey level, registered with a leak form; the scan and
compare of a small synthetic map must then carry it everywhere the built-in metrics go. The
registry and the published schema of summary.json must agree on the built-in metrics.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import make_map

from sfmaudit.cli import main
from sfmaudit.gate import Threshold
from sfmaudit.metrics import IMAGE, LEAK, METRICS, Metric, names, of_kind, register, unregister
from sfmaudit.scores import Target, score, score_flat

SCHEMA = json.loads(
    (Path(__file__).parents[1] / "docs" / "summary.schema.json").read_text(encoding="utf-8")
)
FAST = ("--size", "64", "--threads", "1", "-q", "--max-cameras", "3")


def grey_error(guess) -> float:
    """Mean absolute difference of the grey levels: blind to colour, unlike MAE."""
    return float(np.abs(guess.image.mean(axis=2) - guess.target.image.mean(axis=2)).mean())


def grey_error_flat(guess) -> float:
    """The same for a flat guess: one grey level against the photo's."""
    return float(np.abs(guess.colour.mean() - guess.target.image.mean(axis=2)).mean())


TOY = Metric(
    "toy",
    higher_leaks=False,
    score=grey_error,
    flat=grey_error_flat,
    leak="leak_toy",
    perfect=0.0,
    label="TOY",
)


@pytest.fixture
def toy():
    """The toy metric, registered for one test."""
    yield register(TOY)
    unregister("toy")


def _run(*args) -> tuple[int, Path]:
    """One CLI run in-process; returns its exit code and report folder."""
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, Path(args[args.index("-o") + 1])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """scan and compare of a small map with the toy registered (only while they run)."""
    base = tmp_path_factory.mktemp("plugin")
    root = make_map(base / "map", num_points=300, photos=True)
    register(TOY)
    try:
        gate = ("--fail-on", "toy>0", "--fail-on", "upper_leak_toy>2")
        scan = _run("scan", root, "-o", base / "scan", *FAST, *gate)
        variants = ("--strip", "color", "--keep", "0.5", "--no-utility")
        compare = _run("compare", root, "-o", base / "compare", *FAST, *variants)
    finally:
        unregister("toy")
    return {"scan": scan, "compare": compare}


def _summary(folder: Path) -> dict:
    """A report's summary.json."""
    return json.loads((folder / "summary.json").read_text(encoding="utf-8"))


# ---------------------------------------------------------------- the registry


def test_registering_adds_the_metric_and_its_leak_form(toy):
    assert METRICS["toy"] is toy and METRICS["leak_toy"].of == "toy"
    assert METRICS["leak_toy"].higher_leaks and METRICS["leak_toy"].kind == LEAK
    assert "toy" in names() and "leak_toy" in names()
    assert Threshold.parse("worst_TOY<0.2") == Threshold("worst", "toy", "<", 0.2)
    with pytest.raises(ValueError, match="already registered"):
        register(TOY)


def test_unregistering_removes_both(toy):
    unregister("toy")
    assert "toy" not in METRICS and "leak_toy" not in METRICS
    with pytest.raises(ValueError, match="bad threshold"):
        Threshold.parse("toy>0.1")
    register(TOY)  # for the fixture to remove


@pytest.mark.parametrize(
    "metric",
    [
        Metric("Bad-Name", higher_leaks=True, score=grey_error),
        Metric("guess", higher_leaks=True, score=grey_error),  # a key of the reference record
        Metric("both", higher_leaks=True, score=grey_error, read=float),
        Metric("nothing", higher_leaks=True),
        Metric("no_perfect", higher_leaks=True, score=grey_error, leak="leak_np"),
        Metric("clash", higher_leaks=True, score=grey_error, leak="leak", perfect=0.0),
        Metric("twice", higher_leaks=True, score=grey_error, leak="twice", perfect=0.0),
    ],
)
def test_register_refuses_what_the_gate_or_the_records_cannot_hold(metric):
    before = dict(METRICS)
    with pytest.raises(ValueError):
        register(metric)
    assert before == METRICS


def test_the_toy_is_scored_with_every_guess_and_its_flat_path_agrees(toy):
    rng = np.random.default_rng(0)
    photo = rng.random((40, 48, 3)).astype(np.float32)
    target = Target.of(photo)
    recon = np.clip(photo + rng.normal(0, 0.1, photo.shape), 0, 1)
    want = np.abs(recon.mean(axis=2) - photo.mean(axis=2)).mean()
    assert score(recon, target).toy == pytest.approx(want, rel=1e-5)
    assert score(photo, target)["toy"] == 0.0
    colour = np.array([0.2, 0.5, 0.7])
    flat = score_flat(colour, target)
    image = np.broadcast_to(colour, photo.shape).astype(np.float32)
    assert flat.toy == pytest.approx(score(image, target).toy, abs=1e-6)
    assert list(flat.to_dict()) == [m.name for m in of_kind(IMAGE)]


# ---------------------------------------------------------------- scan and compare


def test_scan_reports_the_toy_per_camera_and_in_the_aggregates(runs):
    _, out = runs["scan"]
    summary = _summary(out)
    scored = [c for c in summary["cameras"] if c["scored"]]
    assert scored
    for cam in scored:
        assert 0 <= cam["scores"]["toy"] <= 1
        assert "toy" in cam["reference"] and cam["reference"]["guess"]["toy"] in (
            "grey",
            "mean colour",
        )
        assert cam["leak"]["toy"] >= 0 and "toy" in cam["leak"]["attack"]
        assert all("toy" in c for c in cam["candidates"])
    values = [c["scores"]["toy"] for c in scored]
    agg = summary["aggregate"]
    assert agg["mean"]["toy"] == pytest.approx(np.mean(values))
    assert agg["worst"]["toy"] == min(values)  # an error: the lowest leaks most
    assert agg["worst_camera"]["toy"] == scored[int(np.argmin(values))]["name"]
    assert "leak_toy" in agg["upper"] and summary["leak"]["toy"]["mean"] is not None


def test_the_gate_reads_the_toy_and_fails_on_it(runs):
    code, out = runs["scan"]
    summary = _summary(out)
    assert code == 1 and summary["verdict"] == "leak" and summary["exit_code"] == 1
    assert [t.split(" ")[0] for t in summary["triggered"]] == ["mean_toy>0"]
    gates = {g["threshold"]: g for g in summary["gate_results"]}
    assert gates["mean_toy>0"]["crossed"] and not gates["upper_leak_toy>2"]["crossed"]
    assert gates["upper_leak_toy>2"]["value"] is not None
    cases = ET.parse(out / "junit.xml").getroot().iter("failure")
    assert any("TOY " in (case.text or "") for case in cases)


def test_the_report_shows_the_toy(runs):
    _, out = runs["scan"]
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "<th>TOY</th>" in html
    mean = _summary(out)["aggregate"]["mean"]["toy"]
    assert f"{mean:.3f}" in html


def test_compare_deltas_hold_the_toy(runs):
    code, out = runs["compare"]
    assert code == 0
    summary = _summary(out)
    base, *others = summary["variants"]
    assert base["delta"]["toy"] == 0.0 and base["delta"]["leak_toy"] == 0.0
    for rec in others:
        want = rec["aggregate"]["mean"]["toy"] - base["aggregate"]["mean"]["toy"]
        assert rec["delta"]["toy"] == pytest.approx(want)
        assert rec["delta"]["leak_toy"] is not None
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "<th>Δ TOY</th>" in html


def test_the_toy_is_gone_after_the_runs(runs):
    assert "toy" not in METRICS and "leak_toy" not in METRICS


# ---------------------------------------------------------------- the schema


def _props(name: str, *path: str) -> dict:
    """A node of the schema's $defs."""
    node = SCHEMA["$defs"][name]
    for key in path:
        node = node["properties"][key]
    return node


def test_the_schema_lists_the_registered_metrics():
    image = {m.name for m in of_kind(IMAGE)}
    leaking = {m.of for m in of_kind(LEAK)}
    assert set(_props("agg_metrics")["properties"]) == set(names())
    assert set(_props("camera", "scores")["required"]) == image
    assert image <= set(_props("camera", "reference")["required"])
    assert image <= set(_props("camera", "candidates")["items"]["required"])
    assert leaking <= set(_props("camera", "leak")["required"])
    for record in ("variant", "scan"):
        assert leaking <= set(_props(record, "leak")["required"])
