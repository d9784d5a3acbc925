"""summary.json: the header, each variant's record, dominance across variants, and scan's and
compare's summaries with the next command to run."""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import platform
import shlex

import cv2
import numpy as np

from . import __version__
from .advice import (
    attack_strength,
    cost_text,
    pareto_front,
    rank_variants,
    recommendation,
)
from .gate import Aggregate, Threshold, aggregate, finite, judge
from .leak import CI_LEVEL, better_reid, raise_to
from .metrics import LEAK, of_kind
from .plan import ScanPlan, Variant
from .results import CameraResult
from .sfmmap import map_facts
from .strip import StripSpec

SCHEMA_SCAN = "sfmaudit.scan/2"
SCHEMA_COMPARE = "sfmaudit.compare/2"
_PACKAGES = ("numpy", "pycolmap", "onnxruntime", "scikit-image", "scipy", "jinja2", "click", "rich")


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
