"""The scan's plan, built once: the map, its variants and their attacks, the viewpoints, the gate.

The CLI parses options into `ScanOptions`, the plan turns them into plain typed values, and
every later stage (camera scans, summaries, report) reads only the plan.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from .attack import (
    VISIB_THRESHOLD,
    Attack,
    CascadeAttack,
    PlanContext,
    make_attack,
    planned_attacks,
)
from .cascade import SessionCache, default_models_dir, load_manifest, parse_attrs
from .gate import Gate  # noqa: F401 (re-exported: plans carry one)
from .leak import mean_colour
from .patches import PatchDecoder, load_decoder_entry
from .reidentify import Gallery, open_gallery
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
    subsets: bool = True  # also attack with each subset of a variant's attributes
    release: bool = True  # also attack with each registered camera's own keypoints
    frame: str = "full"  # "full": the whole image; "centre": the paper's central square
    reid: bool = True  # rank each reconstruction's photo among the map's photos
    time_budget: float | None = None  # seconds: scan cameras in spread order until it is spent
    full_size: bool = False  # keep each camera's images at full size for the report's links
    cameras: frozenset[str] | None = None  # only these registered cameras (a baseline's + new)


@dataclass(frozen=True)
class Variant:
    """One version of the map to attack: the baseline, or a what-if strip of it."""

    label: str
    spec: StripSpec | None
    sfm: SfmMap
    attack: CascadeAttack  # its own attack, on every attribute it keeps
    attacks: tuple[Attack, ...]  # everything it runs at a view, its own attack first

    @property
    def subsets(self) -> tuple[CascadeAttack, ...]:
        """The attacks that ignore some of its attributes (an attacker may ignore any)."""
        return tuple(a for a in self.attacks if a.stage == "subsets_s")

    @property
    def patches(self) -> tuple[Attack, ...]:
        """The release-setting attacks (a camera's own keypoint shapes)."""
        return tuple(a for a in self.attacks if a.setting == "release")

    @property
    def content(self) -> tuple[str, ...]:
        """Which points and values it holds: variants alike here share reconstructions."""
        return self.spec.content if self.spec else ()

    @cached_property  # a pass over every point: once per variant, not per camera
    def colour(self) -> np.ndarray | None:
        """The mean colour of its points: a no-information guess that only colour allows."""
        return mean_colour(self.sfm.rgb) if "C" in self.attack.attrs else None

    def holds(self, other: Variant) -> bool:
        """Whether an attacker of this variant has everything `other` has (so can run it)."""
        mine, theirs = self.spec or StripSpec(), other.spec or StripSpec()
        return theirs.covers(mine) and set(other.attack.attrs) <= set(self.attack.attrs)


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
    population: int  # registered cameras that could be scored: what the views sample
    gallery: Gallery | None = None  # the map's photos embedded, for re-identification
    time_budget: float | None = None  # seconds for the camera scans
    settings: dict = field(default_factory=dict)  # what decides the numbers (summary.json)
    full_size: bool = False  # results keep full-size images until the report writes them


def _attack(target: SfmMap, attrs, options: ScanOptions, cache: SessionCache) -> CascadeAttack:
    """The attack on `target` with `attrs` (None: all it has), from the options."""
    models_dir = options.models_dir or default_models_dir()
    return make_attack(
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


def attribute_subsets(attrs: tuple[str, ...]) -> list[tuple[str, ...]]:
    """Every proper subset of `attrs` that keeps depth, largest first (z+D before z)."""
    extra = [a for a in attrs if a != "z"]
    subsets = [
        ("z", *combo)
        for r in range(len(extra) - 1, -1, -1)
        for combo in itertools.combinations(extra, r)
    ]
    return subsets


def open_decoder(options: ScanOptions) -> PatchDecoder | None:
    """The installed descriptor decoder, or None (the release setting is then not attacked)."""
    entry = load_decoder_entry(options.models_dir or default_models_dir())
    return None if entry is None else PatchDecoder(entry, max(1, options.threads))


def variant(
    sfm: SfmMap,
    spec: StripSpec | None,
    options: ScanOptions,
    cache: SessionCache,
    decoder: PatchDecoder | None = None,
) -> Variant:
    """The map stripped by `spec`, its own attack, and every registered attack on it."""
    target = strip(sfm, spec) if spec else sfm
    attrs = parse_attrs(options.attrs, target.attributes) if options.attrs else None
    attack = _attack(target, attrs, options, cache)
    subsets: tuple[CascadeAttack, ...] = ()
    if options.subsets and attack.cascade is not None:
        found = [_attack(target, sub, options, cache) for sub in attribute_subsets(attack.attrs)]
        # A subset without a model would only repeat the interpolation floor.
        subsets = tuple(replace(a, stage="subsets_s") for a in found if a.cascade is not None)
    where = PlanContext(
        target,
        attack,
        subsets,
        decoder,
        models_dir=options.models_dir,
        threads=max(1, options.threads),
    )
    attacks = planned_attacks(where)
    label = spec.label if spec else "unstripped"
    return Variant(label, spec, target, attack, attacks)


def settings(sfm: SfmMap, options: ScanOptions) -> dict:
    """The options that decide a scan's numbers, and the map's registered images: what a
    later release's `--baseline` scan must share and compare cameras by."""
    names = sorted(im.name for im in sfm.images.values() if im.cam_from_world is not None)
    keys = ("size", "seed", "frame", "visibility", "visib_threshold", "refine", "subsets")
    keys += ("release", "reid", "virtual", "attrs")
    return {k: getattr(options, k) for k in keys} | {"map_images": names}


def _population(sfm: SfmMap) -> int:
    """Registered, posed, attackable images with a photo: the cameras a scan can score."""
    return sum(
        im.cam_from_world is not None
        and not getattr(im, "problem", None)
        and sfm.photo_path(im) is not None
        for im in sfm.images.values()
    )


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
    decoder = open_decoder(options) if options.release and sfm.keypoints is not None else None
    variants = tuple(variant(sfm, spec, options, cache, decoder) for spec in specs)
    views, notes = plan_views(
        sfm,
        options.max_cameras,
        options.virtual,
        options.seed,
        options.size,
        options.frame,
        spread=options.time_budget is not None,
        only=options.cameras,
    )
    population = _population(sfm)
    gallery = None
    if options.reid and population:
        gallery, note = open_gallery(sfm, options.models_dir, options.threads)
        notes.append(note)
    return ScanPlan(
        sfm,
        variants,
        tuple(views),
        tuple(notes),
        gate,
        options.size,
        options.seed,
        population,
        gallery,
        options.time_budget,
        settings(sfm, options),
        full_size=options.full_size,
    )
