"""`sfmaudit scan` and `sfmaudit compare`: attack a map at every camera, gate CI, write a report."""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Callable
from pathlib import Path

import click

from .advice import cost_text, rule_text
from .api import Audit, OptionError, Request, Utility, audit, search_audit, variant_specs
from .attack import VISIB_THRESHOLD, VISIBILITY_MODES
from .gate import DEFAULT_FAIL_ON
from .metrics import names
from .plan import Gate, ScanOptions
from .search import DEFAULT_BUDGET, Budget
from .strip import StripSpec, check_keep
from .terminal import Ui, print_compare, print_scan
from .viewpoints import DEFAULT_VIRTUAL

EXIT_UNSCORED = 2  # nothing could be measured: the gate cannot pass what it did not see

FAIL_ON_HELP = (
    "Leak threshold: [mean_|median_|worst_|upper_]METRIC(>|>=|<|<=)NUMBER over the scored "
    f"cameras, METRIC one of {', '.join(names())}; bare means mean, worst the most leaking "
    "camera, upper the upper bound of the mean's 95 % interval (for sampled cameras). leak: "
    "the share of the gap between the best no-information guess (flat grey or mean colour) and "
    "the photo that the attack closes (0: nothing of the appearance, 1: the photo). reid: how "
    "often a reconstruction finds its own photo first among the map's photos, above chance (0: "
    "chance, 1: always). Repeat or "
    f"comma-separate: any one that holds is a leak (exit 1). Default: {','.join(DEFAULT_FAIL_ON)}"
    ". Why (bench/results/leak.md): a photo blurred by 8 px at 256 px, layout and colours still "
    "recognisable, leaks 0.18 and by 16 px 0.12; depth-only reconstructions stay under 0.03 "
    "and 0.46 re-identification; one camera above 0.5 is a photo blurred by 2 px."
)


class RecordingCommand(click.Command):
    """A command that remembers its exact argument list, for the report."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        """Keep a copy of the raw arguments before click consumes them."""
        ctx.meta["sfmaudit.argv"] = list(args)
        return super().parse_args(ctx, args)


def _command_line(ctx: click.Context) -> str:
    """The command as typed (shell-quoted)."""
    return shlex.join(["sfmaudit", ctx.info_name or "scan", *ctx.meta.get("sfmaudit.argv", [])])


def _duration(ctx: click.Context, param: click.Parameter, value: str | None) -> float | None:
    """Seconds of `90`, `90s`, `10m` or `1.5h`."""
    if value is None:
        return None
    units = {"s": 1, "m": 60, "h": 3600}
    text = value.strip().lower()
    number, unit = (text[:-1], units[text[-1]]) if text[-1:] in units else (text, 1)
    try:
        seconds = float(number) * unit
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a duration like 90s, 10m or 1h") from None
    if not seconds > 0:
        raise click.BadParameter(f"{value!r}: the budget must be positive")
    return seconds


def _check_size(ctx: click.Context, param: click.Parameter, value: int) -> int:
    """Feature maps go through U-Nets with six 2x poolings: multiples of 64 only."""
    if value < 64 or value % 64:
        raise click.BadParameter(f"{value} is not a positive multiple of 64")
    return value


def _options(*, attrs: bool) -> Callable:
    """Options shared by scan and compare (`attrs`: whether --attrs applies)."""

    def decorate(func: Callable) -> Callable:
        opts = [
            click.option(
                "-o",
                "--out",
                type=click.Path(path_type=Path),
                default=Path("sfmaudit-report"),
                show_default=True,
                help="Report folder (replaced if it holds an earlier report).",
            ),
            click.option(
                "--database",
                type=click.Path(path_type=Path),
                help="COLMAP database.db (descriptors).",
            ),
            click.option(
                "--images",
                type=click.Path(path_type=Path),
                help="Folder of source photos to score against.",
            ),
            click.option(
                "--seed",
                type=int,
                default=0,
                show_default=True,
                help="Seed of every choice (cameras, subsampling, descriptors).",
            ),
            click.option(
                "--models",
                type=click.Path(path_type=Path),
                default=None,
                help="Folder with manifest.json [default: $SFMAUDIT_MODELS or models/].",
            ),
            click.option(
                "--visibility",
                type=click.Choice(VISIBILITY_MODES),
                default=None,
                help="How occluded points are dropped: VisibNet, VisibSparse or not at "
                "all [default: net when installed, else sparse].",
            ),
            click.option(
                "--visib-threshold",
                type=click.FloatRange(0, 1),
                default=VISIB_THRESHOLD,
                show_default=True,
                help="VisibNet probability below which a point is dropped as occluded.",
            ),
            click.option("--no-refine", is_flag=True, help="Stop after CoarseNet."),
            click.option(
                "--subsets/--no-subsets",
                default=True,
                show_default=True,
                help="Also attack with every subset of the attributes (z+D, z+C, z for a "
                "z+D+C map): an attacker may ignore any, and on some maps depth alone "
                "recovers more. --no-subsets is faster and may under-report.",
            ),
            click.option(
                "--release/--no-release",
                default=True,
                show_default=True,
                help="Also attack in the release setting: each registered camera's own "
                "keypoints (shapes and descriptors from the database) decoded into patches. "
                "--no-release is faster and may under-report.",
            ),
            click.option(
                "--reid/--no-reid",
                default=True,
                show_default=True,
                help="Rank each reconstruction's photo among the map's photos with an "
                "ImageNet-pretrained embedding (models/manifest.json's reid entry).",
            ),
            click.option(
                "--frame",
                type=click.Choice(("full", "centre")),
                default="full",
                show_default=True,
                help="Attack and score the whole image, or its central square (the paper's "
                "layout, which misses leaks at the sides).",
            ),
            click.option(
                "--threads",
                type=click.IntRange(min=0),
                default=0,
                show_default=True,
                help="onnxruntime intra-op threads with --jobs 1 (0: one per core).",
            ),
            click.option(
                "--jobs",
                "-j",
                type=click.IntRange(min=1),
                default=None,
                help="Worker processes, one camera each at a time, one onnxruntime thread "
                "each; results identical to --jobs 1 [default: one per core].",
            ),
            click.option(
                "--ray",
                default=None,
                metavar="auto|ADDRESS",
                help="Run the cameras as tasks on a Ray cluster (auto: the running one; "
                "replaces --jobs); results identical to --jobs 1. Needs the ray extra.",
            ),
            click.option(
                "--size",
                type=int,
                default=512,
                show_default=True,
                callback=_check_size,
                help="Short side of the scored image in pixels, a multiple of 64.",
            ),
            click.option(
                "--max-cameras",
                type=click.IntRange(min=1),
                default=None,
                help="Attack only N registered cameras, spread over the map (seeded).",
            ),
            click.option(
                "--time-budget",
                callback=_duration,
                default=None,
                metavar="DURATION",
                help="Scan cameras in an order spread over the map until this is spent "
                "(90s, 10m, 1h); the report says how many were scanned, and the interval of "
                "the mean leak says how sure that is.",
            ),
            click.option(
                "--reconstruction",
                type=click.IntRange(min=0),
                default=0,
                show_default=True,
                help="Which reconstruction of a file holding several (OpenSfM): 0 is the largest.",
            ),
            click.option(
                "--baseline",
                type=click.Path(path_type=Path, dir_okay=False),
                default=None,
                metavar="SUMMARY",
                help="The last release's summary.json: scan its cameras (and the new ones) with "
                "its settings, report the change per camera and overall, and gate on "
                "delta_ thresholds (e.g. --fail-on delta_leak>0.02).",
            ),
            click.option(
                "--markdown",
                type=click.Path(path_type=Path, dir_okay=False),
                default=None,
                metavar="FILE",
                help="Also write a short markdown summary (verdict, gate, top cameras) there; "
                "in GitHub Actions it is appended to $GITHUB_STEP_SUMMARY as well.",
            ),
            click.option(
                "--artifact",
                default=None,
                metavar="NAME",
                help="The CI artifact the report folder is uploaded as (linked from the "
                "markdown summary).",
            ),
            click.option(
                "--virtual",
                type=click.IntRange(0, 64),
                default=DEFAULT_VIRTUAL,
                show_default=True,
                help="Virtual viewpoints aimed at the densest points, added when photos "
                "are missing or poses stripped (never scored).",
            ),
            click.option("--fail-on", multiple=True, metavar="EXPR", help=FAIL_ON_HELP),
            click.option(
                "--quiet",
                "-q",
                is_flag=True,
                help="No progress bars or tables (warnings and errors still print).",
            ),
            click.option(
                "--json",
                "as_json",
                is_flag=True,
                help="Print summary.json to stdout (human output goes to stderr).",
            ),
        ]
        if attrs:
            opts.append(
                click.option(
                    "--attrs",
                    default=None,
                    metavar="z,D,C",
                    help="Attack with this subset of the map's attributes [default: all it has].",
                )
            )
        for opt in reversed(opts):
            func = opt(func)
        return func

    return decorate


# ---------------------------------------------------------------- shared pipeline


def _gate(values: tuple[str, ...]) -> Gate:
    """Parsed --fail-on (or the defaults)."""
    try:
        return Gate.parse(values)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--fail-on'") from None


def _jobs(opts: dict) -> int:
    """Worker processes: --jobs, or one per core."""
    return opts.get("jobs") or os.cpu_count() or 1


def _scan_options(opts: dict) -> ScanOptions:
    """The typed options of scan and compare."""
    return ScanOptions(
        size=opts["size"],
        seed=opts["seed"],
        max_cameras=opts["max_cameras"],
        virtual=opts["virtual"],
        models_dir=opts["models"],
        visibility=opts["visibility"],
        visib_threshold=opts["visib_threshold"],
        refine=not opts["no_refine"],
        threads=1 if _jobs(opts) > 1 else opts["threads"],
        attrs=opts.get("attrs"),
        subsets=opts["subsets"],
        release=opts["release"],
        frame=opts["frame"],
        reid=opts["reid"],
        time_budget=opts["time_budget"],
    )


def _execute(
    ctx: click.Context,
    map_spec: str,
    opts: dict,
    specs: list[StripSpec | None],
    compare: bool,
    run: Callable[[Request, Ui], Audit] = audit,
) -> tuple[Ui, dict]:
    """The CLI's request through the API (`run`: audit, or compare's search), printing as it
    goes; returns the summary."""
    ui = Ui(opts["quiet"], opts["as_json"])
    request = Request(
        map_spec,
        tuple(specs),
        _scan_options(opts),
        _gate(opts["fail_on"]),
        compare=compare,
        out=opts["out"],
        database=opts["database"],
        images=opts["images"],
        jobs=_jobs(opts),
        ray=opts["ray"],
        utility=Utility(opts.get("queries"), opts.get("scale")) if opts.get("utility") else None,
        require_recall=opts.get("require_recall"),
        command=_command_line(ctx),
        baseline=opts["baseline"],
        reconstruction=opts["reconstruction"],
        markdown=opts["markdown"],
        artifact=opts["artifact"],
        tour=opts.get("tour", False),
    )
    try:
        return ui, run(request, ui).summary
    except OptionError as e:
        raise click.BadParameter(str(e), param_hint=f"'{e.option}'") from None


def _say_unscored(ui: Ui, summary: dict, most: int = 5) -> None:
    """One line per camera that cost the map a score (a bad photo, a refused database)."""
    lost = [c for c in summary["cameras"] if not c["scored"] and c.get("note")]
    lost = [c for c in lost if c["note"] != "no photo" and c["kind"] == "registered"]
    for camera in lost[:most]:
        ui.note(f"{camera['name']}: not scored: {camera['note']}")
    if len(lost) > most:
        ui.note(f"... and {len(lost) - most} more cameras not scored (the report lists them)")


def _say_change(ui: Ui, summary: dict) -> None:
    """The change since the baseline in one line, and the cameras that moved most."""
    change = summary.get("change")
    if not change:
        return
    leak = change["overall"].get("leak")
    moved = [c for c in change["cameras"] if c["delta"].get("leak") is not None][:3]
    text = f"since the baseline: {change['cameras_compared']} cameras compared"
    if leak is not None:
        lo, hi = leak["ci"]
        text += f", mean leak {leak['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    text += f", {len(change['new_cameras'])} new, {len(change['gone_cameras'])} gone"
    if moved:
        text += "; most: " + ", ".join(f"{c['camera']} {c['delta']['leak']:+.3f}" for c in moved)
    ui.note(text)


def _finish(
    ctx: click.Context,
    ui: Ui,
    summary: dict,
    as_json: bool,
    out: Path,
    status: str,
    detail: str,
    exit_code: int,
) -> None:
    """Print the verdict (and JSON), then exit with the gate's code."""
    ui.verdict(status, detail, out)
    if as_json:
        click.echo(json.dumps(summary, indent=2, allow_nan=False))
    if status == "unscored":
        why = (
            "no viewpoint had a photo to score against (give --images DIR)"
            if not summary["map"]["attributes"]["photos"]
            else "no viewpoint could be scored (each camera's note says why)"
        )
        click.echo(
            f"sfmaudit: error: {summary['map']['source']}: {why}; the report in {out} shows "
            "unscored reconstructions",
            err=True,
        )
    ctx.exit(exit_code)


def _strip_spec(items: tuple[str, ...], keep: float, seed: int) -> StripSpec | None:
    """--strip/--keep of `scan` as one spec, or None when nothing is stripped."""
    if not items and keep == 1.0:
        return None
    try:
        check_keep(keep)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--keep'") from None
    try:
        return StripSpec.parse(items, keep=keep, seed=seed)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--strip'") from None


# ---------------------------------------------------------------- scan


@click.command(cls=RecordingCommand)
@click.argument("map_spec", metavar="MAP")
@_options(attrs=True)
@click.option(
    "--strip",
    "strip_items",
    multiple=True,
    metavar="WHAT",
    help="Scan the map as it would ship without: color, sift, keypoints (their shapes and "
    "the unmatched ones), keep=<fraction> "
    "(repeat or comma-separate to compose).",
)
@click.option(
    "--keep",
    type=float,
    default=1.0,
    show_default=True,
    help="Scan a seeded subsample keeping this fraction of the points.",
)
@click.option(
    "--tour",
    is_flag=True,
    help="Add a short video through the map to report.html (60 frames at 256², 6 fps; "
    "sfmaudit tour makes longer ones), and open each camera's reconstruction, reference and "
    "photo at full size from its thumbnail. Needs the tour extra for MP4.",
)
@click.pass_context
def scan(ctx: click.Context, map_spec: str, **opts) -> None:
    """Attack MAP at every registered camera and report how much of the scene leaks.

    Renders the points each camera sees (the whole frame), runs every attack its attributes
    allow (the ONNX cascade from the models manifest on them and on each subset, and colour
    interpolation), scores the best against the camera's photo and against no-information
    guesses (the leak score; SSIM, MAE, PSNR), ranks the photo among the map's photos
    (re-identification) and applies the --fail-on gate. Writes OUT/report.html, summary.json
    and junit.xml.

    Exit status: 0 no threshold crossed; 1 leak over a threshold; 2 usage or input error,
    including a map none of whose cameras could be scored (the report is still written).
    """
    spec = _strip_spec(opts["strip_items"], opts["keep"], opts["seed"])
    ui, summary = _execute(ctx, map_spec, opts, [spec], compare=False)
    print_scan(ui, summary)
    _say_unscored(ui, summary)
    _say_change(ui, summary)
    detail = "; ".join(summary["triggered"]) or (
        "no threshold crossed" if summary["verdict"] == "pass" else "nothing measured"
    )
    if summary["attack"] == "interpolation":
        detail += " (interpolation attack only)"
    _finish(
        ctx,
        ui,
        summary,
        opts["as_json"],
        opts["out"],
        summary["verdict"],
        detail,
        summary["exit_code"],
    )


# ---------------------------------------------------------------- compare


def _variant_specs(
    items: tuple[str, ...], keeps: tuple[float, ...], seed: int, search: bool = False
) -> list[StripSpec]:
    """One what-if variant per --strip value and per --keep value, duplicates dropped."""
    if not items and not keeps:
        if search:
            return []
        raise click.UsageError(
            "nothing to compare: give at least one --strip or --keep (or --search)"
        )
    try:
        return variant_specs(items, keeps, seed)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--strip'/'--keep'") from None


def _budget(ctx: click.Context, param: click.Parameter, value: str | None) -> Budget | None:
    """--search-budget: a number of variants (8) or a duration (90s, 10m, 1h)."""
    try:
        return None if value is None else Budget.parse(value)
    except ValueError as e:
        raise click.BadParameter(str(e)) from None


def _check_search(opts: dict) -> Budget | None:
    """The search's budget when --search is on (None: off); usage errors for what it cannot do."""
    if not opts["search"]:
        if opts["search_budget"] is not None:
            raise click.UsageError("--search-budget needs --search")
        return None
    for option, why in (
        ("utility", "the search needs the utility measure (drop --no-utility)"),
        ("ray", "the search runs in this process, keeping its memo (drop --ray)"),
        ("time_budget", "bound the search by --search-budget, not --time-budget"),
    ):
        given = opts[option]
        if (option == "utility" and not given) or (option != "utility" and given):
            raise click.UsageError(f"--search: {why}")
    return opts["search_budget"] or Budget.parse(DEFAULT_BUDGET)


@click.command(cls=RecordingCommand)
@click.argument("map_spec", metavar="MAP")
@_options(attrs=False)
@click.option(
    "--strip",
    "strip_items",
    multiple=True,
    metavar="WHAT",
    help="One what-if variant per use: color, sift, keypoints, keep=<fraction>, or a comma list "
    "of them stripped together (e.g. color,sift).",
)
@click.option(
    "--keep",
    "keeps",
    type=float,
    multiple=True,
    metavar="FRACTION",
    help="One what-if variant per use: a seeded subsample keeping this fraction (repeat "
    "for a sweep: --keep 0.5 --keep 0.2 --keep 0.1).",
)
@click.option(
    "--utility/--no-utility",
    default=True,
    show_default=True,
    help="Localise held-out photos against each variant (SIFT, 2D-3D matching, absolute "
    "pose) and show what it still does beside the leak it removes.",
)
@click.option(
    "--queries",
    type=click.IntRange(min=1),
    default=None,
    help="Localise a seeded sample of N registered photos [default: the scored cameras].",
)
@click.option(
    "--scale",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    metavar="METRES_PER_UNIT",
    help="Metres per map unit: recall at hloc's (0.25 m, 2°), (0.5 m, 5°), (5 m, 10°) "
    "[default: 1 %, 2.5 %, 10 % of the scene extent].",
)
@click.option(
    "--require-recall",
    type=click.FloatRange(0, 1),
    default=None,
    metavar="R",
    help="Advise only variants that keep recall >= R at the middle threshold (the others are "
    "ranked after them) [default: 90 % of the unstripped map's recall].",
)
@click.option(
    "--search",
    is_flag=True,
    help="Also search the strips (colour, SIFT, keypoint shapes, unmatched keypoints, "
    "subsamples of 50/20/10 %, and their compositions) for the front of leak against recall "
    "and bytes, reusing every reconstruction; advise the front's least-leaking point that "
    "keeps the recall (docs/search.md). Runs in this process.",
)
@click.option(
    "--search-budget",
    callback=_budget,
    default=None,
    metavar="N|DURATION",
    help=f"Bound the search: variants it scans (8) or time (10m) [default: {DEFAULT_BUDGET}].",
)
@click.pass_context
def compare(ctx: click.Context, map_spec: str, **opts) -> None:
    """Scan MAP and what-if stripped variants of it on the same cameras, side by side.

    The unstripped map is the baseline. Each --strip value is one variant (comma-separated
    items are stripped together) and so is each --keep value: `--strip color --strip sift
    --strip color,sift --keep 0.2` compares five maps. Every variant is attacked with the
    model of its own attributes (and their subsets), at the same viewpoints and seed, and
    ranked by how much mean leak it removes; held-out photos are localised against each to
    show what it still does (--no-utility skips it). The --fail-on gate gives each variant a
    verdict.

    Exit status: 0 done; 2 usage or input error, including a map with no photo to score
    against (the report is still written).
    """
    budget = _check_search(opts)
    specs = _variant_specs(opts["strip_items"], opts["keeps"], opts["seed"], budget is not None)
    if opts["require_recall"] is not None and not opts["utility"]:
        raise click.UsageError("--require-recall needs the utility measure (drop --no-utility)")
    if budget is None:
        ui, summary = _execute(ctx, map_spec, opts, [None, *specs], compare=True)
    else:  # in this process (its memo stays here): --threads, not --jobs

        def run(request: Request, ui: Ui) -> Audit:
            return search_audit(request, budget, ui)

        ui, summary = _execute(ctx, map_spec, {**opts, "jobs": 1}, [None, *specs], True, run)
    records = summary["variants"]
    print_compare(ui, summary)
    base = records[0]
    if base["verdict"] == "unscored":
        status, detail, code = "unscored", "nothing measured", EXIT_UNSCORED
    else:
        status, code = base["verdict"], 0
        detail = f"baseline {base['verdict']}"
        advice = summary["recommendation"]
        if advice:
            detail += f"; advised: {advice['label']} ({cost_text(advice)})"
        elif summary["recall_rule"]["measured"]:
            detail += f"; no variant keeps {rule_text(summary['recall_rule'])}"
        else:
            detail += "; no variant removes leak"
    _finish(ctx, ui, summary, opts["as_json"], opts["out"], status, detail, code)
