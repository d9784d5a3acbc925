"""The Python API: scan and compare a map as the CLI does, and get the same summary back.

    from sfmaudit import api
    summary = api.scan("project/", out="report/", size=256, max_cameras=8)
    summary = api.compare("project/", strips=["color", "sift"], keeps=[0.5])

`sfmaudit scan` and `sfmaudit compare` are thin wrappers over `audit`, and so are the bench
scripts and Ray runs: one path from a MAP to summary.json.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

from .baseline import Baseline, models_fingerprint
from .baseline import apply as apply_baseline
from .executor import run_views
from .files import atomic_write
from .markdown import markdown_summary
from .memory import tune_malloc
from .plan import Gate, ScanOptions, ScanPlan, Variant, build_plan
from .report import ReportFolder, write_report, write_thumbs
from .results import CameraResult
from .sfmmap import SfmMap, load_map
from .source import MapSource, open_source
from .strip import StripSpec, release_size
from .summary import summarise
from .utility import variant_utilities


class OptionError(ValueError):
    """An option the map cannot take (e.g. `--attrs` it lacks): a usage error, not bad input."""

    def __init__(self, option: str, problem: str):
        super().__init__(problem)
        self.option = option


class Reporter(Protocol):
    """Where a run says what it does (the CLI's `terminal.Ui`; `Silent` by default)."""

    bars: bool  # whether downloads and stages show progress bars

    def note(self, text: str) -> None:
        """An informational line."""

    def fallback(self, variant: Variant) -> None:
        """A variant is attacked without a trained model."""

    def loading(self, what: str) -> contextlib.AbstractContextManager:
        """Around a step of unknown length."""

    def stages(self, total: int) -> contextlib.AbstractContextManager[Callable[[str], None]]:
        """Around the camera scans; gives `advance(stage)`."""


@dataclass
class Silent:
    """A reporter that keeps what it was told (`notes`) and prints nothing."""

    bars: bool = False
    notes: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        """Kept in `notes`."""
        self.notes.append(text)

    def fallback(self, variant: Variant) -> None:
        """Kept in `notes`."""
        self.notes.append(f"{variant.label}: {variant.attack.fallback}")

    @contextlib.contextmanager
    def loading(self, what: str) -> Iterator[None]:
        """Nothing to show."""
        yield

    @contextlib.contextmanager
    def stages(self, total: int) -> Iterator[Callable[[str], None]]:
        """Nothing to show."""
        yield lambda stage: None


@dataclass(frozen=True)
class Utility:
    """`compare`'s localisation of held-out photos against each variant."""

    queries: int | None = None  # a seeded sample of N registered photos (None: scored cameras)
    scale: float | None = None  # metres per map unit (None: shares of the scene's extent)


@dataclass(frozen=True)
class Request:
    """One audit: the map, its variants (None: as it is), the options and where to write."""

    map: str | Path | SfmMap
    specs: tuple[StripSpec | None, ...] = (None,)
    options: ScanOptions = ScanOptions()
    gate: Gate = field(default_factory=lambda: Gate.parse(()))
    compare: bool = False
    out: Path | None = None  # None: the report is made in a scratch folder and dropped
    database: Path | None = None
    images: Path | None = None
    jobs: int = 1
    ray: str | None = None  # a Ray cluster's address ("auto": the running one)
    utility: Utility | None = None  # compare only: None skips localisation
    require_recall: float | None = None
    command: str | None = None  # what summary.json records as the command
    baseline: Path | None = None  # the previous release's summary.json: scan its cameras
    reconstruction: int = 0  # which of a file's reconstructions (OpenSfM: 0 the largest)
    markdown: Path | None = None  # also write a markdown summary there
    artifact: str | None = None  # the CI artifact the report folder is uploaded as
    tour: bool = False  # scan: a short tour in the report, and full-size images behind thumbnails


@dataclass
class Audit:
    """A finished audit: the summary (summary.json), the plan and every camera's result."""

    summary: dict
    plan: ScanPlan
    results: list[list[CameraResult]]


def scan(
    map: str | Path | SfmMap,
    out: str | Path | None = None,
    *,
    strip: Sequence[str] = (),
    keep: float = 1.0,
    fail_on: Sequence[str] = (),
    jobs: int = 1,
    ray: str | None = None,
    database: str | Path | None = None,
    images: str | Path | None = None,
    reporter: Reporter | None = None,
    tour: bool = False,
    **options,
) -> dict:
    """`sfmaudit scan`: the summary.json of attacking `map` (options: `ScanOptions` fields;
    `tour`: a short video through the map in the report)."""
    opts = _options(options, jobs)
    spec = StripSpec.parse(list(strip), keep=keep, seed=opts.seed) if strip or keep < 1 else None
    request = Request(
        map,
        (spec,),
        opts,
        Gate.parse(tuple(fail_on)),
        out=_path(out),
        database=_path(database),
        images=_path(images),
        jobs=jobs,
        ray=ray,
        tour=tour,
    )
    return audit(request, reporter).summary


def compare(
    map: str | Path | SfmMap,
    out: str | Path | None = None,
    *,
    strips: Sequence[str] = (),
    keeps: Sequence[float] = (),
    utility: bool = True,
    queries: int | None = None,
    scale: float | None = None,
    require_recall: float | None = None,
    fail_on: Sequence[str] = (),
    jobs: int = 1,
    ray: str | None = None,
    database: str | Path | None = None,
    images: str | Path | None = None,
    reporter: Reporter | None = None,
    **options,
) -> dict:
    """`sfmaudit compare`: one variant per item of `strips` (a comma list strips together)
    and per fraction of `keeps`, beside the map as it is."""
    opts = _options(options, jobs)
    request = _compare_request(
        map, out, variant_specs(strips, keeps, opts.seed), opts, fail_on, database, images
    )
    util = Utility(queries, scale) if utility else None
    request = replace(request, jobs=jobs, ray=ray, utility=util, require_recall=require_recall)
    return audit(request, reporter).summary


def _compare_request(map, out, specs, opts, fail_on, database, images) -> Request:
    """A compare of `specs` beside the map as it is."""
    return Request(
        map,
        (None, *specs),
        opts,
        Gate.parse(tuple(fail_on)),
        compare=True,
        out=_path(out),
        database=_path(database),
        images=_path(images),
    )


def variant_specs(items: Sequence[str], keeps: Sequence[float], seed: int) -> list[StripSpec]:
    """One what-if variant per strip item and per keep fraction, duplicates dropped.

    ValueError for a bad item, for none at all, and for one that strips nothing.
    """
    specs = [StripSpec.parse([item], seed=seed) for item in items]
    specs += [StripSpec.parse([], keep=k, seed=seed) for k in keeps]
    unique = list(dict.fromkeys(specs))
    if not unique:
        raise ValueError("nothing to compare: give at least one strip or keep fraction")
    if any(not s.steps for s in unique):
        raise ValueError("a variant strips nothing")
    return unique


def audit(request: Request, reporter: Reporter | None = None) -> Audit:
    """Load, plan, attack, summarise and write the report of one request."""
    from .cluster import RayScan

    say = reporter or Silent()
    tune_malloc()  # forked workers inherit it; Ray workers apply it themselves
    options = request.options
    if request.tour:  # the tour's report also opens every camera's images at full size
        options = replace(options, full_size=True)
    previous = Baseline.load(request.baseline) if request.baseline is not None else None
    if previous is None and any(t.delta for t in request.gate.thresholds):
        raise OptionError("--fail-on", "delta_ thresholds need --baseline PREVIOUS/summary.json")
    # Connected before the map loads: a wrong address fails in seconds, not after the gallery.
    cluster = RayScan.connect(request.ray, options) if request.ray else None
    with contextlib.ExitStack() as stack:
        sfm = _load(stack, request, say)
        source = sfm.source
        new = gone = []
        if previous is not None:
            names = {im.name for im in sfm.images.values() if im.cam_from_world is not None}
            only, new, gone = previous.cameras_to_scan(names)
            options = replace(options, cameras=only)
            say.note(
                f"baseline {request.baseline}: {len(only) - len(new)} cameras again, "
                f"{len(new)} new, {len(gone)} gone"
            )
        out = request.out or Path(stack.enter_context(tempfile.TemporaryDirectory())) / "r"
        folder = stack.enter_context(ReportFolder(out, _protected(source)))
        try:
            plan = build_plan(sfm, list(request.specs), options, request.gate)
        except ValueError as e:
            raise OptionError("--attrs", str(e)) from None
        if previous is not None:
            models = {
                v.label: models_fingerprint({"models": v.attack.models()}) for v in plan.variants
            }
            previous.check(plan.settings, models)
        for v in plan.variants:
            if v.attack.fallback:
                say.fallback(v)
        for text in plan.notes:
            say.note(text)
        results, thumbs = _scan(say, folder, plan, request.jobs, cluster)
        utilities = _utilities(say, plan, request) if request.compare else None
        summary = summarise(
            plan,
            request.command or _command(request),
            results,
            thumbs,
            compare=request.compare,
            utilities=utilities,
            require_recall=request.require_recall,
        )
        summary["settings"] = plan.settings
        if previous is not None:
            apply_baseline(summary, previous, plan.gate.thresholds, new, gone)
        tour = _tour(say, folder, plan, request.jobs) if request.tour else None
        write_report(folder, summary, plan.gate.thresholds, tour)
        folder.commit()
        _markdown(summary, request)
    return Audit(summary, plan, results)


def _markdown(summary: dict, request: Request) -> None:
    """The markdown summary into `request.markdown` and, in GitHub Actions, the step summary."""
    text = None
    if request.markdown is not None:
        text = markdown_summary(summary, request.artifact)
        atomic_write(request.markdown, text)
    step = os.environ.get("GITHUB_STEP_SUMMARY")
    if step:
        text = text or markdown_summary(summary, request.artifact)
        with open(step, "a", encoding="utf-8") as out:  # other steps write there too
            out.write(text + "\n")


def _load(stack: contextlib.ExitStack, request: Request, say: Reporter) -> SfmMap:
    """The request's map: loaded from its source, or as given."""
    if isinstance(request.map, SfmMap):
        return request.map
    source = stack.enter_context(
        open_source(
            str(request.map),
            request.database,
            request.images,
            progress=say.bars,
            reconstruction=request.reconstruction,
        )
    )
    with say.loading("loading map"):
        sfm = load_map(source, request.options.seed)
    say.note("; ".join(f"{k}: {v or 'none found'}" for k, v in source.resolved().items()))
    for text in sfm.notes:  # e.g. a database refused for some images, a photo over the limit
        say.note(text)
    return sfm


def _scan(
    say: Reporter, folder: ReportFolder, plan: ScanPlan, jobs: int, cluster
) -> tuple[list[list[CameraResult]], list[list[dict[str, str]]]]:
    """Attack every view of every variant, writing thumbnails as results come."""
    results: list[list[CameraResult]] = [[] for _ in plan.variants]
    thumbs: list[list[dict[str, str]]] = [[] for _ in plan.variants]
    if cluster is not None:
        say.note(cluster.describe())
    with say.stages(len(plan.views) * len(plan.variants)) as advance:
        for i, result in run_views(plan, jobs=jobs, cluster=cluster, progress=advance):
            thumbs[i].append(write_thumbs(folder, i, result))
            result.thumbs = {}  # on disk now; 200 cameras of arrays need not stay in memory
            result.full = {}
            results[i].append(result)
    done = len(results[0])
    if done < len(plan.views):
        say.note(f"time budget spent: {done} of {len(plan.views)} viewpoints scanned")
    return results, thumbs


def _utilities(say: Reporter, plan: ScanPlan, request: Request) -> list[dict] | None:
    """What each variant still localises, with the size of what it would ship (compare)."""
    if request.utility is None:
        return None
    scored = [v.image_id for v in plan.views if v.photo is not None and v.image_id is not None]
    with say.loading("localising held-out photos against each variant"):
        found = variant_utilities(
            plan.sfm,
            plan.variants,
            scored,
            scale=request.utility.scale,
            queries=request.utility.queries,
            seed=plan.seed,
        )
        sizes = [release_size(plan.sfm, v.spec) for v in plan.variants]
    return [{**u.to_dict(), "release": size} for u, size in zip(found, sizes, strict=True)]


def _protected(source: MapSource | None) -> list[Path]:
    """Paths of the input a report must neither land in nor replace."""
    if source is None:
        return []
    paths = [source.model_dir]
    paths += [p for p in (source.images_dir, source.database) if p is not None]
    if "://" not in source.origin and Path(source.origin).exists():
        paths.append(Path(source.origin))
    return paths


def _options(options: dict, jobs: int) -> ScanOptions:
    """`ScanOptions` from keyword arguments; forked workers need one-thread sessions."""
    opts = ScanOptions(**options)
    if jobs > 1 and opts.threads != 1:
        opts = ScanOptions(**{**options, "threads": 1})
    return opts


def _path(value: str | Path | None) -> Path | None:
    """A path argument as a Path."""
    return None if value is None else Path(value)


def _command(request: Request) -> str:
    """The CLI line the request amounts to, for summary.json."""
    name = "compare" if request.compare else "scan"
    where = "MAP" if isinstance(request.map, SfmMap) else str(request.map)
    args = ["sfmaudit", name, where, "-o", str(request.out or "(none)")]
    for spec in request.specs:
        if spec is not None:
            args += [a for t in spec.tokens for a in ("--strip", t)]
            args += ["--keep", f"{spec.keep:g}"] if spec.keep < 1 else []
    return shlex.join(args)


# ---------------------------------------------------------------- compare --search


def search(
    map: str | Path | SfmMap,
    out: str | Path | None = None,
    *,
    strips: Sequence[str] = (),
    keeps: Sequence[float] = (),
    budget: str | int | None = None,
    queries: int | None = None,
    scale: float | None = None,
    require_recall: float | None = None,
    fail_on: Sequence[str] = (),
    database: str | Path | None = None,
    images: str | Path | None = None,
    reporter: Reporter | None = None,
    **options,
) -> dict:
    """`sfmaudit compare --search`: `compare` of the given variants (none needed) and of the
    releases a beam search over the strips finds (search.py), within `budget` ('8' variants,
    '10m'; None: search.DEFAULT_BUDGET); summary.json's `search` block says what it cost."""
    from .search import DEFAULT_BUDGET, Budget

    opts = _options(options, 1)
    specs = variant_specs(strips, keeps, opts.seed) if strips or keeps else []
    request = _compare_request(map, out, specs, opts, fail_on, database, images)
    request = replace(request, utility=Utility(queries, scale), require_recall=require_recall)
    return search_audit(request, Budget.parse(budget or DEFAULT_BUDGET), reporter).summary


def search_audit(request: Request, budget, reporter: Reporter | None = None) -> Audit:
    """`audit` of a compare that also searches the strips for the front of leak against recall.

    Runs in this process (`jobs` and `ray` are not used): the search keeps one memo of
    reconstructions per view across its rounds, which workers could not share.
    """
    from dataclasses import replace

    from .cascade import SessionCache
    from .search import Searcher

    if request.utility is None:
        raise OptionError("--search", "the search needs the utility measure (drop --no-utility)")
    if request.options.time_budget is not None:
        raise OptionError("--time-budget", "with --search, bound the search by --search-budget")
    say = reporter or Silent()
    options = request.options
    if request.baseline is not None or any(t.delta for t in request.gate.thresholds):
        raise OptionError("--baseline", "a --search compare takes no --baseline")
    with contextlib.ExitStack() as stack:
        sfm = _load(stack, request, say)
        out = request.out or Path(stack.enter_context(tempfile.TemporaryDirectory())) / "r"
        folder = stack.enter_context(ReportFolder(out, _protected(sfm.source)))
        cache = SessionCache(options.threads)
        try:
            plan = build_plan(sfm, list(request.specs), options, request.gate, cache)
        except ValueError as e:
            raise OptionError("--attrs", str(e)) from None
        for v in plan.variants:
            if v.attack.fallback:
                say.fallback(v)
        for text in plan.notes:
            say.note(text)

        def localise(variants: tuple[Variant, ...]) -> list[dict]:
            return _utilities(say, replace(plan, variants=variants), request) or []

        searcher = Searcher(plan, options, cache, folder, localise, say)
        found = searcher.run(budget, request.require_recall)
        summary = summarise(
            found.plan,
            request.command or _command(request) + " --search",
            found.results,
            found.thumbs,
            compare=True,
            utilities=found.utilities,
            require_recall=request.require_recall,
        )
        summary["search"] = found.describe()
        for record, scored in zip(summary["variants"], found.scored, strict=True):
            record["search"] = {"origin": scored.origin, "round": scored.round}
        summary["settings"] = plan.settings
        write_report(folder, summary, plan.gate.thresholds)
        folder.commit()
        _markdown(summary, request)
    return Audit(summary, found.plan, found.results)


# ---------------------------------------------------------------- tours


def tour(
    map: str | Path | SfmMap,
    out: str | Path = "tour.mp4",
    *,
    specs: Sequence[StripSpec | None] = (None,),
    jobs: int = 1,
    ray: str | None = None,
    database: str | Path | None = None,
    images: str | Path | None = None,
    reporter: Reporter | None = None,
    bar=None,
    **options,
) -> dict:
    """`sfmaudit tour`: a video through `map` at `out` and tour.json beside it; returns the
    record tour.json holds. Options: `tour.TourSettings` and `ScanOptions` fields; `specs`:
    the baseline and the side-by-side variants (`tour.tour_specs`).

        api.tour("project/", "tour.mp4", frames=60, fps=6, path="orbit")
    """
    from dataclasses import fields

    from .cluster import RayScan
    from .tour import TourSettings, check_out, run_tour, silent_bar, tour_plan, video_path

    video_path(Path(out))  # a format this machine cannot write fails before the map loads
    names = {f.name for f in fields(TourSettings)}
    settings = TourSettings(**{k: v for k, v in options.items() if k in names})
    rest = {k: v for k, v in options.items() if k not in names or k in ("size", "frame")}
    # No gallery and no virtual views: the tour makes its own viewpoints and ranks no photo.
    opts = _options({**rest, "size": settings.size, "reid": False, "virtual": 0}, jobs)
    say = reporter or Silent()
    request = Request(map, tuple(specs), opts, database=_path(database), images=_path(images))
    cluster = RayScan.connect(ray, opts) if ray else None
    try:
        with contextlib.ExitStack() as stack:
            sfm = _load(stack, request, say)
            check_out(Path(out), _protected(sfm.source))
            plan, note = tour_plan(sfm, list(specs), opts, settings)
            for v in plan.variants:
                if v.attack.fallback:
                    say.fallback(v)
            say.note(note)
            if cluster is not None:
                say.note("Ray cluster: one frame per task")
            run = bar or silent_bar
            done = run_tour(
                plan, Path(out), settings, jobs=jobs, cluster=cluster, bar=run, note=note
            )
    finally:
        if cluster is not None and cluster.owned:
            cluster.ray.shutdown()
    return done.record


def _tour(say: Reporter, folder: ReportFolder, plan: ScanPlan, jobs: int) -> dict:
    """`scan --tour`: a short tour of the scan into the report folder (forked workers: a Ray
    scan's cluster is released once the cameras are done)."""
    from .tour import REPORT_FRAMES, frame_bar, report_tour, silent_bar

    bar = frame_bar() if say.bars else silent_bar
    say.note(f"a {REPORT_FRAMES}-frame tour for the report")
    return report_tour(folder.tmp, plan, jobs=jobs, bar=bar)
