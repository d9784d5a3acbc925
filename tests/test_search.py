"""compare's advice keeps the map working, and `--search` finds the front of leak against recall.

Runs on the bundled room and on a synthetic map whose descriptors are the same for every view of
a point (so its photos localise: pycolmap's synthetic descriptors are random per keypoint).
"""

from __future__ import annotations

import contextlib
import json
import re
import sqlite3
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import EXAMPLE, REPO, load, make_map, run_cli, run_summary
from jsonschema.validators import validator_for

from sfmaudit import api
from sfmaudit.advice import (
    attack_strength,
    failure_reason,
    kept_recall,
    rank_variants,
    recall_rule,
    release_bytes,
    weaker_attack,
)
from sfmaudit.plots import place_labels, text_box, tradeoff_plot
from sfmaudit.search import Budget, extend, search_steps, space
from sfmaudit.strip import COLOR, KEYPOINTS, SIFT, UNMATCHED, StripSpec, Subsample

FAST = ("--size", "64", "--threads", "1", "-q", "--no-reid", "--no-subsets")
needs_example = pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")


def localising_map(root: Path, num_points: int = 200) -> Path:
    """A synthetic map whose views of one point share its descriptor: every photo localises."""
    make_map(root, num_points=num_points, photos=True)
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    rng = np.random.default_rng(0)
    point = {pid: rng.integers(0, 256, 128).astype(np.uint8) for pid in rec.points3D}
    db = sqlite3.connect(root / "database.db")
    with contextlib.closing(db), db:  # closed: the write-ahead log is merged back
        ids = {name: i for i, name in db.execute("SELECT image_id, name FROM images")}
        for image in rec.images.values():
            rows = rng.integers(0, 256, (len(image.points2D), 128)).astype(np.uint8)
            for j, p2d in enumerate(image.points2D):
                if p2d.has_point3D():
                    rows[j] = point[p2d.point3D_id]
            db.execute(
                "UPDATE descriptors SET rows = ?, cols = 128, data = ? WHERE image_id = ?",
                (len(rows), rows.tobytes(), ids[image.name]),
            )
    return root


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    """The localising synthetic map, made once."""
    return localising_map(tmp_path_factory.mktemp("search") / "map")


@pytest.fixture(scope="module")
def searched(tmp_path_factory) -> tuple[dict, Path]:
    """`compare --search` on the room beside hand-given variants, with a small budget."""
    out = tmp_path_factory.mktemp("room-search") / "r"
    given = ("--strip", "color", "--strip", "sift", "--strip", "keypoints", "--keep", "0.5")
    args = ("compare", EXAMPLE, "-o", out, *FAST, "--max-cameras", "3", *given)
    return run_summary(*args, "--search", "--search-budget", "4", codes=(0,)), out


# ---------------------------------------------------------------- svg label boxes


def chart_labels(html: str) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]]]:
    """The leak-against-recall chart's label boxes, estimated from each text's font size and
    character count (0.6 em per character, an em above the baseline), and its dots' boxes."""
    svg = re.search(r'<svg[^>]*aria-label="leak against localisation recall".*?</svg>', html, re.S)
    assert svg, "no trade-off chart in the report"
    root = ET.fromstring(svg.group(0))
    ns = "{http://www.w3.org/2000/svg}"
    boxes = []
    for text in root.iter(f"{ns}text"):
        if text.get("class") != "label":
            continue
        x, y, font = float(text.get("x")), float(text.get("y")), float(text.get("font-size"))
        assert text.get("text-anchor") == "start"
        boxes.append((x, y - font, x + 0.6 * font * len(text.text or ""), y + 0.2 * font))
    dots = []
    for c in root.iter(f"{ns}circle"):
        x, y, r = float(c.get("cx")), float(c.get("cy")), float(c.get("r"))
        dots.append((x - r, y - r, x + r, y + r))
    return boxes, dots


def _overlap(a, b) -> bool:
    """Whether two (x0, y0, x1, y1) boxes intersect."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def assert_no_overlap(boxes, dots) -> None:
    """No label over another, nor over a dot."""
    for i, a in enumerate(boxes):
        assert not any(_overlap(a, b) for b in boxes[i + 1 :]), a
        assert not any(_overlap(a, d) for d in dots), a


# ---------------------------------------------------------------- the recall rule


def _record(label, leak, recall, *, reason=None, size=1000, cameras=()) -> dict:
    """A variant record as summarise makes it, with what ranking reads."""
    util = None
    if recall is not None:
        util = {
            "reason": reason,
            "recall": [{"label": "t", "recall": recall}] * 3,
            "release": {"model_bytes": size, "database_bytes": 0},
            "queries_tried": 4,
        }
    return {
        "label": label,
        "aggregate": {"mean": {"leak": leak, "ssim": leak, "mae": 0.1, "leak_mae": leak}},
        "utility": util,
        "cameras": list(cameras),
        "attack": "cascade",
        "variant": "zDC",
    }


def test_the_default_rule_keeps_90_percent_of_the_baselines_recall():
    records = [
        _record("unstripped", 0.5, 1.0),
        _record("no sift", 0.0, 0.0, reason="no SIFT"),
        _record("keep 10%", 0.1, 0.75),
        _record("keep 50%", 0.3, 0.9),
        _record("no color", 0.4, 1.0),
    ]
    rule = rank_variants(records)
    assert rule["required"] == pytest.approx(0.9) and rule["share"] == 0.9
    by = {r["label"]: r for r in records}
    assert [by[k]["rank"] for k in ("keep 50%", "no color", "no sift", "keep 10%")] == [1, 2, 3, 4]
    assert by["keep 50%"]["excluded"] is None  # exactly 90 % is enough
    assert by["no sift"]["excluded"] == "recall 0% < 90%: no SIFT"
    assert by["keep 10%"]["excluded"].startswith("recall 75% < 90%")
    # --require-recall replaces the default; without a utility measure, leak alone ranks.
    assert rank_variants(records, require_recall=0.7)["share"] is None
    assert by["keep 10%"]["excluded"] is None and by["keep 10%"]["rank"] == 1
    assert by["no sift"]["rank"] == 4
    bare = [_record("unstripped", 0.5, None), _record("a", 0.2, None), _record("b", 0.1, None)]
    assert not rank_variants(bare)["measured"]
    assert [r["rank"] for r in bare[1:]] == [2, 1] and not any(r["excluded"] for r in bare)


def test_failure_reasons_come_from_the_utility_check_when_it_gives_them():
    assert failure_reason(None) is None
    assert failure_reason({"reason": "no SIFT"}) == "no SIFT"
    note = "5 of 6 queries: too few matches (median 3 matches of 1,817 keypoints)"
    assert failure_reason({"reason": None, "failure_note": note}) == note
    per_query = [{"failure": {"kind": "matches", "why": "too few matches (2 of 37 keypoints)"}}]
    per_query += [{"failure": None}, {"reason": "too few inliers (3 of 9 matches)"}]
    found = failure_reason({"reason": None, "per_query": per_query, "queries_tried": 3})
    assert found == "too few matches (1 of 3 queries); too few inliers (1 of 3 queries)"
    assert failure_reason({"reason": None, "recall": []}) is None  # nothing said: nothing shown


def test_the_attack_strength_compares_the_settings_and_flags_paper_only_advice():
    def camera(paper, release=None):
        candidates = [{"name": "cascade zDC", "kind": "attack", "ssim": paper}]
        if release is not None:
            candidates.append({"name": "patches zDC+K", "kind": "attack", "ssim": release})
        candidates.append({"name": "grey", "kind": "reference", "ssim": 0.2})
        return {
            "scored": True,
            "reference": {"ssim": 0.2},
            "attack_used": "patches" if release else "cascade",
            "leak": {"attack": {"ssim": "patches zDC+K" if release else "cascade zDC"}},
            "candidates": candidates,
        }

    base = _record("unstripped", 0.5, 1.0, cameras=[camera(0.4, 0.6), camera(0.36, 0.68)])
    base["release_attacks"] = ["patches zDC+K"]
    stripped = _record("no keypoints", 0.2, 1.0, cameras=[camera(0.36), camera(0.36)])
    stripped["release_attacks"] = []
    for rec in (base, stripped):
        rec["strength"] = attack_strength(rec)
    settings = base["strength"]["settings"]
    assert settings["paper"]["mean_leak"] == pytest.approx(0.225)  # (0.25 + 0.2) / 2
    assert settings["release"]["mean_leak"] == pytest.approx(0.55)
    assert list(stripped["strength"]["settings"]) == ["paper"]
    assert "only the paper setting" in weaker_attack(stripped, base)
    assert weaker_attack(base, base) is None


# ---------------------------------------------------------------- the default compare


def test_default_compare_never_advises_a_variant_below_the_recall_rule(synthetic, tmp_path):
    strips = ("--strip", "sift", "--strip", "color", "--keep", "0.5", "--keep", "0.05")
    summary = run_summary("compare", synthetic, "-o", tmp_path / "r", *FAST, *strips, codes=(0,))
    by = {v["label"]: v for v in summary["variants"]}
    rule = summary["recall_rule"]
    assert kept_recall(by["unstripped"]) == 1 and rule["required"] == pytest.approx(0.9)
    for label in ("no sift", "keep 5%"):  # cannot localise: no descriptors, too few points
        assert by[label]["excluded"] and by[label]["rank"] > 2, label
    assert "no SIFT descriptors" in by["no sift"]["excluded"]
    best = by[summary["recommended"]]
    assert kept_recall(best) >= rule["required"] and not best["excluded"] and best["front"]
    useful = [v for v in summary["variants"][1:] if not v["excluded"]]
    assert best["rank"] == 1 and {v["rank"] for v in useful} == {1, 2}
    step = summary["next_step"]
    assert step.startswith("sfmaudit strip ") and "# recall 100% (baseline 100%)" in step
    assert "mean leak" in step and " MB (baseline " in step


def test_the_api_searches_too(synthetic):
    summary = api.search(synthetic, budget="2", size=64, reid=False, subsets=False)
    block = summary["search"]
    assert block["scanned"] == 2 and block["space"] == 31 and block["budget"]["variants"] == 2
    assert summary["variants"][0]["search"]["origin"] == "baseline"
    assert summary["recommended"] is None or summary["recommendation"]["recall"] >= 0.9


# ---------------------------------------------------------------- the search


def test_budget_is_variants_or_time():
    assert Budget.parse("8") == Budget(variants=8)
    assert Budget.parse("10m") == Budget(seconds=600) and Budget.parse("90s").seconds == 90
    for bad in ("0", "-3", "ten", "5x", "0s"):
        with pytest.raises(ValueError):
            Budget.parse(bad)
    assert Budget(variants=2).spent(2, 0) and not Budget(seconds=5).spent(99, 1)


@needs_example
def test_the_space_composes_each_axis_once():
    steps = search_steps(load(EXAMPLE), seed=0)
    assert steps[:4] == [COLOR, SIFT, KEYPOINTS, UNMATCHED]
    # colour (2) x descriptors: kept, no unmatched, no shapes, no SIFT (4) x keep 100/50/20/10 %
    assert len(space(steps)) == 2 * 4 * 4 - 1
    half, fifth = Subsample(0.5, 0), Subsample(0.2, 0)
    assert extend(StripSpec(steps=(half,)), fifth) == StripSpec(steps=(fifth,))
    assert extend(StripSpec(steps=(fifth,)), half) is None  # already holds fewer points
    assert extend(StripSpec(steps=(KEYPOINTS,)), SIFT) == StripSpec(sift=True)
    assert extend(StripSpec(sift=True), UNMATCHED) is None


@needs_example
def test_search_finds_a_front_point_at_least_as_good_as_every_given_variant(searched):
    summary, _ = searched
    records = summary["variants"]
    front = [r for r in records if r["front"]]

    def at_least_as_good(a, b):
        size_a, size_b = release_bytes(a), release_bytes(b)
        return (
            a["aggregate"]["mean"]["leak"] <= b["aggregate"]["mean"]["leak"]
            and kept_recall(a) >= kept_recall(b)
            and size_a <= size_b
        )

    given = [r for r in records if r["search"]["origin"] == "given"]
    assert [r["label"] for r in given] == ["no color", "no sift", "no keypoints", "keep 50%"]
    for rec in given:
        assert any(at_least_as_good(f, rec) for f in front), rec["label"]
    best = next(r for r in records if r["label"] == summary["recommended"])
    rule = summary["recall_rule"]
    assert best["front"] and not best["excluded"] and kept_recall(best) >= rule["required"]
    for rec in records[1:]:  # the advice has the least leak of every useful variant
        if not rec["excluded"]:
            assert best["aggregate"]["mean"]["leak"] <= rec["aggregate"]["mean"]["leak"]
    # Nothing scanned twice; the search stayed within its budget and says what it cost.
    assert len({r["label"] for r in records}) == len(records)
    block = summary["search"]
    assert block["scanned"] == 4 == sum(r["search"]["origin"] == "search" for r in records)
    assert block["space"] == 31 and block["reconstructions"]["reused"] > 0
    assert block["contents"] <= len(records)
    schema = json.loads((REPO / "docs" / "summary.schema.json").read_text(encoding="utf-8"))
    errors = list(validator_for(schema)(schema).iter_errors(summary))
    assert not errors, [e.message for e in errors[:5]]


@needs_example
def test_search_report_shows_the_front_with_labels_that_do_not_overlap(searched):
    summary, out = searched
    html = (out / "report.html").read_text()
    assert "The search's front" in html and "advised" in html
    boxes, dots = chart_labels(html)
    front = [r for r in summary["variants"] if r["front"]]
    assert len(boxes) >= 1 + len(front) - 1  # the rule's label, and the front's (shared at a spot)
    assert_no_overlap(boxes, dots)


@needs_example
def test_search_needs_the_utility_measure(tmp_path):
    run = run_cli("compare", EXAMPLE, "-o", tmp_path / "r", *FAST, "--search", "--no-utility")
    assert run.code == 2 and "utility" in run.err
    run = run_cli("compare", EXAMPLE, "-o", tmp_path / "r", *FAST, "--search-budget", "3")
    assert run.code == 2 and "--search-budget needs --search" in run.err


# ---------------------------------------------------------------- labels


def test_labels_at_the_same_spot_share_one_and_none_overlap():
    records = [
        _record("unstripped", 0.30, 1.0, size=2000),
        _record("no color", 0.30, 1.0, size=2000),  # the same spot as the baseline
        _record("no keypoints", 0.12, 1.0, size=1500),
        _record("keep 20%", 0.12, 1.0, size=1500),  # the same spot again
        _record("no color, no keypoints", 0.118, 0.98, size=1400),  # a hair away
        _record("no sift", 0.0, 0.0, reason="no SIFT", size=900),
    ]
    for rec in records:
        rec["front"] = True
    plot = tradeoff_plot(records, recall_rule(records[0], None), "no color, no keypoints")
    texts = [lab["text"] for lab in plot["labels"]]
    assert "unstripped · no color" in texts and "no keypoints · keep 20%" in texts
    assert not plot["unlabelled"]
    boxes = [text_box(lab["x"], lab["y"], lab["text"], plot["font"]) for lab in plot["labels"]]
    rule = plot["rule"]
    boxes.append(text_box(rule["tx"], rule["ty"], rule["text"], plot["font"]))
    dots = [
        (d["x"] - d["r"], d["y"] - d["r"], d["x"] + d["r"], d["y"] + d["r"]) for d in plot["dots"]
    ]
    assert_no_overlap(boxes, dots)


def test_a_crowd_of_labels_never_overlaps_and_drops_what_cannot_fit():
    anchors = [(100 + 3 * i, 100 + 2 * i, f"variant number {i}") for i in range(40)]
    placed = place_labels(anchors, [], (0, 0, 400, 240))
    boxes = [text_box(p["x"], p["y"], p["text"]) for p in placed if p]
    assert 5 < len(boxes) < 40  # most fit, the rest are dropped rather than drawn over others
    assert_no_overlap(boxes, [])
    assert all(b[0] >= 0 and b[1] >= 0 and b[2] <= 400 and b[3] <= 240 for b in boxes)
