"""compare's advice: the recall rule, the ranking, the front, the recommendation, and what
the advice rests on (the attacks and settings behind each variant's leak)."""

from __future__ import annotations

import re
from collections import Counter

import numpy as np

from .metrics import IMAGE, LEAK, METRICS, of_kind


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
