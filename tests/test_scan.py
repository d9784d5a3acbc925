"""scan and compare: gate, aggregates, viewpoints, exit codes, summary.json, junit.xml."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import EXAMPLE, REPO, make_map, map_source, run_cli, tree_hash
from jsonschema.validators import validator_for
from test_cascade import build_models

from sfmaudit.gate import (
    DEFAULT_FAIL_ON,
    Aggregate,
    Threshold,
    aggregate,
    camera_failures,
    judge,
    parse_gate,
)
from sfmaudit.render import render
from sfmaudit.scores import Scores
from sfmaudit.sfmmap import load_map
from sfmaudit.viewpoints import (
    View,
    camera_centres,
    dense_targets,
    farthest_point_sample,
    look_at,
    plan_views,
    virtual_views,
)

needs_example = pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")

# The JSON Schema of summary.json, as published under docs/; checked by _validate.
SUMMARY_SCHEMA = json.loads((REPO / "docs" / "summary.schema.json").read_text(encoding="utf-8"))
SCHEMA_VALIDATOR = validator_for(SUMMARY_SCHEMA)  # the draft its $schema names (2020-12)


def _validate(summary: dict, kind: str) -> None:
    """`summary` is valid summary.json (the schema's oneOf) and, in detail, a `kind` one."""
    as_kind = {k: v for k, v in SUMMARY_SCHEMA.items() if k != "oneOf"}
    as_kind["$ref"] = f"#/$defs/{kind}"
    for schema in (as_kind, SUMMARY_SCHEMA):
        errors = sorted(SCHEMA_VALIDATOR(schema).iter_errors(summary), key=lambda e: e.json_path)
        assert not errors, "\n".join(f"{e.json_path}: {e.message}" for e in errors[:10])


def test_the_summary_schema_is_a_valid_json_schema():
    SCHEMA_VALIDATOR.check_schema(SUMMARY_SCHEMA)


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """A small colour + SIFT map with photos."""
    return make_map(tmp_path_factory.mktemp("scan") / "project", photos=True)


FAST = ("--size", "128", "--threads", "1", "-q")


# ---------------------------------------------------------------- gate expressions


@pytest.mark.parametrize(
    ("text", "agg", "metric", "op", "value"),
    [
        ("ssim>0.5", "mean", "ssim", ">", 0.5),
        ("median_ssim>=0.4", "median", "ssim", ">=", 0.4),
        (" worst_mae < .15 ", "worst", "mae", "<", 0.15),
        ("mean_psnr>2e1", "mean", "psnr", ">", 20.0),
    ],
)
def test_threshold_parses(text, agg, metric, op, value):
    t = Threshold.parse(text)
    assert (t.aggregate, t.metric, t.op, t.value) == (agg, metric, op, value)
    assert Threshold.parse(t.text) == t


@pytest.mark.parametrize(
    "text", ["ssim", "ssim=0.5", "best_ssim>0.5", "lpips>0.1", "ssim>x", "ssim>0.5>0.6", "ssim>inf"]
)
def test_threshold_rejects(text):
    with pytest.raises(ValueError):
        Threshold.parse(text)


def test_gate_splits_commas_and_repeats():
    gate = parse_gate(["ssim>0.5,mae<0.1", "worst_ssim>0.7"])
    assert [t.text for t in gate] == ["mean_ssim>0.5", "mean_mae<0.1", "worst_ssim>0.7"]
    assert [t.text for t in parse_gate(DEFAULT_FAIL_ON)] == [
        Threshold.parse(d).text for d in DEFAULT_FAIL_ON
    ]
    with pytest.raises(ValueError):
        parse_gate([" , "])


def _result(name: str, ssim: float | None, mae: float = 0.2, psnr: float = 15.0):
    """A camera name with given scores (None: unscored), as `aggregate` takes them."""
    return name, None if ssim is None else Scores(mae=mae, ssim=ssim, psnr=psnr).to_dict()


def test_aggregate_worst_is_the_most_leaking_camera():
    results = [
        _result("a", 0.2, mae=0.30, psnr=12),
        _result("b", 0.6, mae=0.25, psnr=14),
        _result("c", 0.4, mae=0.10, psnr=18),
        _result("d", None),
    ]
    agg = aggregate(results)
    assert (agg.cameras, agg.scored) == (4, 3)
    assert agg.value("mean", "ssim") == pytest.approx(0.4)
    assert agg.value("median", "mae") == pytest.approx(0.25)
    assert agg.value("worst", "ssim") == 0.6 and agg.worst_camera["ssim"] == "b"
    assert agg.value("worst", "mae") == 0.10 and agg.worst_camera["mae"] == "c"
    assert agg.value("worst", "psnr") == 18 and agg.worst_camera["psnr"] == "c"


def test_judge_and_exit_codes():
    agg = aggregate([_result("a", 0.3), _result("b", 0.8)])
    verdict = judge(agg, parse_gate(["ssim>0.6", "worst_ssim>0.7"]))
    assert verdict.status == "leak" and verdict.exit_code == 1
    assert verdict.triggered == ("worst_ssim>0.7 (0.8)",)
    assert judge(agg, parse_gate(["ssim>0.6", "mae<0.1"])).exit_code == 0
    unscored = judge(Aggregate(2, 0, {}, {}), parse_gate(["ssim>0"]))
    assert unscored.status == "unscored" and unscored.exit_code == 2


def test_judge_mean_threshold():
    agg = aggregate([_result("a", 0.3), _result("b", 0.8)])
    assert judge(agg, parse_gate(["ssim>0.5"])).status == "leak"  # mean 0.55
    assert judge(agg, parse_gate(["ssim>0.56"])).status == "pass"


def test_camera_failures_use_the_camera_value():
    gate = parse_gate(["median_ssim>0.5", "mae<0.1"])
    assert camera_failures({"mae": 0.3, "ssim": 0.6, "psnr": 10}, gate)[0].startswith("ssim>0.5")
    assert camera_failures({"mae": 0.3, "ssim": 0.4, "psnr": 10}, gate) == []
    assert camera_failures({"mae": 0.3, "ssim": 0.4}, parse_gate(["leak>0"])) == []  # absent
    assert camera_failures(None, gate) == []
    assert not Threshold.parse("ssim>0").holds(math.nan)


# ---------------------------------------------------------------- viewpoints


def test_farthest_point_sampling_spreads_and_is_seeded():
    rng = np.random.default_rng(0)
    cluster = rng.normal(0, 0.01, (50, 3))
    points = np.vstack([cluster, [[10, 0, 0]], [[0, 10, 0]], [[0, 0, 10]]])
    chosen = farthest_point_sample(points, 4, seed=3)
    assert {50, 51, 52} <= set(chosen.tolist())
    assert (farthest_point_sample(points, 4, seed=3) == chosen).all()
    assert len(farthest_point_sample(points, 99, seed=0)) == len(points)


def test_look_at_puts_the_target_on_the_optical_axis():
    pose = look_at(np.array([1.0, 2.0, 3.0]), np.array([4.0, -1.0, 0.5]), np.array([0, -1.0, 0]))
    cam = pose[:, :3] @ np.array([4.0, -1.0, 0.5]) + pose[:, 3]
    assert cam[0] == pytest.approx(0, abs=1e-9) and cam[1] == pytest.approx(0, abs=1e-9)
    assert cam[2] > 0
    np.testing.assert_allclose(pose[:, :3] @ pose[:, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:, :3]) == pytest.approx(1)


def test_dense_targets_find_the_dense_blob():
    rng = np.random.default_rng(1)
    sparse = rng.uniform(-5, 5, (2000, 3))
    blob = rng.normal([2, 2, 2], 0.05, (3000, 3))
    (centre, normal), *_ = dense_targets(np.vstack([sparse, blob]), 3, seed=0)
    assert np.linalg.norm(centre - [2, 2, 2]) < 0.5
    assert np.linalg.norm(normal) == pytest.approx(1)


def test_plan_views_registered_with_photos(project):
    sfm = load_map(map_source(project, photos=True))
    views, notes = plan_views(sfm, None, 8, seed=0, size=128)
    assert [v.kind for v in views] == ["registered"] * 6 and notes == []
    assert all(v.photo is not None for v in views)
    few, notes = plan_views(sfm, 3, 8, seed=0, size=128)
    assert len(few) == 3 and "3 of 6 cameras" in notes[0]
    assert [v.name for v in plan_views(sfm, 3, 8, seed=0, size=128)[0]] == [v.name for v in few]


def test_virtual_views_when_photos_are_missing(project):
    sfm = load_map(map_source(project, photos=False))
    views, notes = plan_views(sfm, None, 4, seed=0, size=128)
    virtual = [v for v in views if v.kind == "virtual"]
    assert len(virtual) == 4 and len(views) == 10
    assert any("no photo" in n for n in notes) and any("virtual" in n for n in notes)
    for v in virtual:
        fm = render(sfm, v.camera, v.cam_from_world, v.crop(128))
        assert fm.valid.sum() > 20, f"{v.name} sees almost nothing"
    again = virtual_views(sfm, 4, 0, 128, start=6)
    assert all(
        np.allclose(a.cam_from_world, b.cam_from_world) for a, b in zip(virtual, again, strict=True)
    )
    assert plan_views(sfm, None, 0, seed=0, size=128)[0] == views[:6]


def test_virtual_views_when_poses_are_stripped(project):
    sfm = load_map(map_source(project, photos=True))
    images = {i: replace(im, cam_from_world=None) for i, im in sfm.images.items()}
    stripped = replace(sfm, images=images)
    views, notes = plan_views(stripped, None, 3, seed=0, size=128)
    assert [v.kind for v in views] == ["virtual"] * 3
    assert any("no pose" in n for n in notes)
    assert all(
        render(stripped, v.camera, v.cam_from_world, v.crop(128)).valid.sum() > 20 for v in views
    )
    assert camera_centres([]).shape == (0, 3)


def test_view_describe_reports_the_camera_centre(project):
    sfm = load_map(map_source(project, photos=True))
    image = sfm.images[min(sfm.images)]
    view = View(0, image.name, "registered", sfm.cameras[image.camera_id], image.cam_from_world)
    centre = np.array(view.describe()["centre"])
    np.testing.assert_allclose(
        image.cam_from_world[:, :3] @ centre + image.cam_from_world[:, 3], 0, atol=1e-5
    )


# ---------------------------------------------------------------- scan end to end


def test_scan_pass_fail_and_schema(project, tmp_path):
    before = tree_hash(project)
    out = tmp_path / "report"
    passed = run_cli("scan", project, "-o", out, *FAST, "--fail-on", "ssim>0.99")
    assert passed.code == 0, passed.err
    summary = json.loads((out / "summary.json").read_text())
    _validate(summary, "scan")
    assert summary["verdict"] == "pass" and summary["exit_code"] == 0
    assert summary["attack"] == "interpolation" and "manifest.json" in summary["fallback_reason"]
    assert summary["aggregate"]["scored"] == 6 and len(summary["cameras"]) == 6
    assert summary["gate"] == {"fail_on": ["mean_ssim>0.99"], "defaults": False}
    assert "--fail-on 'ssim>0.99'" in summary["command"]  # shell-quoted, as typed
    assert "WARNING" in passed.err and "INTERPOLATION" in passed.err  # loud even with -q

    failed = run_cli("scan", project, "-o", out, *FAST, "--fail-on", "mae<1")
    assert failed.code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] == "leak" and summary["triggered"][0].startswith("mean_mae<1 (")
    assert all(c["gate_failures"] for c in summary["cameras"])
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "LEAK" in html and "mean_mae&lt;1" in html  # the verdict on top, escaped
    assert tree_hash(project) == before


TWO_CAMERAS = ("--size", "64", "--threads", "1", "--max-cameras", "2")


def test_scan_json_to_stdout(project, tmp_path):
    out = tmp_path / "r"
    run = run_cli("scan", project, "-o", out, *TWO_CAMERAS, "--json", "--fail-on", "ssim>0.99")
    assert run.code == 0, run.err
    printed = json.loads(run.out)
    assert printed == json.loads((tmp_path / "r" / "summary.json").read_text())
    assert len(printed["cameras"]) == 2


def test_scan_human_output(project, tmp_path):
    run = run_cli("scan", project, "-o", tmp_path / "r", *TWO_CAMERAS, "--fail-on", "mae<1")
    assert run.code == 1
    assert "LEAK" in run.out and "most leaking cameras" in run.out
    assert "report.html" in run.out
    quiet = run_cli("scan", project, "-o", tmp_path / "r", *TWO_CAMERAS, "-q")
    assert quiet.out.count("\n") == 1 and quiet.out.startswith("sfmaudit: PASS")


def test_junit_one_case_per_camera(project, tmp_path):
    out = tmp_path / "r"
    assert run_cli("scan", project, "-o", out, *FAST, "--fail-on", "ssim>0.99").code == 0
    first = json.loads((out / "summary.json").read_text())["cameras"]
    threshold = sorted(c["scores"]["ssim"] for c in first)[3]
    run = run_cli("scan", project, "-o", out, *FAST, "--fail-on", f"worst_ssim>={threshold}")
    assert run.code == 1
    root = ET.parse(out / "junit.xml").getroot()
    assert root.tag == "testsuites"
    (suite,) = root.findall("testsuite")
    cases = suite.findall("testcase")
    assert len(cases) == 7 and cases[-1].get("name") == "aggregate gate"
    names = [c["name"] for c in first]
    assert [c.get("name") for c in cases[:-1]] == names
    failing = {c.get("name") for c in cases[:-1] if c.find("failure") is not None}
    assert failing == {c["name"] for c in first if c["scores"]["ssim"] >= threshold}
    assert len(failing) == 3
    assert cases[-1].find("failure") is not None
    assert suite.get("failures") == "4" and suite.get("tests") == "7"


def test_scan_without_photos_reports_virtual_views_and_exits_2(tmp_path):
    root = make_map(tmp_path / "np", num_points=300, photos=False)
    out = tmp_path / "r"
    run = run_cli("scan", root, "-o", out, *FAST, "--virtual", "3")
    assert run.code == 2
    assert "no viewpoint had a photo" in run.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] == "unscored" and summary["exit_code"] == 2
    kinds = [c["kind"] for c in summary["cameras"]]
    assert kinds.count("virtual") == 3 and kinds.count("registered") == 6
    assert all(c["scores"] is None for c in summary["cameras"])
    junit = ET.parse(out / "junit.xml").getroot()
    # Each camera is skipped; the map as a whole is an error, as its exit code 2 says.
    assert len(junit.findall(".//skipped")) == 9
    assert len(junit.findall(".//error")) == 1 and junit.get("errors") == "1"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fail-on", "ssim~0.5"], "bad threshold"),
        (["--size", "100"], "multiple of 64"),
        (["--attrs", "z,X"], "unknown attribute"),
        (["--strip", "bogus"], "unknown strip"),
        (["--visib-threshold", "2"], "visib-threshold"),
        (["--visibility", "net"], "visib model"),
    ],
)
def test_scan_usage_errors_exit_2(project, tmp_path, args, message):
    run = run_cli("scan", project, "-o", tmp_path / "r", *FAST, *args)
    assert run.code == 2
    assert message in run.err
    assert not (tmp_path / "r").exists()


def test_scan_input_errors_exit_2(project, tmp_path):
    missing = run_cli("scan", tmp_path / "nothing", "-o", tmp_path / "r", *FAST)
    assert missing.code == 2 and "sfmaudit: error:" in missing.err
    inside = run_cli("scan", project, "-o", project / "sparse" / "report", *FAST)
    assert inside.code == 2 and "inside the input map" in inside.err
    assert not (project / "sparse" / "report").exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    clash = run_cli("scan", project, "-o", foreign, *FAST)
    assert clash.code == 2 and "not an sfmaudit report" in clash.err
    assert (foreign / "notes.txt").read_text() == "mine"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_scan_with_cascade_models(project, tmp_path):
    models = build_models(tmp_path / "models", ("zDC",))
    out = tmp_path / "r"
    run = run_cli("scan", project, "-o", out, "--models", models, *FAST, "--fail-on", "ssim>0.99")
    assert run.code == 0, run.err
    assert "WARNING" not in run.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attack"] == "cascade" and summary["visibility"] == "net"
    assert summary["refine"] is True and summary["fallback_reason"] is None
    assert {m["net"] for m in summary["models"]} == {"visib", "coarse", "refine"}
    timing = summary["cameras"][0]["timing_s"]
    assert {"render_s", "visib_s", "coarse_s", "refine_s", "score_s"} <= set(timing)
    coarse = run_cli(
        "scan",
        project,
        "-o",
        out,
        "--models",
        models,
        *FAST,
        "--no-refine",
        "--visibility",
        "none",
        "--fail-on",
        "ssim>0.99",
    )
    assert coarse.code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["refine"] is False and summary["visibility"] == "none"
    assert all(c["points"] == c["visible_points"] for c in summary["cameras"])
    (models / "coarse_zDC.onnx").write_bytes(b"tampered")
    tampered = run_cli("scan", project, "-o", out, "--models", models, *FAST)
    assert tampered.code == 2 and "sha256 mismatch" in tampered.err


def test_scan_strip_option_changes_the_variant(project, tmp_path):
    out = tmp_path / "r"
    assert (
        run_cli(
            "scan",
            project,
            "-o",
            out,
            *FAST,
            "--strip",
            "color",
            "--keep",
            "0.5",
            "--fail-on",
            "ssim>0.99",
        ).code
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["variant"] == "zD" and summary["label"] == "no color, keep 50%"
    want = {"color": True, "sift": False, "keypoints": False, "keep": 0.5, "seed": 0}
    assert summary["strip"] == want


# ---------------------------------------------------------------- compare end to end


def test_compare_variants_same_cameras(project, tmp_path):
    before = tree_hash(project)
    out = tmp_path / "cmp"
    run = run_cli(
        "compare",
        project,
        "-o",
        out,
        *FAST,
        "--max-cameras",
        "4",
        "--strip",
        "color",
        "--strip",
        "color,sift",
        "--keep",
        "0.25",
    )
    assert run.code == 0, run.err
    summary = json.loads((out / "summary.json").read_text())
    _validate(summary, "compare")
    labels = [v["label"] for v in summary["variants"]]
    assert labels == ["unstripped", "no color", "no color, no sift", "keep 25%"]
    assert [v["variant"] for v in summary["variants"]] == ["zDC", "zD", "z", "zDC"]
    names = [[c["name"] for c in v["cameras"]] for v in summary["variants"]]
    assert all(n == names[0] for n in names) and len(names[0]) == 4
    base = summary["variants"][0]
    assert base["delta"]["ssim"] == 0 and base["rank"] is None
    for v in summary["variants"][1:]:
        want = v["aggregate"]["mean"]["ssim"] - base["aggregate"]["mean"]["ssim"]
        assert v["delta"]["ssim"] == pytest.approx(want)
        leak = v["aggregate"]["mean"]["leak"] - base["aggregate"]["mean"]["leak"]
        assert v["delta"]["leak"] == pytest.approx(leak)
        assert v["leakage_removed"] == pytest.approx(-leak) and v["leakage_removed"] >= 0
    ranked = [next(v for v in summary["variants"] if v["label"] == n) for n in summary["ranking"]]
    # Variants that keep the map working come first; within each group, most leak removed.
    useful = [v["excluded"] is None for v in ranked]
    assert useful == sorted(useful, reverse=True) and len(ranked) == 3
    for group in (True, False):
        removed = [v["leakage_removed"] for v, u in zip(ranked, useful, strict=True) if u == group]
        assert removed == sorted(removed, reverse=True)
    assert [v["rank"] for v in summary["variants"][1:]] == [
        summary["ranking"].index(v["label"]) + 1 for v in summary["variants"][1:]
    ]
    junit = ET.parse(out / "junit.xml").getroot()
    assert len(junit.findall("testsuite")) == 4
    assert tree_hash(project) == before


def test_compare_needs_a_variant(project, tmp_path):
    run = run_cli("compare", project, "-o", tmp_path / "r", *FAST)
    assert run.code == 2 and "nothing to compare" in run.err
    bad = run_cli("compare", project, "-o", tmp_path / "r", *FAST, "--keep", "1.5")
    assert bad.code == 2


# ---------------------------------------------------------------- the bundled example


@needs_example
def test_example_scan_end_to_end(tmp_path):
    before = tree_hash(EXAMPLE)
    out = tmp_path / "room"
    run = run_cli(
        "scan", EXAMPLE, "-o", out, "--size", "256", "--max-cameras", "4", "--threads", "1", "-q"
    )
    assert run.code in (0, 1), run.err
    summary = json.loads((out / "summary.json").read_text())
    _validate(summary, "scan")
    assert summary["gate"]["defaults"] and summary["exit_code"] == run.code
    assert summary["aggregate"]["scored"] == 4
    for cam in summary["cameras"]:
        assert 0 < cam["visible_points"] <= cam["points"]
        assert -1 <= cam["scores"]["ssim"] <= 1 and 0 <= cam["scores"]["mae"] <= 1
    assert tree_hash(EXAMPLE) == before


@needs_example
def test_example_compare_end_to_end(tmp_path):
    before = tree_hash(EXAMPLE)
    out = tmp_path / "room"
    run = run_cli(
        "compare",
        EXAMPLE,
        "-o",
        out,
        "--size",
        "128",
        "--max-cameras",
        "3",
        "--threads",
        "1",
        "-q",
        "--strip",
        "color",
        "--strip",
        "sift",
        "--keep",
        "0.2",
    )
    assert run.code == 0, run.err
    summary = json.loads((out / "summary.json").read_text())
    _validate(summary, "compare")
    assert len(summary["variants"]) == 4 and len(summary["ranking"]) == 3
    assert (out / "report.html").is_file()
    assert tree_hash(EXAMPLE) == before


def test_unusable_photo_leaves_that_camera_unscored(tmp_path):
    root = make_map(tmp_path / "map", num_points=300, photos=True)
    victim = sorted((root / "images").iterdir())[0]
    cv2.imwrite(str(victim), np.zeros((50, 200, 3), np.uint8))  # wrong aspect for 320x240
    out = tmp_path / "r"
    run = run_cli("scan", root, "-o", out, *FAST, "--fail-on", "ssim>0.99", "--virtual", "0")
    assert run.code == 0, run.err
    cams = {c["name"]: c for c in json.loads((out / "summary.json").read_text())["cameras"]}
    assert cams[victim.name]["scores"] is None
    assert cams[victim.name]["note"].startswith("photo unusable: photo is 200x50")
    assert sum(c["scored"] for c in cams.values()) == 5


def test_attrs_limit_what_the_interpolation_attack_sees(project, tmp_path):
    out = tmp_path / "r"
    run = run_cli("scan", project, "-o", out, *FAST, "--attrs", "z,D", "--fail-on", "ssim>0.99")
    assert run.code == 0, run.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["variant"] == "zD" and summary["attack"] == "interpolation"
    # Told not to use colour, interpolation can only guess flat grey.
    recon = cv2.imread(str(out / summary["cameras"][0]["thumbs"]["recon"]))
    assert recon.std() < 1 and abs(float(recon.mean()) - 127.5) < 1.5
