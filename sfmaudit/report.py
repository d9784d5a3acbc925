"""The report folder: summary.json, junit.xml, report.html and the PNG thumbnails in it.

A report is written into a temporary sibling folder and renamed into place at the end, so a
failed run never leaves half a report, and it never lands inside the map it describes. What
goes in it is made elsewhere, one module per thing: summary.py (summary.json), advice.py
(compare's ranking and recommendation), junit.py, plots.py (the SVG charts), html.py.
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from . import data_dir
from .errors import InputError
from .gate import Threshold
from .html import render_html
from .junit import junit_xml
from .plots import compare_plot, scan_plot, tradeoff_plot
from .results import CameraResult

SCHEMA_SCAN = "sfmaudit.scan/2"
SCHEMA_COMPARE = "sfmaudit.compare/2"
TEMPLATES = data_dir("templates")
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
_PACKAGES = ("numpy", "pycolmap", "onnxruntime", "scikit-image", "scipy", "jinja2", "click", "rich")
# Characters XML 1.0 cannot hold at all, even escaped.
_XML_BAD = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


# ---------------------------------------------------------------- output folder


def _is_report(folder: Path) -> bool:
    """Whether `folder` holds an earlier sfmaudit report (which may be replaced)."""
    try:
        data = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and str(data.get("schema", "")).startswith("sfmaudit.")


def check_output(out: Path, protect: list[Path]) -> None:
    """Refuse an OUT that is a file, someone else's folder, or overlaps the input map."""
    target = out.resolve()
    for root in protect:
        root = root.resolve()
        if target == root or root in target.parents:
            raise InputError(out, "output must not lie inside the input map")
        if target in root.parents:
            raise InputError(out, "output must not contain the input map")
    if out.exists() and not out.is_dir():
        raise InputError(out, "output exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not _is_report(out):
        raise InputError(out, "output folder exists and is not an sfmaudit report")


class ReportFolder:
    """A temporary folder beside OUT that becomes OUT on commit(), or vanishes on error."""

    def __init__(self, out: Path, protect: list[Path]):
        check_output(out, protect)
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
        (self.tmp / "thumbs").mkdir()

    def __enter__(self) -> ReportFolder:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)

    def write(self, rel: str, data: bytes | str) -> str:
        """Write a file at relative path `rel`; returns `rel`, as the HTML refers to it."""
        path = self.tmp / rel
        if isinstance(data, str):
            path.write_text(data, encoding="utf-8")
        else:
            path.write_bytes(data)
        return rel

    def commit(self) -> None:
        """Move the finished report into place, replacing an earlier report."""
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}-old-", dir=self.out.parent))
            self.out.rename(old / "report")
        self.tmp.rename(self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB u8 image."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def write_thumbs(folder: ReportFolder, variant_index: int, result: CameraResult) -> dict[str, str]:
    """Write one result's thumbnails and, when kept (`ScanOptions.full_size`), its full-size
    images beside them (the photo once per view); returns kind -> relative path."""
    paths = {}
    full = ((f"{kind}_full", image) for kind, image in result.full.items())
    for kind, image in [*result.thumbs.items(), *full]:
        if kind.startswith("photo"):
            rel = f"thumbs/{result.view.index:04d}_{kind}.png"
            if not (folder.tmp / rel).exists():
                folder.write(rel, encode_png(image))
        else:
            rel = f"thumbs/{result.view.index:04d}_v{variant_index:02d}_{kind}.png"
            folder.write(rel, encode_png(image))
        paths[kind] = rel
    return paths


# ---------------------------------------------------------------- summaries


def write_report(
    folder: ReportFolder,
    summary: dict,
    thresholds: tuple[Threshold, ...],
    tour: dict | None = None,
) -> None:
    """summary.json, junit.xml and report.html into the (still temporary) folder.

    `tour`: a scan's tour (`tour.report_tour`), shown under its own heading.
    """
    records = summary.get("variants") or [summary]
    if "variants" in summary:
        template, plot = "compare.html.j2", compare_plot(records, thresholds)
        advised = summary.get("recommended")
        plot = {**plot, "tradeoff": tradeoff_plot(records, summary.get("recall_rule"), advised)}
    else:
        template, plot = "scan.html.j2", {**scan_plot(summary, thresholds), "tour": tour}
    folder.write("summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    folder.write("junit.xml", junit_xml(records, summary["command"]))
    folder.write("report.html", render_html(template, summary, plot))
