"""The scan's plan, built once: the map, its variants and their attacks, the viewpoints, the gate.

The CLI parses options into `ScanOptions`, the plan turns them into plain typed values, and
every later stage (camera scans, summaries, report) reads only the plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .attack import VISIB_THRESHOLD, Attack, make_attack
from .cascade import SessionCache, default_models_dir, load_manifest, parse_attrs
from .gate import DEFAULT_FAIL_ON, Threshold, parse_gate
from .sfmmap import SfmMap
from .strip import StripSpec, strip
from .viewpoints import DEFAULT_VIRTUAL, View, plan_views


@dataclass(frozen=True)
class ScanOptions:
    """What the user asked for, as plain values (the CLI's options after parsing)."""

    size: int = 512
    seed: int = 0
    max_cameras: int | None = None
    virtual: int = DEFAULT_VIRTUAL
    models_dir: Path | None = None
    visibility: str | None = None  # net | sparse | none; None: net when installed
    visib_threshold: float = VISIB_THRESHOLD
    refine: bool = True
    threads: int = 0
    attrs: str | None = None  # `--attrs z,D`: checked against each variant's attributes
    fail_on: tuple[str, ...] = ()


@dataclass(frozen=True)
class Gate:
    """The `--fail-on` thresholds in force, and whether they are the defaults."""

    thresholds: tuple[Threshold, ...]
    defaults: bool

    @classmethod
    def parse(cls, values: tuple[str, ...]) -> Gate:
        """The gate of `--fail-on` values (the defaults when none); ValueError if malformed."""
        return cls(parse_gate(values or DEFAULT_FAIL_ON), not values)

    def to_dict(self) -> dict:
        """The gate as given, for summary.json."""
        return {"fail_on": [t.text for t in self.thresholds], "defaults": self.defaults}


@dataclass(frozen=True)
class Variant:
    """One version of the map to attack: the baseline, or a what-if strip of it."""

    label: str
    spec: StripSpec | None
    sfm: SfmMap
    attack: Attack


@dataclass(frozen=True)
class ScanPlan:
    """Everything a scan does, decided before the first camera is rendered."""

    sfm: SfmMap  # the map as loaded (viewpoints and photos come from it)
    variants: tuple[Variant, ...]  # the baseline first
    views: tuple[View, ...]
    notes: tuple[str, ...]  # what planning decided that a reader should know
    gate: Gate
    size: int
    seed: int


def variant(sfm: SfmMap, spec: StripSpec | None, options: ScanOptions, cache: SessionCache):
    """The map stripped by `spec` and the attack on what it keeps."""
    target = strip(sfm, spec) if spec else sfm
    attrs = parse_attrs(options.attrs, target.attributes) if options.attrs else None
    models_dir = options.models_dir or default_models_dir()
    attack = make_attack(
        target,
        load_manifest(models_dir),
        cache,
        attrs=attrs,
        visibility=options.visibility,
        threshold=options.visib_threshold,
        refine=options.refine,
        size=options.size,
        models_dir=models_dir,
    )
    return Variant(spec.label if spec else "unstripped", spec, target, attack)


def build_plan(
    sfm: SfmMap,
    specs: list[StripSpec | None],
    options: ScanOptions,
    gate: Gate,
    cache: SessionCache | None = None,
) -> ScanPlan:
    """The plan of attacking `sfm` stripped by each of `specs` (None: as it is).

    Raises ValueError for `--attrs` the map does not have, InputError for bad models.
    """
    cache = cache or SessionCache(options.threads)
    variants = tuple(variant(sfm, spec, options, cache) for spec in specs)
    views, notes = plan_views(
        sfm, options.max_cameras, options.virtual, options.seed, options.size
    )
    return ScanPlan(sfm, variants, tuple(views), tuple(notes), gate, options.size, options.seed)
