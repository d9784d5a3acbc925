"""The report folder: HTML that parses, escapes hostile names, works offline; atomic writes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pycolmap
import pytest
from conftest import EXAMPLE, make_map, run_cli, tree_hash

from sfmaudit import summary
from sfmaudit.errors import InputError
from sfmaudit.gate import parse_gate
from sfmaudit.junit import junit_xml
from sfmaudit.plots import camera_plot
from sfmaudit.report import ReportFolder, check_output

HOSTILE = 'x"><script>alert(1)</script><img src=q onerror=alert(2)>&amp;\x1b[31m.png'
VOID = {
    "area",
    "base",
    "br",
    "col",
    "embed",
    "hr",
    "img",
    "input",
    "link",
    "meta",
    "source",
    "track",
    "wbr",
}
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SMALL = ("--size", "64", "--threads", "1", "-q")  # a quick scan of a small map


class _Checker(HTMLParser):
    """Collects tags, referenced URLs and scripts; fails on unbalanced elements."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.refs: list[str] = []
        self.tags: list[str] = []
        self.handlers: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href") and value is not None:
                self.refs.append(value)
            if name.startswith("on"):
                self.handlers.append(name)
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.handle_starttag(tag, attrs)
        if tag not in VOID:
            self.stack.pop()

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes {self.stack[-1:]}"
        self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


def _parse(html: str) -> _Checker:
    """Parse and check balance."""
    checker = _Checker()
    checker.feed(html)
    checker.close()
    assert checker.stack == [], f"unclosed: {checker.stack}"
    return checker


def _hostile_map(root: Path) -> Path:
    """A map whose first image (and its photo) carries a name built to break HTML and XML."""
    make_map(root, num_points=300, database=False, photos=True)
    model = root / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    image = rec.images[min(rec.images)]
    old = root / "images" / image.name
    image.name = HOSTILE
    rec.write_binary(str(model))
    new = root / "images" / HOSTILE
    new.parent.mkdir(parents=True, exist_ok=True)
    old.rename(new)
    return root


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> tuple[Path, Path, dict[str, str], str]:
    """A scan report of the hostile map: (map, report folder, map hash before, stdout)."""
    base = tmp_path_factory.mktemp("hostile")
    root = _hostile_map(base / "map")
    before = tree_hash(root)
    out = base / "report"
    code, stdout, stderr = run_cli(
        "scan", root, "-o", out, "--size", "64", "--threads", "1", "--fail-on", "ssim>0.99"
    )
    assert code == 0, stderr
    return root, out, before, stdout


@pytest.fixture(scope="module")
def compared(tmp_path_factory) -> Path:
    """A compare report of a plain map."""
    base = tmp_path_factory.mktemp("compared")
    root = make_map(base / "map", num_points=300, photos=True)
    out = base / "report"
    code, _, stderr = run_cli(
        "compare", root, "-o", out, *SMALL, "--strip", "color", "--keep", "0.5"
    )
    assert code == 0, stderr
    return out


def _local_refs(folder: Path, checker: _Checker) -> list[Path]:
    """Every src/href must be a relative path to a file inside the folder (or a data: URL)."""
    paths = []
    for ref in checker.refs:
        url = urlparse(ref)
        if url.scheme == "data":
            continue
        assert not url.scheme and not url.netloc and not ref.startswith("/"), ref
        path = (folder / unquote(url.path)).resolve()
        assert folder.resolve() in path.parents, ref
        assert path.is_file(), f"{ref} does not exist"
        paths.append(path)
    return paths


# ---------------------------------------------------------------- the HTML


def test_scan_report_parses_and_references_only_existing_files(hostile):
    _, out, _, _ = hostile
    checker = _parse((out / "report.html").read_text(encoding="utf-8"))
    refs = _local_refs(out, checker)
    summary = json.loads((out / "summary.json").read_text())
    thumbs = {out / p for c in summary["cameras"] for p in c["thumbs"].values()}
    assert {p.resolve() for p in thumbs} <= set(refs)
    assert len(thumbs) == 5 * 6  # points, reconstruction, reference, photo, error per camera
    assert sorted(p.name for p in out.iterdir()) == [
        "junit.xml",
        "report.html",
        "summary.json",
        "thumbs",
    ]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in thumbs)
    assert "script" not in checker.tags and "iframe" not in checker.tags
    assert checker.tags.count("svg") == 1 and "polyline" in checker.tags


def test_hostile_image_name_is_escaped_everywhere(hostile):
    _, out, _, stdout = hostile
    html = (out / "report.html").read_text(encoding="utf-8")
    checker = _parse(html)
    assert "<script>" not in html and "onerror" not in [h for h in checker.handlers]
    assert not checker.handlers
    assert HOSTILE in "".join(checker.text)  # shown, as text
    summary = json.loads((out / "summary.json").read_text())
    assert HOSTILE in [c["name"] for c in summary["cameras"]]
    assert not any(HOSTILE.split("/")[0] in str(p) for p in out.rglob("*"))  # never a file name
    cases = ET.parse(out / "junit.xml").getroot().iter("testcase")
    assert any(c.get("name") == HOSTILE.replace("\x1b", "\ufffd") for c in cases)
    assert "\x1b" not in stdout


def test_input_map_is_byte_identical(hostile):
    root, _, before, _ = hostile
    assert tree_hash(root) == before


def test_report_page_head(hostile):
    _, out, _, _ = hostile
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "script-src 'none'" in html  # nothing may run, whatever the names hold
    assert "PASS" in html and "No trained model was used" in html
    assert "sfmaudit scan" in html and "onnxruntime" in html


def test_compare_report_parses(compared):
    html = (compared / "report.html").read_text(encoding="utf-8")
    checker = _parse(html)
    _local_refs(compared, checker)
    summary = json.loads((compared / "summary.json").read_text())
    assert summary["schema"] == "sfmaudit.compare/2"
    assert checker.tags.count("polyline") >= 3  # one line per variant
    for label in ("unstripped", "no color", "keep 50%"):
        assert label in html
    assert "Variants, ranked by leak removed" in html


@pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")
def test_example_report_has_thumbnails_of_every_kind(tmp_path):
    out = tmp_path / "r"
    code, _, err = run_cli(
        "scan", EXAMPLE, "-o", out, "--size", "128", "--max-cameras", "2", "--threads", "1", "-q"
    )
    assert code in (0, 1), err
    checker = _parse((out / "report.html").read_text(encoding="utf-8"))
    names = {p.name.split("_", 1)[1] for p in _local_refs(out, checker)}
    assert {"photo.png", "v00_points.png", "v00_recon.png", "v00_error.png"} <= names


def test_report_opens_in_headless_chromium(hostile, tmp_path):
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail("chromium must be installed in CI (.ci/run installs it)")
        pytest.skip("chromium not installed")
    _, out, _, _ = hostile
    shot = tmp_path / "shot.png"
    args = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        f"--screenshot={shot}",
        "--window-size=1280,1600",
        "--enable-logging=stderr",
        "--v=0",
        (out / "report.html").resolve().as_uri(),
    ]
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert shot.is_file() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert shot.stat().st_size > 20_000  # a blank page compresses to a few kB
    # The page has no script: any console line at all (an error, a CSP refusal) is a bug.
    console = [
        line
        for line in done.stderr.splitlines()
        if ":CONSOLE" in line or "Uncaught" in line or "Refused to" in line
    ]
    assert console == []


# ---------------------------------------------------------------- the folder


def test_failed_run_leaves_no_report(tmp_path, monkeypatch):
    root = make_map(tmp_path / "map", num_points=200, photos=True)

    def broken(*args, **kwargs):
        raise RuntimeError("template exploded")

    monkeypatch.setattr("sfmaudit.report.render_html", broken)
    with pytest.raises(RuntimeError):
        run_cli("scan", root, "-o", tmp_path / "out", "--size", "64", "-q")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]


def test_earlier_report_is_replaced_whole(tmp_path):
    root = make_map(tmp_path / "map", num_points=200, photos=True)
    out = tmp_path / "out"
    args = ("scan", root, "-o", out, *SMALL, "--fail-on", "ssim>0.99")
    assert run_cli(*args)[0] == 0
    (out / "thumbs" / "stale.png").write_bytes(b"old")
    assert run_cli(*args, "--max-cameras", "2")[0] == 0
    assert not (out / "thumbs" / "stale.png").exists()
    assert len(json.loads((out / "summary.json").read_text())["cameras"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map", "out"]


def test_check_output_rules(tmp_path):
    protect = [tmp_path / "map"]
    (tmp_path / "map").mkdir()
    check_output(tmp_path / "new", protect)
    with pytest.raises(InputError, match="inside the input"):
        check_output(tmp_path / "map" / "r", protect)
    with pytest.raises(InputError, match="contain the input"):
        check_output(tmp_path, protect)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        check_output(tmp_path / "file", protect)


def test_report_folder_discards_on_error(tmp_path):
    with pytest.raises(ValueError), ReportFolder(tmp_path / "out", []) as folder:
        folder.write("summary.json", "{}")
        raise ValueError("boom")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- pieces


def test_camera_plot_geometry_names_cameras_and_keeps_gate_labels_off_the_data():
    gate = parse_gate(["ssim>0.5", "worst_ssim>0.7", "mae<0.1"])
    plot = camera_plot(
        ["a", "b", "c", "d"], [("base", [0.2, None, 0.9, 0.4]), ("x", [0.1] * 4)], gate, "ssim"
    )
    first = plot["lines"][0]
    assert len(first["dots"]) == 3 and len(first["runs"]) == 2  # the gap splits the line
    ys = [d["y"] for d in first["dots"]]
    assert ys[1] < ys[2] < ys[0]  # SSIM 0.9 is highest on screen, 0.2 lowest
    assert plot["top"] <= min(ys) and max(ys) <= plot["bottom"]
    assert [g["label"] for g in plot["gates"]] == ["mean_ssim>0.5", "worst_ssim>0.7"]
    assert [x["label"] for x in plot["xlabels"]] == ["a", "b", "c", "d"]
    # Threshold labels are drawn in the right margin, right of every data point.
    assert max(d["x"] for line in plot["lines"] for d in line["dots"]) < plot["right"]
    assert not plot["empty"]
    assert camera_plot(["a"], [("base", [None])], gate)["empty"]


def test_junit_survives_characters_xml_cannot_hold():
    record = {
        "label": "unstripped",
        "variant": "zDC",
        "attack": "cascade",
        "visibility": "net",
        "verdict": "leak",
        "triggered": ["mean_ssim>0.5 (0.6)"],
        "cameras": [
            {
                "name": "a\x00b\x1b\ud800.png",
                "scored": True,
                "note": None,
                "gate_failures": ["ssim>0.5 (0.6)"],
                "timing_s": {"render_s": 0.5},
                "scores": {"ssim": 0.6, "mae": 0.1, "psnr": None},
            }
        ],
    }
    root = ET.fromstring(junit_xml([record], "sfmaudit scan \x07"))
    case = root.find("testsuite/testcase")
    assert case.get("name") == "a\ufffdb\ufffd\ufffd.png"
    assert case.find("failure").get("message") == "ssim>0.5 (0.6)"
    assert root.get("tests") == "2" and root.get("failures") == "2"


def test_versions_name_the_libraries():
    v = summary.versions()
    assert {"sfmaudit", "python", "onnxruntime", "pycolmap", "numpy", "opencv"} <= set(v)
