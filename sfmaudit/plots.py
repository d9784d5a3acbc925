"""The report's SVG charts: leak per camera, and compare's front of leak against recall."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from .advice import RECALL_AT, kept_recall
from .gate import Threshold
from .metrics import IMAGE, of_kind

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def fmt(value: float | None, digits: int = 3) -> str:
    """A metric for display; a dash when absent."""
    if value is None:
        return "–"
    if isinstance(value, float) and math.isinf(value):
        return "∞"
    return f"{value:.{digits}f}"


def signed(value: float | None, digits: int = 3) -> str:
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


def leak_of(camera: dict) -> float | None:
    """A camera record's leak score, None when unscored."""
    return (camera.get("leak") or {}).get("ssim")


def scan_plot(record: dict, thresholds: tuple[Threshold, ...]) -> dict:
    """Leak-per-camera plot of one variant, with the image metrics the tables list."""
    labels = [c["name"] for c in record["cameras"]]
    series = [(record["label"], [leak_of(c) for c in record["cameras"]])]
    # The templates' one view of the registry: their metric columns.
    return {**camera_plot(labels, series, thresholds), "metrics": of_kind(IMAGE)}


def compare_plot(records: list[dict], thresholds: tuple[Threshold, ...]) -> dict:
    """Leak-per-camera plot, one line per variant, with the image metrics the tables list."""
    labels = [c["name"] for c in records[0]["cameras"]]
    series = [(r["label"], [leak_of(c) for c in r["cameras"]]) for r in records]
    return {**camera_plot(labels, series, thresholds), "metrics": of_kind(IMAGE)}
