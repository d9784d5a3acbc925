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
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from jinja2 import Environment, FileSystemLoader, StrictUndefined

from . import __version__, data_dir
from .errors import InputError
from .gate import Aggregate, Threshold, aggregate, finite, judge
from .leak import CI_LEVEL, better_reid, raise_to
from .metrics import IMAGE, LEAK, METRICS, of_kind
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
                "value": finite(t.value_in(agg)),
                "crossed": t.holds(t.value_in(agg)),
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
USEFUL_SHARE = 0.9  # by default, advice keeps at least 90 % of the baseline's recall
_SLACK = 1e-9  # 0.9 x 100 % must admit a recall of exactly 90 %


def kept_recall(record: dict) -> float | None:
    """The variant's recall at the middle threshold, None without a utility measure."""
    util = record.get("utility")
    return None if not util else util["recall"][RECALL_AT]["recall"]


def release_bytes(record: dict) -> int | None:
    """Bytes the variant would ship (model files and database), None when unknown."""
    release = (record.get("utility") or {}).get("release")
    return None if not release else release["model_bytes"] + release["database_bytes"]


def recall_rule(base: dict, require_recall: float | None) -> dict:
    """What a variant must localise to be advised: `require_recall`, else 90 % of the baseline's."""
    recall = kept_recall(base)
    if recall is None:
        return {"measured": False, "required": None, "baseline": None, "share": None}
    share = USEFUL_SHARE if require_recall is None else None
    return {
        "measured": True,
        "required": USEFUL_SHARE * recall if share else require_recall,
        "baseline": recall,
        "share": share,  # None: --require-recall gave the requirement
        "threshold": base["utility"]["recall"][RECALL_AT]["label"],
    }


def rule_text(rule: dict) -> str:
    """e.g. 'recall >= 90% (90% of the baseline's 100%) at 2.5% of extent, 5°'."""
    if not rule["measured"]:
        return "recall not measured (--no-utility): ranked by leak alone"
    why = (
        f"{rule['share']:.0%} of the baseline's {rule['baseline']:.0%}"
        if rule["share"]
        else "--require-recall"
    )
    return f"recall >= {rule['required']:.0%} ({why}) at {rule['threshold']}"


def failure_reason(util: dict | None) -> str | None:
    """Why the variant's queries failed to localise, as the utility check says (None: unsaid).

    The variant's own `reason` first, then its note on how most queries failed
    (`failure_note`, `failure_reason`); else the queries' own reasons, counted.
    """
    if not util:
        return None
    for key in ("reason", "failure_note", "failure_reason"):
        if isinstance(util.get(key), str) and util[key]:
            return util[key]
    counted: Counter[str] = Counter()
    for query in util.get("per_query") or []:
        why = _why(query.get("failure") or query.get("reason"))
        if why:
            counted[why] += 1
    tried = util.get("queries_tried")
    shown = [f"{why} ({n} of {tried} queries)" for why, n in counted.most_common(2)]
    return "; ".join(shown) or None


def _why(value: object) -> str | None:
    """A query's failure as text, its numbers left out so that alike failures count together."""
    if isinstance(value, dict):
        value = value.get("why") or value.get("reason") or value.get("kind")
    if not isinstance(value, str) or not value:
        return None
    return re.sub(r"\s*\(.*\)\s*$", "", value) or value


def exclusion(record: dict, rule: dict) -> str | None:
    """Why the variant cannot be advised (it fails the recall rule), or None."""
    if not rule["measured"]:
        return None
    recall = kept_recall(record)
    if recall is not None and recall >= rule["required"] - _SLACK:
        return None
    text = "recall not measured" if recall is None else f"recall {recall:.0%}"
    text += f" < {rule['required']:.0%}"
    why = failure_reason(record.get("utility"))
    return f"{text}: {why}" if why else text


def rank_variants(records: list[dict], require_recall: float | None = None) -> dict:
    """Add deltas to the baseline (records[0]) and rank the others; returns the recall rule.

    The variants that keep the recall the rule asks for come first, by mean leak removed; those
    that fail it follow (ranked the same way, `excluded` says why). Without a utility measure
    every variant is ranked by leak alone.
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
    rule = recall_rule(base, require_recall)
    for rec in records[1:]:
        rec["excluded"] = exclusion(rec, rule)
    scored = [r for r in records[1:] if r["leakage_removed"] is not None]
    for i, rec in enumerate(sorted(scored, key=_rank_key), 1):
        rec["rank"] = i
    return rule


def _rank_key(record: dict) -> tuple:
    """Useful first, then most leak removed; ties go to more recall, fewer bytes, then fewer
    attributes shipped (a tie in leak is often a variant raised to one it holds)."""
    size = release_bytes(record)
    recall = kept_recall(record)
    return (
        record["excluded"] is not None,
        -record["leakage_removed"],
        -(recall or 0.0),
        0 if size is None else size,
        len(record.get("attrs") or ()),
    )


def _objectives(record: dict) -> tuple[float, float, float]:
    """What a release minimises: mean leak, lost recall, bytes (unknown ones tie)."""
    size = release_bytes(record)
    return (_mean(record, "leak"), -(kept_recall(record) or 0.0), 0.0 if size is None else size)


def pareto_front(records: list[dict]) -> list[dict]:
    """The scored variants no other beats at once on leak, recall and bytes, in their order."""
    points = [(r, _objectives(r)) for r in records if _mean(r, "leak") is not None]
    return [r for r, p in points if not any(_dominates(q, p) for _, q in points)]


def _dominates(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Whether `a` is no worse than `b` everywhere and better somewhere (all minimised)."""
    return all(x <= y for x, y in zip(a, b, strict=True)) and a != b


def attack_strength(record: dict) -> dict:
    """What scored the variant: its attacks, which won at each camera, its mean leak by setting.

    The settings' leaks come from the cameras' candidates (the variant's own attacks, before
    what it holds raises them): the release setting reads a camera's own keypoints, the
    paper's only the points, so a variant scored by the paper's alone leans on a weaker attack
    where the release setting leaks more.
    """
    release = set(record.get("release_attacks") or ())
    by_setting: dict[str, list[float]] = {}
    used: Counter[str] = Counter()
    won: Counter[str] = Counter()
    for cam in record["cameras"]:
        ref = (cam.get("reference") or {}).get("ssim")
        if not cam["scored"] or ref is None:
            continue
        used[cam["attack_used"]] += 1
        won[((cam.get("leak") or {}).get("attack") or {}).get("ssim") or "–"] += 1
        best: dict[str, float] = {}
        for c in cam["candidates"]:
            if c["kind"] == "attack" and c.get("ssim") is not None:
                setting = "release" if c["name"] in release else "paper"
                best[setting] = max(best.get(setting, 0.0), _ssim_leak(c["ssim"], ref))
        for setting, value in best.items():
            by_setting.setdefault(setting, []).append(value)
    return {
        "attack": record["attack"],
        "variant": record["variant"],
        "subset_attacks": list(record.get("subset_attacks") or ()),
        "release_attacks": sorted(release),
        "attack_used": dict(used.most_common()),
        "leak_from": dict(won.most_common()),
        "settings": {
            s: {"mean_leak": float(np.mean(v)), "cameras": len(v)}
            for s, v in sorted(by_setting.items())
        },
    }


def _ssim_leak(ssim: float, reference: float) -> float:
    """The leak of one guess: the share of the SSIM gap to the photo it closes (never < 0)."""
    perfect = METRICS["ssim"].perfect
    gap = perfect - reference
    return max(0.0, (ssim - reference) / gap) if gap > 1e-12 else 0.0


WEAKER_BY = 0.02  # a release setting this much above the paper's makes paper-only advice weak


def weaker_attack(record: dict, base: dict) -> str | None:
    """Why the advice on `record` may lean on a weaker attack than this map allows, or None."""
    if record["attack"] == "interpolation":
        return "no trained model: only the interpolation floor scored it (a floor, not a bound)"
    mine = record["strength"]["settings"]
    theirs = base["strength"]["settings"]
    if "release" in mine or "release" not in theirs or "paper" not in theirs:
        return None
    paper, release = theirs["paper"]["mean_leak"], theirs["release"]["mean_leak"]
    if release - paper <= WEAKER_BY:
        return None
    return (
        f"only the paper setting could attack it; on the unstripped map the paper-setting "
        f"attack leaks {paper:.3f} against the release setting's {release:.3f}: a better "
        "attack without the keypoints could close part of that gap"
    )


def recommendation(records: list[dict], rule: dict) -> dict | None:
    """The advice: the front's useful variant with the least leak, its cost, what it rests on."""
    useful = [r for r in records[1:] if r["front"] and not r["excluded"] and r["rank"]]
    if not useful:
        return None
    best, base = min(useful, key=lambda r: r["rank"]), records[0]
    return {
        "label": best["label"],
        "leak": _mean(best, "leak"),
        "baseline_leak": _mean(base, "leak"),
        "recall": kept_recall(best),
        "baseline_recall": kept_recall(base),
        "recall_threshold": rule.get("threshold"),
        "bytes": release_bytes(best),
        "baseline_bytes": release_bytes(base),
        "settings": best["strength"]["settings"],
        "baseline_settings": base["strength"]["settings"],
        "leak_from": best["strength"]["leak_from"],
        "weaker_attack": weaker_attack(best, base),
    }


def cost_text(advice: dict) -> str:
    """What the advised release costs, e.g. 'recall 100% (baseline 100%), mean leak 0.170
    (baseline 0.565), 3.84 MB (baseline 4.13 MB)'."""
    parts = []
    if advice["recall"] is None:
        parts.append("recall not measured (--no-utility)")
    else:
        parts.append(f"recall {advice['recall']:.0%} (baseline {advice['baseline_recall']:.0%})")
    parts.append(f"mean leak {advice['leak']:.3f} (baseline {advice['baseline_leak']:.3f})")
    if advice["bytes"] is not None and advice["baseline_bytes"] is not None:
        parts.append(
            f"{advice['bytes'] / 1e6:.2f} MB (baseline {advice['baseline_bytes'] / 1e6:.2f} MB)"
        )
    return ", ".join(parts)


def strength_text(advice: dict) -> str:
    """What the advice rests on, e.g. 'leak from cascade zD (3); mean leak by setting: paper
    0.170 (unstripped: paper 0.301, release 0.565)'."""
    won = ", ".join(f"{name} ({n})" for name, n in advice["leak_from"].items()) or "none"
    text = (
        f"leak from {won}; mean leak by setting: {_by_setting(advice['settings'])} "
        f"(unstripped: {_by_setting(advice['baseline_settings'])})"
    )
    return f"{text}; {advice['weaker_attack']}" if advice["weaker_attack"] else text


def _by_setting(settings: dict) -> str:
    """'paper 0.301, release 0.565' of a strength block's settings."""
    return ", ".join(f"{s} {v['mean_leak']:.3f}" for s, v in settings.items()) or "none"


def search_cost_text(search: dict) -> str:
    """What the search scanned and skipped of the space, and what it reused."""
    made = search["reconstructions"]
    text = (
        f"search: {search['scanned']} variants scanned beside the baseline and "
        f"{search['given']} given ({search['contents']} point sets in all) of {search['space']} "
        f"releases in the space, in {search['rounds']} rounds; {len(search['skipped'])} localised "
        "and not scanned (below the recall rule, or dominated by one that strips more)"
    )
    if search["unexplored"]:
        text += f"; {search['unexplored']} left by the budget"
    return (
        f"{text}; {made['computed']} reconstructions made, {made['reused']} reused; "
        f"{search['seconds']:.0f} s"
    )


def compare_summary(
    head: dict, gate: dict, records: list[dict], require_recall: float | None = None
) -> dict:
    """summary.json of `compare`: variants side by side, baseline first, and the advice."""
    rule = rank_variants(records, require_recall)
    front = {id(r) for r in pareto_front(records)}
    for rec in records:
        rec["front"] = id(rec) in front
        rec["strength"] = attack_strength(rec)
    ranking = sorted((r for r in records if r["rank"]), key=lambda r: r["rank"])
    advice = recommendation(records, rule)
    return {
        "schema": SCHEMA_COMPARE,
        **head,
        "gate": gate,
        "baseline": records[0]["label"],
        "require_recall": require_recall,
        "recall_rule": rule,
        "ranking": [r["label"] for r in ranking],
        "recommended": None if advice is None else advice["label"],
        "recommendation": advice,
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
        summary["next_step"] = next_step(origin, plan.variants, records, summary["recommendation"])
        return summary
    summary = scan_summary(head, plan.gate.to_dict(), records[0])
    summary["next_step"] = compare_command(
        origin, plan.variants[0].attack.attrs, plan.variants[0].sfm.keypoints is not None
    )
    return summary


def next_step(
    origin: str, variants: tuple[Variant, ...], records: list[dict], advice: dict | None
) -> str | None:
    """The `sfmaudit strip` line of the advised variant, with what it costs as a shell comment."""
    if advice is None:
        return None
    spec = next(
        v.spec for v, r in zip(variants, records, strict=True) if r["label"] == advice["label"]
    )
    return None if spec is None else f"{strip_command(origin, spec)}  # {cost_text(advice)}"


def strip_command(origin: str, spec: StripSpec) -> str:
    """The `sfmaudit strip` line that writes the variant `spec` (OUT left to the user)."""
    items = spec.tokens  # the steps another covers left out (no sift implies no shapes)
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


LABEL_FONT = 11  # px: the report's SVG text (base.html.j2's `svg text`)
CHAR_WIDTH = 0.62  # of the font size, a generous mean glyph width: estimated boxes err wide
_DOT = 5  # radius of a front point (others 3.5)
_RINGS = (8, 16, 28, 44, 64, 90)  # label distances tried, nearest first
_SAME_SPOT = 4.0  # px: dots closer than this share one label


Box = tuple[float, float, float, float]  # x0, y0, x1, y1


def text_box(x: float, y: float, text: str, font: float = LABEL_FONT) -> Box:
    """The box a `text-anchor="start"` label at baseline (x, y) covers, estimated as the plot
    lays them out: CHAR_WIDTH of the font size per character, an em above the baseline and a
    quarter below."""
    return (x, y - font, x + len(text) * CHAR_WIDTH * font, y + 0.25 * font)


def _overlap(a: Box, b: Box) -> bool:
    """Whether two boxes intersect."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _inside(a: Box, frame: Box) -> bool:
    """Whether box `a` lies within `frame`."""
    return a[0] >= frame[0] and a[1] >= frame[1] and a[2] <= frame[2] and a[3] <= frame[3]


def _spots(x: float, y: float, w: float, h: float) -> Iterator[tuple[Box, int]]:
    """Boxes of a w x h label around (x, y), nearest ring first: right, left, above, below,
    then the four corners; with the ring's index."""
    for ring, r in enumerate(_RINGS):
        d = r * 0.7
        yield (x + r, y - h / 2, x + r + w, y + h / 2), ring
        yield (x - r - w, y - h / 2, x - r, y + h / 2), ring
        yield (x - w / 2, y - r - h, x + w / 2, y - r), ring
        yield (x - w / 2, y + r, x + w / 2, y + r + h), ring
        yield (x + d, y - d - h, x + d + w, y - d), ring
        yield (x - d - w, y - d - h, x - d, y - d), ring
        yield (x + d, y + d, x + d + w, y + d + h), ring
        yield (x - d - w, y + d, x - d, y + d + h), ring


def place_labels(
    anchors: list[tuple[float, float, str]],
    obstacles: list[Box],
    frame: Box,
    font: float = LABEL_FONT,
) -> list[dict | None]:
    """Greedy label placement: each label (in the order given, most important first) takes the
    nearest spot around its point that stays in `frame` and overlaps neither a label placed
    before it nor an obstacle (the dots); None when no spot is free (the label is dropped
    rather than drawn over another). A label away from the first ring gets a leader line."""
    placed: list[Box] = []
    out: list[dict | None] = []
    for x, y, text in anchors:
        w, h = text_box(0, 0, text, font)[2], 1.25 * font
        spot = next(
            (
                (box, ring)
                for box, ring in _spots(x, y, w, h)
                if _inside(box, frame) and not any(_overlap(box, b) for b in (*placed, *obstacles))
            ),
            None,
        )
        if spot is None:
            out.append(None)
            continue
        box, ring = spot
        placed.append(box)
        near = (min(max(x, box[0]), box[2]), min(max(y, box[1]), box[3]))
        out.append(
            {
                "x": round(box[0], 1),
                "y": round(box[1] + font, 1),  # the baseline: an em below the box's top
                "text": text,
                "leader": None if ring == 0 else [x, y, round(near[0], 1), round(near[1], 1)],
            }
        )
    return out


def tradeoff_plot(
    records: list[dict],
    rule: dict | None = None,
    advised: str | None = None,
    width: int = 640,
    height: int = 360,
) -> dict | None:
    """Geometry of the leak-against-recall scatter, one point per variant (None: no utility).

    Points on the Pareto front are large and joined by the front's line (leak against recall);
    every point of a plain compare is labelled, in a search only the front's, the baseline's
    and the given variants'. Points at one spot share a label; no label overlaps another or
    a point (`place_labels`).
    """
    points = [(r, kept_recall(r), (r["aggregate"]["mean"] or {}).get("leak")) for r in records]
    points = [(r, x, y) for r, x, y in points if x is not None and y is not None]
    if not points:
        return None
    left, right, top, bottom = 52, 20, 14, 44
    pad = 10  # points at 0 % and 100 % recall stay off the frame
    inner_w, inner_h = width - left - right - 2 * pad, height - top - bottom - 2 * pad
    top_leak = max(0.05, max(y for _, _, y in points) * 1.15)

    def at(recall: float, leak: float) -> tuple[float, float]:
        return (
            round(left + pad + inner_w * recall, 1),
            round(top + pad + inner_h * (1 - leak / top_leak), 1),
        )

    dots = [_chart_dot(r, k, at(x, y), advised) for k, (r, x, y) in enumerate(points)]
    frame = (left, top, width - right, height - bottom)
    rule = _rule_line(rule, at, frame)
    obstacles = [(d["x"] - d["r"], d["y"] - d["r"], d["x"] + d["r"], d["y"] + d["r"]) for d in dots]
    if rule:
        obstacles.append(text_box(rule["tx"], rule["ty"], rule["text"]))
    groups = _same_spot([d for d in dots if d["named"]])
    groups.sort(key=lambda g: min(d["priority"] for d in g))
    anchors = [(g[0]["x"], g[0]["y"], " · ".join(d["label"] for d in g)) for g in groups]
    labels = place_labels(anchors, obstacles, frame)
    front = sorted((d for d in dots if d["r"] == _DOT), key=lambda d: d["x"])
    # Points no other beats on leak and recall alone, joined: the front as the chart shows it.
    front = [d for d in front if not any(_beats(o, d) for o in front)]
    ticks_y = [{"y": at(0, v)[1], "label": f"{v:.2f}"} for v in np.linspace(0, top_leak, 5)]
    ticks_x = [{"x": at(v, 0)[0], "label": f"{v:.0%}"} for v in (0, 0.5, 1)]
    return {
        **_frame(width, height, left, right, top, bottom),
        "dots": sorted(dots, key=lambda d: -d["priority"]),  # the advice drawn last, on top
        "labels": [lab for lab in labels if lab is not None],
        "unlabelled": [a[2] for a, lab in zip(anchors, labels, strict=True) if lab is None],
        "front_line": " ".join(f"{d['x']},{d['y']}" for d in front),
        "rule": rule,
        "font": LABEL_FONT,
        "ticks_y": ticks_y,
        "ticks_x": ticks_x,
        "threshold": records[0]["utility"]["recall"][RECALL_AT]["label"],
    }


def _chart_dot(record: dict, index: int, xy: tuple[float, float], advised: str | None) -> dict:
    """One variant's point on the trade-off chart."""
    leak, recall = record["aggregate"]["mean"]["leak"], kept_recall(record)
    off = "" if record["front"] else " (off the front)"
    priority = 2 if record["front"] else 3
    return {
        "x": xy[0],
        "y": xy[1],
        "r": _DOT if record["front"] else 3.5,
        "label": record["label"],
        "colour": _dot_colour(record, index, advised),
        "title": f"{record['label']}: recall {recall:.0%}, mean leak {leak:.3f}{off}",
        "named": _named(record, index),
        # Whose label is placed first: the advice's, the baseline's, the front's, the others'.
        "priority": 0 if record["label"] == advised else 1 if index == 0 else priority,
    }


def _dot_colour(record: dict, index: int, advised: str | None) -> str:
    """Green for the advice, the palette's first colour for the baseline, the others' for the
    front, grey off it."""
    if record["label"] == advised:
        return "#1b7f3b"
    if index == 0:
        return PALETTE[0]
    return PALETTE[1 + index % (len(PALETTE) - 1)] if record["front"] else "#999"


def _named(record: dict, index: int) -> bool:
    """Whether the chart labels a variant: all of a plain compare; of a search, the baseline,
    the given variants and the front."""
    origin = (record.get("search") or {}).get("origin")
    return origin in (None, "baseline", "given") or record["front"] or index == 0


def _same_spot(dots: list[dict]) -> list[list[dict]]:
    """The dots grouped by spot (closer than _SAME_SPOT px), in their order."""
    groups: list[list[dict]] = []
    for d in dots:
        near = next(
            (g for g in groups if math.dist((g[0]["x"], g[0]["y"]), (d["x"], d["y"])) < _SAME_SPOT),
            None,
        )
        if near is None:
            groups.append([d])
        else:
            near.append(d)
    return groups


def _beats(a: dict, b: dict) -> bool:
    """Whether dot `a` has at least `b`'s recall and at most its leak, at another spot (SVG y
    grows downwards: less leak is a larger y)."""
    return a["x"] >= b["x"] and a["y"] >= b["y"] and (a["x"], a["y"]) != (b["x"], b["y"])


def _rule_line(rule: dict | None, at, frame: Box) -> dict | None:
    """The recall rule as a dashed vertical line, labelled at its top (None: no rule)."""
    if not rule or not rule.get("measured"):
        return None
    x = at(rule["required"], 0)[0]
    text = f"advised: recall ≥ {rule['required']:.0%}"
    w = text_box(0, 0, text)[2]
    tx = x - w - 4 if x + 4 + w > frame[2] else x + 4
    return {
        "x": x,
        "top": frame[1],
        "bottom": frame[3],
        "text": text,
        "tx": round(tx, 1),
        "ty": frame[1] + LABEL_FONT + 2,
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
