"""report.html: the jinja2 templates, rendered offline (no network, no scripts)."""

from __future__ import annotations

from jinja2 import Environment, FileSystemLoader, StrictUndefined

from . import data_dir
from .plots import fmt, leak_of, signed

TEMPLATES = data_dir("templates")


def environment() -> Environment:
    """Jinja2 with autoescaping everywhere: image names and paths may be hostile."""
    env = Environment(
        loader=FileSystemLoader(str(TEMPLATES)),
        autoescape=True,
        undefined=StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["fmt"] = fmt
    env.filters["signed"] = signed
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
        key=lambda i: -(leak_of((summary.get("variants") or [summary])[0]["cameras"][i]) or -1),
    )
    return (
        environment().get_template(template).render(s=summary, plot=plot, rows=rows, order=cameras)
    )
