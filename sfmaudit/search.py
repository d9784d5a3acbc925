"""`compare --search`: the Pareto front of leak against recall and bytes, over the strips.

The space is every composition of the single steps that strip something the map has: colour,
SIFT, keypoint shapes, unmatched keypoints and seeded subsamples at `FRACTIONS`. A composition
keeps the stronger of two steps that cover each other (keep 20 % over keep 50 %, no SIFT over no
keypoints), so the space is a small lattice (31 releases of a map with all four attributes).
A beam search walks up it from the unstripped map:

1. round 0 scans the baseline and the hand-given variants (`--strip`, `--keep`);
2. each round takes every one-step extension of the `BEAM` least-leaking variants that keep the
   recall `compare` asks for (90 % of the baseline's, or `--require-recall`);
3. each candidate is localised first (cheap, and shared by variants that hold the same points)
   and sized. One below the recall rule is not scanned, nor extended: stripping more never
   localises better. Nor is one that another strips more than, localising at least as well in
   no more bytes: an attacker of the first can run every attack on the second, so it leaks at
   least as much (the report's dominance) and cannot beat it on the front;
4. the rest are scanned, the children of the least-leaking parents first, until the budget
   (variants scanned by the search, or seconds) is spent or no useful variant has an untried
   extension.

Every reconstruction is memoised per view across all rounds by content fingerprint and attack
key (`attack.ViewContext`), so a variant that only removes an attribute of a scanned one costs
the reconstructions its own attacks do not share, not a scan: what costs is each new set of
points (a subsample, unmatched keypoints dropped).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from .advice import RECALL_AT, exclusion, recall_rule
from .cascade import SessionCache
from .plan import ScanOptions, ScanPlan, Variant, open_decoder, variant
from .report import ReportFolder, write_thumbs
from .results import CameraResult
from .scan import THUMB, scan_variant, view_photo
from .sfmmap import SfmMap
from .strip import COLOR, KEYPOINTS, SIFT, UNMATCHED, Strip, StripSpec, Subsample, release_size

FRACTIONS = (0.5, 0.2, 0.1)  # the subsamples tried (one seed: the fractions are nested)
BEAM = 2  # parents extended per round
DEFAULT_BUDGET = "12"  # variants scanned by the search beside the baseline and the given ones

Localise = Callable[[tuple[Variant, ...]], list[dict]]  # variants -> their utility blocks


@dataclass(frozen=True)
class Budget:
    """How much the search may scan: a number of variants, or seconds (None: unbounded)."""

    variants: int | None = None
    seconds: float | None = None

    @classmethod
    def parse(cls, text: str | int) -> Budget:
        """'8' (variants) or '90s', '10m', '1.5h' (time); ValueError otherwise."""
        value = str(text).strip().lower()
        units = {"s": 1, "m": 60, "h": 3600}
        try:
            if value[-1:] in units:
                seconds = float(value[:-1]) * units[value[-1]]
                if seconds > 0:
                    return cls(seconds=seconds)
            elif int(value) > 0:
                return cls(variants=int(value))
        except ValueError:
            pass
        raise ValueError(f"{text!r} is not a budget like 8 (variants), 90s, 10m or 1h")

    def spent(self, scanned: int, elapsed: float) -> bool:
        """Whether `scanned` variants or `elapsed` seconds use it up."""
        return (self.variants is not None and scanned >= self.variants) or (
            self.seconds is not None and elapsed >= self.seconds
        )

    def to_dict(self) -> dict:
        """For summary.json."""
        return {"variants": self.variants, "seconds": self.seconds}


# ---------------------------------------------------------------- the space


def search_steps(sfm: SfmMap, seed: int, fractions: Iterable[float] = FRACTIONS) -> list[Strip]:
    """The single steps the search composes: those that strip something this map has."""
    steps: list[Strip] = [COLOR] * (sfm.rgb is not None)
    steps += [SIFT] * (sfm.descriptors is not None)
    steps += [KEYPOINTS, UNMATCHED] * (sfm.keypoints is not None)
    return steps + [Subsample(f, seed) for f in fractions]


def extend(spec: StripSpec | None, step: Strip) -> StripSpec | None:
    """`spec` with `step` added and the steps it covers dropped (None: `spec` covers it)."""
    steps = spec.steps if spec else ()
    if any(s.covers(step) for s in steps):
        return None
    return StripSpec(steps=(*(s for s in steps if not step.covers(s)), step))


def space(steps: list[Strip]) -> set[StripSpec]:
    """Every release the steps compose to, the unstripped map left out."""
    found: set[StripSpec] = set()
    todo: list[StripSpec | None] = [None]
    while todo:
        parent = todo.pop()
        for step in steps:
            child = extend(parent, step)
            if child is not None and child not in found:
                found.add(child)
                todo.append(child)
    return found


def points_key(sfm: SfmMap) -> bytes:
    """What localisation reads of a variant (points, tracks, whether SIFT ships), hashed."""
    digest = hashlib.blake2b(digest_size=16)
    for array in (sfm.xyz, sfm.track_offsets, sfm.track_image_ids, sfm.track_point2D_idxs):
        digest.update(np.ascontiguousarray(array).data)
    digest.update(b"D" if sfm.descriptors is not None else b"-")
    return digest.digest()


# ---------------------------------------------------------------- scanning


class CountingMemo(dict):
    """A view's memo that counts the reconstructions taken from it (a hit reads an item)."""

    hits = 0

    def __getitem__(self, key):
        self.hits += 1
        return super().__getitem__(key)


@dataclass
class Scored:
    """One scanned variant: its results and thumbnails per view, and what it localises."""

    variant: Variant
    results: list[CameraResult]
    thumbs: list[dict[str, str]]
    utility: dict | None
    origin: str  # "baseline" | "given" | "search"
    round: int


@dataclass
class Found:
    """A finished search: every scanned variant in scan order, and how it went."""

    plan: ScanPlan  # the base plan with every scanned variant
    scored: list[Scored]
    skipped: list[tuple[StripSpec, dict]]  # localised, not scanned (their `excluded`: why)
    unexplored: int  # candidates left when the budget ran out
    space: int  # releases in the whole space
    rounds: int
    budget: Budget
    seconds: float
    computed: int  # reconstructions made
    reused: int  # reconstructions taken from the memo
    notes: list[str] = field(default_factory=list)

    @property
    def results(self) -> list[list[CameraResult]]:
        """Per variant, its camera results (summarise's input)."""
        return [s.results for s in self.scored]

    @property
    def thumbs(self) -> list[list[dict[str, str]]]:
        """Per variant, its thumbnails' paths."""
        return [s.thumbs for s in self.scored]

    @property
    def utilities(self) -> list[dict | None]:
        """Per variant, its utility block."""
        return [s.utility for s in self.scored]

    def describe(self) -> dict:
        """summary.json's `search` block."""
        searched = sum(s.origin == "search" for s in self.scored)
        return {
            "budget": self.budget.to_dict(),
            "space": self.space,
            "rounds": self.rounds,
            "scanned": searched,
            "given": sum(s.origin == "given" for s in self.scored),
            "contents": len({s.variant.content for s in self.scored}),
            "skipped": [
                {"label": spec.label, "recall": _recall(u), "reason": u.get("excluded")}
                for spec, u in self.skipped
            ],
            "unexplored": self.unexplored,
            "reconstructions": {"computed": self.computed, "reused": self.reused},
            "seconds": round(self.seconds, 3),
            "notes": list(self.notes),
        }


def _bytes(utility: dict) -> float:
    """The release's bytes in a utility block (inf when unknown: nothing is smaller)."""
    size = utility.get("release")
    return float("inf") if not size else size["model_bytes"] + size["database_bytes"]


def _recall(utility: dict) -> float | None:
    """A utility block's recall at the rule's threshold."""
    return utility["recall"][RECALL_AT]["recall"]


class Searcher:
    """Scans variants at the plan's views, one memo per view kept across every round."""

    def __init__(
        self,
        plan: ScanPlan,
        options: ScanOptions,
        cache: SessionCache,
        folder: ReportFolder,
        localise: Localise,
        reporter=None,  # an api.Reporter: notes and progress (None: silent)
    ):
        self.plan, self.options, self.cache = plan, options, cache
        self.folder, self.localise, self.say = folder, localise, reporter
        has_keypoints = plan.sfm.keypoints is not None
        self.decoder = open_decoder(options) if options.release and has_keypoints else None
        self.memos = [CountingMemo() for _ in plan.views]
        self.photos = [view_photo(plan, v) for v in plan.views]
        self.scored: list[Scored] = []
        self.localised: dict[bytes, dict] = {}  # points_key -> utility block
        self.notes: list[str] = []
        self._points: dict[int, tuple[SfmMap, bytes]] = {}

    def points(self, v: Variant) -> bytes:
        """`points_key` of a variant's map, hashed once."""
        if id(v.sfm) not in self._points:
            self._points[id(v.sfm)] = (v.sfm, points_key(v.sfm))  # the map kept: ids stay unique
        return self._points[id(v.sfm)][1]

    def utilities(self, variants: tuple[Variant, ...]) -> list[dict]:
        """Each variant's utility block, localised once per set of points it holds."""
        keys = [self.points(v) for v in variants]
        todo: dict[bytes, Variant] = {}
        for key, v in zip(keys, variants, strict=True):
            if key not in self.localised:
                todo.setdefault(key, v)
        found = dict(zip(todo, self.localise(tuple(todo.values())), strict=True)) if todo else {}
        self.localised.update(found)
        # A variant that shares another's points shares its localisation, not its release size.
        return [
            found[key]
            if todo.get(key) is v
            else {**self.localised[key], "release": release_size(self.plan.sfm, v.spec)}
            for key, v in zip(keys, variants, strict=True)
        ]

    def scan_all(self, todo: list[tuple[Variant, dict | None, str, int]]) -> None:
        """Scan each (variant, utility, origin, round) of `todo`, with progress bars."""
        if not todo:
            return
        if self.say is None:
            for item in todo:
                self.scan(*item)
            return
        with self.say.stages(len(todo) * len(self.plan.views)) as advance:
            for item in todo:
                self.scan(*item, advance)

    def scan(
        self, v: Variant, utility: dict | None, origin: str, round: int, progress=None
    ) -> Scored:
        """Attack `v` at every view (reusing the memo) and keep its results."""
        index = len(self.scored)
        results, thumbs = [], []
        for k in range(len(self.plan.views)):
            result = self._view(k, v, progress)
            thumbs.append(write_thumbs(self.folder, index, result))
            result.thumbs = {}  # on disk now
            results.append(result)
        scored = Scored(v, results, thumbs, utility, origin, round)
        self.scored.append(scored)
        return scored

    def _view(self, k: int, v: Variant, progress=None) -> CameraResult:
        """One variant at one view, as `scan.scan_one_view` does, with the search's memo."""
        view = self.plan.views[k]
        return scan_variant(self.plan, v, view, self.photos[k], self.memos[k], THUMB, progress)

    def run(self, budget: Budget, require_recall: float | None) -> Found:
        """Round 0 (the plan's variants), then the beam search until the budget is spent."""
        start = time.monotonic()
        plan = self.plan
        utilities = self.utilities(plan.variants)
        origins = ["baseline"] + ["given"] * (len(plan.variants) - 1)
        self.scan_all(list(zip(plan.variants, utilities, origins, [0] * len(origins), strict=True)))
        rule = recall_rule({"utility": self.scored[0].utility}, require_recall)
        steps = search_steps(plan.sfm, plan.seed)
        tried = {s.variant.spec or StripSpec() for s in self.scored}
        skipped: list[tuple[StripSpec, dict]] = []
        rounds = unexplored = searched = 0
        while not unexplored and (candidates := self._candidates(steps, tried, rule)):
            if budget.spent(searched, time.monotonic() - start):
                unexplored = len(candidates)
                break
            rounds += 1
            tried.update(candidates)
            useful = self._triage(candidates, rule, skipped)
            for j, (v, util) in enumerate(useful):
                if budget.spent(searched, time.monotonic() - start):
                    unexplored = len(useful) - j
                    break
                self.scan_all([(v, util, "search", rounds)])
                searched += 1
            self._note(
                f"search round {rounds}: {len(candidates)} candidates, "
                f"{len(candidates) - len(useful)} not scanned (below the recall rule, or "
                f"dominated by one that strips more), {len(useful) - unexplored} scanned"
            )
        return Found(
            replace(plan, variants=tuple(s.variant for s in self.scored)),
            self.scored,
            skipped,
            unexplored,
            len(space(steps)),
            rounds,
            budget,
            time.monotonic() - start,
            sum(len(m) for m in self.memos),
            sum(m.hits for m in self.memos),
            self.notes,
        )

    def _triage(
        self, candidates: list[StripSpec], rule: dict, skipped: list[tuple[StripSpec, dict]]
    ) -> list[tuple[Variant, dict]]:
        """The candidates worth scanning, with their utility; the others go to `skipped`.

        Localised first: one below the recall rule is left (stripping more never localises
        better, so it is not extended either), and so is one that another candidate or scanned
        variant dominates without a scan (`_dominated`).
        """
        plan = self.plan
        built = tuple(
            variant(plan.sfm, c, self.options, self.cache, self.decoder) for c in candidates
        )
        useful = []
        for v, util in zip(built, self.utilities(built), strict=True):
            why = exclusion({"utility": util}, rule)
            if why:
                skipped.append((v.spec, {**util, "excluded": why}))
            else:
                useful.append((v, util))
        pool = useful + [(s.variant, s.utility) for s in self.scored]
        for v, util in list(useful):
            better = self._dominated(v, util, pool)
            if better is not None:
                useful.remove((v, util))
                why = f"{better.label} strips more, localises as well and ships no more"
                skipped.append((v.spec, {**util, "excluded": why}))
        return useful

    def _dominated(
        self, v: Variant, util: dict, pool: list[tuple[Variant, dict | None]]
    ) -> Variant | None:
        """A variant of `pool` that strips more than `v`, localises at least as well and ships
        no more bytes: `v` holds it, so leaks at least as much, and cannot beat it anywhere."""
        mine = v.spec or StripSpec()
        for other, theirs in pool:
            spec = other.spec or StripSpec()
            if other is v or spec == mine or not spec.covers(mine) or theirs is None:
                continue
            if _recall(theirs) >= _recall(util) and _bytes(theirs) <= _bytes(util):
                return other
        return None

    def _note(self, text: str) -> None:
        """Tell the reporter, and keep it for summary.json."""
        self.notes.append(text)
        if self.say is not None:
            self.say.note(text)

    def _candidates(self, steps: list[Strip], tried: set[StripSpec], rule: dict) -> list[StripSpec]:
        """The untried one-step extensions of the `BEAM` least-leaking useful variants."""
        parents = []
        for i in sorted(range(len(self.scored)), key=self.mean_leak):
            if exclusion({"utility": self.scored[i].utility}, rule) is None:
                children = self._children(self.scored[i].variant.spec, steps, tried)
                if children:
                    parents.append(children)
            if len(parents) == BEAM:
                break
        return list(dict.fromkeys(c for children in parents for c in children))

    @staticmethod
    def _children(spec: StripSpec | None, steps: list[Strip], tried: set) -> list[StripSpec]:
        """The untried extensions of `spec` by one step."""
        found = (extend(spec, step) for step in steps)
        return [c for c in found if c is not None and c not in tried]

    def mean_leak(self, i: int) -> float:
        """Variant i's mean leak over its cameras, raised to that of every scanned variant it
        holds (as the report's dominance does); inf when none was scored."""
        mine = self.scored[i]
        held = [s for s in self.scored if s is not mine and mine.variant.holds(s.variant)]
        values = []
        for k, result in enumerate(mine.results):
            if result.leak is None:
                continue
            others = [s.results[k].leak for s in held if s.results[k].leak is not None]
            values.append(max([result.leak.ssim, *(o.ssim for o in others)]))
        return float(np.mean(values)) if values else float("inf")
