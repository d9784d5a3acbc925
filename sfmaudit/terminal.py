"""Terminal output of scan and compare: progress bars, tables, the verdict line, warnings.

People get bars and tables, CI logs one verdict line even with -q, and `--json` moves the
human output to stderr. Every name printed comes from the map, so it is made printable first.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.panel import Panel
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from .advice import kept_recall, release_bytes, rule_text, search_cost_text, strength_text
from .metrics import IMAGE, of_kind
from .plan import Variant
from .utility import FAILURES


def _safe(text: object) -> str:
    """Printable text: an image name must not steer the terminal."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _width(stderr: bool) -> int | None:
    """Terminal width; in a CI log (no terminal) wide enough that no table is cut at 80."""
    probe = Console(stderr=stderr)
    return None if probe.is_terminal else max(probe.width, 160)


class Ui:
    """Terminal output: bars and tables for people, loud warnings always, JSON when asked."""

    def __init__(self, quiet: bool, as_json: bool):
        self.err = Console(stderr=True, highlight=False, width=_width(True))
        self.human = self.err if as_json else Console(highlight=False, width=_width(False))
        self.quiet = quiet
        self.tables = not quiet
        self.bars = not quiet and self.err.is_terminal

    def note(self, text: str) -> None:
        """An informational line."""
        if self.tables:
            self.human.print(f"[dim]·[/] {escape(_safe(text))}")

    def fallback(self, variant: Variant) -> None:
        """Say loudly that no model was used for this variant."""
        reason = variant.attack.fallback or "no model"
        message = (
            f"[bold]{escape(_safe(variant.label))}[/]: {escape(_safe(reason))}.\n"
            "Falling back to the INTERPOLATION attack. It is a floor: the learned cascade "
            "recovers more, so a pass does not mean the map is safe."
        )
        self.err.print(
            Panel(
                message,
                title="[bold red]WARNING: no trained model[/]",
                border_style="bold red",
                expand=False,
            )
        )

    @contextmanager
    def loading(self, what: str) -> Iterator[None]:
        """A spinner while something without a known length runs."""
        columns = (SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn())
        with Progress(*columns, console=self.err, transient=True, disable=not self.bars) as bar:
            bar.add_task(what, total=None)
            yield

    @contextmanager
    def stages(self, total: int) -> Iterator[Callable[[str], None]]:
        """Bars for rendering, inference and scoring; yields `advance(stage)`."""
        columns = (
            TextColumn("{task.description:>10}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        with Progress(*columns, console=self.err, transient=True, disable=not self.bars) as bar:
            tasks = {
                stage: bar.add_task(label, total=total)
                for stage, label in (
                    ("render", "rendering"),
                    ("inference", "inference"),
                    ("scoring", "scoring"),
                )
            }
            yield lambda stage: bar.advance(tasks[stage])

    def verdict(self, status: str, detail: str, out: Path) -> None:
        """The one line that matters; printed even with -q, so a CI log always says it."""
        word = {"leak": "LEAK", "pass": "PASS"}.get(status, "NOT SCORED")
        if self.quiet:
            self.human.print(Text(f"sfmaudit: {word}: {_safe(detail)} ({out / 'report.html'})"))
            return
        style = {"leak": "bold white on red", "pass": "bold white on green"}.get(
            status, "bold black on yellow"
        )
        self.human.print(Text(f" {word} ", style=style), Text(" " + _safe(detail)))
        self.human.print(f"report: {escape(str(out / 'report.html'))}")


def _metric(value: float | None, digits: int = 3) -> str:
    """Metric cell text."""
    return "–" if value is None else f"{value:.{digits}f}"


def _values(row: dict) -> list[str]:
    """Cells of the leak and of every image metric, from a metric -> value dict."""
    return [_metric(row.get("leak"))] + [_metric(row.get(m.name), m.digits) for m in of_kind(IMAGE)]


def _ci(block: dict | None) -> str:
    """'0.21 [0.15, 0.27]' for a leak block, a dash when absent."""
    if not block:
        return "–"
    lo, hi = block["ci"]
    return f"{_metric(block['mean'])} [{_metric(lo, 2)}, {_metric(hi, 2)}]"


def _reid_line(leak: dict) -> str | None:
    """'re-identified: top-1 40% (chance 4%), top-5 ...' or None without re-identification."""
    reid = leak.get("reid")
    if not reid:
        return None
    return (
        f"re-identified among {reid['gallery']} photos: top-1 {reid['top1']:.0%} "
        f"(chance {reid['chance_top1']:.0%}), top-5 {reid['top5']:.0%} "
        f"(chance {reid['chance_top5']:.0%})"
    )


def print_scan(ui: Ui, summary: dict) -> None:
    """Leak and scores, and the five most leaking cameras."""
    if not ui.tables:
        return
    agg = summary["aggregate"]
    table = Table(title=Text(f"sfmaudit scan — {_safe(summary['map']['source'])}"))
    table.add_column("")
    table.add_column("leak", justify="right")
    for m in of_kind(IMAGE):
        table.add_column(m.heading, justify="right")
    for which in ("mean", "median"):
        table.add_row(which, *_values(agg[which]))
    most = agg.get("most_leaking")
    if most:
        table.add_row(Text(f"most leaking: {_safe(most['camera'])}"), *_values(most))
    ui.human.print(table)
    leak = summary["leak"]
    ui.human.print(Text(f"mean leak {_ci(leak['ssim'])} ({leak['ci_level']:.0%} interval)"))
    if reid := _reid_line(leak):
        ui.human.print(Text(reid))
    attack = summary["attack"]
    line = f"attack {attack}, variant {summary['variant']}, visibility {summary['visibility']}"
    ui.human.print(Text(f"{line}; {agg['scored']} of {agg['cameras']} viewpoints scored"))
    scored = [c for c in summary["cameras"] if c["scores"]]
    if scored:
        top = Table(title="most leaking cameras")
        for col in (
            "rank",
            "camera",
            "leak",
            "SSIM",
            "reference SSIM",
            "best attack",
            "re-id rank",
            "gate",
        ):
            top.add_column(
                col, justify="left" if col in ("camera", "best attack", "gate") else "right"
            )
        ranked = sorted(scored, key=lambda c: -(c["leak"] or {}).get("ssim", c["scores"]["ssim"]))
        for rank, cam in enumerate(ranked[:5], 1):
            leak_c = cam["leak"] or {}
            top.add_row(
                str(rank),
                Text(_safe(cam["name"])),
                _metric(leak_c.get("ssim")),
                _metric(cam["scores"]["ssim"]),
                _metric((cam["reference"] or {}).get("ssim")),
                Text(_safe((leak_c.get("attack") or {}).get("ssim", cam["attack_used"]))),
                str(leak_c.get("rank", "–")),
                Text(
                    "leaks" if cam["gate_failures"] else "ok",
                    style="red" if cam["gate_failures"] else "green",
                ),
            )
        ui.human.print(top)
    if summary.get("next_step"):
        ui.human.print(Text(f"next: {summary['next_step']}"))


def _recall_cell(record: dict) -> str:
    """Recall at the middle threshold, with why most queries failed when they did."""
    util = record.get("utility")
    if not util:
        return "–"
    if util["reason"]:
        return "0% (no SIFT)" if not util["descriptors"] else "0%"
    cell = f"{kept_recall(record):.0%}"
    return f"{cell} ({util['failure_reason']})" if util.get("failure_reason") else cell


def _print_recall_notes(ui: Ui, summary: dict) -> None:
    """The table's footnote on recall: where queries' features came from, why queries failed."""
    records = [r for r in summary["variants"] if r.get("utility")]
    if not records:
        return
    base = records[0]["utility"]
    sources = ", ".join(f"{n} {k}" for k, n in base.get("features", {}).items())
    if sources:
        ui.human.print(Text(f"recall: query features {sources}"))
    for note in base.get("notes", []):
        ui.human.print(Text(f"  {_safe(note)}", style="dim"))
    for r in records:
        util = r["utility"]
        failed = [q for q in util.get("per_query", []) if q.get("failure")]
        if util["reason"] or not failed:
            continue
        label = _safe(r["label"])
        if util.get("failure_note"):  # most failed one way: that way, with its numbers
            ui.human.print(Text(f"recall, {label}: {_safe(util['failure_note'])}"))
            continue
        kinds = ", ".join(f"{FAILURES[k]}: {n}" for k, n in util.get("failures", {}).items())
        tried = util["queries_tried"]
        ui.human.print(Text(f"recall, {label}: {len(failed)} of {tried} queries failed ({kinds})"))
        for q in failed[:3]:
            why = q["failure"]["why"]
            ui.human.print(Text(f"  {_safe(q['name'])}: {_safe(why)}", style="dim"))


def _rank_cell(record: dict, advised: str | None) -> Text:
    """'1 ★' for the advice, '6 ✗' for a variant below the recall rule, else the rank."""
    if not record["rank"]:
        return Text("–")
    if record["excluded"]:
        return Text(f"{record['rank']} ✗", style="dim")
    return Text(f"{record['rank']} ★" if record["label"] == advised else str(record["rank"]))


def print_compare(ui: Ui, summary: dict) -> None:
    """Variants side by side with deltas: those that keep the recall first, by leak removed."""
    if not ui.tables:
        return
    table = Table(title=Text(f"sfmaudit compare — {_safe(summary['map']['source'])}"))
    cols = (
        "rank",
        "variant",
        "attack",
        "mean leak [CI]",
        "Δ leak",
        "mean SSIM",
        "Δ SSIM",
        "re-id top-1",
        "recall",
        "verdict",
    )
    for col in cols:
        table.add_column(
            col, justify="left" if col in ("variant", "attack", "verdict") else "right"
        )
    records = summary["variants"]
    order = [
        records[0],
        *sorted((r for r in records[1:] if r["rank"]), key=lambda r: r["rank"]),
        *(r for r in records[1:] if not r["rank"]),
    ]
    for i, r in enumerate(order):
        agg, delta = r["aggregate"], r["delta"]
        reid = r["leak"].get("reid")
        table.add_row(
            "base" if i == 0 else _rank_cell(r, summary.get("recommended")),
            Text(_safe(r["label"])),
            f"{r['attack']} {r['variant']}",
            _ci(r["leak"]["ssim"]),
            "" if i == 0 else _signed(delta.get("leak")),
            _metric(agg["mean"].get("ssim")),
            "" if i == 0 else _signed(delta["ssim"]),
            "–" if not reid else f"{reid['top1']:.0%}",
            _recall_cell(r),
            Text(r["verdict"], style={"leak": "red", "pass": "green"}.get(r["verdict"], "yellow")),
        )
    ui.human.print(table)
    _print_recall_notes(ui, summary)
    _print_advice(ui, summary)


def _print_advice(ui: Ui, summary: dict) -> None:
    """The recall rule, why some variants are not advised, the search's front, the advice."""
    rule = summary["recall_rule"]
    ui.human.print(
        Text(f"advised only with {rule_text(rule)}" if rule["measured"] else rule_text(rule))
    )
    for r in summary["variants"][1:]:
        if r["excluded"]:
            ui.human.print(Text(f"✗ {_safe(r['label'])}: {_safe(r['excluded'])}", style="dim"))
    if summary.get("search"):
        _print_front(ui, summary)
    if summary.get("next_step"):
        ui.human.print(Text(f"next: {_safe(summary['next_step'])}"))
    if summary.get("recommendation"):
        ui.human.print(Text(f"advice rests on: {_safe(strength_text(summary['recommendation']))}"))


def _print_front(ui: Ui, summary: dict) -> None:
    """The search's Pareto front and what the search cost."""
    table = Table(title="front of leak against recall and bytes (search)")
    for col in ("variant", "mean leak", "recall", "MB", "found"):
        table.add_column(col, justify="left" if col in ("variant", "found") else "right")
    front = [r for r in summary["variants"] if r["front"]]
    for r in sorted(front, key=lambda r: -(kept_recall(r) or 0)):
        size = release_bytes(r)
        origin = (r.get("search") or {}).get("origin", "")
        found = f"round {r['search']['round']}" if origin == "search" else origin
        table.add_row(
            Text(_safe(r["label"]) + (" ★" if r["label"] == summary.get("recommended") else "")),
            _metric(r["aggregate"]["mean"].get("leak")),
            _recall_cell(r),
            "–" if size is None else f"{size / 1e6:.2f}",
            found,
        )
    ui.human.print(table)
    ui.human.print(Text(search_cost_text(summary["search"])))


def _signed(value: float | None) -> str:
    """Delta cell text."""
    return "–" if value is None else f"{value:+.3f}"
