"""The summary where reviewers read it: a short markdown verdict for a CI step or a review.

GitHub shows `$GITHUB_STEP_SUMMARY` on the run's page and a merge request takes the same text
as a comment: the verdict, the gate's lines, the most leaking cameras (and their change since
the baseline), what stripping would buy (compare), and where the full report is.
"""

from __future__ import annotations

import os

TOP = 5  # cameras listed
_WORD = {"leak": "LEAK", "pass": "PASS", "unscored": "NOT SCORED"}


def markdown_summary(summary: dict, artifact: str | None = None) -> str:
    """The markdown text of a scan or compare summary."""
    record = summary["variants"][0] if "variants" in summary else summary
    lines = [_headline(summary, record), ""]
    lines += _gate(record)
    lines += _cameras(record)
    if "variants" in summary:
        lines += _stripping(summary)
    lines += _where(summary, artifact)
    return "\n".join(lines).rstrip() + "\n"


def _cell(text: object) -> str:
    """Text safe inside a table cell (pipes and newlines would break the row)."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _num(value: float | None, signed: bool = False) -> str:
    """A metric value, or a dash."""
    if value is None:
        return "–"
    return f"{value:+.3f}" if signed else f"{value:.3f}"


def _headline(summary: dict, record: dict) -> str:
    """`## sfmaudit: LEAK — map` with the mean leak and its change."""
    word = _WORD.get(record.get("verdict"), "NOT SCORED")
    mean = (record.get("aggregate") or {}).get("mean", {}).get("leak")
    change = ((record.get("change") or {}).get("overall") or {}).get("leak")
    text = f"## sfmaudit: **{word}** — `{_cell(summary['map'].get('source', 'map'))}`"
    if mean is not None:
        text += f"\n\nMean leak **{mean:.3f}**"
        if change is not None:
            lo, hi = change["ci"]
            text += f" ({change['mean']:+.3f} since the baseline, 95 % CI {lo:+.3f} to {hi:+.3f})"
        text += f" over {record['aggregate'].get('scored', 0)} cameras."
    return text


def _gate(record: dict) -> list[str]:
    """The gate's thresholds, their values and which held."""
    rows = record.get("gate_results") or []
    if not rows:
        return []
    lines = ["| threshold | value | crossed |", "|---|---|---|"]
    for r in rows:
        mark = "**yes**" if r.get("crossed") else "no"
        lines.append(f"| `{_cell(r['threshold'])}` | {_num(r.get('value'))} | {mark} |")
    return [*lines, ""]


def _cameras(record: dict) -> list[str]:
    """The most leaking cameras, with their change since the baseline when there is one."""
    scored = [c for c in record.get("cameras", []) if c.get("scored") and c.get("leak")]
    if not scored:
        return []
    change = {c["camera"]: c["delta"] for c in (record.get("change") or {}).get("cameras", [])}
    new = set((record.get("change") or {}).get("new_cameras", []))
    top = sorted(scored, key=lambda c: -(c["leak"].get("ssim") or 0.0))[:TOP]
    head = "| camera | leak | attack |" + (" change |" if change or new else "")
    lines = [f"Most leaking cameras ({len(top)} of {len(scored)}):", "", head]
    lines.append("|---|---|---|" + ("---|" if change or new else ""))
    for c in top:
        row = f"| {_cell(c['name'])} | {_num(c['leak'].get('ssim'))} | {_cell(c['attack_used'])} |"
        if change or new:
            delta = change.get(c["name"], {}).get("leak")
            row += " new |" if c["name"] in new else f" {_num(delta, signed=True)} |"
        lines.append(row)
    gone = (record.get("change") or {}).get("gone_cameras") or []
    if gone:
        lines += ["", f"Cameras gone since the baseline: {_cell(', '.join(gone[:10]))}"]
    return [*lines, ""]


def _stripping(summary: dict) -> list[str]:
    """What each what-if variant would buy: leak, its change, recall, verdict."""
    lines = ["What stripping would buy:", ""]
    lines += ["| variant | mean leak | Δ leak | recall | verdict |", "|---|---|---|---|---|"]
    for v in summary["variants"]:
        mean = (v.get("aggregate") or {}).get("mean", {}).get("leak")
        delta = (v.get("delta") or {}).get("leak")
        util = v.get("utility") or {}
        recall = None
        recalls = util.get("recall") or []
        if len(recalls) > 1 and isinstance(recalls[1], dict):
            recall = recalls[1].get("recall")
        cell = "–" if recall is None else f"{recall:.0%}"
        lines.append(
            f"| {_cell(v['label'])} | {_num(mean)} | {_num(delta, signed=True)} | {cell} | "
            f"{_cell(v.get('verdict', ''))} |"
        )
    if summary.get("next_step"):
        lines += ["", f"Next: `{_cell(summary['next_step'])}`"]
    return [*lines, ""]


def _where(summary: dict, artifact: str | None) -> list[str]:
    """Where the full report is: the CI artifact (linked to the run in GitHub Actions)."""
    if not artifact:
        return ["Full report: `report.html` in the report folder."]
    server, repo, run = (
        os.environ.get(k) for k in ("GITHUB_SERVER_URL", "GITHUB_REPOSITORY", "GITHUB_RUN_ID")
    )
    if server and repo and run:
        url = f"{server}/{repo}/actions/runs/{run}"
        return [f"Full report: artifact [`{_cell(artifact)}`]({url}) (`report.html`)."]
    return [f"Full report: artifact `{_cell(artifact)}` (`report.html`)."]
