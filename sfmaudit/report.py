"""The report folder: report.html (jinja2, offline), PNG thumbnails, summary.json, junit.xml.

A report is written into a temporary sibling folder and renamed into place at the end, so a
failed run never leaves half a report, and it never lands inside the map it describes.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import math
import platform
import re
import shlex
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
from jinja2 import Environment, FileSystemLoader, StrictUndefined

from . import __version__, data_dir
from .errors import InputError
from .gate import Aggregate, Threshold, aggregate, finite, judge
from .leak import CI_LEVEL, better_reid, raise_to
from .metrics import IMAGE, LEAK, of_kind
from .plan import ScanPlan, Variant
from .results import CameraResult
from .sfmmap import map_facts
from .strip import StripSpec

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
    """Write one result's thumbnails (the photo once per view); returns kind -> relative path."""
    paths = {}
    for kind, image in result.thumbs.items():
        if kind == "photo":
            rel = f"thumbs/{result.view.index:04d}_photo.png"
            if not (folder.tmp / rel).exists():
                folder.write(rel, encode_png(image))
        else:
            rel = f"thumbs/{result.view.index:04d}_v{variant_index:02d}_{kind}.png"
            folder.write(rel, encode_png(image))
        paths[kind] = rel
    return paths


# ---------------------------------------------------------------- summaries


def versions() -> dict[str, str]:
    """Versions of sfmaudit, Python and every library that shapes the numbers."""
    out = {"sfmaudit": __version__, "python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["opencv"] = cv2.__version__
    out["platform"] = platform.platform()
    return out


def header(command: str, size: int, seed: int, facts: dict, view_notes: list[str]) -> dict:
    """Fields shared by scan and compare summaries."""
    return {
        "tool": {"name": "sfmaudit", "version": __version__},
        "created_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": command,
        "size": size,
        "seed": seed,
        "map": facts,
        "view_notes": list(view_notes),
    }


def variant_record(
    variant: Variant,
    results: list[CameraResult],
    thumbs: list[dict[str, str]],
    thresholds: tuple[Threshold, ...],
    seed: int = 0,
    population: int | None = None,
) -> dict:
    """Everything about one attacked variant: attack, aggregates, verdict, cameras."""
    agg = aggregate([(r.view.name, r.metrics()) for r in results], seed, population)
    verdict = judge(agg, thresholds)
    cameras = []
    for result, paths in zip(results, thumbs, strict=True):
        cameras.append({**result.to_dict(thresholds), "thumbs": paths})
    spec = variant.spec
    return {
        "label": variant.label,
        "strip": None
        if spec is None
        else {
            "color": spec.color,
            "sift": spec.sift,
            "keypoints": spec.keypoints,
            "keep": spec.keep,
            "seed": spec.seed,
        },
        **variant.attack.describe(),
        "subset_attacks": [a.name for a in variant.subsets],
        "release_attacks": [p.name for p in variant.patches],
        "verdict": verdict.status,
        "triggered": list(verdict.triggered),
        "gate_results": [
            {
                "threshold": t.text,
                "value": finite(agg.value(t.aggregate, t.metric)),
                "crossed": t.holds(agg.value(t.aggregate, t.metric)),
            }
            for t in thresholds
        ],
        "aggregate": agg.to_dict(),
        "leak": leak_block(agg, results),
        "cameras": cameras,
    }


def leak_block(agg: Aggregate, results: list[CameraResult]) -> dict:
    """The variant's leak: mean leak scores with their interval, re-identification rates."""
    ranked = [r.reid for r in results if r.scores is not None and r.reid is not None]
    reid = None
    if ranked:
        reid = {
            "cameras": len(ranked),
            "top1": float(np.mean([r["hit_top1"] for r in ranked])),
            "top5": float(np.mean([r["hit_top5"] for r in ranked])),
            "chance_top1": float(np.mean([r["chance_top1"] for r in ranked])),
            "chance_top5": float(np.mean([r["chance_top5"] for r in ranked])),
            "gallery": ranked[0]["gallery"],
            "lift": finite(agg.value("mean", "reid")),  # top-1 above chance: 0 chance, 1 always
        }
    return {
        "definition": "leak = (ssim - ssim_ref) / (1 - ssim_ref), best over allowed attacks",
        "ci_level": CI_LEVEL,
        **{
            name: None
            if agg.value("mean", metric) is None
            else {
                "mean": finite(agg.value("mean", metric)),
                "ci": [finite(agg.value("lower", metric)), finite(agg.value("upper", metric))],
                "median": finite(agg.value("median", metric)),
                "worst": finite(agg.value("worst", metric)),
            }
            for name, metric in ((m.of, m.name) for m in of_kind(LEAK))
        },
        "reid": reid,
    }


def scan_summary(head: dict, gate: dict, record: dict) -> dict:
    """summary.json of `scan`."""
    exit_code = {"pass": 0, "leak": 1}.get(record["verdict"], 2)
    return {
        "schema": SCHEMA_SCAN,
        **head,
        "gate": gate,
        "exit_code": exit_code,
        **record,
        "versions": versions(),
    }


def _mean(record: dict, metric: str) -> float | None:
    """Mean of a metric in a variant record, None when unscored."""
    return record["aggregate"]["mean"].get(metric)


RECALL_AT = 1  # which utility threshold the trade-off reads: the middle one, hloc's (0.5 m, 5°)


def kept_recall(record: dict) -> float | None:
    """The variant's recall at the middle threshold, None without a utility measure."""
    util = record.get("utility")
    return None if not util else util["recall"][RECALL_AT]["recall"]


def rank_variants(records: list[dict], require_recall: float | None = None) -> None:
    """Add deltas to the baseline (records[0]) and rank the others by mean leak removed.

    With `require_recall`, a variant that localises fewer queries than that is not ranked.
    """
    base = records[0]
    for rec in records:
        rec["delta"] = {}
        for metric in (m.name for m in of_kind(IMAGE, LEAK)):
            a, b = _mean(rec, metric), _mean(base, metric)
            rec["delta"][metric] = None if a is None or b is None else a - b
        removed = rec["delta"]["leak"]
        rec["leakage_removed"] = None if removed is None else -removed
        rec["rank"] = None
        rec["excluded"] = None
    for rec in records[1:]:
        recall = kept_recall(rec)
        rec["excluded"] = (
            f"recall {recall:.0%} < {require_recall:.0%}"
            if require_recall is not None and (recall is None or recall < require_recall)
            else None
        )
    ranked = sorted(
        (r for r in records[1:] if r["leakage_removed"] is not None and not r["excluded"]),
        key=lambda r: -r["leakage_removed"],
    )
    for i, rec in enumerate(ranked, 1):
        rec["rank"] = i


def compare_summary(
    head: dict, gate: dict, records: list[dict], require_recall: float | None = None
) -> dict:
    """summary.json of `compare`: variants side by side, baseline first."""
    rank_variants(records, require_recall)
    ranking = sorted((r for r in records if r["rank"]), key=lambda r: r["rank"])
    return {
        "schema": SCHEMA_COMPARE,
        **head,
        "gate": gate,
        "baseline": records[0]["label"],
        "require_recall": require_recall,
        "ranking": [r["label"] for r in ranking],
        "variants": records,
        "versions": versions(),
    }


def dominate(variants: tuple[Variant, ...], results: list[list[CameraResult]]) -> None:
    """Raise each variant's camera leak to that of every variant it holds (it can run them).

    Removing an attribute can then never raise the leak: `compare` ranks what stripping buys.
    Each is raised from the others' own leaks, so a label names the variant where the attack
    ran (holding is transitive: every variant a held one holds is held too).
    """
    own = [[(r.leak, r.reid) for r in rows] for rows in results]
    for i, holder in enumerate(variants):
        for j, held in enumerate(variants):
            if i == j or not holder.holds(held):
                continue
            for mine, (leak, reid) in zip(results[i], own[j], strict=True):
                if mine.leak is None or leak is None:
                    continue
                mine.leak = raise_to(mine.leak, leak, held.label)
                if mine.reid is not None and reid is not None:
                    mine.reid = better_reid(mine.reid, reid)


def summarise(
    plan: ScanPlan,
    command: str,
    results: list[list[CameraResult]],
    thumbs: list[list[dict[str, str]]],
    compare: bool,
    utilities: list[dict] | None = None,
    require_recall: float | None = None,
) -> dict:
    """summary.json of a finished plan: `compare`'s when asked, else `scan`'s.

    `utilities`: per variant, what it still localises (`utility.Utility.to_dict()` plus the
    release's file sizes), shown beside the leak; `require_recall` ranks only the variants
    that keep at least that recall.
    """
    notes = list(plan.notes)
    if len(results[0]) < len(plan.views):
        notes.append(
            f"time budget of {plan.time_budget:g} s spent: {len(results[0])} of "
            f"{len(plan.views)} viewpoints scanned, in an order spread over the map"
        )
    head = header(command, plan.size, plan.seed, map_facts(plan.sfm), notes)
    thresholds = plan.gate.thresholds
    dominate(plan.variants, results)
    records = [
        variant_record(v, r, t, thresholds, plan.seed, plan.population)
        for v, r, t in zip(plan.variants, results, thumbs, strict=True)
    ]
    origin = plan.sfm.source.origin if plan.sfm.source else "MAP"
    for rec, util in zip(records, utilities or [None] * len(records), strict=True):
        rec["utility"] = util
    if compare:
        summary = compare_summary(head, plan.gate.to_dict(), records, require_recall)
        best = next((v for v in plan.variants if summary["ranking"][:1] == [v.label]), None)
        summary["next_step"] = strip_command(origin, best.spec) if best and best.spec else None
        return summary
    summary = scan_summary(head, plan.gate.to_dict(), records[0])
    summary["next_step"] = compare_command(
        origin, plan.variants[0].attack.attrs, plan.variants[0].sfm.keypoints is not None
    )
    return summary


def strip_command(origin: str, spec: StripSpec) -> str:
    """The `sfmaudit strip` line that writes the variant `spec` (OUT left to the user)."""
    items = ["color"] * spec.color + ["sift"] * spec.sift
    items += ["keypoints"] * (spec.keypoints and not spec.sift)
    args = ["sfmaudit", "strip", origin, "stripped-map"]
    args += ["--strip", ",".join(items)] if items else []
    args += ["--keep", f"{spec.keep:g}"] if spec.keep < 1 else []
    args += ["--seed", str(spec.seed)] if spec.keep < 1 else []
    return shlex.join(args)


def compare_command(origin: str, attrs: tuple[str, ...], keypoints: bool = False) -> str:
    """The `sfmaudit compare` line with the what-ifs that apply to a map with `attrs`."""
    items = ["color"] * ("C" in attrs) + ["sift"] * ("D" in attrs)
    args = ["sfmaudit", "compare", origin]
    for what in [*items, ",".join(items)] if len(items) > 1 else items:
        args += ["--strip", what]
    if keypoints and "D" in attrs:  # the release setting's inputs, beside colour and SIFT
        args += ["--strip", "keypoints"]
    return shlex.join([*args, "--keep", "0.5", "--keep", "0.2"])


def write_report(folder: ReportFolder, summary: dict, thresholds: tuple[Threshold, ...]) -> None:
    """summary.json, junit.xml and report.html into the (still temporary) folder."""
    records = summary.get("variants") or [summary]
    if "variants" in summary:
        template, plot = "compare.html.j2", compare_plot(records, thresholds)
        plot = {**plot, "tradeoff": tradeoff_plot(records)}
    else:
        template, plot = "scan.html.j2", scan_plot(summary, thresholds)
    folder.write("summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    folder.write("junit.xml", junit_xml(records, summary["command"]))
    folder.write("report.html", render_html(template, summary, plot))


# ---------------------------------------------------------------- junit.xml


def _xml_text(text: object) -> str:
    """Text XML 1.0 can carry: impossible characters become U+FFFD."""
    return _XML_BAD.sub("\ufffd", str(text))


def _suite(
    parent: ET.Element, name: str, record: dict, classname: str
) -> tuple[int, int, int, int]:
    """One <testsuite> for a variant; returns (tests, failures, skipped, errors)."""
    suite = ET.SubElement(parent, "testsuite", name=_xml_text(name))
    props = ET.SubElement(suite, "properties")
    for key in ("attack", "variant", "visibility", "verdict"):
        ET.SubElement(props, "property", name=key, value=_xml_text(record[key]))
    failures = skipped = errors = 0
    total_time = 0.0
    for cam in record["cameras"]:
        seconds = sum(cam["timing_s"].values())
        total_time += seconds
        case = ET.SubElement(
            suite,
            "testcase",
            classname=_xml_text(classname),
            name=_xml_text(cam["name"]),
            time=f"{seconds:.3f}",
        )
        if not cam["scored"]:
            skipped += 1
            ET.SubElement(case, "skipped", message=_xml_text(cam["note"] or "not scored"))
        elif cam["gate_failures"]:
            failures += 1
            fail = ET.SubElement(
                case, "failure", type="leak", message=_xml_text("; ".join(cam["gate_failures"]))
            )
            shown = [
                " ".join([m.heading, _fmt(cam["scores"].get(m.name), 4), m.unit]).rstrip()
                for m in of_kind(IMAGE)
            ]
            fail.text = _xml_text(f"{cam['name']}: {', '.join(shown)}")
    # The aggregate gate decides the exit code; it gets its own case so CI shows why.
    case = ET.SubElement(suite, "testcase", classname=_xml_text(classname), name="aggregate gate")
    if record["verdict"] == "leak":
        failures += 1
        ET.SubElement(
            case, "failure", type="leak", message=_xml_text("; ".join(record["triggered"]))
        )
    elif record["verdict"] == "unscored":
        # The job exits 2: a skip would show a green dashboard for a map nobody measured.
        errors += 1
        ET.SubElement(case, "error", type="unscored", message="no camera could be scored")
    tests = len(record["cameras"]) + 1
    suite.set("tests", str(tests))
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    suite.set("skipped", str(skipped))
    suite.set("time", f"{total_time:.3f}")
    return tests, failures, skipped, errors


def junit_xml(records: list[dict], command: str) -> bytes:
    """JUnit XML: one suite per variant, one test case per camera plus the aggregate gate."""
    root = ET.Element("testsuites", name=_xml_text(f"sfmaudit: {command}"))
    totals = [0, 0, 0, 0]
    for rec in records:
        label = re.sub(r"[^A-Za-z0-9]+", "_", rec["label"]).strip("_") or "variant"
        counts = _suite(
            root, f"{rec['label']} ({rec['variant']}, {rec['attack']})", rec, f"sfmaudit.{label}"
        )
        totals = [a + b for a, b in zip(totals, counts, strict=True)]
    root.set("tests", str(totals[0]))
    root.set("failures", str(totals[1]))
    root.set("skipped", str(totals[2]))
    root.set("errors", str(totals[3]))
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


# ---------------------------------------------------------------- HTML


def _fmt(value: float | None, digits: int = 3) -> str:
    """A metric for display; a dash when absent."""
    if value is None:
        return "–"
    if isinstance(value, float) and math.isinf(value):
        return "∞"
    return f"{value:.{digits}f}"


def _signed(value: float | None, digits: int = 3) -> str:
    """A delta for display, always signed."""
    return "–" if value is None else f"{value:+.{digits}f}"


def camera_plot(
    labels: list[str],
    series: list[tuple[str, list[float | None]]],
    thresholds: tuple[Threshold, ...],
    metric: str = "leak",
    width: int = 860,
    height: int = 300,
) -> dict:
    """Geometry of the inline SVG plot of `metric` per camera (by name), one line per variant."""
    left, right, top, bottom = 44, 120, 14, 84
    inner_w, inner_h = width - left - right, height - top - bottom
    n = max(len(labels), 1)

    def x_at(i: int) -> float:
        return left + (inner_w * (i + 0.5) / n)

    def y_at(v: float) -> float:
        return top + inner_h * (1 - min(max(v, 0.0), 1.0))

    lines = []
    for k, (label, values) in enumerate(series):
        colour = PALETTE[k % len(PALETTE)]
        runs, run = [], []
        dots = []
        for i, v in enumerate(values):
            if v is None:
                runs, run = runs + [run] * bool(run), []
                continue
            x, y = round(x_at(i), 1), round(y_at(v), 1)
            run.append(f"{x},{y}")
            dots.append({"x": x, "y": y, "title": f"{labels[i]} — {label}: {metric} {v:.3f}"})
        runs += [run] * bool(run)
        # The baseline is drawn wide underneath, so a variant that matches it does not hide it.
        lines.append(
            {
                "label": label,
                "colour": colour,
                "runs": [" ".join(r) for r in runs],
                "dots": dots,
                "width": 4.5 if k == 0 and len(series) > 1 else 1.5,
                "radius": 5 if k == 0 and len(series) > 1 else 3,
            }
        )
    ticks = [{"y": round(y_at(v), 1), "label": f"{v:.2f}"} for v in (0, 0.25, 0.5, 0.75, 1)]
    step = max(1, math.ceil(n / 40))
    xlabels = [
        {"x": round(x_at(i), 1), "label": _short(labels[i], 14)}
        for i in range(0, len(labels), step)
    ]
    # Threshold labels sit in the right margin, never on a data point.
    gates = [
        {"y": round(y_at(t.value), 1), "label": t.text}
        for t in thresholds
        if t.metric == metric and 0 <= t.value <= 1
    ]
    return {
        **_frame(width, height, left, right, top, bottom),
        "metric": metric,
        "lines": lines,
        "ticks": ticks,
        "xlabels": xlabels,
        "gates": gates,
        "empty": not any(line["dots"] for line in lines),
    }


def _frame(width: int, height: int, left: int, right: int, top: int, bottom: int) -> dict:
    """An SVG plot's size and the edges of its inner area (margins given)."""
    return {
        "width": width,
        "height": height,
        "left": left,
        "right": width - right,
        "top": top,
        "bottom": height - bottom,
    }


def tradeoff_plot(records: list[dict], width: int = 520, height: int = 320) -> dict | None:
    """Geometry of the leak-against-recall scatter, one point per variant (None: no utility)."""
    points = [(r, kept_recall(r), (r["aggregate"]["mean"] or {}).get("leak")) for r in records]
    points = [(r, x, y) for r, x, y in points if x is not None and y is not None]
    if not points:
        return None
    left, right, top, bottom = 52, 20, 14, 44
    inner_w, inner_h = width - left - right, height - top - bottom
    top_leak = max(0.05, max(y for _, _, y in points) * 1.15)
    dots = []
    for k, (r, x, y) in enumerate(points):
        dots.append(
            {
                "x": round(left + inner_w * x, 1),
                "y": round(top + inner_h * (1 - y / top_leak), 1),
                "label": r["label"],
                "colour": PALETTE[k % len(PALETTE)],
                "title": f"{r['label']}: recall {x:.0%}, mean leak {y:.3f}",
                # Labels of points on the right half go to their left, inside the plot.
                "anchor": "end" if x > 0.5 else "start",
                "dx": -8 if x > 0.5 else 8,
            }
        )
    ticks_y = [
        {"y": round(top + inner_h * (1 - v / top_leak), 1), "label": f"{v:.2f}"}
        for v in np.linspace(0, top_leak, 5)
    ]
    ticks_x = [{"x": round(left + inner_w * v, 1), "label": f"{v:.0%}"} for v in (0, 0.5, 1)]
    return {
        **_frame(width, height, left, right, top, bottom),
        "dots": dots,
        "ticks_y": ticks_y,
        "ticks_x": ticks_x,
        "threshold": records[0]["utility"]["recall"][RECALL_AT]["label"],
    }


def _short(text: str, limit: int) -> str:
    """`text` cut in the middle to `limit` characters."""
    return text if len(text) <= limit else text[: limit // 2 - 1] + "…" + text[-(limit // 2) :]


def environment() -> Environment:
    """Jinja2 with autoescaping everywhere: image names and paths may be hostile."""
    env = Environment(
        loader=FileSystemLoader(str(TEMPLATES)),
        autoescape=True,
        undefined=StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["fmt"] = _fmt
    env.filters["signed"] = _signed
    return env


def render_html(template: str, summary: dict, plot: dict) -> str:
    """report.html from a summary (scan or compare) and its plot geometry."""
    rows = []
    if "variants" in summary:
        records = summary["variants"]
        ranked = sorted((r for r in records[1:] if r["rank"]), key=lambda r: r["rank"])
        rows = [records[0], *ranked, *(r for r in records[1:] if not r["rank"])]
    cameras = sorted(
        range(len((summary.get("variants") or [summary])[0]["cameras"])),
        key=lambda i: -(_leak((summary.get("variants") or [summary])[0]["cameras"][i]) or -1),
    )
    return (
        environment().get_template(template).render(s=summary, plot=plot, rows=rows, order=cameras)
    )


def _leak(camera: dict) -> float | None:
    """A camera record's leak score, None when unscored."""
    return (camera.get("leak") or {}).get("ssim")


def scan_plot(record: dict, thresholds: tuple[Threshold, ...]) -> dict:
    """Leak-per-camera plot of one variant, with the image metrics the tables list."""
    labels = [c["name"] for c in record["cameras"]]
    series = [(record["label"], [_leak(c) for c in record["cameras"]])]
    # The templates' one view of the registry: their metric columns.
    return {**camera_plot(labels, series, thresholds), "metrics": of_kind(IMAGE)}


def compare_plot(records: list[dict], thresholds: tuple[Threshold, ...]) -> dict:
    """Leak-per-camera plot, one line per variant, with the image metrics the tables list."""
    labels = [c["name"] for c in records[0]["cameras"]]
    series = [(r["label"], [_leak(c) for c in r["cameras"]]) for r in records]
    return {**camera_plot(labels, series, thresholds), "metrics": of_kind(IMAGE)}
